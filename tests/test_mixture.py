"""The mixture experiment without the engine: the seed clump, the deck, and bad inputs."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest

from demcal.engine import deck
from demcal.errors import DemcalError
from demcal.experiments import EXPERIMENTS, load_study
from demcal.experiments.base import RunFailed
from demcal.experiments.mixture.experiment import Mixture, MixtureGeometry
from demcal.experiments.mixture.seed import seed_clump, shape_mismatch, union_volume

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "studies" / "mixture-demo.toml"
PAPER = ROOT / "studies" / "paper" / "mixture.toml"
WHEAT = (0.00708, 0.00327, 0.00298)  # Tabatabaeefar 2003, m


def _study_text(**changes: str) -> str:
    """The demo study with lines replaced (old -> new)."""
    text = DEMO.read_text()
    for old, new in changes.items():
        assert old in text, old
        text = text.replace(old, new)
    return text


def _load(write_study, text: str):
    return load_study(write_study(text))


@pytest.mark.parametrize("n", [3, 4, 5])
def test_seed_clump_spans_the_seed_and_has_the_ellipsoids_volume(n):
    clump = seed_clump(*WHEAT, n)
    assert len(clump.radii) == n
    assert clump.span == pytest.approx(WHEAT[0], rel=1e-9)
    # Width and thickness are matched by their geometric mean, within 5 % of each.
    assert clump.diameter == pytest.approx(math.sqrt(WHEAT[1] * WHEAT[2]), rel=0.03)
    assert abs(clump.diameter / WHEAT[1] - 1) < 0.07 and abs(clump.diameter / WHEAT[2] - 1) < 0.07
    # The end spheres are chosen so the union's volume is the ellipsoid's (bisection: 1e-6).
    assert abs(clump.volume_error) < 1e-6
    # An independent Monte Carlo of the union agrees with the quadrature within 1 %.
    outside, uncovered = shape_mismatch(clump, samples=400_000)
    assert outside - uncovered == pytest.approx(clump.volume_error, abs=0.01)
    # The shape error (symmetric difference) falls with more spheres: below 30 %, 20 %, 12 %.
    assert outside + uncovered < {3: 0.30, 4: 0.20, 5: 0.12}[n]


@pytest.mark.parametrize("length", [0.0055, 0.006, 0.0065, 0.0085])
@pytest.mark.parametrize("n", [3, 4, 5])
def test_a_short_seeds_clump_keeps_the_ellipsoids_volume_too(length: float, n: int):
    # The seed_shape effect's lengths (5.5-8.5 mm) at the paper's width and thickness: a short seed of 4
    # or 5 spheres has a union above the ellipsoid's already with its end spheres on the spheroid, which
    # had been kept (+4.2 % and +6.0 % at 5.5 mm), so the effect changed the seeds' mass as well as
    # their shape. Its end spheres now shrink until the volume matches.
    clump = seed_clump(length, WHEAT[1], WHEAT[2], n)
    assert abs(clump.volume_error) < 1e-6
    assert clump.span == pytest.approx(length, rel=1e-9) and min(clump.radii) > 0


@pytest.mark.parametrize("length", [0.0045, 0.005])
def test_a_seed_too_short_for_its_spheres_keeps_end_spheres_of_half_its_radius(length: float):
    # Shrinking the end spheres towards nothing had matched the volume with spheres of 2.5e-9 m, and a
    # deck timestep of 7e-11 s. They stop at R0 / 2; the volume left over is reported.
    clump = seed_clump(length, WHEAT[1], WHEAT[2], 5)
    r0 = math.sqrt(WHEAT[1] * WHEAT[2]) / 2
    assert min(clump.radii) == pytest.approx(r0 / 2, rel=1e-6)
    assert 0 < clump.volume_error < 0.25 and clump.span == pytest.approx(length, rel=1e-9)


def test_clump_volume_is_the_union_not_the_sum_of_spheres():
    clump = seed_clump(*WHEAT, 5)
    spheres = sum(4 / 3 * math.pi * r**3 for r in clump.radii)
    assert clump.volume < 0.8 * spheres
    # One sphere alone: the quadrature gives 4/3 pi r^3.
    assert union_volume((0.0,), (0.002,)) == pytest.approx(4 / 3 * math.pi * 0.002**3, rel=1e-6)


def test_seed_count_follows_the_seed_mass_or_the_mixture_fraction(write_study):
    geo = MixtureGeometry(load_study(DEMO).cases()[0])
    m_stalk, m_seed = geo.mixture_mass
    assert m_seed / (m_stalk + m_seed) == pytest.approx(0.37, abs=0.002)
    assert geo.seed_mass == pytest.approx(1350.0 * seed_clump(*WHEAT, 3).ellipsoid_volume, rel=1e-6)
    by_mass = _load(write_study, _study_text(**{"seed_mass_fraction = 0.37": "seed_mass = 0.0049"}))
    assert MixtureGeometry(by_mass.cases()[0]).seeds == round(0.0049 / geo.seed_mass)


def test_the_series_suggested_vary_the_seed_by_the_key_the_study_uses(write_study):
    # A fraction study asked to measure a seed-mass series would have to be rewritten, and vice versa.
    by_fraction = load_study(DEMO)
    assert "seed_mass" not in by_fraction.spec.series_for(by_fraction.conditions)
    assert "seed_mass_fraction" in by_fraction.spec.series_for(by_fraction.conditions)
    by_mass = _load(write_study, _study_text(**{"seed_mass_fraction = 0.37": "seed_mass = [0.004, 0.0049]"}))
    assert "seed_mass_fraction" not in by_mass.spec.series_for(by_mass.conditions)
    assert "seed_mass" in by_mass.spec.series_for(by_mass.conditions)


def test_paper_scale_study_has_the_papers_mixture():
    geo = MixtureGeometry(load_study(PAPER).cases()[0])
    assert geo.segments == 100 and geo.length == 0.02
    assert geo.mixture_mass[1] == pytest.approx(0.2, rel=0.001)


def test_deck_writes_every_pair_of_the_three_types(write_study):
    case = load_study(DEMO).cases()[0]
    files = Mixture().inputs(case)
    text = files["in.deck"]
    assert "{{" not in text and "{%" not in text
    contacts = case.contacts

    def row(key):
        c = lambda a, b: contacts.get(f"{a}-{b}") or contacts[f"{b}-{a}"]  # noqa: E731
        t = ("stalk", "seed", "steel")
        return " ".join(str(c(a, b)[key] if not a == b == "steel" else contacts["stalk-steel"][key])
                        for a in t for b in t)

    assert f"coefficientRestitution peratomtypepair 3 {row('restitution')}" in text
    assert f"coefficientFriction peratomtypepair 3 {row('static_friction')}" in text
    assert f"coefficientRollingFriction peratomtypepair 3 {row('rolling_friction')}" in text
    # Every contact pair's values reach the deck (the stalk-seed ones are unique in the demo).
    assert "0.434" in text and "0.884" in text and "0.339" in text
    assert "create_box      3 domain" in text
    assert re.search(r"particletemplate/multisphere \d+ atom_type 1 .* nspheres 9 ", text)
    assert re.search(r"particletemplate/multisphere \d+ atom_type 2 .* nspheres 3 ", text)
    geo = MixtureGeometry(case)
    # One insertion per kind at the same steps: exact numbers, both kinds in every wave.
    assert f"distributiontemplate dseg nparticles {geo.segments} " in text
    assert f"distributiontemplate dgrain nparticles {geo.seeds} " in text
    assert len(set(re.findall(r"insert_every (\d+)", text))) == 1
    rates = [float(r) for r in re.findall(r"particlerate ([0-9.e+-]+)", text)]
    assert rates[0] / rates[1] == pytest.approx(geo.segments / geo.seeds)
    assert set(files) == {"in.deck", geo.plate_mesh, geo.cylinder_mesh}


def test_deck_is_rendered_with_strict_undefined():
    context = MixtureGeometry(load_study(DEMO).cases()[0]).context()
    context.pop("seed_spheres")
    with pytest.raises(DemcalError, match="'seed_spheres' is undefined"):
        deck.render("mixture.lmp.j2", context)


def test_distinct_prime_seeds_for_both_templates_distribution_and_insertion():
    text = Mixture().inputs(load_study(DEMO).cases()[0])["in.deck"]
    found = [int(s) for s in re.findall(r"multisphere (\d+)|discrete (\d+)|seed (\d+) distributiontemplate",
                                        text) for s in s if s]
    assert len(found) == 6 and len(set(found)) == 6


def test_registered_with_its_materials_and_pairs():
    e = EXPERIMENTS["mixture"]
    assert e.materials == ("stalk", "seed", "steel")
    assert set(e.contact_pairs) == {"stalk-stalk", "stalk-seed", "seed-seed", "stalk-steel", "seed-steel"}
    assert {"segments_in_heap", "seeds_in_heap", "repose_angle_deg"} <= set(e.responses)


@pytest.mark.parametrize(("changes", "message"), [
    ({"seed_mass_fraction = 0.37": "seed_mass_fraction = 0.37\nseed_mass = 0.01"},
     r"\[mixture\]: give exactly one of seed_mass or seed_mass_fraction"),
    ({"seed_mass_fraction = 0.37": "seed_mass_fraction = 1.0"}, r"\[mixture\] seed_mass_fraction: must be < 1"),
    ({"seed_spheres = 3": "seed_spheres = 6"}, r"\[mixture\] seed_spheres: must be <= 5"),
    ({"[mixture]": "[mixture]\nseed_width = 0.008"}, r"\[mixture\] seed_width: seed_length >= seed_width"),
    ({"[mixture]": "[mixture]\nseed_thickness = -0.001"}, r"\[mixture\] seed_thickness: must be >= 1e-05"),
    ({"seed_mass_fraction = 0.37": "seed_mass = 500.0"}, r"\[mixture\] seed_mass: 500 makes .* seeds"),
    ({"seed_mass_fraction = 0.37": "seed_mass_fraction = 0.9"}, r"\[mixture\]: 30 segments and .* seeds would "
     r"fill"),
    ({"cylinder_inner_diameter = 0.045": "cylinder_inner_diameter = 0.02"},
     r"\[mixture\] cylinder_inner_diameter: 0.02 m is narrower"),
    ({"[contacts.seed-seed]": "[contacts.seed-seeds]"}, r"missing section \[contacts.seed-seed\]"),
    ({"restitution = 0.434": "restitution = 0.0"}, r"\[contacts.stalk-seed\] restitution: must be > 0"),
    ({"[materials.seed]": "[materials.grain]"}, r"missing section \[materials.seed\]"),
    ({"shear_modulus = 1.0e7": "shear_modulus = 1e308"}, r"\[materials.seed\] shear_modulus: .* not finite"),
    ({'rolling_friction_model = "epsd2"': 'rolling_friction_model = "epsd2"\ncohesion = "sjkr"'},
     r"\[physics\] cohesion: experiment mixture does not use this switch"),
    # The rig's checks, which the mixture shares with the repose experiment (repose/rig.py).
    ({"settle_velocity = 0.02": "settle_velocity = 1e200"}, r"\[numerics\] settle_velocity: .* not a usable number"),
    ({"max_settle_time = 1.0": "max_settle_time = 1e300"}, r"\[numerics\] max_settle_time: .* 32-bit integers"),
    ({"plate_size = 0.3": "plate_size = 0.05"}, r"\[mixture\] plate_size: 0.05 m must be at least twice"),
    ({"[mixture]": "[mixture]\nseed_length = 0.05\nseed_width = 0.004"},
     r"\[mixture\] cylinder_inner_diameter: 0.045 m is narrower than a segment or a seed \(0.05 m long\)"),
    # A clump that misses its seed's volume (its mass) by more than 2 %, or reaches past its ends.
    ({"seed_spheres = 3": "seed_spheres = 5\nseed_length = 0.0045"},
     r"\[mixture\] seed_spheres: 5 spheres make the 4.5 x 3.27 x 2.98 mm seed 4.7 % heavier than its ellipsoid "
     r"\(.*\): use 3 or 4 spheres"),
    ({"seed_spheres = 3": "seed_spheres = 5\nseed_length = 0.0036"},
     r"seed 17.5 % heavier than its ellipsoid and 11.5 % longer .*: use 3 spheres"),
    ({"seed_spheres = 3": "seed_spheres = 3\nseed_length = 0.012"}, r"seed 22.0 % lighter .*: use 4 or 5 spheres"),
    ({"seed_spheres = 3": "seed_spheres = 3\nseed_length = 0.02"},
     r"no clump of 3 to 5 spheres comes closer; change the seed's size"),
])
def test_bad_inputs_are_one_line_errors_naming_the_field(write_study, changes, message):
    with pytest.raises(DemcalError, match=message) as err:
        _load(write_study, _study_text(**changes))
    assert "\n" not in str(err.value)


def test_a_run_without_all_particles_or_a_heap_fails_with_a_reason(tmp_path):
    case = load_study(DEMO).cases()[0]
    geo = MixtureGeometry(case)
    log = ["demcal: inserted atoms {}", "demcal: final atoms 10", "demcal: final step 1000",
           "demcal: timestep fraction of rayleigh time 0.3", "demcal: timestep fraction of hertz time 0.1"]
    (tmp_path / "log.liggghts").write_text("\n".join(log).format(geo.total_spheres - 3) + "\n")
    with pytest.raises(RunFailed, match=f"only {geo.total_spheres - 3} of {geo.total_spheres} spheres"):
        Mixture().read_responses(tmp_path, case)
    (tmp_path / "log.liggghts").write_text("\n".join(log).format(geo.total_spheres) + "\n")
    (tmp_path / "final.dump").write_text(
        "ITEM: TIMESTEP\n1\nITEM: NUMBER OF ATOMS\n2\nITEM: BOX BOUNDS ff ff ff\n-1 1\n-1 1\n0 1\n"
        "ITEM: ATOMS id type x y z radius\n1 1 0 0 0.002 0.002\n2 2 0.01 0 0.002 0.0015\n")
    with pytest.raises(RunFailed, match="no measurable heap"):
        Mixture().read_responses(tmp_path, case)
    assert np.isfinite(geo.timestep)


def test_mixture_fraction_is_a_condition_series(write_study):
    study = _load(write_study, _study_text(**{"seed_mass_fraction = 0.37": "seed_mass_fraction = [0.2, 0.37, 0.5]"}))
    assert study.varied_conditions == ["seed_mass_fraction"]
    seeds = [MixtureGeometry(c).seeds for c in study.cases()]
    assert seeds[0] < seeds[1] < seeds[2] and seeds[1] == 151
    decks = {Mixture().inputs(c)["in.deck"] for c in study.cases()}
    assert len(decks) == 3


def test_progress_reads_the_phase_from_the_log(tmp_path):
    case = load_study(DEMO).cases()[0]
    mixture = Mixture()
    assert mixture.progress(tmp_path, case) == "starting"
    thermo = "Step Atoms c_kems v_zmax\n    1000   723   0.5   0.1\n"
    (tmp_path / "log.liggghts").write_text(thermo)
    dt = MixtureGeometry(case).timestep
    # The rig's progress line, as in the repose experiment: the phase, and the time against its end.
    fill_end = case.numerics["max_fill_time"] + MixtureGeometry(case).pour_time
    assert mixture.progress(tmp_path, case) == f"fill {1000 * dt:.2f} of at most {fill_end:.2f} s"
    (tmp_path / "log.liggghts").write_text(thermo + "demcal: phase fill ended ke 0.1 J\n    3000 723 0.3 0.1\n")
    assert mixture.progress(tmp_path, case).startswith(f"lift {3000 * dt:.2f} s")


def test_a_heap_too_flat_for_an_angle_keeps_its_height_and_leaves_the_angle_out(tmp_path):
    # A column of spheres that did not collapse: a heap stands (its height is known) but has no flank. As in
    # the repose experiment this is a measurement failure of the angle, not of the run: a mixture
    # diagnosis on heap height must still see the run.
    case = load_study(DEMO).cases()[0]
    geo = MixtureGeometry(case)
    log = ["demcal: inserted atoms {n}", "demcal: final atoms {n}", "demcal: final step 1000",
           "demcal: timestep fraction of rayleigh time 0.3", "demcal: timestep fraction of hertz time 0.1"]
    (tmp_path / "log.liggghts").write_text("\n".join(log).format(n=geo.total_spheres) + "\n")
    (tmp_path / "params.json").write_text(json.dumps(case.record()))
    grid = np.arange(-0.012, 0.0121, 0.004)
    xyz = [(x, y, z) for x in grid for y in grid for z in np.arange(0.002, 0.019, 0.004) if x * x + y * y <= 0.012**2]
    rows = [f"{i + 1} {1 if i % 3 else 2} {x:.4f} {y:.4f} {z:.4f} 0.002" for i, (x, y, z) in enumerate(xyz)]
    (tmp_path / "final.dump").write_text(
        f"ITEM: TIMESTEP\n1\nITEM: NUMBER OF ATOMS\n{len(rows)}\nITEM: BOX BOUNDS ff ff ff\n-1 1\n-1 1\n0 1\n"
        "ITEM: ATOMS id type x y z radius\n" + "\n".join(rows) + "\n")
    out = Mixture().read_responses(tmp_path, case)
    assert out["angle_measured"] == 0.0
    assert math.isnan(out["repose_angle_deg"]) and math.isnan(out["base_radius_m"])
    assert 0.015 < out["heap_height_m"] < 0.025
    assert out["heap_spread_m"] > 0.003 and out["n_particles"] == len(rows)
    assert all(math.isnan(out[k]) for k in ("segments_in_heap", "seeds_in_heap", "seed_mass_fraction_in_heap"))
    assert {"repose_angle_deg", "segments_in_heap"} <= set(Mixture.optional_responses)
    with pytest.raises(RunFailed, match="too small or flat"):
        Mixture().plot(tmp_path, tmp_path / "heap.png", "flat")
