from __future__ import annotations

from pathlib import Path

import pytest
from tests.conftest import small_study_text

from demcal.cli import main
from demcal.core.physics import rayleigh_time, youngs_modulus
from demcal.errors import DemcalError
from demcal.experiments import load_study

ROOT = Path(__file__).resolve().parents[1]


def test_demo_study_loads_with_paper_values():
    study = load_study(ROOT / "studies" / "demo.toml")
    assert study.experiment == "repose"
    assert study.contacts["stalk-stalk"] == {"restitution": 0.551, "static_friction": 0.797,
                                             "rolling_friction": 0.079}
    assert len(study.cases()) == len(study.seeds) == 3
    assert study.measurements is not None and study.measurements.name == "demo-measurements.csv"


def test_defaults_fill_numerics(write_study):
    study = load_study(write_study())
    assert study.numerics["timestep_fraction"] == 0.35
    assert study.physics["cohesion"] == "off"


@pytest.mark.parametrize(("old", "new", "message"), [
    ("static_friction = 0.797", "static_friction = -0.1", "[contacts.stalk-stalk] static_friction: must be >= 0"),
    ("restitution = 0.551", "restitution = 0.0", "restitution: must be > 0"),
    ("restitution = 0.551", "restitution = 1.2", "restitution: must be <= 1"),
    ("restitution = 0.551", "restitution = 'high'", "restitution: must be a number"),
    ("poisson_ratio = 0.4", "poisson_ratio = 0.5", "poisson_ratio: must be < 0.5"),
    ("density = 1642.0", "densty = 1642.0", "unknown key 'densty'"),
    # Unit slips: the unit beside the numbers, and the likely slip named.
    ("density = 1642.0", "density = 1.642", "density: must be >= 10 kg/m3 (got 1.642 kg/m3); a density in g/cm3?"),
    ("shear_modulus = 5.52e6", "shear_modulus = 5.52", "shear_modulus: must be >= 1000 Pa (got 5.52 Pa); a modulus "
                                                       "in MPa?"),
    ("cylinder_inner_diameter = 0.05", "cylinder_inner_diameter = 50",
     "cylinder_inner_diameter: must be <= 10 m (got 50 m); a length in mm? It is in m (0.05 m)"),
    ("density = 1642.0", "", "[materials.stalk]: missing value 'density'"),
    ('rolling_friction_model = "epsd2"', 'rolling_friction_model = "epsd2; run 1"',
     "rolling_friction_model: must be one of off, cdt, epsd2"),
    ("segments = 100", "segments = 100.5", "segments: must be a whole number"),
    ("cylinder_inner_diameter = 0.05", "cylinder_inner_diameter = 0.02",
     "cylinder_inner_diameter: 0.02 m is narrower than a segment"),
    ("segments = 100", "segments = 5000", "raise cylinder_height"),
    ("plate_size = 0.3", "plate_size = 0.06", "plate_size: 0.06 m must be at least twice"),
    ("[physics]", "[physic]", "unknown section [physic]"),
])
def test_bad_values_name_file_section_and_key(write_study, old, new, message):
    text = small_study_text()
    assert old in text
    path = write_study(text.replace(old, new, 1))
    with pytest.raises(DemcalError) as err:
        load_study(path)
    assert message in str(err.value)
    assert str(path) in str(err.value)


def test_both_segments_and_fill_mass_is_an_error(write_study):
    path = write_study(extra="fill_mass = 0.1")
    with pytest.raises(DemcalError, match="exactly one of segments or fill_mass"):
        load_study(path)


def test_fill_mass_gives_segment_count(write_study):
    from demcal.experiments.repose.experiment import ReposeGeometry

    study = load_study(write_study(segments=0, extra="fill_mass = 0.05"))
    geo = ReposeGeometry(study.cases()[0])
    assert geo.segments == round(0.05 / geo.segment_mass)
    # The 9-sphere union is a little less than the 20 mm x 4.3 mm capsule (0.44 g): about 0.42 g.
    assert 110 < geo.segments < 125


def test_condition_series_and_seeds_expand(write_study):
    text = small_study_text(seeds="[3, 5]").replace("lift_speed = 0.1", "lift_speed = [0.05, 0.1, 0.2]")
    study = load_study(write_study(text))
    cases = study.cases()
    assert len(cases) == 6
    assert sorted({c.conditions["lift_speed"] for c in cases}) == [0.05, 0.1, 0.2]
    assert {c.seed for c in cases} == {3, 5}
    assert study.varied_conditions == ["lift_speed"]


