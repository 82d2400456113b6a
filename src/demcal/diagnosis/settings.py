"""The [diagnosis] section of a study: what the diagnosis calibrates and which effects it tries.

    [diagnosis]
    parameters = { "contacts.stalk-stalk.rolling_friction" = [0.1, 0.5] }  # calibrated, SI units
    responses = ["repose_angle_deg", "heap_height_m"]   # default: the measured ones
    candidates = ["cohesion", "rolling_model", "plate_friction"]  # default: every library effect
    levels = 3          # levels of each parameter in the simulation design (3 or more)
    candidate_seeds = [1]   # seeds of the own runs of candidates that reuse the base runs (default: the study's)
    alpha = 0.05        # significance of the misfit tests
    measured = { "conditions.sphere_radius" = [0.002225, 3.1e-5] }  # measured apart: mean, its se (SI)

The parameters are shared by every measured condition; the conditions vary as the study's condition
series. The study's seeds are the seeds of every base design point, `candidate_seeds` those of the
candidates' own points: the same at every point. `measured` holds
parameters known from measurements apart from the experiment (a segment's thickness measured on the
samples, a friction coefficient from an inclined plane): each calibration of a model with such a
parameter counts it as one observation more, (value - mean)^2 / se^2 in chi2 (docs/diagnosis.md).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

from demcal.core.schema import Field, check_section, did_you_mean, nearest
from demcal.core.study import Study, varied_range
from demcal.diagnosis.effect_library import Effect, library
from demcal.errors import DemcalError

FIELDS = {
    "levels": Field(int, default=3, low=3, high=7, doc="levels of each parameter in the design"),
    "alpha": Field(default=0.05, low=0, high=0.5, low_open=True, doc="significance of the misfit tests"),
    "min_delta_aicc": Field(default=4.0, low=0, doc="a winner lowers AICc by at least this much"),
}


@dataclass(frozen=True)
class Settings:
    """The validated [diagnosis] section of a study."""

    parameters: dict[str, tuple[float, float]]
    responses: list[str]
    candidates: dict[str, Effect]
    levels: int
    candidate_seeds: list[int]
    alpha: float
    min_delta_aicc: float
    measured: dict[str, tuple[float, float]] = field(default_factory=dict)  # path -> mean, se (SI)


def read_settings(study: Study, measured_responses: list[str]) -> Settings:
    """Validate `study.extra["diagnosis"]` and the study's own effects against the experiment."""
    where = f"{study.path} [diagnosis]"
    raw: dict[str, Any] = dict(study.extra.get("diagnosis", {}))
    if not raw:
        raise DemcalError(f"{where}: the study has no [diagnosis] section; give at least parameters = "
                          '{ "contacts.stalk-stalk.rolling_friction" = [0.1, 0.5] } (the values to calibrate)')
    params_raw = raw.pop("parameters", None)
    measured_raw = raw.pop("measured", {})
    seeds_raw = raw.pop("candidate_seeds", None)
    if seeds_raw is None:
        candidate_seeds = list(study.seeds)
    elif (not isinstance(seeds_raw, list) or not seeds_raw
          or not all(isinstance(v, int) and not isinstance(v, bool) and 1 <= v < 10**6 for v in seeds_raw)
          or len(set(seeds_raw)) != len(seeds_raw)):
        raise DemcalError(f"{where} candidate_seeds: a list of distinct whole numbers from 1 to 999999")
    else:
        candidate_seeds = list(seeds_raw)
    values = _check_lists(raw, where)
    if not isinstance(params_raw, dict) or not params_raw:
        raise DemcalError(f"{where} parameters: give the calibrated parameters as an inline table "
                          '"path" = [low, high]')
    parameters = {}
    for path, rng in params_raw.items():
        at = f"{where} parameters {path}"
        low, high = varied_range(path, rng, study.spec, study.conditions, at)
        if not (math.isfinite(low) and math.isfinite(high)):
            raise DemcalError(f"{at}: both ends must be finite numbers (got [{low:g}, {high:g}])")
        parameters[path] = (float(low), float(high))
    known = library(study.experiment, study.extra.get("effects"), str(study.path))
    names = values["candidates"] or list(known)
    twice = [n for i, n in enumerate(names) if n in names[:i]]
    if twice:
        # Counted twice it would also be counted twice in the focused test's correction.
        raise DemcalError(f"{where} candidates: {twice[0]!r} is listed twice; list each effect once")
    for name in names:
        if name not in known:
            raise DemcalError(f"{where} candidates: unknown effect {name!r}{did_you_mean(name, known)} "
                              f"(known: {', '.join(known)}; add your own in [effects.NAME])")
    # A study's own [effects.NAME] that no candidate names would be defined for nothing (a misspelt
    # library effect's name among them, whose range the study meant to set).
    unused = [n for n in (study.extra.get("effects") or {}) if n not in names]
    if unused:
        near = nearest(unused[0], known)
        hint = (f"did you mean [effects.{near}]?" if near
                else f"add {unused[0]!r} to candidates, or remove the section")
        raise DemcalError(f"{study.path} [effects.{unused[0]}]: not among the [diagnosis] candidates "
                          f"({', '.join(names)}); {hint}")
    candidates = {name: known[name] for name in names}
    for effect in candidates.values():
        clash = set(effect.parameters) & set(parameters)
        if clash:
            raise DemcalError(f"{where} candidates: effect {effect.name} varies {sorted(clash)[0]}, which is "
                              "already a calibrated parameter")
    responses = values["responses"] or list(measured_responses)
    for r in responses:
        if r not in study.spec.responses:
            raise DemcalError(f"{where} responses: {r!r} is not a response of experiment {study.experiment}"
                              f"{did_you_mean(r, study.spec.responses)} "
                              f"(its responses: {', '.join(study.spec.responses)})")
    return Settings(parameters=parameters, responses=list(responses), candidates=candidates,
                    levels=values["levels"], candidate_seeds=candidate_seeds, alpha=values["alpha"],
                    min_delta_aicc=values["min_delta_aicc"],
                    measured=_check_measured(measured_raw, parameters, candidates, f"{where} measured"))


