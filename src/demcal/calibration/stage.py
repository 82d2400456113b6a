"""The generic calibration stage: a stage file names a study, a response and its target, the factors
(parameter paths with [low, high] ranges in SI units) and a sequence of steps of `calibration.steps`,
with their options; `run_stage` runs them in order on one evaluator and writes every step's table.

Steps and what each hands on to the next:

- `screen`     a two-level design over all factors (`fractional` with generators, `factorial` or `pb`);
               the factors whose effect exceeds Lenth's margin of error go on (at least `min_factors`,
               at most `max_factors`, by the size of their effects), the others are fixed at their
               midpoints for the rest of the stage.
- `bracket`    a ladder of every factor from its low to its high together towards the target,
               continued proportionally beyond its end and refined until two neighbouring levels
               straddle the target closely (the bond-stiffness stage, the paper's Table 3); the
               response surface then spans that bracket.
- `steepest`   the steepest path of the first-order fit of the screening data over the factors that
               went on, from the centre towards the target (ascent when the centre lies below it) to the
               edge of the factor box in `steps` equal steps; the measured step nearest the target is the
               centre of the response surface.
- `response_surface`  a Box-Behnken (`bbd`) or central composite (`ccd`) design of `half_width` coded
               units (of the stage's factor ranges) around that centre, shifted to lie inside the ranges
               (after `bracket`: over the bracket);
               the quadratic fit on every seed's run, its ANOVA with lack of fit against the pure error of
               the seed replicates.
- `optimise`   the point on the target contour nearest the design centre; when the target cannot be
               reached inside the design's box, the stage says so plainly and takes the closest point.
- `validate`   live runs (every seed) at that point.

Files in runs/<study>/<stage>/ (the stage's name, by default the stage file's stem): screen_design.csv,
screen_effects.csv, screen_factors.csv, bracket.csv, steepest_path.csv, steepest_coefficients.csv,
surface_design.csv, surface_runs.csv, surface_coefficients.csv, surface_anova.csv, optimum.csv,
validation.csv, calibration.csv (name, value, unit of every factor of the stage) and summary.json.
Every run goes through the runner, cached by its input hash, so an interrupted stage resumes where it
stopped. A deck without a random element (bending) runs one seed: replicate seeds would be one run.
A stage may use the calibration.csv of earlier stages ([[uses]]): their values are fixed
parameters here; a missing one is an error naming the make target that produces it.

The stage file format is described in docs/calibration.md.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import re
import sys
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, TextIO

import numpy as np
import pandas as pd

from demcal import doe
from demcal.calibration import steps
from demcal.calibration.evaluator import Evaluator
from demcal.core.design import resolve_generators
from demcal.core.schema import (
    MAX_NAME_LENGTH,
    STUDY_NAME_RE,
    Field,
    check_section,
    nearest,
    parameter_fields,
    parameter_units,
    quote,
    read_toml,
)
from demcal.core.study import Study, check_seeds, not_scenarios, varied_range
from demcal.engine.binary import Engine
from demcal.errors import DemcalError
from demcal.execution import runner
from demcal.execution.backends import Backend
from demcal.execution.rundir import ID_LENGTH
from demcal.experiments import load_study
from demcal.files import atomic_write, json_ready, read_csv_table

# What demcal itself keeps in runs/<study>/ beside the run folders (named by ID_LENGTH hex digits), which a
# stage's folder runs/<study>/<stage>/ must not take.
STUDY_ENTRIES = frozenset({"diagnosis", "simulations", "slurm", "report", "scenarios", "results.csv",
                           "comparison.csv", "simulations.csv", "ladder.csv", "ladder.png", "study.toml", "template",
                           "README.md"})
RUN_ID_RE = re.compile(f"[0-9a-f]{{{ID_LENGTH}}}")

STEPS = ("screen", "bracket", "steepest", "response_surface", "optimise", "validate")
NEEDS = {"steepest": "screen", "optimise": "response_surface", "validate": "optimise"}

STAGE_FIELDS = {
    "study": Field(str, doc="study file, relative to the stage file"),
    "name": Field(str, default="", doc="output folder runs/<study>/<name>/ (default: the stage file's stem)"),
    "response": Field(str, doc="the response calibrated (one of the study experiment's responses)"),
    "target": Field(default=math.nan, doc="its target (default: the study's [targets])"),
    "steps": Field(str, default="", doc="the steps in order (a list)"),  # checked by hand: a list
    "seeds": Field(str, default="", doc="replicate seeds of every point (a list; default: the study's)"),
}
SCREEN_FIELDS = {
    "kind": Field(str, "fractional", choices=("fractional", "factorial", "pb"), doc="two-level design"),
    "generators": Field(str, default="", doc="fractional: e.g. \"x5=x1*x2*x3, x6=x2*x3*x4\" (x1.. in the "
                                             "order of [factors], or the parameter paths)"),
    "center": Field(int, default=0, low=0, high=100, doc="centre points of the screening design"),
    "alpha": Field(default=0.05, low=0, high=0.5, low_open=True, doc="level of Lenth's margin of error"),
    "min_factors": Field(int, default=1, low=1, high=50,
                         doc="at least this many factors go on (the largest effects when fewer are active)"),
    "max_factors": Field(int, default=50, low=1, high=50, doc="at most this many factors go on"),
}
BRACKET_FIELDS = {
    "levels": Field(int, default=6, low=2, high=50,
                    doc="levels of the first ladder, every factor from its low to its high together"),
    "max_extensions": Field(int, default=4, low=0, high=20,
                            doc="levels added beyond the ladder's end while it brackets nothing"),
    "extension_overshoot": Field(default=1.5, low=1, low_open=True,
                                 doc="an extension aims this factor past the proportional estimate"),
    "refine_ratio": Field(default=2.5, low=1, high=5.8, low_open=True,
                          doc="a bracket wider than this ratio (high over low) is refined (below 5.8 keeps the "
                              "axial points of an alpha = sqrt 2 CCD over it positive)"),
    "refine_levels": Field(int, default=6, low=3, high=20, doc="levels of a refining ladder"),
    "max_refinements": Field(int, default=3, low=0, high=10, doc="refining ladders at most"),
}
STEEPEST_FIELDS = {
    "steps": Field(int, default=4, low=1, high=50, doc="steps from the centre to the edge of the factor box"),
    "direction": Field(str, "target", choices=("target", "ascent", "descent"),
                       doc="target: ascent when the fitted centre lies below the target, else descent"),
}
SURFACE_FIELDS = {
    "kind": Field(str, "bbd", choices=("bbd", "ccd"), doc="Box-Behnken or central composite"),
    "half_width": Field(default=0.5, low=0, high=1, low_open=True,
                        doc="half width of the design box in coded units of the stage's factor ranges"),
    "center": Field(int, default=3, low=1, high=100, doc="centre points"),
    "alpha": Field(str, "rotatable", choices=("rotatable", "face", "spherical"), doc="ccd: axial distance"),
}
VALIDATE_FIELDS = {
    "digits": Field(int, default=6, low=2, high=15, doc="significant digits of the validated point"),
}
USES_FIELDS = {
    "stage": Field(str, doc="the earlier stage file, relative to this one"),
    "make": Field(str, default="", doc="the make target that runs it"),
}
SECTIONS = {"screen": SCREEN_FIELDS, "bracket": BRACKET_FIELDS, "steepest": STEEPEST_FIELDS,
            "response_surface": SURFACE_FIELDS,
            "validate": VALIDATE_FIELDS, "optimise": {}}

# Writes one table of a stage's folder by its file name.
Writer = Callable[[str, pd.DataFrame], None]


@dataclasses.dataclass
class Uses:
    stage: Path
    make: str


@dataclasses.dataclass
class StageConfig:
    path: Path
    name: str
    study_path: Path
    response: str
    target: float | None
    factors: list[doe.Factor]
    steps: list[str]
    seeds: list[int] | None
    options: dict[str, dict[str, Any]]
    uses: list[Uses]


def _list(sec: Mapping[str, Any], key: str, where: str) -> list[Any] | None:
    value = sec.get(key)
    if value is None:
        return None
    if not isinstance(value, list) or not value:
        raise DemcalError(f"{where} {key}: give a non-empty list (got {quote(value)})")
    return value


def load_stage(path: str | Path) -> StageConfig:
    """Read and validate a stage file and its study; DemcalError naming the file and key on a problem."""
    path = Path(path)
    raw = read_toml(path, "stage file")
    sec = raw.get("stage")
    if not isinstance(sec, dict):
        if isinstance(raw.get("study"), dict):
            raise DemcalError(f"{path}: a study file (it has [study]), not a stage: run it with `demcal run {path}`, "
                              "or name it in a stage file's [stage] study")
        not_scenarios(raw, str(path))
        raise DemcalError(f"{path}: missing section [stage] (study, response, steps)")
    known = {"stage", "factors", "uses", *SECTIONS}
    unknown = [k for k in raw if k not in known]
    if unknown:
        near = nearest(unknown[0], sorted(known))
        hint = f"did you mean [{near}]? " if near else ""
        raise DemcalError(f"{path}: unknown section [{unknown[0]}] ({hint}known: {', '.join(sorted(known))})")
    where = f"{path} [stage]"
    vals = check_section({k: v for k, v in sec.items() if k not in ("steps", "seeds")}, STAGE_FIELDS, where)
    names = _list(sec, "steps", where)
    if names is None:
        raise DemcalError(f"{where}: missing value 'steps' (e.g. steps = [{', '.join(map(repr, STEPS))}])")
    for i, name in enumerate(names):
        if name not in STEPS:
            raise DemcalError(f"{where} steps: unknown step {quote(name)} (known: {', '.join(STEPS)})")
        if name in names[:i]:
            raise DemcalError(f"{where} steps: {name!r} is given twice")
        need = NEEDS.get(name)
        if need and need not in names[:i]:
            raise DemcalError(f"{where} steps: {name!r} needs {need!r} before it")
    seeds = check_seeds(sec["seeds"], 1, f"{where} seeds") if sec.get("seeds") is not None else None
    study_path = path.parent / vals["study"]
    study = _stage_study(study_path, where)
    if vals["response"] not in study.spec.responses:
        raise DemcalError(f"{where} response: {vals['response']!r} is not a response of experiment "
                          f"{study.experiment} (responses: {', '.join(study.spec.responses)})")
    target = vals["target"] if not math.isnan(vals["target"]) else study.targets.get(vals["response"])
    if target is not None:
        target = study.spec.check_response(vals["response"], target, f"{where} target")
        if target == 0:
            # Each step judges a point by its error relative to the target.
            raise DemcalError(f"{where} target: {vals['response']} = 0 has no relative error to judge a point by; "
                              "give the measured value it stands for")
    if target is None and any(s in names for s in ("optimise", "validate")):
        raise DemcalError(f"{where}: the steps {', '.join(s for s in names if s in ('optimise', 'validate'))} "
                          f"need a target: give target = <value> here or [targets] {vals['response']} in "
                          f"{study_path}")
    if "bracket" in names and not (target is not None and target > 0):
        raise DemcalError(f"{where}: the bracket step follows a proportional path to a target > 0; give "
                          f"target = <value> here or [targets] {vals['response']} in {study_path}"
                          + (f" (got {target:g})" if target is not None else ""))
    options = {}
    for name, schema in SECTIONS.items():
        if name in raw and name not in names:
            raise DemcalError(f"{path} [{name}]: options of a step that [stage] steps does not list")
        options[name] = check_section(raw.get(name, {}), schema, f"{path} [{name}]")
    # Checked here, not when the path is reached: by then the screening runs are spent.
    if target is None and "steepest" in names and options["steepest"]["direction"] == "target":
        raise DemcalError(f"{path} [steepest] direction = 'target' (the default) needs a target: give target = "
                          f"<value> in [stage] or [targets] {vals['response']} in {study_path}, or set "
                          "direction = 'ascent' or 'descent'")
    factors = _factors(raw, path, study)
    uses = []
    entries = raw.get("uses", [])
    if not isinstance(entries, list):
        raise DemcalError(f"{path} [uses]: give [[uses]] entries with stage = \"earlier.toml\"")
    for i, entry in enumerate(entries, start=1):
        u = check_section(entry, USES_FIELDS, f"{path} [[uses]] {i}")
        if (path.parent / u["stage"]).resolve() == path.resolve():
            raise DemcalError(f"{path} [[uses]] {i} stage: names this stage itself; a stage uses earlier ones")
        uses.append(Uses(path.parent / u["stage"], u["make"]))
    name = vals["name"] or path.stem
    # The stage's folder is runs/<study>/<name>/: one folder of that runs folder, none of demcal's own.
    if not STUDY_NAME_RE.fullmatch(name) or len(name) > MAX_NAME_LENGTH or name in STUDY_ENTRIES \
            or RUN_ID_RE.fullmatch(name):
        raise DemcalError(f"{path} [stage] name: {quote(name)} is no name for the stage's folder "
                          f"runs/{study.name}/<name>/: use letters, digits, '_', '-', '.' (starting with a letter or "
                          f"digit, at most {MAX_NAME_LENGTH}), not one of demcal's own entries there "
                          f"({', '.join(sorted(STUDY_ENTRIES))}) nor {ID_LENGTH} hex digits (a run folder's name)"
                          + ("" if vals["name"] else "; it is the stage file's stem unless [stage] name gives one"))
    cfg = StageConfig(path=path, name=name, study_path=study_path, response=vals["response"],
                      target=target, factors=factors, steps=list(names), seeds=seeds, options=options, uses=uses)
    _check_plan(cfg, study)
    _check_corners(cfg, study)
    return cfg


def _factors(raw: Mapping[str, Any], path: Path, study: Study) -> list[doe.Factor]:
    sec = raw.get("factors")
    if not isinstance(sec, dict) or not sec:
        raise DemcalError(f"{path}: give the factors as [factors] \"contacts.stalk-stalk.restitution\" = [low, high]")
    out = []
    for name, rng in sec.items():
        low, high = varied_range(name, rng, study.spec, study.conditions, f"{path} [factors] {name}")
        out.append(doe.Factor(name, float(low), float(high)))
    return out


# Factors up to which every corner of the [factors] box is resolved at load time (2^8 points); above,
# each factor's two ends with the others at their centres.
CORNER_FACTORS = 8


def _check_corners(cfg: StageConfig, study: Study) -> None:
    """Every run the study resolves at the corners of the [factors] box (an overfilled tube, a seed too
    long for the tube), named as the stage's range, before any engine time is spent on its steps. The
    other values are the study's (an earlier stage's calibration replaces some when the stage runs)."""
    ends = [(f.low, f.high) for f in cfg.factors]
    if len(ends) <= CORNER_FACTORS:
        corners = [dict(zip([f.name for f in cfg.factors], c, strict=True)) for c in itertools.product(*ends)]
    else:
        centre = {f.name: f.center for f in cfg.factors}
        corners = [{**centre, f.name: v} for f in cfg.factors for v in (f.low, f.high)]
    for corner in corners:
        try:
            study.with_points([corner])  # resolves every run
        except DemcalError as err:
            at = ", ".join(f"{k} = {v:g}" for k, v in corner.items())
            raise DemcalError(f"{cfg.path} [factors]: the box's corner {at} cannot run: {err}") from None


def _check_plan(cfg: StageConfig, study: Study) -> None:
    """What can be checked before anything runs: the study's own design, the designs' sizes."""
    if study.factors or study.design["kind"] != "baseline":
        raise DemcalError(f"{study.path}: the stage sets the factors itself; remove [factors] and [design] "
                          f"from the study (see {cfg.path})")
    names = [f.name for f in cfg.factors]
    if study.varied_conditions:
        raise DemcalError(f"{study.path}: a stage calibrates one condition set; the study varies "
                          f"{', '.join(study.varied_conditions)} (give each a single value, or one stage per value)")
    fields = parameter_fields(study.spec)
    whole = [f.name for f in cfg.factors if fields[f.name].kind is int]
    if whole and any(s != "screen" for s in cfg.steps):
        raise DemcalError(f"{cfg.path} [factors] {whole[0]}: a whole number; the steps after a screening put "
                          "factors at values between their levels, so only a screening stage may vary it")
    if "bracket" in cfg.steps:
        if "response_surface" in cfg.steps and cfg.steps.index("response_surface") < cfg.steps.index("bracket"):
            raise DemcalError(f"{cfg.path} [stage] steps: 'bracket' sets the response surface's box; it comes "
                              "before 'response_surface'")
        if "screen" in cfg.steps or "steepest" in cfg.steps:
            raise DemcalError(f"{cfg.path} [stage] steps: 'bracket' finds the centre itself; it does not go with "
                              "'screen' or 'steepest'")
        negative = [f.name for f in cfg.factors if not f.low > 0]
        if negative:
            raise DemcalError(f"{cfg.path} [factors] {negative[0]}: the bracket step continues its path "
                              "proportionally and needs a range above 0")
    if "screen" in cfg.steps:
        sc = cfg.options["screen"]
        if sc["kind"] == "fractional":
            if not sc["generators"]:
                raise DemcalError(f"{cfg.path} [screen]: kind = 'fractional' needs generators, e.g. "
                                  "generators = \"x4=x1*x2*x3\"")
            try:
                doe.fractional_factorial(cfg.factors, resolve_generators(sc["generators"], names))
            except DemcalError as err:
                raise DemcalError(f"{cfg.path} [screen] generators: {err}") from None
        elif sc["generators"]:
            raise DemcalError(f"{cfg.path} [screen] generators: only kind = 'fractional' takes generators")
        if sc["min_factors"] > sc["max_factors"]:
            raise DemcalError(f"{cfg.path} [screen]: min_factors ({sc['min_factors']}) exceeds max_factors "
                              f"({sc['max_factors']})")
        if "steepest" in cfg.steps:
            gens = resolve_generators(sc["generators"], names) if sc["kind"] == "fractional" else None
            runs = len(steps.screen_design(cfg.factors, sc["kind"], gens, sc["center"]))
            kept = min(sc["max_factors"], len(names))
            if runs <= kept + 1:
                raise DemcalError(f"{cfg.path} [screen]: the screening design has {runs} points, and the steepest "
                                  f"path's first-order fit of up to {kept} factors needs more than {kept + 1}; "
                                  "add centre points (center) or lower max_factors")
    if "response_surface" in cfg.steps:
        rs = cfg.options["response_surface"]
        kind = rs["kind"]
        least = 3 if kind == "bbd" else 2
        goes_on = (min(cfg.options["screen"]["max_factors"], len(names)) if "screen" in cfg.steps else len(names))
        if goes_on < least:
            raise DemcalError(f"{cfg.path} [response_surface]: a {kind} design needs at least {least} factors "
                              f"(at most {goes_on} reach it)")
        if kind == "ccd" and "bracket" not in cfg.steps:
            # A box at the edge of a range puts an axial point (alpha - 1) half widths beyond it.
            a = float(doe.designs.ccd_alpha(goes_on, rs["alpha"]))
            for f in cfg.factors:
                out = (a - 1) * rs["half_width"] * f.half_range
                for value in (f.low - out, f.high + out):
                    try:
                        fields[f.name].check(float(value), f.name)
                    except DemcalError as err:
                        raise DemcalError(f"{cfg.path} [response_surface]: a {rs['alpha']} CCD's axial points "
                                          f"(alpha {a:.3g}) can reach {f.name} = {value:.4g}, beyond what the "
                                          f"parameter allows ({str(err).split(': ', 1)[-1]}); use alpha = \"face\", "
                                          "a smaller half_width or a narrower range") from None


def stage_header(stage_path: Path) -> tuple[Study, str]:
    """The study of a stage file and the stage's name, read without checking the rest of the file
    (a report names stages that have not run)."""
    raw = read_toml(stage_path, "stage file")
    sec = raw.get("stage")
    if not isinstance(sec, dict) or not isinstance(sec.get("study"), str):
        raise DemcalError(f"{stage_path}: not a stage file (no [stage] study)")
    study = _stage_study(stage_path.parent / sec["study"], f"{stage_path} [stage]")
    return study, str(sec.get("name") or stage_path.stem)


def _stage_study(path: Path, where: str) -> Study:
    """The study a stage names, a missing one traced to the stage's key."""
    if not path.is_file():
        raise DemcalError(f"{where} study: {path} not found (the path is read from the stage file's folder)")
    return load_study(path)