def test_duplicate_seeds_rejected(write_study):
    with pytest.raises(DemcalError, match="seeds must be distinct"):
        load_study(write_study(seeds="[1, 1]"))


def test_factor_must_be_a_parameter_with_a_valid_range(write_study):
    base = small_study_text()
    bad_name = base + '\n[factors]\n"contacts.stalk-stalk.stickiness" = [0.1, 0.2]\n[design]\nkind = "table"\n'
    with pytest.raises(DemcalError, match="not a parameter of experiment repose"):
        load_study(write_study(bad_name))
    bad_range = base + '\n[factors]\n"contacts.stalk-stalk.restitution" = [0.6, 0.4]\n'
    with pytest.raises(DemcalError, match="low must be below high"):
        load_study(write_study(bad_range))
    no_design = base + '\n[factors]\n"contacts.stalk-stalk.restitution" = [0.4, 0.6]\n'
    with pytest.raises(DemcalError, match="factors are given but kind = 'baseline'"):
        load_study(write_study(no_design))


def test_table_design_sets_factor_values(write_study, tmp_path):
    (tmp_path / "design.csv").write_text("contacts.stalk-stalk.restitution\n0.4\n0.6\n")
    text = (small_study_text() + '\n[factors]\n"contacts.stalk-stalk.restitution" = [0.4, 0.6]\n'
            '[design]\nkind = "table"\nfile = "design.csv"\n')
    cases = load_study(write_study(text)).cases()
    assert [c.contacts["stalk-stalk"]["restitution"] for c in cases] == [0.4, 0.6]
    assert [c.point_index for c in cases] == [0, 1]
    (tmp_path / "design.csv").write_text("contacts.stalk-stalk.restitution\n0.4\n0.9\n")
    with pytest.raises(DemcalError, match="outside the factor range"):
        load_study(write_study(text))
    # A rotatable CCD of `demcal doe design` on the same ranges: its axial points say how to get past them.
    (tmp_path / "design.csv").write_text("point_type,contacts.stalk-stalk.restitution\ncenter,0.5\naxial,0.358579\n")
    with pytest.raises(DemcalError, match=r"line \d+ .*outside the factor range \[0.4, 0.6\] \(a CCD's axial points "
                                          r"lie outside .*--alpha face"):
        load_study(write_study(text))


def test_cli_exits_2_and_runs_nothing_on_a_bad_study(write_study, tmp_path, capsys):
    path = write_study(small_study_text().replace("restitution = 0.551", "restitution = 2"))
    code = main(["run", str(path), "--runs-dir", str(tmp_path / "runs")])
    assert code == 2
    err = capsys.readouterr().err
    assert err.startswith("demcal: error:") and "restitution" in err and "Traceback" not in err
    assert not (tmp_path / "runs").exists()


def test_missing_study_file(tmp_path):
    with pytest.raises(DemcalError, match="study file not found"):
        load_study(tmp_path / "nope.toml")


def test_rayleigh_time_of_a_stalk_sphere():
    # pi r sqrt(rho/G) / (0.1631 nu + 0.8766) for the paper's stalk: LIGGGHTS reports 2.5e-5 s as 20.2 %.
    t = rayleigh_time(0.00215, 1642.0, 5.52e6, 0.4)
    assert t == pytest.approx(2.5e-5 / 0.20212, rel=1e-3)
    assert youngs_modulus({"shear_modulus": 5.52e6, "poisson_ratio": 0.4}) == pytest.approx(1.5456e7)


def test_segment_volume_limits():
    import math

    from demcal.experiments.repose.rig import segment_volume

    r = 0.002
    assert segment_volume(2 * r, r, 1) == pytest.approx(4 / 3 * math.pi * r**3, rel=1e-5)
    # Two touching spheres do not overlap.
    assert segment_volume(4 * r, r, 2) == pytest.approx(8 / 3 * math.pi * r**3, rel=1e-4)
    capsule = math.pi * r**2 * (0.02 - 2 * r) + 4 / 3 * math.pi * r**3
    assert 0.9 * capsule < segment_volume(0.02, r, 9) < capsule