def with_measured(settings: Settings, measured: Any, where: str) -> Settings:
    """The settings with more parameters measured apart (path -> [mean, standard error], SI), checked
    as the study's own `measured` are; `where` names their source in an error."""
    more = _check_measured(measured, settings.parameters, settings.candidates, where)
    return dataclasses.replace(settings, measured={**settings.measured, **more})


def _check_measured(raw: Any, parameters: dict[str, tuple[float, float]], candidates: dict[str, Effect],
                    at: str) -> dict[str, tuple[float, float]]:
    """`measured`: path -> [mean, standard error] of a calibrated parameter or a candidate's, the mean
    inside the range the diagnosis varies it over."""
    if not isinstance(raw, dict):
        raise DemcalError(f'{at}: give an inline table "path" = [mean, standard error] (SI)')
    ranges = dict(parameters)
    for effect in candidates.values():
        ranges.update(effect.parameters)
    out = {}
    for path, value in raw.items():
        if path not in ranges:
            raise DemcalError(f"{at} {path}: neither a calibrated parameter nor a candidate's "
                              f"(known: {', '.join(ranges) or 'none'})")
        if (not isinstance(value, list) or len(value) != 2
                or not all(isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) for v in value)):
            raise DemcalError(f"{at} {path}: give [mean, standard error] as two numbers (got {value!r})")
        mean, se = float(value[0]), float(value[1])
        low, high = ranges[path]
        if se <= 0:
            raise DemcalError(f"{at} {path}: the standard error must be above 0 (got {se:g})")
        if not low <= mean <= high:
            raise DemcalError(f"{at} {path}: the measured mean {mean:g} lies outside the range the diagnosis "
                              f"varies it over [{low:g}, {high:g}]")
        out[path] = (mean, se)
    return out


def _check_lists(raw: dict[str, Any], where: str) -> dict[str, Any]:
    left_out = {"responses": "the measured ones", "candidates": "every effect of the library"}
    for key, default in left_out.items():
        value = raw.get(key, [])
        if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
            raise DemcalError(f"{where} {key}: must be a list of names")
        if key in raw and not value:
            raise DemcalError(f"{where} {key}: an empty list names none; leave the key out for {default}")
    lists = {k: raw.pop(k, []) for k in left_out}
    # The keys read before this one are known too, for the message of a misspelt one.
    scalars = check_section(raw, FIELDS, where, also=("parameters", "responses", "candidates", "candidate_seeds",
                                                      "measured"))
    return {**lists, **scalars}
