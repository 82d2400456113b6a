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

The runs go through the runner, so every run is cached by its input hash and an interrupted stage
resumes. The simulation is deterministic (no random insertion), so the CCD's centre points are one
run whose result fills all centre rows, and the fit's pure error is zero.

Tables (CSV) are written to runs/<study>/stage/: ascent.csv, ccd.csv, ccd_coefficients.csv,
ccd_anova.csv, solution.csv, and summary.json.

Usage: demcal bending-stage STAGE.toml [--workers N] [--runs-dir runs] [--dry-run] [--backend slurm]
"""

from __future__ import annotations

import contextlib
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
from demcal.core.errors import DemcalError
from demcal.core.files import atomic_write
from demcal.core.schema import Field, check_section, read_toml
from demcal.core.study import Study
from demcal.engine.binary import Engine
from demcal.execution import runner
from demcal.execution.backends import Backend
from demcal.experiments import load_study

KN = "conditions.bond_normal_stiffness"
KT = "conditions.bond_tangential_stiffness"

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


class Stage:
    """Runs the points the stage asks for and keeps every result, keyed by (kn, kt)."""

    def __init__(self, study: Study, engine: Engine, root: Path, backend: Backend, response: str,
                 stream: Any = sys.stderr):
        if study.factors or study.design["kind"] != "baseline":
            raise DemcalError(f"{study.path}: the bending stage sets the stiffness itself; remove "
                              "[factors] and [design] from the study")
        if len(study.condition_series) != 1:
            raise DemcalError(f"{study.path} [bending]: the stage calibrates one condition set; "
                              f"remove the lists from {', '.join(study.varied_conditions)}")
        if len(study.seeds) != 1:
            # The bending deck has no random element: replicate seeds would be identical runs.
            study = dataclasses.replace(study, seeds=study.seeds[:1])
        self.study, self.engine, self.root = study, engine, root
        self.backend, self.response, self.stream = backend, response, stream
        self.results: dict[tuple[float, float], dict[str, Any]] = {}
        self.jobs: list[runner.Job] = []
        self.batches = 0

    def run(self, points: Sequence[tuple[float, float]]) -> list[dict[str, Any]]:
        """Run (kn, kt) points not run before; return the result row of each requested point."""
        new = sorted({p for p in points if p not in self.results})
        if new:
            self.batches += 1
            lo = min(min(p) for p in new)
            hi = max(max(p) for p in new)
            table = pd.DataFrame({KN: [p[0] for p in new], KT: [p[1] for p in new]})
            folder = runner.study_dir(self.study, self.root) / "stage"
            folder.mkdir(parents=True, exist_ok=True)
            csv = folder / f"batch{self.batches:02d}.csv"
            atomic_write(csv, table.to_csv(index=False))
            sub = dataclasses.replace(self.study, factors={KN: (lo, hi), KT: (lo, hi)},
                                      design={"kind": "table", "file": str(csv.resolve())})
            out = runner.run_study(sub, self.engine, self.root, scheduler=self.backend,
                                   stream=self.stream)
            self.jobs.extend(runner.plan(sub, self.engine, self.root))
            for _, row in out.iterrows():
                self.results[(float(row[KN]), float(row[KT]))] = row.to_dict()
        rows = []
        for p in points:
            r = self.results[p]
            if r["status"] != "done":
                raise DemcalError(f"bending run {r['run_id']} (kn {p[0]:g}, kt {p[1]:g}) "
                                  f"{r['status']}: {r.get('reason', '')}; see runs/.../{r['run_id']}")
            rows.append(r)
        return rows

    def force(self, point: tuple[float, float]) -> float:
        return float(self.run([point])[0][self.response])

    def write_results(self) -> None:
        """results.csv of the study folder: every run of the stage, once."""
        unique = {j.run.id: j for j in self.jobs}
        runner.write_results(self.study, list(unique.values()), self.root)


def _ascent_rows(stage: Stage, levels: Sequence[float], phase: str, target: float) -> list[dict[str, Any]]:
    rows = stage.run([(k, k) for k in levels])
    out = []
    for k, r in zip(levels, rows, strict=True):
        f = float(r[stage.response])
        out.append({"phase": phase, "kn": k, "kt": k, "response": f, "relative_error": (f - target) / target,
                    "abs_relative_error_pct": 100 * abs(f - target) / target, "run_id": r["run_id"]})
    return out


def find_bracket(levels: Sequence[float], errors: Sequence[float]) -> tuple[int, int] | None:
    """Indices (i, i+1) of the first neighbouring levels (sorted) whose signed errors straddle zero."""
    for i in range(len(levels) - 1):
        if errors[i] == 0:
            return i, i + 1
        if errors[i] < 0 <= errors[i + 1] or errors[i] > 0 >= errors[i + 1]:
            return i, i + 1
    return None


def run_stage(cfg: StageConfig, engine: Engine, root: Path, backend: Backend, stream: Any = sys.stderr,
              dry_run: bool = False) -> dict[str, Any]:
    """Run the whole stage; return the summary (also written to runs/<study>/stage/summary.json)."""
    study = load_study(cfg.study_path)
    if study.experiment != "bending":
        raise DemcalError(f"{study.path} [study] experiment: the bending stage needs a bending study "
                          f"(got {study.experiment!r}; see {cfg.path} [stage] study)")
    target = stage_target(study, cfg.response)
    stage = Stage(study, engine, root, backend, cfg.response, stream)
    out_dir = runner.study_dir(stage.study, root) / "stage"
    out_dir.mkdir(parents=True, exist_ok=True)
    if dry_run:
        base = dataclasses.replace(stage.study, factors={}, design={"kind": "baseline", "file": ""})
        runner.run_study(base, engine, root, dry_run=True, stream=stream)
        return {"dry_run": True}

    # 1. Steepest ascent over the stage's levels (kn = kt), with the DOE engine's levels series.
    series = doe.levels_series([doe.Factor("kn", cfg.levels[0], cfg.levels[-1]),
                                doe.Factor("kt", cfg.levels[0], cfg.levels[-1])],
                               [float(doe.Factor("k", cfg.levels[0], cfg.levels[-1]).to_coded(v))
                                for v in cfg.levels])
    ladder = [float(v) for v in series["kn"]]
    ascent = _ascent_rows(stage, ladder, "ascent", target)

    def bracket_of(rows: list[dict[str, Any]]) -> tuple[float, float] | None:
        rows = sorted(rows, key=lambda r: r["kn"])
        b = find_bracket([r["kn"] for r in rows], [r["relative_error"] for r in rows])
        return None if b is None else (rows[b[0]]["kn"], rows[b[1]]["kn"])

    # 2. Continue the path while nothing brackets the target.
    bracket = bracket_of(ascent)
    extensions = 0
    while bracket is None and extensions < cfg.max_extensions:
        rows = sorted(ascent, key=lambda r: r["kn"])
        below = rows[-1]["relative_error"] < 0  # the target lies above every level run so far
        edge = rows[-1] if below else rows[0]
        ratio = target / edge["response"] if edge["response"] > 0 else 10.0
        step = ratio * cfg.extension_overshoot if below else ratio / cfg.extension_overshoot
        step = float(np.clip(step, 1.5, 1e5)) if below else float(np.clip(step, 1e-5, 1 / 1.5))
        ascent += _ascent_rows(stage, [float(f"{edge['kn'] * step:.4g}")], "extension", target)
        extensions += 1
        bracket = bracket_of(ascent)
    if bracket is None:
        _write_table(out_dir / "ascent.csv", ascent)
        raise DemcalError(f"the bending force never reached the target {target:g} N between "
                          f"{min(r['kn'] for r in ascent):g} and {max(r['kn'] for r in ascent):g} N/m3 "
                          f"after {extensions} extensions; raise max_extensions or check the target "
                          f"(see {out_dir / 'ascent.csv'})")

    # 3. Refine a wide bracket with a second, finer ascent across it.
    refinements = 0
    while bracket[1] / bracket[0] > cfg.refine_ratio and refinements < cfg.max_refinements:
        inner = [float(f"{v:.4g}") for v in np.linspace(bracket[0], bracket[1], cfg.refine_levels)[1:-1]]
        ascent += _ascent_rows(stage, inner, f"refine{refinements + 1}", target)
        refinements += 1
        bracket = bracket_of(ascent)
        assert bracket is not None  # the outer bracket still straddles the target
    _write_table(out_dir / "ascent.csv", ascent)

    # 4. CCD over the bracket, quadratic fit of the response, the point meeting the target.
    lo, hi = bracket
    factors = [doe.Factor("kn", lo, hi), doe.Factor("kt", lo, hi)]
    design = doe.central_composite(factors, alpha=cfg.ccd_alpha, center=cfg.ccd_center)
    if (design[["kn", "kt"]] <= 0).any(axis=None):
        raise DemcalError(f"the CCD over [{lo:g}, {hi:g}] N/m3 reaches a stiffness <= 0 at its axial "
                          "points; lower refine_ratio so the bracket is refined first")
    pts = [(float(a), float(b)) for a, b in zip(design["kn"], design["kt"], strict=True)]
    rows = stage.run(pts)
    design[cfg.response] = [float(r[cfg.response]) for r in rows]
    design["relative_error"] = (design[cfg.response] - target) / target
    design["run_id"] = [r["run_id"] for r in rows]
    atomic_write(out_dir / "ccd.csv", design.to_csv(index=False))
    fit = doe.fit(design, factors, cfg.response, model="quadratic")
    atomic_write(out_dir / "ccd_coefficients.csv", fit.coefficients().to_csv(index=False))
    # The ANOVA is a report, not needed for the solution.
    with contextlib.suppress(DemcalError, ValueError, ZeroDivisionError):
        atomic_write(out_dir / "ccd_anova.csv", fit.anova().to_csv(index=False))
    sol = doe.optimize_to_target(fit, target, bounds=[(-cfg.ccd_alpha, cfg.ccd_alpha)] * 2)
    atomic_write(out_dir / "solution.csv", sol.solutions.to_csv(index=False))
    best = sol.best["factors"]
    summary: dict[str, Any] = {
        "study": stage.study.name, "response": cfg.response, "target": target,
        "ladder_levels": ladder, "extensions": extensions, "refinements": refinements,
        "bracket": [lo, hi], "reachable": sol.reachable, "message": sol.message,
        "kn": best["kn"], "kt": best["kt"], "predicted": sol.best["predicted"],
        "fit": fit.summary(), "engine_runs": len({r["run_id"] for r in stage.results.values()}),
    }
    # 5. One run at the calibrated point tells how well the quadratic model predicts the simulation.
    if cfg.verify:
        point = (float(f"{best['kn']:.6g}"), float(f"{best['kt']:.6g}"))
        f = stage.force(point)
        summary.update(verified=f, verified_relative_error=(f - target) / target,
                       verify_run_id=stage.results[point]["run_id"])
        summary["engine_runs"] = len({r["run_id"] for r in stage.results.values()})
    stage.write_results()
    text = json.dumps(summary, indent=2, sort_keys=True, default=float)
    atomic_write(out_dir / "summary.json", text + "\n")
    return summary


def _write_table(path: Path, rows: list[dict[str, Any]]) -> None:
    atomic_write(path, pd.DataFrame(rows).to_csv(index=False))
