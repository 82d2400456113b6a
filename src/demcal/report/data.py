"""The tables of a study's report, gathered once for every format (the HTML page and the Markdown).

Everything comes from `results.csv`, the run folders (`params.json`, `engine.txt`) and the
measurements file; the comparison with the measurements is recomputed here, so a stale
`comparison.csv` never reaches a report. Formats only lay these tables out.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from demcal.core.samples import sample_stats
from demcal.core.schema import CONTACT, MATERIAL, NUMERICS, physics_fields
from demcal.core.study import Study, read_record
from demcal.diagnosis.compare import comparison_table, load_study_measurements
from demcal.execution.rundir import RunDir
from demcal.execution.runner import current_results
from demcal.experiments.base import Experiment

#: The responses a reader of each experiment's report asks for, in that order; every other response
#: of the experiment is bookkeeping of the run and goes to the run-quality table.
PHYSICAL = {
    "repose": ("repose_angle_deg", "heap_height_m", "base_radius_m"),
    "bending": ("force_at_deflection_N", "slope_force_N", "slope_N_per_m", "peak_force_N",
                "peak_deflection_m", "beam_force_N"),
}
#: A response that is the spread of another over one run (not an uncertainty of the mean over seeds).
SPREAD = {"repose": ("repose_angle_sd_deg", "repose_angle_deg")}
#: Missing values print as this, with a footnote (MISSING_NOTE) below the table.
MISSING = "\u2014"
MISSING_NOTE = (f"{MISSING}: no value (not measured or not applicable; or fewer than two values for a standard "
                "deviation or standard error; or no finished run)")

UNITS = {"deg": "deg", "m": "m", "N": "N", "N_per_m": "N/m", "s": "s"}


def unit_of(name: str) -> str:
    """The unit a column name carries (`heap_height_m` -> m, `slope_N_per_m` -> N/m; a standard error
    or deviation of one, `slope_force_N_se`, its response's), or ''."""
    name = name.removesuffix("_se").removesuffix("_sd")
    for suffix in sorted(UNITS, key=len, reverse=True):
        if name.endswith("_" + suffix):
            return UNITS[suffix]
    return ""


def header(name: str, units: Mapping[str, str] | None = None) -> str:
    """A column name with its unit in the docs' style: `heap_height_m (m)`; `units` gives those the name
    does not carry (a parameter path's, from the schema)."""
    unit = (units or {}).get(name) or unit_of(name)
    return f"{name} ({unit})" if unit and unit != "-" else name


def fmt(value: Any, digits: int = 4) -> str:
    """A cell: numbers to `digits` significant digits, missing values as MISSING."""
    if value is None:
        return MISSING
    if isinstance(value, bool | np.bool_):
        return str(value)
    if isinstance(value, int | np.integer):
        return str(int(value))
    if isinstance(value, float | np.floating):
        if not math.isfinite(value):
            return MISSING
        if float(value).is_integer() and abs(value) < 1e6:
            return str(int(value))
        return f"{value:.{digits}g}"
    if isinstance(value, str) and value.strip() in ("", "nan"):
        return MISSING
    return str(value)


@dataclass
class Group:
    """The runs of one condition (design point x condition series) of a study."""

    key: dict[str, Any]  # point_index and the varied conditions
    title: str  # what varies, with units ("lift_speed = 0.05 m/s"), or "the study's values"
    slug: str  # for file names
    runs: pd.DataFrame  # every run of the condition
    done: pd.DataFrame  # its finished runs, by seed
    target: dict[str, float] = field(default_factory=dict)  # response -> measured mean (or [targets])
    measured: dict[str, dict[str, Any]] = field(default_factory=dict)  # response -> its comparison row


@dataclass
class Table:
    """A table ready to lay out: headers and rows of formatted cells, and notes below it."""

    headers: list[str]
    rows: list[list[str]]
    notes: list[str] = field(default_factory=list)

    @property
    def has_missing(self) -> bool:
        return any(MISSING in cell for row in self.rows for cell in row)


@dataclass
class ReportData:
    study: Study
    base: Path
    results: pd.DataFrame
    groups: list[Group]
    physical: list[str]
    quality: list[str]
    spread: tuple[str, str] | None
    comparison: pd.DataFrame | None
    comparison_notes: list[str]
    measurements: pd.DataFrame | None
    parameters: pd.DataFrame
    cost: dict[str, Any]
    results_notes: list[str] = field(default_factory=list)  # rows of results.csv left out, and why

    @property
    def experiment(self) -> Experiment:
        return self.study.spec

    @property
    def condition_columns(self) -> list[str]:
        """The columns that tell the groups apart (none when the study has one condition)."""
        cols = list(self.study.varied_conditions)
        if self.results["point_index"].nunique() > 1:
            cols = ["point_index", *self.study.factors, *cols]
        return cols

    # --- the tables, as DataFrames of numbers (what a test compares with the CSV files) ---

    def summary(self) -> pd.DataFrame:
        """Per condition and physical response: mean, sd over seeds, standard error of the mean, n."""
        rows = []
        for g in self.groups:
            for r in self.physical:
                mean, sd, se, n = sample_stats(g.done.get(r, []))
                rows.append({"condition": g.title, "response": r, "mean": mean, "sd_over_seeds": sd,
                             "se_of_mean": se, "seeds": n, "target": g.target.get(r, math.nan),
                             "target_se": g.measured.get(r, {}).get("meas_se", math.nan)})
        return pd.DataFrame(rows, columns=["condition", "response", "mean", "sd_over_seeds", "se_of_mean",
                                           "seeds", "target", "target_se"])

    def seeds(self, group: Group) -> pd.DataFrame:
        """One row per finished run of a condition: seed, run id, physical responses (+ the spread)."""
        cols = ["seed", "run_id", *self.physical]
        if self.spread:
            cols.append(self.spread[0])
        return group.done[[c for c in cols if c in group.done]].reset_index(drop=True)

    def quality_runs(self) -> pd.DataFrame:
        """One row per run: condition, seed, status, the bookkeeping responses, wall time, reason."""
        cols = [*self.condition_columns, "seed", "run_id", "status", *self.quality, "wall_time_s", "reason"]
        return self.results[[c for c in cols if c in self.results]].reset_index(drop=True)

    # --- the same, laid out as cells ---

    def summary_table(self, group: Group) -> Table:
        s = self.summary()
        s = s[s["condition"] == group.title]
        # A measured mean and a [targets] value apart: one column had headed both "measured mean".
        is_measured = s["response"].isin(list(group.measured)).to_numpy()
        has_measured = bool(is_measured.any())
        has_target = bool((s["target"].notna().to_numpy() & ~is_measured).any())
        headers = ["response", "meaning", "mean over seeds", "sd over seeds", "standard error of the mean",
                   "seeds", *(["measured mean", "measured standard error"] if has_measured else []),
                   *(["target [targets]"] if has_target else [])]
        rows = [[self.header(r.response), self.response_doc(r.response), fmt(r.mean), fmt(r.sd_over_seeds),
                 fmt(r.se_of_mean), fmt(r.seeds),
                 *([fmt(r.target), fmt(r.target_se)] if m else [MISSING, MISSING] if has_measured else []),
                 *([MISSING if m else fmt(r.target)] if has_target else [])]
                for r, m in zip(s.itertuples(), is_measured, strict=True)]
        return _with_note(Table(headers, rows))

    def seeds_table(self, group: Group) -> Table:
        t = self.seeds(group)
        headers = [self.header(c) for c in t.columns]
        notes = []
        if self.spread and self.spread[0] in t:
            headers[list(t.columns).index(self.spread[0])] = f"{self.header(self.spread[0])}: spread over sectors"
            notes.append(f"{self.spread[0]} is the standard deviation of {self.spread[1]} over the azimuthal "
                         "sectors of one heap: how uneven that heap is, not an uncertainty of the angle. The "
                         "uncertainty of the mean over seeds is the standard error above.")
        rows = [[fmt(v) for v in row] for row in t.itertuples(index=False)]
        return _with_note(Table(headers, rows, notes))

    def quality_table(self) -> Table:
        t = self.quality_runs()
        docs = self.experiment.responses
        headers = [self.header(c) for c in t.columns]
        notes = [f"{c}: {docs[c]}" for c in self.quality if c in t]
        text = {"reason", "status", "run_id"}  # words: an empty reason is no failure, not a missing value
        rows = [[(str(v) if isinstance(v, str) else "") if c in text else fmt(v)
                 for c, v in zip(t.columns, row, strict=True)] for row in t.itertuples(index=False)]
        return _with_note(Table(headers, rows, notes))

    def comparison_cells(self) -> Table | None:
        if self.comparison is None:
            return None
        t = self.comparison
        # One design point (a study without a design): its index 0 tells nothing apart. Judged on the
        # study's runs, not the comparison, which may hold one point of several.
        t = t.drop(columns=[c for c in ("point_index", "model_version")
                            if c in t and (self.results[c] if c in self.results else t[c]).nunique() <= 1])
        names = {"point_index": "design point", "model_version": "model version", "sim_mean": "simulated mean",
                 "sim_sd": "simulated sd (seeds)", "sim_se": "simulated standard error (seeds)", "sim_n": "seeds",
                 "meas_mean": "measured mean", "meas_sd": "measured sd", "meas_se": "measured standard error",
                 "meas_n": "replicates", "difference": "difference", "z_score": "z-score"}
        headers = [self.header(c) if c not in names else names[c] for c in t.columns]
        rows = [[self.header(v) if c == "response" else fmt(v) for c, v in zip(t.columns, row, strict=True)]
                for row in t.itertuples(index=False)]
        notes = ["z-score = difference / sqrt(simulated SE^2 + measured SE^2); the other columns are in the "
                 "response's unit."]
        pooled = [c for c in self.study.varied_conditions if c not in t.columns]
        if pooled:
            notes.append(f"The measurements give no {', '.join(pooled)}: each row compares them with the runs of "
                         f"every {', '.join(pooled)} together; the sections below compare them with each "
                         "condition alone.")
        return _with_note(Table(headers, rows, [*notes, *self.comparison_notes]))

    def parameters_table(self) -> Table:
        t = self.parameters
        rows = [[r.section, r.name, r.value, r.unit] for r in t.itertuples()]
        return Table(["section", "key", "value", "unit"], rows)

    def header(self, name: str) -> str:
        """A column's header with its unit: conditions and parameters from the schema, responses and
        other columns from the unit their name carries."""
        fields = self.experiment.conditions
        if name in fields and fields[name].unit:
            return f"{name} ({fields[name].unit})"
        return header(name)

    def response_doc(self, name: str) -> str:
        return self.experiment.responses.get(name, "")


def frame_table(frame: pd.DataFrame, columns: list[str] | None = None, units: Mapping[str, str] | None = None
                ) -> Table:
    """A DataFrame as a Table: its `columns` that exist (default all), headers with units (`header`),
    cells by `fmt`."""
    frame = frame[[c for c in (columns or frame.columns) if c in frame.columns]]
    return _with_note(Table(headers=[header(c, units) for c in frame.columns],
                            rows=[[fmt(v) for v in row] for row in frame.itertuples(index=False)]))


def _with_note(table: Table) -> Table:
    if table.has_missing and MISSING_NOTE not in table.notes:
        table.notes.append(MISSING_NOTE)
    return table


def gather(study: Study, base: Path, measurements: Path | None = None) -> ReportData:
    """Everything a report of `study` shows, from the runs in `base` (its runs folder)."""
    results_notes: list[str] = []
    results = current_results(study, base, list(study.spec.responses), warn=results_notes.append)
    experiment = study.spec
    notes: list[str] = []
    comparison = meas = None
    path = measurements or study.measurements
    if path is not None:
        meas = load_study_measurements(study, path)
        comparison = comparison_table(results, meas, warn=notes.append)
        notes = [n.replace(str(path), Path(path).name) for n in notes]
    # A measured response is one the reader asks for, whatever the experiment's default list.
    asked = [*PHYSICAL.get(study.experiment, tuple(experiment.responses)),
             *([] if comparison is None else comparison["response"].unique())]
    spread = SPREAD.get(study.experiment)
    if spread and spread[0] not in results:
        spread = None
    # The spread goes with the seeds' table, measured or not: not a second time among the responses.
    physical = [r for r in dict.fromkeys(asked) if r in results and (not spread or r != spread[0])]
    quality = [r for r in experiment.responses
               if r in results and r not in physical and (not spread or r != spread[0])]
    groups = _groups(study, results, comparison)
    return ReportData(study=study, base=base, results=results, groups=groups, physical=physical,
                      quality=quality, spread=spread, comparison=comparison, comparison_notes=notes,
                      results_notes=results_notes,
                      measurements=meas, parameters=_parameters(study, base, results),
                      cost=run_cost(base, results))


def condition_title(study: Study, values: dict[str, Any], factors: dict[str, Any] | None = None) -> str:
    """What sets a condition apart, with units: `lift_speed = 0.05 m/s`, or "the study's values"."""
    parts = [f"{k} = {v:g}" for k, v in (factors or {}).items()]
    if study.varied_conditions:
        parts.append(study.spec.condition_words({k: values[k] for k in study.varied_conditions}))
    return ", ".join(parts) or "the study's values"


def _groups(study: Study, results: pd.DataFrame, comparison: pd.DataFrame | None) -> list[Group]:
    keys = ["point_index", *study.varied_conditions]
    many_points = results["point_index"].nunique() > 1
    groups = []
    for key, runs in results.groupby(keys, sort=True):
        key = dict(zip(keys, key if isinstance(key, tuple) else (key,), strict=True))
        factors = {f: runs[f].iloc[0] for f in study.factors if f in runs} if many_points else None
        title = condition_title(study, key, factors)
        if many_points:
            title = f"design point {key['point_index']}: {title}"
        slug = "-".join(f"{k}{v:g}" for k, v in key.items() if k != "point_index" or many_points) or "study"
        done = runs[runs["status"] == "done"].sort_values("seed")
        target = {r: float(v) for r, v in study.targets.items()}
        if comparison is not None:
            mask = np.ones(len(comparison), dtype=bool)
            for c in comparison.columns:
                if c in key:
                    mask &= np.isclose(comparison[c].astype(float), float(key[c]))
            measured = {row["response"]: row for row in comparison[mask].to_dict("records")}
            target.update({r: float(row["meas_mean"]) for r, row in measured.items()})
        else:
            measured = {}
        groups.append(Group(key=key, title=title, slug=slug, runs=runs, done=done, target=target,
                            measured=measured))
    return groups


def _run_records(base: Path, results: pd.DataFrame, name: str) -> list[dict[str, Any] | None]:
    """The JSON record `name` (params.json, engine.txt) of every run in results: None where a run not
    yet prepared has none; an unreadable record is an error naming its file, never a silent default."""
    paths = [base / str(rid) / name for rid in results["run_id"]]
    return [read_record(path) if path.exists() else None for path in paths]


def _parameters(study: Study, base: Path, results: pd.DataFrame) -> pd.DataFrame:
    """The material, contact, physics and numerics values and the experiment's conditions the runs used
    (their params.json), else the study's. A value that differs between runs (a design factor, a
    condition series) shows its range."""
    records = [r for r in _run_records(base, results, "params.json") if r]
    source = "runs"
    if not records:
        records, source = [case.record() for case in study.cases()], "study"
    rows = []
    sections = [("materials", MATERIAL), ("contacts", CONTACT), ("physics", physics_fields(study.spec)),
                ("numerics", NUMERICS), ("conditions", study.spec.conditions)]
    for section, schema in sections:
        # Every key any run has: a run from before a study declared its own switch has not that one.
        names = list(dict.fromkeys(name for r in records for name in r.get(section, {})))
        nested = section in ("materials", "contacts")
        for name in names:
            keys = dict.fromkeys(k for r in records for k in r.get(section, {}).get(name, {})) if nested else [name]
            for key in keys:
                values = [(r.get(section, {}).get(name, {}) if nested else r.get(section, {})).get(key)
                          for r in records]
                unit = schema[key].unit if key in schema else ""
                title = study.experiment if section == "conditions" else section  # the study file's [repose]
                rows.append({"section": f"{section}.{name}" if nested else title, "name": key,
                             "value": _value_text(values), "unit": unit or "-"})
    table = pd.DataFrame(rows, columns=["section", "name", "value", "unit"])
    table.attrs["source"] = source  # the runs' params.json, or the study file where no run folder is there
    return table


def _value_text(values: list[Any]) -> str:
    distinct = sorted({v for v in values if v is not None}, key=str)
    if not distinct:
        return MISSING
    if len(distinct) == 1:
        return fmt(distinct[0])
    try:
        return f"{fmt(min(distinct))} to {fmt(max(distinct))} (varies by run)"
    except TypeError:
        return ", ".join(map(str, distinct))


def run_cost(base: Path, results: pd.DataFrame) -> dict[str, Any]:
    """Engine runs and the CPU hours they cost: wall time times MPI ranks, summed over finished and
    failed runs (their wall_time_s)."""
    wall = pd.to_numeric(results["wall_time_s"], errors="coerce")
    ranks = [RunDir(base / str(rid)).engine()["mpi"] if (base / str(rid) / "engine.txt").exists() else 1
             for rid in results["run_id"]]
    ran = wall.notna()
    counts = results["status"].value_counts().to_dict()
    return {"planned": len(results), "ran": int(ran.sum()), "done": int(counts.get("done", 0)),
            "failed": int(counts.get("failed", 0)),
            "pending": len(results) - int(counts.get("done", 0)) - int(counts.get("failed", 0)),
            "wall_hours": float(wall[ran].sum()) / 3600.0,
            "cpu_hours": float((wall[ran] * pd.Series(ranks, index=results.index)[ran]).sum()) / 3600.0,
            "mean_wall_s": float(wall[ran].mean()) if ran.any() else math.nan}


__all__ = ["MISSING", "MISSING_NOTE", "PHYSICAL", "Group", "ReportData", "Table", "condition_title", "fmt",
           "frame_table", "gather", "header", "run_cost", "unit_of"]
