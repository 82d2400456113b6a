"""Geometry and bonds of the bonded-particle stalk, and its data file."""

from __future__ import annotations

import math

import numpy as np
import pytest

from demcal.errors import DemcalError
from demcal.experiments.bending.bond_stiffness import BondStiffness, bond_types
from demcal.experiments.bending.datafile import count_lines, data_file_text
from demcal.experiments.bending.stalk import StalkGeometry, build_stalk, layer_layout


def test_hollow_tube_counts_and_positions() -> None:
    g = StalkGeometry(outer_diameter=4.45e-3, wall_thickness=0.5e-3, length=50e-3, particle_radius=0.5e-3,
                      ring_bracing=1)
    s = build_stalk(g)
    (radius, n), = s.layers
    assert radius == pytest.approx(4.45e-3 / 2 - 0.5e-3)
    assert n == round(2 * math.pi * radius / 1e-3) == 11
    rings = 50
    assert s.n_particles == rings * n
    # Outer particle surfaces touch the outer diameter.
    rr = np.hypot(s.positions[:, 1], s.positions[:, 2]) + g.particle_radius
    assert np.allclose(rr, g.outer_diameter / 2)
    # Rings one diameter apart, centred on x = 0.
    xs = np.unique(np.round(s.positions[:, 0], 12))
    assert np.allclose(np.diff(xs), 1e-3)
    assert xs.mean() == pytest.approx(0.0, abs=1e-12)
    counts = {c: int(np.sum(s.bond_class == c)) for c in ("axial", "ring", "diagonal", "chord", "radial")}
    assert counts == {"axial": (rings - 1) * n, "ring": rings * n, "diagonal": 2 * (rings - 1) * n,
                      "chord": 0, "radial": 0}


def test_bonds_unique_ordered_and_at_rest_lengths() -> None:
    s = build_stalk(StalkGeometry(6e-3, 2e-3, 30e-3, 0.5e-3, ring_bracing=3))
    assert np.all(s.bonds[:, 0] < s.bonds[:, 1])
    assert len({tuple(b) for b in s.bonds.tolist()}) == len(s.bonds)
    r0 = s.rest_lengths()
    a = 1e-3
    assert np.allclose(r0[s.bond_class == "axial"], a)
    for lay, (radius, n) in enumerate(s.layers):
        in_lay = s.layer[s.bonds[:, 0]] == lay
        c = 2 * radius * math.sin(math.pi / n)
        assert np.allclose(r0[(s.bond_class == "ring") & in_lay], c)
        assert np.allclose(r0[(s.bond_class == "diagonal") & in_lay], math.hypot(a, c))
        # chords skip one and two neighbours: every chord has one of the two lengths, and both occur
        chords = r0[(s.bond_class == "chord") & in_lay]
        is_skip = [np.isclose(chords, 2 * radius * math.sin(m * math.pi / n), rtol=1e-12, atol=0) for m in (2, 3)]
        assert np.all(is_skip[0] | is_skip[1]) and is_skip[0].any() and is_skip[1].any()
    # Two layers: every inner particle has two radial bonds to the outer layer, about one diameter long.
    assert len(s.layers) == 2
    radial = r0[s.bond_class == "radial"]
    assert len(radial) == 2 * s.layers[1][1] * (s.ring.max() + 1)
    assert np.all((radial > 0.95e-3) & (radial < 1.3e-3))
    # No bond longer than a diagonal or one through the tube.
    assert r0.max() < 2 * s.layers[0][0]


def test_small_ring_has_no_duplicate_bonds() -> None:
    # 4 particles per ring: the second-neighbour chord from both ends is the same pair.
    s = build_stalk(StalkGeometry(2.3e-3, 0.5e-3, 5e-3, 0.5e-3, ring_bracing=4))
    assert s.layers[0][1] == 4
    assert len({tuple(b) for b in s.bonds.tolist()}) == len(s.bonds)
    assert int(np.sum(s.bond_class == "chord")) == 2 * 5


def test_solid_rod_layers_and_axis_line() -> None:
    g = StalkGeometry(7e-3, None, 20e-3, 0.5e-3)
    layers, axis_line = layer_layout(g)
    assert g.solid
    assert [round(r * 1e3, 6) for r, _ in layers] == [3.0, 2.0, 1.0]
    assert axis_line  # innermost layer at 1 mm: a centre particle fits one diameter inside it
    s = build_stalk(g)
    centre = np.flatnonzero(s.layer == -1)
    assert len(centre) == 20
    assert np.allclose(s.positions[centre, 1:], 0.0)
    # Each centre particle: spokes to the innermost layer, axial bonds to its neighbours on the axis.
    spokes = (s.bond_class == "radial") & np.isin(s.bonds, centre).any(axis=1)
    assert int(np.sum(spokes)) == 20 * layers[-1][1]
    # 8 mm rod: the innermost layer sits at 0.5 mm, too close to the axis for a centre line.
    layers8, axis8 = layer_layout(StalkGeometry(8e-3, 4e-3, 20e-3, 0.5e-3))
    assert round(layers8[-1][0] * 1e3, 6) == 0.5 and not axis8


@pytest.mark.parametrize("kwargs", [
    {"outer_diameter": 1e-3, "wall_thickness": 0.5e-3, "length": 0.05},
    {"outer_diameter": 4e-3, "wall_thickness": -1e-3, "length": 0.05},
    {"outer_diameter": 4e-3, "wall_thickness": 0.5e-3, "length": 1e-3},
    {"outer_diameter": 4e-3, "wall_thickness": 0.5e-3, "length": 0.05, "particle_radius": 0.0},
])
def test_invalid_geometry_is_refused(kwargs: dict[str, float]) -> None:
    with pytest.raises(DemcalError):
        StalkGeometry(**kwargs)


def test_data_file_sections_match_stalk() -> None:
    s = build_stalk(StalkGeometry(4.45e-3, 0.5e-3, 10e-3))
    type_of, table = bond_types(s, BondStiffness(5e8, 6.35e8, 0.5e-3))
    box = ((-0.02, 0.02), (-0.01, 0.01), (-0.02, 0.02))
    text = data_file_text(s, type_of, len(table), 1642.0, box)
    assert f"{s.n_particles} atoms" in text
    assert f"{len(s.bonds)} bonds" in text
    assert f"{len(table)} bond types" in text
    assert count_lines(text, "Atoms") == s.n_particles
    assert count_lines(text, "Bonds") == len(s.bonds)
    atoms = text.split("\nAtoms\n")[1].split("\nBonds\n")[0].split()
    first = atoms[:8]
    # id type x y z diameter density molecule
    assert first[0] == "1" and first[1] == "1" and float(first[5]) == pytest.approx(1e-3)
    assert float(first[6]) == pytest.approx(1642.0) and first[7] == "1"
    bonds = np.array(text.split("\nBonds\n")[1].split(), dtype=int).reshape(-1, 4)
    assert bonds[:, 2:].min() >= 1 and bonds[:, 2:].max() <= s.n_particles
    assert set(bonds[:, 1]) == set(range(1, len(table) + 1))
