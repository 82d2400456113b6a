"""A [physics] switch the study's experiment does not use is refused at load, not silently ignored."""

from __future__ import annotations

import pytest
from tests.conftest import SHORT_BENDING, small_study_text

from demcal.core.schema import PHYSICS
from demcal.errors import DemcalError
from demcal.experiments import EXPERIMENTS, load_study


def test_every_declared_switch_is_a_physics_key():
    for experiment in EXPERIMENTS.values():
        assert set(experiment.physics) <= set(PHYSICS), experiment.name
    assert EXPERIMENTS["repose"].physics == ("rolling_friction_model", "cohesion", "cohesion_energy_density",
                                             "wall_cohesion_energy_density", "plate_friction_ratio",
                                             "segment_length_spread")
    assert EXPERIMENTS["bending"].physics == ()


@pytest.mark.parametrize("line", ['cohesion = "sjkr"', 'rolling_friction_model = "cdt"',
                                  "cohesion_energy_density = 1000.0"])
def test_bending_refuses_a_switch_it_ignores(write_study, line):
    path = write_study(SHORT_BENDING + f"\n\n[physics]\n{line}\n")
    with pytest.raises(DemcalError) as err:
        load_study(path)
    key = line.split(" =")[0]
    assert str(err.value).startswith(f"{path} [physics] {key}: experiment bending does not use this switch")
    assert "uses no [physics] key" in str(err.value)


def test_bending_accepts_the_defaults_written_out(write_study):
    path = write_study(SHORT_BENDING + '\n\n[physics]\ncohesion = "off"\nrolling_friction_model = "epsd2"\n'
                                       "cohesion_energy_density = 0.0\n")
    assert load_study(path).physics["cohesion"] == "off"


def test_bending_refuses_a_physics_factor(write_study):
    path = write_study(SHORT_BENDING + '\n\n[factors]\n"physics.cohesion_energy_density" = [0.0, 1000.0]\n')
    with pytest.raises(DemcalError, match=r"\[factors\] physics.cohesion_energy_density: experiment bending does "
                                          "not use"):
        load_study(path)


def test_repose_honours_its_switches(write_study):
    text = small_study_text().replace('rolling_friction_model = "epsd2"',
                                      'rolling_friction_model = "cdt"\ncohesion = "sjkr"\n'
                                      "cohesion_energy_density = 500.0")
    study = load_study(write_study(text))
    assert study.physics == {"rolling_friction_model": "cdt", "cohesion": "sjkr", "cohesion_energy_density": 500.0,
                             "wall_cohesion_energy_density": 0.0, "plate_friction_ratio": 1.0,
                             "segment_length_spread": 0.0}