def stage_dir(stage_path: Path, root: Path) -> Path:
    """runs/<study>/<stage name>/ of any stage file, where its tables and calibration.csv go."""
    study, name = stage_header(stage_path)
    return runner.study_dir(study, root) / name


def inherited(cfg: StageConfig, study: Study, root: Path,
              missing_ok: bool = False) -> tuple[dict[str, float], list[str], list[str]]:
    """The values of earlier stages' calibration.csv that are parameters of this study and not factors
    of this stage, the names skipped (parameters of another experiment, and this stage's own factors,
    which it calibrates afresh), and, with `missing_ok` (a dry
    run), what to run for each earlier result not there yet; without it a missing one is an error."""
    fields = parameter_fields(study.spec)
    mine = {f.name for f in cfg.factors}
    values: dict[str, float] = {}
    skipped: list[str] = []
    missing: list[str] = []
    for use in cfg.uses:
        if not use.stage.is_file():
            raise DemcalError(f"{cfg.path} [[uses]] stage: {use.stage} not found")
        file = stage_dir(use.stage, root) / "calibration.csv"
        if not file.is_file():
            # The command for this runs folder; the make target writes into the project's runs/ only.
            own = root.resolve() == runner.default_runs_dir(use.stage).resolve()
            how = f"`demcal stage {use.stage}{'' if own else f' --runs-dir {root}'}`"
            if use.make and own:
                how = f"`make {use.make}` ({how})"
            if missing_ok:
                missing.append(f"{file} (the result of {use.stage}; {how} makes it)")
                continue
            raise DemcalError(f"stage {cfg.name} needs {file} (the result of {use.stage}); run {how} first")
        table = read_csv_table(file, "calibration table")
        if not {"name", "value"} <= set(table.columns):
            raise DemcalError(f"{file}: a calibration table has columns name, value, unit (got "
                              f"{', '.join(map(str, table.columns))}); run {use.stage} again to write it")
        for line, row in zip(table.index, table.itertuples(index=False), strict=True):  # the file's lines
            name = str(row.name)
            if name in fields and name not in mine:
                try:
                    value = float(row.value)
                except (TypeError, ValueError):
                    raise DemcalError(f"{file} line {line} value: not a number ({row.value!r}); run {use.stage} "
                                      "again to write it") from None
                values[name] = fields[name].check(value, f"{file} line {line} {name}")
            else:
                skipped.append(name)
    return values, skipped, missing


