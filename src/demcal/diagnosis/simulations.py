"""The simulation designs of a diagnosis: engine runs over parameters x conditions, per model version.

A model version is the study with a sequence of effects switched on (`effect_library.apply`), labelled by
their names joined with '.' ("base" for none). Its design crosses the levels of every parameter it
calibrates (the [diagnosis] parameters, then each effect's own) with the study's condition series and
seeds, the same seeds at every point. Those common random numbers buy nothing measurable in these
decks (docs/diagnosis.md, "How it works"): a seed's heaps at two points correlate at 0.06 on average.

The designs do not depend on the measurements, so they are run once and reused: a model's design
is its parent's (the model without its last effect) crossed with the new effect's levels, and where
the effect has an `off` value inside its range the parent's runs are the effect's off slice. Runs
live in `<root>/<model label>/<run id>/`, cached by input hash as every run is, so an interrupted
diagnosis resumes and a second one runs nothing twice.
"""

from __future__ import annotations

import dataclasses
import itertools
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TextIO

import numpy as np
import pandas as pd

from demcal.calibration.evaluator import Evaluator
from demcal.core.study import Study
from demcal.diagnosis.effect_library import Effect, apply
from demcal.diagnosis.settings import Settings
from demcal.engine.binary import Engine
from demcal.errors import DemcalError
from demcal.execution import runner
from demcal.execution.backends import Backend

BASE = "base"


def label(effects: Sequence[Effect]) -> str:
    """The model version's label: its effects' names in the order added ('base' for none)."""
    return ".".join(e.name for e in effects) or BASE


def grid(low: float, high: float, n: int) -> list[float]:
    """`n` equally spaced levels from `low` to `high` (both included), as plain floats."""
    return [float(v) for v in np.linspace(low, high, n)]


def base_points(settings: Settings) -> list[dict[str, float]]:
    """The base design: every combination of `levels` levels of each calibrated parameter."""
    names = list(settings.parameters)
    axes = [grid(*settings.parameters[n], settings.levels) for n in names]
    if len(names) > 3:
        raise DemcalError(f"[diagnosis] parameters: {len(names)} parameters make a grid of "
                          f"{settings.levels ** len(names)} points per condition; calibrate at most 3")
    return [dict(zip(names, combo, strict=True)) for combo in itertools.product(*axes)]


def new_levels(effect: Effect, study: Study, levels: int) -> dict[str, list[float]]:
    """Levels of each of the effect's parameters that its own runs cover: the grid over its range,
    less the level nearest its off value when that lies inside the range (the parent's runs are there)."""
    off = effect.off_values(study)
    out = {}
    for path, (low, high) in effect.parameters.items():
        values = grid(low, high, levels)
        if path in off and low <= off[path] <= high:
            values.pop(int(np.argmin([abs(v - off[path]) for v in values])))
        out[path] = values
    return out


def reuses_parent(effect: Effect, study: Study) -> bool:
    """Whether the parent's runs stand for this effect switched off (its off values are in range)."""
    off = effect.off_values(study)
    return bool(effect.parameters) and all(
        path in off and low <= off[path] <= high for path, (low, high) in effect.parameters.items())


def data_points(settings: Settings, study: Study, effects: Sequence[Effect]) -> list[tuple[str, dict[str, float]]]:
    """Every design point the model's surrogate is fitted on, as (model label whose runs hold it,
    the point with every parameter of the model, absent effects at their off values)."""
    if not effects:
        return [(BASE, p) for p in base_points(settings)]
    *parents, effect = effects
    parent = data_points(settings, study, parents)
    off = effect.off_values(study)
    own = [(label(effects), p) for p in _own_points(parent, effect, study, settings.levels)]
    if reuses_parent(effect, study):
        return [(lbl, {**p, **off}) for lbl, p in parent] + own
    return own


