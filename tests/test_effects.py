"""The effect library and a study's own effects: what is refused, with which message."""

from __future__ import annotations

import pytest

from demcal.core.errors import DemcalError
from demcal.diagnosis.effects import library

GOOD = {"doc": "stalks stick to the walls", "parameters": {"physics.wall_cohesion_energy_density": [0.0, 4e4]},
        "off": {"physics.wall_cohesion_energy_density": 0.0}}


@pytest.mark.parametrize(("name", "change", "message"), [
    ("Wall-Adhesion", {}, "lower-case letters, digits and _"),
    ("wall_adhesion", {"parameters": {"physics.wall_cohesion_energy_density": [4e4, 0.0]}}, "low < high"),
    ("wall_adhesion", {"off": {"physics.cohesion_energy_density": 0.0}}, "is not one of its parameters"),
    ("wall_adhesion", {"off": {"physics.wall_cohesion_energy_density": "none"}}, "a number or \"study\""),
    ("wall_adhesion", {"measurable": "yes"}, "measurable: must be true or false"),
    ("wall_adhesion", {"measurabel": True}, "unknown key"),
    ("wall_adhesion", {"parameters": {}, "off": {}}, "needs a switch"),
])
def test_a_bad_effect_is_refused_naming_its_section(name: str, change: dict, message: str):
    with pytest.raises(DemcalError, match=message) as err:
        library("repose", {name: {**GOOD, **change}}, "study.toml")
    assert f"study.toml [effects.{name}]" in str(err.value)


def test_a_study_effect_of_a_library_name_replaces_it_whole():
    ours = library("repose", {"segment_thickness": {**GOOD}}, "study.toml")["segment_thickness"]
    assert (ours.source, ours.measurable) == ("study", False)
    assert library("repose")["segment_thickness"].measurable
    assert not library("repose")["cohesion"].measurable