@dataclasses.dataclass
class State:
    """What the steps hand on: the factors still varied, the fixed parameters, the centre."""

    factors: list[doe.Factor]
    fixed: dict[str, float]
    centre: dict[str, float] | None = None
    box: list[doe.Factor] | None = None  # the response surface's box, when a step sets it (bracket)
    screen_data: pd.DataFrame | None = None
    surface: steps.Surface | None = None
    bounds: list[tuple[float, float]] | None = None
    radius: float | None = None  # coded distance of the response surface's farthest design point
    point: dict[str, float] | None = None
    fields: dict[str, Any] = dataclasses.field(default_factory=dict)  # the study's parameter schemas
    folder: Path = Path()  # where the stage writes its tables


def _say(stream: TextIO, text: str) -> None:
    print(f"stage: {text}", file=stream, flush=True)


def run_stage(cfg: StageConfig, engine: Engine | None, root: Path, backend: Backend | None,
              stream: TextIO | None = None, dry_run: bool = False,
              evaluator: Callable[[Study], Any] | None = None) -> dict[str, Any]:
    """Run the stage's steps; return the summary (also written as summary.json). `evaluator(study)`
    replaces the engine's evaluator (tests)."""
    stream = stream or sys.stderr
    study = load_study(cfg.study_path)
    if cfg.seeds is not None and study.spec.deterministic and len(cfg.seeds) > 1:
        # Said here: the runner's "identical inputs, give distinct seeds" does not apply to distinct seeds.
        raise DemcalError(f"{cfg.path} [stage] seeds: the {study.experiment} deck has no random element, so "
                          f"its {len(cfg.seeds)} seeds would be one run; give one seed (or leave seeds out)")
    if cfg.seeds is not None:
        study = study.with_points([{}], seeds=cfg.seeds)
    elif study.spec.deterministic and len(study.seeds) > 1:
        study = study.with_points([{}], seeds=study.seeds[:1])
    out = runner.study_dir(study, root) / cfg.name
    ev = (evaluator(study) if evaluator  # type: ignore[arg-type]
          else Evaluator(study, engine, root, backend, stream, require=[cfg.response],
                         results=out / "results.csv"))
    fixed, skipped, missing = inherited(cfg, study, root, missing_ok=dry_run)
    _check_owner(cfg, out)
    out.mkdir(parents=True, exist_ok=True)
    if dry_run:
        ev.dry_run([{**fixed, **{f.name: f.center for f in cfg.factors}}])
        return {"dry_run": True, "plan": planned_runs(cfg, len(study.condition_series) * len(study.seeds)),
                "inherited_missing": missing}
    # What an earlier run of the stage left is not this run's: a rerun that fails (or is stopped) midway
    # must leave no calibration.csv for the next stage to take, and no step table of another run beside
    # its own. The runs stay on disk, so the steps done before cost nothing again.
    for table in STAGE_TABLES:
        (out / table).unlink(missing_ok=True)
    atomic_write(out / "summary.json", json.dumps({"stage": cfg.name, "stage_file": str(cfg.path.resolve()),
                                                   "complete": False}) + "\n")
    target, response = cfg.target, cfg.response
    summary: dict[str, Any] = {"stage": cfg.name, "stage_file": str(cfg.path.resolve()), "study": study.name,
                               "response": response, "target": target,
                               "steps": cfg.steps, "seeds": list(study.seeds), "inherited": fixed,
                               "inherited_skipped": skipped}
    state = State(list(cfg.factors), dict(fixed), fields=parameter_fields(study.spec), folder=out)
    write = _writer(out)
    for name in cfg.steps:
        opts = cfg.options[name]
        if name == "screen":
            _screen(ev, cfg, state, opts, write, summary, stream)
        elif name == "bracket":
            _bracket(ev, cfg, state, opts, write, summary, stream)
        elif name == "steepest":
            _steepest(ev, cfg, state, opts, write, summary, stream)
        elif name == "response_surface":
            _surface(ev, cfg, state, opts, write, summary, stream)
        elif name == "optimise":
            assert state.surface is not None and target is not None
            opt = steps.optimise(state.surface.fit, target, bounds=state.bounds, radius=state.radius)
            write("optimum.csv", opt.solutions)
            state.point = opt.point
            summary["optimum"] = {"reachable": opt.reachable, "message": opt.message, "point": opt.point,
                                  "predicted": opt.predicted, "predicted_se": _num(opt.predicted_se)}
            _say(stream, f"optimise: {opt.message}")
        elif name == "validate":
            assert state.point is not None
            table = steps.validate(ev, state.point, response, target, base=state.fixed, digits=opts["digits"]).table
            write("validation.csv", table)
            y = float(table[response].iloc[0])
            summary["validation"] = {"point": {k: float(table[k].iloc[0]) for k in state.point},
                                     "measured": y, "se": _num(table[f"{response}_se"].iloc[0]),
                                     "n": int(table["n"].iloc[0]), "run_ids": table["run_ids"].iloc[0]}
            if target is not None:
                summary["validation"]["relative_error"] = (y - target) / target
            summary["validation"].update(_against_surface(summary["validation"], summary.get("optimum")))
            _say(stream, f"validate: {response} = {y:.4g} at the calibrated point"
                         + (f" ({100 * (y - target) / target:+.1f}% from the target {target:g})" if target else "")
                         + _surface_words(summary["validation"]))
    final = _final(cfg, state)
    units = parameter_units(study.spec)
    summary["calibration"] = final
    summary["engine_runs"] = len(ev.run_ids)
    summary["runs_run"] = ev.ran
    summary["retries"] = list(ev.retries)
    summary["left_out"] = list(ev.left_out)
    summary["reachable"] = summary.get("optimum", {}).get("reachable")
    summary["complete"] = True
    ev.write_results()
    # The result the next stage takes, last: a stop before it leaves none (and the summary unfinished).
    write("calibration.csv", pd.DataFrame({"name": list(final), "value": list(final.values()),
                                           "unit": [units.get(k, "-") for k in final]}))
    atomic_write(out / "summary.json", json.dumps(json_ready(summary), indent=2, sort_keys=True) + "\n")
    return summary


