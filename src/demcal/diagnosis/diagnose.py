"""Where the model fails, in words: the misfit tests of `misfit` run on a study's comparison, per model
version and design point, with what the measured conditions can and cannot show.

Pure: `diagnose` takes the comparison table (`compare.comparison_table`) and the experiment's
suggested condition series, and returns the tables, the numbers (JSON-ready) and a plain-language
summary; `write_diagnosis` puts them with their plots into a folder.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from demcal.diagnosis import misfit, plots
from demcal.diagnosis.compare import MODEL_VERSION, lend_scatter, model_groups, without_scatter, z_scores
from demcal.diagnosis.misfit import MIN_LEVELS
from demcal.errors import DemcalError
from demcal.files import atomic_write, json_ready

ALPHA = 0.05


@dataclass(frozen=True)
class Diagnosis:
    """What `diagnose` found: the residuals, the numbers per model version and design point, and the
    summary (Markdown)."""

    residuals: pd.DataFrame
    misfit: dict[str, Any]
    summary: str


# Seeds per condition below which a fit within noise says how little the test could see.
FEW_SEEDS = 5


def _finite(value: float) -> float | None:
    return float(value) if value is not None and math.isfinite(value) else None


def _group_label(model: Any, point: Any) -> str:
    parts = [f"model {model}"] if _label_text(model) else []
    return ", ".join([*parts, f"design point {int(point)}"])


def diagnose(comparison: pd.DataFrame, conditions: Sequence[str], series: Mapping[str, str],
             alpha: float = ALPHA, deterministic: bool = False, runs: pd.DataFrame | None = None,
             lab: pd.DataFrame | None = None) -> Diagnosis:
    """Misfit tests of every model version and design point of a comparison.

    `conditions` are the measured condition columns; `series` the experiment's condition series worth
    measuring (name -> what it varies), suggested when the measurements cannot show a trend;
    `deterministic`: the experiment's runs have no seed scatter (`Experiment.deterministic`), so a
    single seed leaves no simulation noise unknown; `runs`, the study's results the comparison was
    made of: the responses of one heap are then weighed together by their noise's correlation
    (`misfit.response_blocks`: the seeds' as the runs show, the lab's as its replicates `lab` show,
    `compare.replicate_table`), not summed as independent."""
    if comparison.empty:
        raise DemcalError("diagnose: the comparison has no rows (no measured condition matches the study)")
    measured = comparison  # reachability judges a measurement by its own noise only (none lent)
    comparison, lent = lend_seed_scatter(comparison)
    keys = [c for c in (MODEL_VERSION, "point_index") if c in comparison.columns]
    groups = comparison.groupby(keys, dropna=False, sort=True) if keys else [((), comparison)]
    varied = [c for c in conditions if comparison[c].nunique() >= MIN_LEVELS]
    few = [c for c in conditions if comparison[c].nunique() < MIN_LEVELS]
    # Each group's finished runs, by the labels the comparison gives it (`compare.model_groups`).
    done = {} if runs is None else {
        (str(labels.get(MODEL_VERSION, "")), labels["point_index"]): group[group["status"] == "done"]
        for labels, group in model_groups(runs)}
    results = []
    for key, rows in groups:
        key = key if isinstance(key, tuple) else (key,)
        labels = dict(zip(keys, key, strict=True))
        own = done.get((_label_text(labels.get(MODEL_VERSION)), int(labels.get("point_index", 0))))
        blocks = [] if own is None else misfit.response_blocks(own, rows.reset_index(drop=True), conditions, lab)
        results.append(_one_group(rows, labels, varied, alpha, blocks))
    if len(results) == 1 and not results[0]["label"].startswith("model"):
        results[0]["label"] = "the study"  # one model at its own values: no point to name
    out = {"alpha": alpha, "conditions": list(conditions), "trend_variables": varied,
           "levels": {c: int(comparison[c].nunique()) for c in conditions}, "groups": results,
           "reachability": _reachability(measured, alpha), "noise_lent": lent}
    return Diagnosis(comparison, out, _summary(out, conditions, few, series, deterministic))


def lend_seed_scatter(comparison: pd.DataFrame) -> tuple[pd.DataFrame, dict[str, int]]:
    """The comparison with the measurements that give no scatter of their own (one replicate and no
    sd, or replicates that all agree: an sd of 0, which no repeated physical test gives) taking the
    simulated runs' seed scatter at the same condition as theirs (sd, and se = sd / sqrt(n)), marked
    `noise_lent`, with the runs' n - 1 as its degrees of freedom (`meas_df`), their z-scores
    recomputed; and how many rows of each kind. Judged as exact, such a measurement had made a right
    model a misfit in 173 of 200 synthetic sets at alpha 0.05 (one replicate at each of 3 conditions,
    10 seeds); lent, in 57 of 1000 (42 with 3 seeds), against 51 of 1000 with 5 measured replicates. A
    row whose runs give no scatter either (one seed, a deterministic deck) keeps its own: its z rests
    on what noise there is, or there is none."""
    se = comparison["meas_se"].to_numpy(dtype=float)
    mean = comparison["meas_mean"].to_numpy(dtype=float)
    sim_sd = comparison["sim_sd"].to_numpy(dtype=float) if "sim_sd" in comparison else np.full(len(se), np.nan)
    missing = np.isfinite(mean) & without_scatter(comparison) & np.isfinite(sim_sd) & (sim_sd > 0)
    counts = {"no_sd": int((missing & ~np.isfinite(se)).sum()), "zero_sd": int((missing & np.isfinite(se)).sum())}
    if not missing.any():
        return comparison, counts
    out = lend_scatter(comparison, missing, sim_sd)
    out["meas_df"] = np.where(missing, pd.to_numeric(out["sim_n"], errors="coerce") - 1.0, np.nan)
    out["z_score"] = z_scores(out["difference"], out["sim_se"], out["meas_se"])
    return out, counts


def _label_text(model: Any) -> str:
    return "" if model is None or (isinstance(model, float) and math.isnan(model)) else str(model)


def _one_group(rows: pd.DataFrame, labels: dict[str, Any], varied: Sequence[str], alpha: float,
               blocks: Sequence[tuple[np.ndarray, np.ndarray]] = ()) -> dict[str, Any]:
    found: dict[str, Any] = {"model_version": labels.get(MODEL_VERSION), "point_index": labels.get("point_index", 0),
                             "label": _group_label(labels.get(MODEL_VERSION), labels.get("point_index", 0))}
    z = rows["z_score"].to_numpy(dtype=float)
    simulated = np.isfinite(pd.to_numeric(rows.get("sim_mean", pd.Series(dtype=float)), errors="coerce")).any()
    if not np.isfinite(z).any():
        found["chi_square"] = None
        found["note"] = ("no residual has a standard error: more seeds (and measured replicates) are needed"
                         if simulated else "no finished run at the measured conditions: `demcal status STUDY` "
                         "lists the runs (`demcal run STUDY` runs them); check that the study simulates the "
                         "conditions the measurements name")
    else:
        chi = misfit.chi_square(rows, blocks=blocks)
        found["chi_square"] = {"statistic": chi.statistic, "dof": chi.dof, "n_residuals": chi.n_residuals,
                               "p_value": chi.p_value, "misfit": bool(chi.p_value < alpha),
                               # conditions whose responses were weighed together (`misfit.response_blocks`)
                               "joint_conditions": chi.joint}
    found["trends"] = misfit.trends_per_response(rows, varied, alpha)
    # Over the conditions that were simulated at all: one without runs has no z to judge.
    seeds = pd.to_numeric(rows.get("sim_n", pd.Series(dtype=float)), errors="coerce")
    seeds = seeds[seeds > 0]
    found["fewest_seeds"] = int(seeds.min()) if len(seeds) else None
    found["mean_abs_z"] = _finite(float(np.nanmean(np.abs(z)))) if np.isfinite(z).any() else None
    return found


def _reachability(comparison: pd.DataFrame, alpha: float) -> list[dict[str, Any]] | None:
    """Measurements outside the range of the design's simulated means (only with several points); a
    model version whose test cannot be formed gives a row with its `error` instead."""
    if "point_index" not in comparison or comparison["point_index"].nunique() < 2:
        return None
    out = []
    versions = comparison.groupby(MODEL_VERSION, dropna=False) if MODEL_VERSION in comparison else [(None, comparison)]
    for version, part in versions:
        version = None if version is None or pd.isna(version) else version
        try:
            reach = misfit.reachability(part, alpha=alpha)
        except DemcalError as err:
            out.append({"model_version": version, "error": str(err)})
            continue
        for rec in reach.table.to_dict("records"):
            out.append({"model_version": version,
                        **{k: (_finite(v) if isinstance(v, float) else v) for k, v in rec.items()}})
    return out


def _summary(found: dict[str, Any], conditions: Sequence[str], few: Sequence[str], series: Mapping[str, str],
             deterministic: bool = False) -> str:
    lines = ["# Diagnosis", ""]
    for group in found["groups"]:
        chi = group["chi_square"]
        if chi is None:
            lines.append(f"- **{group['label']}**: cannot judge the fit: {group['note']}.")
            continue
        verdict = (f"misfit: chi2 {chi['statistic']:.3g} on {chi['dof']} dof (p = {chi['p_value']:.2g})"
                   if chi["misfit"] else
                   f"fits within noise: chi2 {chi['statistic']:.3g} on {chi['dof']} dof (p = {chi['p_value']:.2g})")
        trend_words = [f"the {t['response']} residual {'grows' if t['slope'] > 0 else 'falls'} with {t['variable']} "
                       f"({t['slope']:+.3g} per unit, Holm p = {t['p_holm']:.2g})"
                       for t in group["trends"] if t.get("significant")]
        lines.append(f"- **{group['label']}**: {verdict}" + (f"; {'; '.join(trend_words)}." if trend_words else "."))
        seeds = group.get("fewest_seeds")
        if chi["misfit"] and seeds == 1 and not deterministic:
            # One seed leaves the seed scatter out of every z: it then reads as misfit, and mostly does.
            lines.append("  The simulated means rest on a single seed at some condition: their seed scatter is "
                         "unknown there and left out of the z-scores, so the scatter alone can make this misfit. "
                         f"Run {FEW_SEEDS} or more seeds per condition before reading it as a failure of the model.")
        elif not chi["misfit"] and seeds is not None and seeds < FEW_SEEDS and not deterministic:
            # The z of `demcal compare` is plain; here each is judged for the few values behind it.
            lines.append(f"  The simulated means rest on as few as {seeds} seed(s): each residual is judged for so "
                         "few values (the z-scores of `demcal compare` are not), which leaves this test little "
                         f"power against a gap of a few standard errors; run {FEW_SEEDS} or more seeds per "
                         "condition before reading it as a fit.")
    lent = found.get("noise_lent") or {}
    said = [f"{lent['no_sd']} measurement(s) give no scatter (one replicate, or a mean without its sd)"
            if lent.get("no_sd") else "",
            f"{lent['zero_sd']} give a standard deviation of 0, which no repeated test gives" if lent.get("zero_sd")
            else ""]
    if any(said):
        lines += ["", " and ".join(w for w in said if w) + ": their noise is taken as the simulated runs' seed "
                  "scatter at the same condition (residuals.csv: `noise_lent`). To judge the fit properly, give the "
                  "tests' sd, or one row per replicate with two or more replicates."]
    reach = [r for r in found["reachability"] or [] if "error" not in r]
    for r in found["reachability"] or []:
        if "error" in r:
            lines += ["", f"Reachability{' of model ' + str(r['model_version']) if r['model_version'] else ''} "
                      f"not tested: {r['error']}."]
    if reach:
        out = [r for r in reach if r.get("unreachable")]
        lines += ["", f"Reachability over the design: {len(out)} of {len(reach)} measurement(s) lie outside what "
                  "any design point reaches within their noise" + (" (a structural failure, not a tuning one)."
                                                                    if out else ".")]
    lines += ["", "## What these measurements can show", ""]
    if not found["trend_variables"]:
        measured = ", ".join(f"{c} ({found['levels'][c]} level{'' if found['levels'][c] == 1 else 's'})"
                             for c in conditions) or "no condition variable"
        lines.append(f"The measurements vary {measured}: with fewer than {MIN_LEVELS} levels of a condition, a "
                     "misfit can be seen but not traced to a cause. A gap at one condition is as consistent with "
                     "a parameter still to tune as with a missing physical effect, and the two cannot be told "
                     "apart here.")
        suggestions = [f"`{name}` ({what})" for name, what in series.items() if name not in conditions or name in few]
        if suggestions:
            lines.append(f"Measure a series of at least {MIN_LEVELS} levels in one of: {', '.join(suggestions)}; "
                         "effects that act differently along it (cohesion with heap size, say) then show as a "
                         "residual trend.")
    else:
        lines.append(f"Trends were tested against {', '.join(found['trend_variables'])} "
                     f"(Holm-corrected, alpha {found['alpha']:g}).")
    return "\n".join(lines) + "\n"


def write_diagnosis(diagnosis: Diagnosis, conditions: Sequence[str], folder: Path) -> dict[str, Path]:
    """Write residuals.csv, misfit.json, summary.md and residuals.png into `folder`."""
    paths = {"residuals": folder / "residuals.csv", "misfit": folder / "misfit.json",
             "summary": folder / "summary.md", "plot": folder / "residuals.png"}
    atomic_write(paths["residuals"], diagnosis.residuals.to_csv(index=False))
    atomic_write(paths["misfit"], json.dumps(json_ready(diagnosis.misfit), indent=2, allow_nan=False) + "\n")
    atomic_write(paths["summary"], diagnosis.summary)
    plots.plot_comparison(diagnosis.residuals, conditions, paths["plot"])
    return paths
