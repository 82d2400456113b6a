"""Mapping of per-unit-area bond stiffness to harmonic springs, and the equivalent beam."""

from __future__ import annotations

import math

import numpy as np
import pytest

from demcal.errors import DemcalError
from demcal.experiments.bending.beam import (
    equivalent_beam,
    lattice_cell,
    modulus_from_stiffness,
    three_point_deflection,
    tube_second_moment,
    tube_shear_coefficient,
)
from demcal.experiments.bending.bond_stiffness import BondStiffness, bond_types, diagonal_spring, spring_constants
from demcal.experiments.bending.stalk import StalkGeometry, build_stalk


def test_normal_bonds_get_kn_times_area_and_K_is_half() -> None:
    s = build_stalk(StalkGeometry(4.45e-3, 0.5e-3, 10e-3, ring_bracing=2))
    bs = BondStiffness(5e8, 6.35e8, 0.5e-3)
    k = spring_constants(s, bs)
    area = math.pi * 0.5e-3**2
    for cls in ("axial", "ring", "chord"):
        assert np.allclose(k[s.bond_class == cls], 5e8 * area)
    type_of, table = bond_types(s, bs)
    for b, t in zip(k, type_of, strict=True):
        assert pytest.approx(b / 2) == table[t - 1].K
    # Rest lengths of the types reproduce the bond lengths to the grouping resolution.
    r0 = np.array([table[t - 1].r0 for t in type_of])
    assert np.allclose(r0, s.rest_lengths(), atol=1e-9)


def test_diagonal_carries_kt_area_of_shear() -> None:
    bs = BondStiffness(5e8, 6.35e8, 0.5e-3)
    a, c = 1e-3, 0.9e-3
    kd = diagonal_spring(bs, a, c)
    # Shear u between two rings: two diagonals pull back with 2 kd (c/d)^2 u around the ring.
    d2 = a * a + c * c
    assert 2 * kd * c * c / d2 == pytest.approx(bs.tangential * bs.area)
    assert diagonal_spring(bs, a, a) == pytest.approx(bs.tangential * bs.area)
    cell = lattice_cell(1.0, 1.0, kd, a, c)
    assert cell.k_shear == pytest.approx(bs.tangential * bs.area)


def test_lattice_cell_square_closed_form() -> None:
    # Square cell, k_a = k_c = kn, k_d = kt: relaxed axial stiffness kn (kn + 2 kt) / (kn + kt).
    kn, kt = 3.0, 2.0
    cell = lattice_cell(kn, kn, kt, 1e-3, 1e-3)
    assert cell.k_axial_constrained == pytest.approx(kn + kt)
    assert cell.k_axial_relaxed == pytest.approx(kn * (kn + 2 * kt) / (kn + kt))
    assert cell.k_shear == pytest.approx(kt)


def test_equivalent_beam_scales_with_stiffness() -> None:
    s = build_stalk(StalkGeometry(4.45e-3, 0.5e-3, 50e-3))
    b1 = equivalent_beam(s, BondStiffness(5e8, 5e8, 0.5e-3), 1642)
    b2 = equivalent_beam(s, BondStiffness(1e9, 1e9, 0.5e-3), 1642)
    assert pytest.approx(2 * b1.EI) == b2.EI
    assert b2.kGA == pytest.approx(2 * b1.kGA)
    assert b2.stiffness(0.04) == pytest.approx(2 * b1.stiffness(0.04))
    # EI = k_eff a n R^2 / 2 for one layer.
    (radius, _n), = s.layers
    assert pytest.approx(b1.EA * radius**2 / 2) == b1.EI
    # Shear adds to the deflection and matters more on a short span.
    for span in (0.04, 0.15):
        bend_only = three_point_deflection(1.0, span, b1.EI)
        assert b1.deflection(1.0, span) > bend_only
    short = b1.deflection(1.0, 0.04) / three_point_deflection(1.0, 0.04, b1.EI) - 1
    long = b1.deflection(1.0, 0.15) / three_point_deflection(1.0, 0.15, b1.EI) - 1
    assert short > 10 * long


def test_tube_formulas() -> None:
    assert tube_second_moment(4e-3, None) == pytest.approx(math.pi * 4e-3**4 / 64)
    assert tube_second_moment(4e-3, 1e-3) == pytest.approx(math.pi * (4e-3**4 - 2e-3**4) / 64)
    assert tube_shear_coefficient(4e-3, None, 0.0) == pytest.approx(6 / 7)
    assert tube_shear_coefficient(4e-3, 0.01e-3, 0.0) == pytest.approx(0.5, abs=0.01)
    # 0.683 N at 0.5 mm over 150 mm on the paper's 4.45 mm stalk: E of order 10 GPa (hollow, 0.5 mm wall).
    e = modulus_from_stiffness(0.683, 0.5e-3, 0.15, 4.45e-3, 0.5e-3)
    assert 5e9 < e < 1e10
    with pytest.raises(DemcalError):
        three_point_deflection(1.0, 0.0, 1.0)


def test_invalid_stiffness_refused() -> None:
    with pytest.raises(DemcalError):
        BondStiffness(0.0, 1e8, 0.5e-3)
    with pytest.raises(DemcalError):
        BondStiffness(1e8, 1e8, 0.0)