def _check_owner(cfg: StageConfig, out: Path) -> None:
    """Refuse a folder that another stage file, still there, wrote: two stages of one name on one study
    would overwrite each other's tables."""
    try:
        recorded = json.loads((out / "summary.json").read_text()).get("stage_file")
    except (OSError, ValueError, AttributeError):
        return
    if recorded and Path(recorded).is_file() and Path(recorded).resolve() != cfg.path.resolve():
        raise DemcalError(f"{out} holds the tables of the stage {recorded}, which has the same name "
                          f"({cfg.name!r}) on this study as {cfg.path}: give one of them another [stage] name")


def _final(cfg: StageConfig, state: State) -> dict[str, float]:
    """Every factor of the stage: calibrated (the optimum, else the surface or steepest centre) or fixed."""
    point = state.point or state.centre or {}
    out = {}
    for f in cfg.factors:
        value = point.get(f.name, state.fixed.get(f.name, f.center))
        out[f.name] = float(f"{value:.6g}")
    return out


def planned_runs(cfg: StageConfig, per_point: int) -> list[tuple[str, int, int]]:
    """What each step will cost, before anything runs: (step, fewest, most engine runs), `per_point` runs
    (condition series x seeds) a design point. A later step's design depends on what the earlier ones
    find (the factors the screening lets go on, the bracket's extensions and refinements), hence a
    range; a point already run by an earlier step (the steepest path's centre) counts again; each failed
    run costs one retry more."""
    out = []
    n = len(cfg.factors)
    going = range(n, n + 1)  # the factors a surface is fitted over
    for name in cfg.steps:
        opts = cfg.options[name]
        if name == "screen":
            names = [f.name for f in cfg.factors]
            gens = resolve_generators(opts["generators"], names) if opts["kind"] == "fractional" else None
            points = len(steps.screen_design(cfg.factors, opts["kind"], gens, opts["center"]))
            out.append((name, points, points))
            going = range(min(opts["min_factors"], n), min(opts["max_factors"], n) + 1)
        elif name == "bracket":
            # Each refinement runs the levels between the two that straddle the target.
            most = opts["levels"] + opts["max_extensions"] + (opts["refine_levels"] - 2) * opts["max_refinements"]
            out.append((name, opts["levels"], most))
        elif name == "steepest":
            out.append((name, opts["steps"] + 1, opts["steps"] + 1))  # the centre and each step to the edge
        elif name == "response_surface":
            sizes = [_surface_size(opts, k) for k in going if opts["kind"] == "ccd" or k >= 3]
            out.append((name, min(sizes), max(sizes)))
        elif name == "validate":
            out.append((name, 1, 1))
    return [(name, low * per_point, high * per_point) for name, low, high in out]


