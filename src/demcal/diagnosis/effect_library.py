"""Candidate physical effects: switches of an experiment's deck with the parameters they add.

The library (`library.toml` beside this module, docs/effects.md) holds the effects demcal knows; a
study adds its own in `[effects.NAME]` sections of the same form. An effect is data: the values that
turn it on (`set`), the parameters it adds to the calibration with their ranges (`parameters`, SI
units), and the value of each at which it is absent (`off`; "study" means the study's own value).
`apply` gives the study with the effect switched on, checked by the study's own schema.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from demcal.core.schema import parameter_fields
from demcal.core.study import Study
from demcal.errors import DemcalError

LIBRARY = Path(__file__).with_name("library.toml")
NAME_CHARS = set("abcdefghijklmnopqrstuvwxyz0123456789_")


@dataclass(frozen=True)
class Effect:
    """One candidate effect of one experiment."""

    name: str
    experiment: str
    doc: str
    set: dict[str, Any] = field(default_factory=dict)  # parameter path -> value that switches it on
    parameters: dict[str, tuple[float, float]] = field(default_factory=dict)  # path -> (low, high), SI
    off: dict[str, float | str] = field(default_factory=dict)  # path -> value where the effect is absent
    source: str = "library"
    # Its parameters are properties of the samples that can be measured (a segment's thickness), not
    # physics the model lacks: a misfit it removes is a question for a calliper first.
    measurable: bool = False

    def off_values(self, study: Study) -> dict[str, float]:
        """The value of each added parameter at which the effect is absent, for this study."""
        return {path: (_study_value(study, path) if value == "study" else float(value))
                for path, value in self.off.items()}

    def absent_at_bound(self, study: Study) -> bool:
        """Whether the effect adds one parameter and is absent at an end of its range (cohesion at 0,
        a length spread of 0): it can then only be added in one direction, which the power analysis of
        its likelihood-ratio test takes into account (`power.detection_power`)."""
        if len(self.parameters) != 1 or len(self.off) != 1:
            return False
        (path, (low, high)), = self.parameters.items()
        off = self.off_values(study)[path]
        return math.isclose(off, low) or math.isclose(off, high)


def _study_value(study: Study, path: str) -> float:
    section, _, rest = path.partition(".")
    if section == "conditions":
        value = study.conditions[rest]
        if isinstance(value, list):
            raise DemcalError(f"effect parameter {path}: the study varies it as a condition series")
        return float(value)
    if section in ("materials", "contacts"):
        name, _, key = rest.partition(".")
        return float(getattr(study, section)[name][key])
    return float(study.physics[rest])


def _parse(name: str, raw: Any, experiment: str, where: str, source: str) -> Effect:
    if not isinstance(raw, dict):
        raise DemcalError(f"{where}: must be a table (doc, set, parameters, off)")
    if not name or set(name) - NAME_CHARS or len(name) > 60:
        raise DemcalError(f"{where}: an effect name is lower-case letters, digits and _ (got {name!r})")
    unknown = set(raw) - {"doc", "set", "parameters", "off", "measurable", "experiment"}
    if unknown:
        raise DemcalError(f"{where} {sorted(unknown)[0]}: unknown key (doc, set, parameters, off, measurable)")
    measurable = raw.get("measurable", False)
    if not isinstance(measurable, bool):
        raise DemcalError(f"{where} measurable: must be true or false (got {measurable!r})")
    sets, params, off = raw.get("set", {}), raw.get("parameters", {}), raw.get("off", {})
    for key, value in (("set", sets), ("parameters", params), ("off", off)):
        if not isinstance(value, dict):
            raise DemcalError(f"{where} {key}: must be an inline table of \"path\" = value")
    ranges = {}
    for path, rng in params.items():
        if (not isinstance(rng, list) or len(rng) != 2 or not all(isinstance(v, int | float) for v in rng)
                or not all(math.isfinite(v) for v in rng) or not rng[0] < rng[1]):
            raise DemcalError(f"{where} parameters {path}: must be [low, high] with low < high (got {rng!r})")
        ranges[path] = (float(rng[0]), float(rng[1]))
    if set(off) - set(ranges):
        raise DemcalError(f"{where} off: {sorted(set(off) - set(ranges))[0]} is not one of its parameters "
                          f"({', '.join(ranges) or 'none'}): is one of the two misspelt?")
    for path, value in off.items():
        if not (value == "study" or (isinstance(value, int | float) and math.isfinite(value))):
            raise DemcalError(f"{where} off {path}: must be a number or \"study\" (got {value!r})")
    if not sets and not ranges:
        raise DemcalError(f"{where}: an effect needs a switch (set) or parameters, or both")
    return Effect(name=name, experiment=experiment, doc=str(raw.get("doc", "")), set=dict(sets),
                  parameters=ranges, off=dict(off), source=source, measurable=measurable)


def library(experiment: str, extra: Mapping[str, Any] | None = None, where: str = "") -> dict[str, Effect]:
    """The library's effects of `experiment`, with a study's own `[effects.NAME]` sections (`extra`)
    added. A section named as a library effect changes the keys it gives and keeps the library's
    others (a narrower range keeps the effect's switch, its off value and `measurable`)."""
    with LIBRARY.open("rb") as fh:
        raw = tomllib.load(fh).get(experiment, {})
    out = {name: _parse(name, spec, experiment, f"{LIBRARY.name} [{experiment}.{name}]", "library")
           for name, spec in raw.items()}
    for name, spec in (extra or {}).items():
        sec = f"{where} [effects.{name}]"
        if isinstance(spec, dict) and spec.get("experiment", experiment) != experiment:
            continue
        if isinstance(spec, dict) and name in raw:
            spec = {**raw[name], **spec}
        out[name] = _parse(name, spec, experiment, sec, "study")
    return out


def apply(study: Study, effect: Effect) -> Study:
    """The study with `effect`'s `[physics]` switches set (its parameters stay at the study's values,
    for a design to vary), every value checked by the study's schema."""
    fields = parameter_fields(study.spec)
    for path in effect.parameters:
        if path not in fields:
            raise DemcalError(f"effect {effect.name}: {path} is not a parameter of experiment {study.experiment}")
    physics = dict(study.physics)
    for path, value in effect.set.items():
        section, _, key = path.partition(".")
        if section != "physics" or key not in physics:
            raise DemcalError(f"effect {effect.name} set {path}: only [physics] switches can be set "
                              f"(known: {', '.join('physics.' + k for k in physics)})")
        physics[key] = value
    try:
        return study.with_physics(physics)
    except DemcalError as err:  # a value of the effect's, not of the study's [physics]
        raise DemcalError(f"effect {effect.name} set: {err}") from None
