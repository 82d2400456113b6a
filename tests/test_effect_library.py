"""The effect library and a study's own effects: what is refused, with which message."""

from __future__ import annotations

import pytest

from demcal.diagnosis.effect_library import library
from demcal.errors import DemcalError

GOOD = {"doc": "stalks stick to the walls", "parameters": {"physics.wall_cohesion_energy_density": [0.0, 4e4]},
        "off": {"physics.wall_cohesion_energy_density": 0.0}}


@pytest.mark.parametrize(("name", "change", "message"), [
    ("Wall-Adhesion", {}, "lower-case letters, digits and _"),
    ("wall_adhesion", {"parameters": {"physics.wall_cohesion_energy_density": [4e4, 0.0]}}, "low < high"),
    ("wall_adhesion", {"off": {"physics.cohesion_energy_density": 0.0}},
     r"is not one of its parameters \(physics\.wall_cohesion_energy_density\): is one of the two misspelt\?"),
    ("wall_adhesion", {"off": {"physics.wall_cohesion_energy_density": "none"}}, "a number or \"study\""),
    ("wall_adhesion", {"measurable": "yes"}, "measurable: must be true or false"),
    ("wall_adhesion", {"measurabel": True}, "unknown key"),
    ("wall_adhesion", {"parameters": {}, "off": {}}, "needs a switch"),
])
def test_a_bad_effect_is_refused_naming_its_section(name: str, change: dict, message: str):
    with pytest.raises(DemcalError, match=message) as err:
        library("repose", {name: {**GOOD, **change}}, "study.toml")
    assert f"study.toml [effects.{name}]" in str(err.value)


def test_a_study_effect_of_a_library_name_changes_only_the_keys_it_gives():
    narrow = {"parameters": {"conditions.sphere_radius": [0.0018, 0.0024]}}
    ours = library("repose", {"segment_thickness": narrow}, "study.toml")["segment_thickness"]
    lib = library("repose")["segment_thickness"]
    assert (ours.source, ours.parameters) == ("study", {"conditions.sphere_radius": (0.0018, 0.0024)})
    assert (ours.off, ours.measurable, ours.doc) == (lib.off, True, lib.doc)
    assert not library("repose", {"segment_thickness": {"measurable": False}}, "s.toml")["segment_thickness"].measurable
    assert not library("repose")["cohesion"].measurable
    # A new parameter path needs its own off value: the library's names the old one.
    with pytest.raises(DemcalError, match="is not one of its parameters"):
        library("repose", {"segment_thickness": {"parameters": {"conditions.segment_length": [0.01, 0.03]}}}, "s.toml")