def _surface_size(opts: Mapping[str, Any], k: int) -> int:
    factors = [doe.Factor(f"x{i}", 0.0, 1.0) for i in range(1, k + 1)]
    return len(doe.make_design(opts["kind"], factors, alpha=opts["alpha"], center=opts["center"]))


def _screen(ev: steps.PointEvaluator, cfg: StageConfig, state: State, opts: dict[str, Any], write: Writer,
            summary: dict[str, Any], stream: TextIO) -> None:
    names = [f.name for f in state.factors]
    gens = resolve_generators(opts["generators"], names) if opts["kind"] == "fractional" else None
    _say(stream, f"screen: {opts['kind']} design of {len(names)} factors")
    res = steps.screen(ev, state.factors, cfg.response, kind=opts["kind"], generators=gens, center=opts["center"],
                       base=state.fixed, alpha=opts["alpha"])
    write("screen_design.csv", steps.with_target_errors(res.design, cfg.response, cfg.target))
    write("screen_effects.csv", res.effects)
    mains = res.effects.set_index("term").loc[names]
    me = res.lenth["me"]
    order = sorted(names, key=lambda n: -abs(float(mains.loc[n, "effect"])))
    active = [n for n in order if bool(mains.loc[n, "active"])]
    keep = active[:opts["max_factors"]]
    filled = [n for n in order if n not in keep][:max(0, opts["min_factors"] - len(keep))]
    keep += filled
    rows = []
    for rank, n in enumerate(order, start=1):
        f = next(x for x in state.factors if x.name == n)
        why = ("goes on: |effect| > Lenth's ME" if n in active and n in keep else
               "goes on: among the largest effects (too few beyond the ME)" if n in filled else
               "fixed at its midpoint")
        rows.append({"factor": n, "effect": float(mains.loc[n, "effect"]), "rank": rank,
                     "effect_se": float(mains["se"].get(n, math.nan)) if "se" in mains else math.nan,
                     "p_pure_error": float(mains["p"].get(n, math.nan)) if "p" in mains else math.nan,
                     "lenth_pse": res.lenth["pse"], "lenth_me": me, "lenth_sme": res.lenth["sme"],
                     "active": n in active, "decision": why, "value": None if n in keep else f.center})
    write("screen_factors.csv", pd.DataFrame(rows))
    # Beside Lenth's choice (the paper's, for unreplicated designs): which effects the seed replicates
    # show to stand above the seed noise, so that a reader sees whether the choice is the data's.
    clear = [r["factor"] for r in rows if r["p_pure_error"] < opts["alpha"]]
    state.screen_data = res.design
    state.fixed.update({f.name: f.center for f in state.factors if f.name not in keep})
    state.factors = [f for f in state.factors if f.name in keep]
    summary["screen"] = {"lenth": res.lenth, "active": active, "goes_on": [f.name for f in state.factors],
                         "fixed": {k: v for k, v in state.fixed.items() if k in names},
                         "seed_noise": {**res.noise, "beyond": clear, "alpha": opts["alpha"]}}
    _say(stream, f"screen: Lenth's ME {me:.3g}; active: {', '.join(active) or 'none'}; going on: "
                 f"{', '.join(f.name for f in state.factors)}")
    if res.noise["dof"]:
        _say(stream, f"screen: seed-to-seed sd {res.noise['sd']:.3g} ({res.noise['dof']} dof); beyond the seed "
                     f"noise at p < {opts['alpha']:g}: {', '.join(clear) or 'none'}")