def test_a_target_no_run_can_give_is_refused(write_study):
    # An angle above 90 deg or a negative height would have spent a whole stage on it.
    for target, message in (
            ("repose_angle_deg = 95.0", r"\[targets\] repose_angle_deg: repose_angle_deg = 95 is outside its physical "
                                        r"range \[0, 90\]"),
            ("heap_height_m = -0.02", r"\[targets\] heap_height_m: heap_height_m = -0.02 is outside its physical "
                                      r"range \[0, 10\]"),
            # A height in mm: 21 for 0.021 m.
            ("heap_height_m = 21.0", r"heap_height_m = 21 is outside its physical range \[0, 10\]: check the sign "
                                     r"convention and the unit")):
        with pytest.raises(DemcalError, match=message):
            load_study(write_study(small_study_text() + f"\n[targets]\n{target}\n"))
    assert load_study(write_study(small_study_text() + "\n[targets]\nrepose_angle_deg = 39.08\n")).targets == {
        "repose_angle_deg": 39.08}


def test_a_key_outside_any_section_is_named_as_such(tmp_path):
    # It had been "unknown section [foo]".
    path = tmp_path / "s.toml"
    path.write_text("foo = 1\n" + small_study_text(name="s"))
    with pytest.raises(DemcalError, match=r"s\.toml: foo = \.\.\. stands outside any section"):
        load_study(path)


def test_a_fraction_given_in_percent_is_named_as_such():
    from demcal.core.schema import Field

    with pytest.raises(DemcalError, match=r"must be < 1 \(got 20\); a fraction in percent\? It is a fraction \(0\.2\)"):
        Field(low=0, high=1, high_open=True).check_scalar(20, "x")
    for beyond in (250, 1.2):  # no fraction in percent either: 1.2 is a slip past 1, not 1.2 %
        with pytest.raises(DemcalError, match=rf"\(got {beyond}\)$"):
            Field(low=0, high=1, high_open=True).check_scalar(beyond, "x")


def test_a_tube_is_checked_against_the_segment_end_to_end(write_study):
    """segment_length is end to end (the spheres' caps included); the check had added a sphere diameter
    to it and refused a 22 mm tube for 20 mm segments as too narrow for a 24.3 mm one."""
    load_study(write_study(small_study_text(diameter=0.022, segments=10, height=0.5)))
    with pytest.raises(DemcalError, match=r"0.02 m is narrower than a segment \(0.02 m long\) can turn in"):
        load_study(write_study(small_study_text(diameter=0.02, segments=10, height=0.5)))


def test_a_segment_whose_spheres_do_not_touch_is_refused(write_study):
    # 9 spheres of 2.15 mm over 50 mm sit 5.7 mm apart: 1.4 mm gaps, a chain of beads.
    text = small_study_text(diameter=0.08).replace("[repose]\n", "[repose]\nsegment_length = 0.05\n", 1)
    with pytest.raises(DemcalError, match=r"spheres_per_segment: 9 spheres of radius 0.00215 m leave gaps of "
                                          r"0.00141 m .* use at least 12"):
        load_study(write_study(text))
    load_study(write_study(text.replace("[repose]\n", "[repose]\nspheres_per_segment = 12\n", 1)))


def test_an_empty_diagnosis_section_or_effects_without_one_are_refused(write_study):
    # Both had been passed over: diagnose ran a plain comparison and advised adding a [diagnosis] section.
    with pytest.raises(DemcalError, match=r"\[diagnosis\]: an empty section"):
        load_study(write_study(small_study_text() + "\n[diagnosis]\n"))
    with pytest.raises(DemcalError, match=r"\[effects\.sticky\]: effects serve a \[diagnosis\] section"):
        load_study(write_study(small_study_text() + '\n[effects.sticky]\ndoc = "x"\n'))


def test_a_heap_too_small_to_measure_is_refused_before_it_runs(write_study):
    # One segment is 9 spheres, fewer than the 30 the heap measurement needs: every run would have failed
    # after its engine time was spent.
    with pytest.raises(DemcalError, match=r"1 segments are 9 spheres, fewer than the 30 a heap needs"):
        load_study(write_study(small_study_text(segments=1)))
    load_study(write_study(small_study_text(segments=4)))