def _own_points(parent: Sequence[tuple[str, dict[str, float]]], effect: Effect, study: Study,
                levels: int) -> list[dict[str, float]]:
    points = [p for _, p in parent]
    if not effect.parameters:
        return [dict(p) for p in points]
    axes = new_levels(effect, study, levels)
    combos = [dict(zip(axes, c, strict=True)) for c in itertools.product(*axes.values())]
    return [{**p, **c} for p in points for c in combos]


def model_study(study: Study, effects: Sequence[Effect]) -> Study:
    """The study with the effects switched on, named by the model's label."""
    out = study
    for effect in effects:
        out = apply(out, effect)
    return dataclasses.replace(out, name=label(effects))  # each model version's run folders sit apart


Evaluate = Callable[[Study, Sequence[dict[str, float]]], pd.DataFrame]


def simulate(settings: Settings, study: Study, effects: Sequence[Effect], evaluate: Evaluate) -> pd.DataFrame:
    """Run (or find on disk) the design of the model version and of every ancestor it reuses.

    `evaluate(model_study, points)` returns the run table of `calibration.evaluator.Evaluator.evaluate_runs`.
    Returns one row per run: `model`, `point`, the model's parameters (absent effects at their off
    values), the varied conditions, `replicate`, `seed`, `run_id` and every response."""
    tables = []
    chain = data_points(settings, study, effects)
    for lbl in dict.fromkeys(lbl for lbl, _ in chain):
        points = [p for m, p in chain if m == lbl]
        depth = 0 if lbl == BASE else len(lbl.split("."))
        sub = dataclasses.replace(model_study(study, effects[:depth]),
                                  seeds=seeds_for(settings, study, effects[:depth]))
        own = [{k: v for k, v in p.items() if k in model_parameters(settings, effects[:depth])} for p in points]
        runs = evaluate(sub, own)
        full = pd.DataFrame(points)
        runs = runs.drop(columns=[c for c in full.columns if c in runs.columns])
        runs = runs.join(full, on="point")
        runs.insert(0, "model", lbl)
        tables.append(runs)
    return pd.concat(tables, ignore_index=True)


def seeds_for(settings: Settings, study: Study, effects: Sequence[Effect]) -> list[int]:
    """Seeds of a model version's own runs: the study's for the base model and for a switch that
    reuses no runs (its surface rests on its own runs alone, which one seed would leave to chance),
    `candidate_seeds` for an effect whose off slice is the parent's runs."""
    if not effects or not reuses_parent(effects[-1], study):
        return list(study.seeds)
    return list(settings.candidate_seeds)


def design_problem(settings: Settings, study: Study, effects: Sequence[Effect]) -> str:
    """Why the model version's own runs cannot run, '' when they can: a run that cannot be resolved (an
    effect's level that overfills the tube) or two runs that render identical engine inputs (an effect
    that the experiment's deck does not resolve over its range). Its ancestors' runs (the parent's,
    reused as the effect's off slice) are theirs to check. Every run is rendered; nothing is written
    or run."""
    try:
        own = own_design(settings, study, effects)
        if own is not None:
            runner.render(own)
    except runner.IdenticalRuns as err:
        # The design is demcal's, not the user's: the advice to give distinct runs does not apply.
        return (f"model {label(effects)}: two runs of its design have identical inputs ({err.differences}): the "
                f"{study.experiment} experiment does not resolve that difference over the effect's range")
    except DemcalError as err:
        return f"model {label(effects)}: {err}"
    return ""


def candidate_problem(settings: Settings, study: Study, current: Sequence[Effect], effect: Effect) -> str:
    """`design_problem` of the current model with `effect` added, '' when its design can run. An effect
    of the study's own section (or its override of a library effect's range) is the user's to mend: a
    DemcalError naming that section, whether the design is to run now or was recorded."""
    problem = design_problem(settings, study, [*current, effect])
    if problem and effect.source == "study":
        raise DemcalError(f"{study.path} [effects.{effect.name}]: its design cannot run: {problem}")
    return problem