def _bracket(ev: steps.PointEvaluator, cfg: StageConfig, state: State, opts: dict[str, Any], write: Writer,
             summary: dict[str, Any], stream: TextIO) -> None:
    assert cfg.target is not None
    _say(stream, f"bracket: {opts['levels']} levels of {', '.join(f.name for f in state.factors)} together")
    res = steps.bracket(ev, state.factors, cfg.response, cfg.target, levels=opts["levels"],
                        max_extensions=opts["max_extensions"], overshoot=opts["extension_overshoot"],
                        refine_ratio=opts["refine_ratio"], refine_levels=opts["refine_levels"],
                        max_refinements=opts["max_refinements"], base=state.fixed)
    write("bracket.csv", res.table)
    lead = state.factors[0].name
    if res.box is None:
        raise DemcalError(f"the {cfg.response} never reached the target {cfg.target:g} between {lead} = "
                          f"{res.table[lead].min():g} and {res.table[lead].max():g} after {res.extensions} "
                          f"extensions; raise max_extensions or check the target (see "
                          f"{state.folder / 'bracket.csv'})")
    state.box = res.box
    state.centre = {f.name: f.center for f in res.box}
    summary["bracket"] = {"box": {f.name: [f.low, f.high] for f in res.box}, "extensions": res.extensions,
                          "refinements": res.refinements,
                          "ladder": [float(v) for v in res.table.loc[res.table["phase"] == "ladder", lead]]}
    _say(stream, f"bracket: {lead} between {res.box[0].low:g} and {res.box[0].high:g} ({res.extensions} "
                 f"extensions, {res.refinements} refinements)")


