"""The stalk-stiffness calibration stage (the paper's Tables 3-5): from a target loading force at
0.5 mm deflection to the bond normal and tangential stiffness.

1. Steepest ascent: the bond normal and tangential stiffness rise together (kn = kt) through the
   levels of the stage file (the paper's Table 3: 1e8 ... 1.1e9 N/m3); the signed relative error
   (F - target) / target of each level is recorded.
2. If no pair of neighbouring levels brackets the target (the error does not change sign), the path is
   continued beyond its end, one level at a time, with a step that would reach the target if the force
   were proportional to the stiffness, times an overshoot (the force of this model is close to
   proportional); at most `max_extensions` levels.
3. A bracket much wider than a CCD can span (ratio above `refine_ratio`, e.g. after an extension) is
   refined by a second ascent of equally spaced levels across it.
4. A two-factor central composite design (alpha = sqrt 2, 5 centre points) over the final bracket,
   both factors from its low to its high level; a quadratic model of the force; the (kn, kt) on the
   target contour nearest the design centre (`demcal.doe.optimize_to_target`); optionally one
   verification run there.

The stage is a configuration of the stage engine's steps (`calibration.steps`: ladder, measure,
response_surface, optimise, validate) on one evaluator (`calibration.evaluator`): every run goes
through the runner, cached by its input hash, so an interrupted stage resumes, and results.csv lists
every run of the stage. The simulation is deterministic (no random insertion), so the CCD's centre
points are one run whose result fills all centre rows, and the fit's pure error is zero.

Tables (CSV) are written to runs/<study>/<stage>/ (the stage file's stem, as for every stage):
ascent.csv, ccd.csv, ccd_coefficients.csv, ccd_anova.csv, solution.csv, calibration.csv (name, value,
unit of kn and kt, as every stage writes it) and summary.json.

Usage: demcal bending-stage STAGE.toml [--workers N] [--runs-dir runs] [--dry-run] [--backend slurm]
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from demcal import doe
from demcal.calibration import steps
from demcal.calibration.evaluator import Evaluator
from demcal.calibration.stage import stage_dir
from demcal.calibration.steps import find_bracket
from demcal.core.errors import DemcalError
from demcal.core.files import atomic_write
from demcal.core.schema import Field, check_section, parameter_fields, read_toml
from demcal.core.study import Study
from demcal.engine.binary import Engine
from demcal.execution.backends import Backend
from demcal.experiments import load_study

KN = "conditions.bond_normal_stiffness"
KT = "conditions.bond_tangential_stiffness"
PATHS = {"kn": KN, "kt": KT}  # the stage's short factor names
ASCENT_COLUMNS = ["phase", "kn", "kt", "response", "relative_error", "abs_relative_error_pct", "run_id"]

STAGE_FIELDS = {
    "study": Field(str, doc="study file of the bending experiment, relative to the stage file"),
    "response": Field(str, "slope_force_N",
                      choices=("force_at_deflection_N", "slope_force_N"),
                      doc="response calibrated; its target comes from the study's [targets]"),
    "max_extensions": Field(int, default=4, low=0, high=20,
                            doc="levels added beyond the ladder's end when it brackets nothing"),
    "extension_overshoot": Field(default=1.5, low=1, low_open=True,
                                 doc="an extension aims this factor past the proportional estimate"),
    "refine_ratio": Field(default=2.5, low=1, high=5.8, low_open=True,
                          doc="a bracket wider than this ratio is refined before the CCD (below 5.8 keeps "
                              "the axial points of an alpha = sqrt 2 CCD positive)"),
    "refine_levels": Field(int, default=6, low=3, high=20, doc="levels of a refining ascent"),
    "max_refinements": Field(int, default=3, low=0, high=10, doc="refining ascents at most"),
    "ccd_alpha": Field(default=math.sqrt(2.0), low=0, low_open=True, doc="CCD axial distance (coded)"),
    "ccd_center": Field(int, default=5, low=1, high=20, doc="CCD centre points"),
    "verify": Field(str, "yes", choices=("yes", "no"), doc="run the calibrated point once"),
}


@dataclasses.dataclass
class StageConfig:
    path: Path
    study_path: Path
    levels: list[float]
    response: str
    max_extensions: int
    extension_overshoot: float
    refine_ratio: float
    refine_levels: int
    max_refinements: int
    ccd_alpha: float
    ccd_center: int
    verify: bool


def load_stage(path: str | Path) -> StageConfig:
    """Read and validate a stage file; DemcalError naming the file and key on a problem."""
    path = Path(path)
    raw = read_toml(path, "stage file")
    sec = raw.get("stage")
    if not isinstance(sec, dict) or set(raw) != {"stage"}:
        raise DemcalError(f"{path}: give exactly one section [stage]")
    where = f"{path} [stage]"
    vals = check_section(sec, STAGE_FIELDS, where, extra=lambda key: key == "levels")
    levels = sec.get("levels", [1e8, 3e8, 5e8, 7e8, 9e8, 1.1e9])
    if not isinstance(levels, list) or len(levels) < 2:
        raise DemcalError(f"{where} levels: give at least two stiffness levels (N/m3)")
    levels = [Field(low=0, low_open=True).check(v, f"{where} levels") for v in levels]
    if any(b <= a for a, b in itertools.pairwise(levels)):
        raise DemcalError(f"{where} levels: must increase (got {levels})")
    return StageConfig(path=path, study_path=path.parent / vals["study"], levels=levels,
                       response=vals["response"], max_extensions=vals["max_extensions"],
                       extension_overshoot=vals["extension_overshoot"], refine_ratio=vals["refine_ratio"],
                       refine_levels=vals["refine_levels"], max_refinements=vals["max_refinements"],
                       ccd_alpha=vals["ccd_alpha"], ccd_center=vals["ccd_center"],
                       verify=vals["verify"] == "yes")


def stage_target(study: Study, response: str) -> float:
    if response not in study.targets:
        raise DemcalError(f"{study.path} [targets]: the bending stage needs a target {response} = <N>")
    target = study.targets[response]
    if not target > 0:
        raise DemcalError(f"{study.path} [targets] {response}: must be > 0 N (got {target:g})")
    return target


def stage_study(study: Study) -> Study:
    """The study the stage runs: a bending study of one condition set, its stiffness left to the stage;
    one seed (the bending deck has no random element: replicate seeds would be identical runs)."""
    if study.factors or study.design["kind"] != "baseline":
        raise DemcalError(f"{study.path}: the bending stage sets the stiffness itself; remove "
                          "[factors] and [design] from the study")
    if len(study.condition_series) != 1:
        raise DemcalError(f"{study.path} [bending]: the stage calibrates one condition set; "
                          f"remove the lists from {', '.join(study.varied_conditions)}")
    return study if len(study.seeds) == 1 else study.with_points([{}], seeds=study.seeds[:1])


def _ascent(ev: Any, ks: Sequence[float], phase: str, response: str, target: float,
            factors: Sequence[doe.Factor]) -> pd.DataFrame:
    """Levels with kn = kt = k, as rows of ascent.csv."""
    table = steps.measure(ev, pd.DataFrame({"kn": list(ks), "kt": list(ks)}), factors, response, target,
                          PATHS)
    return _ascent_table(table, phase, response)


def _ascent_table(table: pd.DataFrame, phase: str, response: str) -> pd.DataFrame:
    out = table.rename(columns={response: "response", "run_ids": "run_id"})
    out["phase"] = phase
    return out[ASCENT_COLUMNS]


def run_stage(cfg: StageConfig, engine: Engine, root: Path, backend: Backend, stream: Any = sys.stderr,
              dry_run: bool = False) -> dict[str, Any]:
    """Run the whole stage; return the summary (also written to runs/<study>/<stage>/summary.json)."""
    study = load_study(cfg.study_path)
    if study.experiment != "bending":
        raise DemcalError(f"{study.path} [study] experiment: the bending stage needs a bending study "
                          f"(got {study.experiment!r}; see {cfg.path} [stage] study)")
    target = stage_target(study, cfg.response)
    study = stage_study(study)
    ev = Evaluator(study, engine, root, backend, stream)
    out_dir = stage_dir(cfg.path, root)  # where the report and later stages look, as for every stage
    out_dir.mkdir(parents=True, exist_ok=True)
    if dry_run:
        ev.dry_run()
        return {"dry_run": True}

    # 1. Steepest ascent over the stage's levels (kn = kt): the levels series of the DOE engine.
    lo, hi = cfg.levels[0], cfg.levels[-1]
    path = [doe.Factor("kn", lo, hi), doe.Factor("kt", lo, hi)]
    coded = [float(doe.Factor("k", lo, hi).to_coded(v)) for v in cfg.levels]
    first = steps.ladder(ev, path, coded, cfg.response, target, PATHS, phase="ascent").table
    ladder = [float(v) for v in first["kn"]]
    ascent = _ascent_table(first, "ascent", cfg.response)

    def bracket_of(rows: pd.DataFrame) -> tuple[float, float] | None:
        rows = rows.sort_values("kn", kind="stable")
        b = find_bracket(list(rows["kn"]), list(rows["relative_error"]))
        return None if b is None else (float(rows["kn"].iloc[b[0]]), float(rows["kn"].iloc[b[1]]))

    def more(ks: Sequence[float], phase: str) -> pd.DataFrame:
        return pd.concat([ascent, _ascent(ev, ks, phase, cfg.response, target, path)], ignore_index=True)

    # 2. Continue the path while nothing brackets the target.
    bracket = bracket_of(ascent)
    extensions = 0
    while bracket is None and extensions < cfg.max_extensions:
        rows = ascent.sort_values("kn", kind="stable")
        below = rows["relative_error"].iloc[-1] < 0  # the target lies above every level run so far
        edge = rows.iloc[-1] if below else rows.iloc[0]
        ratio = target / edge["response"] if edge["response"] > 0 else 10.0
        step = ratio * cfg.extension_overshoot if below else ratio / cfg.extension_overshoot
        step = float(np.clip(step, 1.5, 1e5)) if below else float(np.clip(step, 1e-5, 1 / 1.5))
        ascent = more([float(f"{edge['kn'] * step:.4g}")], "extension")
        extensions += 1
        bracket = bracket_of(ascent)
    if bracket is None:
        _write_table(out_dir / "ascent.csv", ascent)
        raise DemcalError(f"the bending force never reached the target {target:g} N between "
                          f"{ascent['kn'].min():g} and {ascent['kn'].max():g} N/m3 "
                          f"after {extensions} extensions; raise max_extensions or check the target "
                          f"(see {out_dir / 'ascent.csv'})")

    # 3. Refine a wide bracket with a second, finer ascent across it.
    refinements = 0
    while bracket[1] / bracket[0] > cfg.refine_ratio and refinements < cfg.max_refinements:
        inner = [float(f"{v:.4g}") for v in np.linspace(bracket[0], bracket[1], cfg.refine_levels)[1:-1]]
        ascent = more(inner, f"refine{refinements + 1}")
        refinements += 1
        bracket = bracket_of(ascent)
        assert bracket is not None  # the outer bracket still straddles the target
    _write_table(out_dir / "ascent.csv", ascent)

    # 4. CCD over the bracket, quadratic fit of the response, the point meeting the target.
    lo, hi = bracket
    factors = [doe.Factor("kn", lo, hi), doe.Factor("kt", lo, hi)]

    def positive(design: pd.DataFrame) -> None:
        if (design[["kn", "kt"]] <= 0).any(axis=None):
            raise DemcalError(f"the CCD over [{lo:g}, {hi:g}] N/m3 reaches a stiffness <= 0 at its axial "
                              "points; lower refine_ratio so the bracket is refined first")

    surface = steps.response_surface(ev, factors, cfg.response, "ccd", alpha=cfg.ccd_alpha,
                                     center=cfg.ccd_center, target=target, paths=PATHS, check=positive)
    design = surface.design.rename(columns={"run_ids": "run_id"})
    design = design.drop(columns=[f"{cfg.response}_se", "n", "abs_relative_error_pct"])
    _write_table(out_dir / "ccd.csv", design)
    _write_table(out_dir / "ccd_coefficients.csv", surface.coefficients)
    _write_table(out_dir / "ccd_anova.csv", surface.anova)
    optimum = steps.optimise(surface.fit, target, bounds=[(-cfg.ccd_alpha, cfg.ccd_alpha)] * 2)
    _write_table(out_dir / "solution.csv", optimum.solutions)
    best = optimum.point
    summary: dict[str, Any] = {
        "study": study.name, "response": cfg.response, "target": target,
        "ladder_levels": ladder, "extensions": extensions, "refinements": refinements,
        "bracket": [lo, hi], "reachable": optimum.reachable, "message": optimum.message,
        "kn": best["kn"], "kt": best["kt"], "predicted": optimum.predicted,
        "fit": surface.fit.summary(), "engine_runs": len(ev.run_ids),
    }
    # 5. One run at the calibrated point tells how well the quadratic model predicts the simulation.
    if cfg.verify:
        check = steps.validate(ev, {"kn": best["kn"], "kt": best["kt"]}, cfg.response, target, PATHS).table
        f = float(check[cfg.response].iloc[0])
        summary.update(verified=f, verified_relative_error=(f - target) / target,
                       verify_run_id=check["run_ids"].iloc[0], engine_runs=len(ev.run_ids))
    # The stage's result in the form every stage writes (demcal.calibration.stage): name, value, unit.
    units = {name: f.unit or "-" for name, f in parameter_fields(study.spec).items()}
    _write_table(out_dir / "calibration.csv", pd.DataFrame(
        {"name": [KN, KT], "value": [float(f"{best['kn']:.6g}"), float(f"{best['kt']:.6g}")],
         "unit": [units[KN], units[KT]]}))
    ev.write_results()
    text = json.dumps(summary, indent=2, sort_keys=True, default=float)
    atomic_write(out_dir / "summary.json", text + "\n")
    return summary


def _write_table(path: Path, table: pd.DataFrame) -> None:
    atomic_write(path, table.to_csv(index=False))