def own_jobs(settings: Settings, study: Study, effects: Sequence[Effect], engine: Engine,
             root: Path) -> list[runner.Job]:
    """The model version's own design runs as the evaluator plans them under `root`, with their
    folders' status; nothing is written or run."""
    own = own_design(settings, study, effects)
    return runner.plan(own, engine, root) if own is not None else []


def own_design(settings: Settings, study: Study, effects: Sequence[Effect]) -> Study | None:
    """The model version's study with its own design points (its ancestors' runs are theirs), or None
    when it has none; DemcalError when a point cannot be resolved."""
    own_label = label(effects)
    own = [{k: v for k, v in p.items() if k in model_parameters(settings, effects)}
           for m, p in data_points(settings, study, effects) if m == own_label]
    if not own:
        return None
    sub = dataclasses.replace(model_study(study, effects), seeds=seeds_for(settings, study, effects))
    return sub.with_points(own)


def model_parameters(settings: Settings, effects: Sequence[Effect]) -> dict[str, tuple[float, float]]:
    """The parameters a model version calibrates, path -> (low, high) in SI: the study's [diagnosis]
    parameters and those of its effects (an effect's range over the study's for the same path)."""
    out = dict(settings.parameters)
    for e in effects:
        out.update(e.parameters)
    return out


def freedom(measured_values: int, settings: Settings, effects: Sequence[Effect]) -> tuple[int, int]:
    """The values a model version is calibrated on (the measured ones and its parameters measured apart)
    and the parameters it calibrates: their difference is the degrees of freedom left to test its fit."""
    paths = set(model_parameters(settings, effects))
    return measured_values + len(paths & set(settings.measured or {})), len(paths)


def evaluator_for(engine: Engine, root: Path, backend: Backend | None = None, stream: TextIO | None = None
                  ) -> Evaluate:
    """An `Evaluate` that runs through `calibration.evaluator.Evaluator` (the runner and its backend)
    with the run folders under `root`."""

    def evaluate(sub: Study, points: Sequence[dict[str, float]]) -> pd.DataFrame:
        ev = Evaluator(sub.with_points(points), engine, root, backend=backend, stream=stream)
        # A design point the rig cannot run (a jammed tube, twice) leaves a hole in the design, not a
        # stop: the surface is fitted on the runs there are, and the holes are reported.
        runs = ev.evaluate_runs(points, strict=False)
        if runs.empty and ev.missing:
            # Said as it is: a search on no runs would only report that nothing is on disk.
            raise DemcalError(f"model {sub.name}: all {len(ev.missing)} design run(s) failed, even after a retry "
                              f"with a new seed (first: {ev.missing[0]}); see the run folders under {root}")
        for what in ev.missing:
            print(f"diagnose: model {sub.name}: left out of the design: {what}", file=stream or sys.stderr)
        return runs

    return evaluate


def foreign_runs(settings: Settings, study: Study, sims: pd.DataFrame, engine: Engine, root: Path,
                 sample: int = 3) -> str:
    """Whether a recorded simulations table was made for this study, '' when it was: the run ids (input
    hashes) of a few of the base model's design runs, rendered here, must be among its `run_id`s. A
    table of another rig, other fixed parameters or another LIGGGHTS build holds none of them. Renders
    `sample` points; nothing is written or run."""
    base = own_design(settings, study, [])
    assert base is not None  # the base model's design is never empty (`base_points`)
    sub = base.with_points(base.design_points()[:sample], seeds=base.seeds[:1])
    mine = {job.run.id for job in runner.plan(sub, engine, root)}
    if mine & set(sims["run_id"].astype(str)):
        return ""
    return (f"none of {len(mine)} base design runs this study renders ({', '.join(sorted(mine)[:2])}, ...) is in "
            "the recorded table: it was made for another rig, other fixed values or another LIGGGHTS build, "
            "and its surrogates describe that study, not this one")