def _steepest(ev: steps.PointEvaluator, cfg: StageConfig, state: State, opts: dict[str, Any], write: Writer,
              summary: dict[str, Any], stream: TextIO) -> None:
    assert state.screen_data is not None
    fit = doe.fit(state.screen_data, state.factors, cfg.response, model="linear")
    centre = float(fit.predict_coded(np.zeros((1, len(state.factors))))[0])
    if opts["direction"] == "target":
        assert cfg.target is not None  # load_stage refuses a target direction without a target
        ascent = centre < cfg.target
    else:
        ascent = opts["direction"] == "ascent"
    b = fit.gradient_coded(np.zeros(len(state.factors)))
    if not np.any(b):
        raise DemcalError(f"the first-order fit of {cfg.response} has no slope: no steepest path")
    # Distance from the centre to the box's face, a hair short of it so that rounding never leaves the
    # range (a friction of -1e-17 at a range that starts at 0 would be refused).
    edge = float(np.linalg.norm(b) / np.abs(b).max()) * (1 - 1e-9)
    _say(stream, f"steepest: {'ascent' if ascent else 'descent'} from {centre:.4g} in {opts['steps']} steps "
                 "to the edge of the factor box")
    res = steps.steepest(ev, state.screen_data, state.factors, cfg.response, steps=opts["steps"],
                         step=edge / opts["steps"], ascent=ascent, base=state.fixed)
    path = steps.with_target_errors(res.path, cfg.response, cfg.target)
    write("steepest_path.csv", path)
    write("steepest_coefficients.csv", res.coefficients)
    score = ((path[cfg.response] - cfg.target).abs() if cfg.target is not None else
             (-path[cfg.response] if ascent else path[cfg.response]))
    best = int(score.to_numpy().argmin())
    state.centre = {f.name: float(path[f.name].iloc[best]) for f in state.factors}
    summary["steepest"] = {"ascent": ascent, "best_step": int(path["step"].iloc[best]),
                           "best_response": float(path[cfg.response].iloc[best]), "centre": state.centre}
    _say(stream, f"steepest: step {int(path['step'].iloc[best])} is nearest the target "
                 f"({cfg.response} = {float(path[cfg.response].iloc[best]):.4g})")


def _surface(ev: steps.PointEvaluator, cfg: StageConfig, state: State, opts: dict[str, Any], write: Writer,
             summary: dict[str, Any], stream: TextIO) -> None:
    ranges = {f.name: f for f in cfg.factors}
    centre = state.centre or {f.name: f.center for f in state.factors}
    factors = list(state.box or [])
    for f in state.factors if not factors else []:
        r = ranges[f.name]
        half = opts["half_width"] * r.half_range
        low = min(max(centre[f.name] - half, r.low), r.high - 2 * half)  # type: ignore[type-var]
        factors.append(doe.Factor(f.name, float(f"{low:.6g}"), float(f"{low + 2 * half:.6g}")))
    kind = opts["kind"]
    _say(stream, f"response surface: {kind} of {len(factors)} factors, " +
         ", ".join(f"{f.name} {f.low:g}..{f.high:g}" for f in factors))

    def valid(design: pd.DataFrame) -> None:  # axial points of a CCD may leave the ranges
        for f in factors:
            for v in design[f.name]:
                state.fields[f.name].check(float(v), f"{cfg.path} [response_surface]: the {kind} design's point "
                                                     f"{f.name}")

    surf = steps.response_surface(ev, factors, cfg.response, kind=kind, alpha=opts["alpha"],
                                  center=opts["center"], target=cfg.target, base=state.fixed, check=valid)
    write("surface_design.csv", surf.design)
    write("surface_runs.csv", surf.runs)
    write("surface_coefficients.csv", surf.coefficients)
    write("surface_anova.csv", surf.anova)
    state.surface = surf
    a = float(doe.designs.ccd_alpha(len(factors), opts["alpha"])) if kind == "ccd" else 1.0
    # The optimum is sought where the design has points (+-alpha of a CCD) and, unless a bracket set the
    # box beyond them on purpose, inside the stage's [factors] ranges, so that calibration.csv never
    # holds a value the stage file ruled out (a rotatable CCD's corner lies outside both). Within that box,
    # only as far from the centre as the farthest design point: the box's corners beyond it (a CCD's
    # +-alpha corners at alpha sqrt(k), a BBD's cube corners at sqrt(k) against its sqrt(2)) hold no point
    # and the quadratic extrapolates there.
    state.bounds = [(-a, a) if state.box else
                    (max(-a, float(f.to_coded(ranges[f.name].low))), min(a, float(f.to_coded(ranges[f.name].high))))
                    for f in factors]
    coded = np.column_stack([f.to_coded(surf.design[f.name].to_numpy(dtype=float)) for f in factors])
    state.radius = float(np.linalg.norm(coded, axis=1).max())
    fit = surf.fit.summary()
    table = surf.anova.set_index(surf.anova.columns[0])
    lof = _num(table.loc["Lack of fit", "p"]) if "Lack of fit" in table.index else None
    summary["response_surface"] = {"kind": kind, "box": {f.name: [f.low, f.high] for f in factors},
                                   "r2": _num(fit.get("r2")), "lack_of_fit_p": lof}
    _say(stream, f"response surface: R2 {fit.get('r2', math.nan):.4f}"
                 + (f", lack of fit p = {lof:.3g}" if lof is not None else ""))


# Every table a stage writes into its folder (`_writer`); its results.csv is the evaluator's.
STAGE_TABLES = ("screen_design.csv", "screen_effects.csv", "screen_factors.csv", "bracket.csv",
                "steepest_coefficients.csv", "steepest_path.csv", "surface_design.csv", "surface_runs.csv",
                "surface_coefficients.csv", "surface_anova.csv", "optimum.csv", "validation.csv", "calibration.csv")


def _writer(out: Path) -> Writer:
    def write(name: str, table: pd.DataFrame) -> None:
        assert name in STAGE_TABLES, name  # a new table is cleared with the others at a stage's start
        atomic_write(out / name, table.to_csv(index=False))

    return write


def _against_surface(validation: Mapping[str, Any], optimum: Mapping[str, Any] | None) -> dict[str, float]:
    """The live runs' mean less the surface's prediction at the same point, with the standard error of
    the difference (both errors; empty without a prediction or its error)."""
    if not optimum or optimum.get("predicted_se") is None or validation.get("se") is None:
        return {}
    difference = validation["measured"] - optimum["predicted"]
    return {"surface_difference": difference,
            "surface_difference_se": math.hypot(validation["se"], optimum["predicted_se"])}


def _surface_words(v: Mapping[str, Any]) -> str:
    if "surface_difference" not in v:
        return ""
    d, se = v["surface_difference"], v["surface_difference_se"]
    return (f"; the live runs differ from the surface's prediction by {d:+.3g} +- {se:.2g}"
            + (f" ({d / se:+.1f} se)" if se > 0 else ""))


def _num(value: Any) -> float | None:
    try:
        v = float(value)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def describe(summary: Mapping[str, Any]) -> list[str]:
    """The stage's result as lines of text (what `demcal stage` prints)."""
    lines = [f"stage {summary['stage']} of {summary['study']}: {summary['response']}"
             + (f", target {summary['target']:g}" if summary.get("target") is not None else "")]
    if summary.get("inherited"):
        lines.append("  inherited ([[uses]]): " + ", ".join(f"{k} = {v:.4g}" for k, v in summary["inherited"].items()))
    if "screen" in summary:
        lines.append(f"  screening: going on {', '.join(summary['screen']['goes_on'])}")
    if "bracket" in summary:
        br = summary["bracket"]
        lines.append("  bracket: " + "; ".join(f"{k} {lo:.4g} to {hi:.4g}" for k, (lo, hi) in br["box"].items())
                     + f" ({br['extensions']} extensions, {br['refinements']} refinements)")
    if "optimum" in summary:
        lines.append(f"  {summary['optimum']['message']}")
    if "validation" in summary:
        v = summary["validation"]
        lines.append(f"  validation: {summary['response']} = {v['measured']:.4g} over {v['n']} run(s)"
                     + (f" ({100 * v['relative_error']:+.1f}% from the target)" if "relative_error" in v else "")
                     + _surface_words(v))
    lines.append("  calibrated: " + ", ".join(f"{k} = {v:.4g}" for k, v in summary["calibration"].items()))
    lines.append(f"  {summary['engine_runs']} engine runs ({summary.get('runs_run', 0)} run now, the rest found done "
                 "on disk: earlier runs of this stage, or of another stage on the same study)")
    if summary.get("retries"):
        lines.append(f"  {len(summary['retries'])} unusable run(s) retried with a new seed: "
                     + "; ".join(f"{r['run_id']} ({r['reason']}) -> {r['retry_run_id']}" for r in summary["retries"]))
    if summary.get("left_out"):
        lines.append(f"  {len(summary['left_out'])} run(s) failed after a retry and were left out of their points' "
                     f"means: {'; '.join(summary['left_out'])}")
    return lines


__all__ = ["StageConfig", "describe", "inherited", "load_stage", "run_stage", "stage_dir", "stage_header"]
