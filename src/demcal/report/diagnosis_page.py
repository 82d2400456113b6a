"""The diagnosis page of a study: `runs/<study>/diagnosis/report.html`, self-contained, laid out from
the files `demcal diagnose` and `demcal add-effect` wrote (the verdict, the candidate table, the
residuals, the ladder), so it never shows numbers the CSV tables do not hold."""

from __future__ import annotations

import datetime
import json
import math
from pathlib import Path
from typing import Any

import pandas as pd

from demcal import __version__
from demcal.core.study import Study
from demcal.diagnosis.ladder import fingerprint, read_ladder, read_model
from demcal.diagnosis.loop import coverage_words, measured, rules_words
from demcal.diagnosis.simulations import BASE
from demcal.errors import DemcalError
from demcal.files import atomic_write, read_csv_table, read_json_object
from demcal.report.data import MISSING, frame_table
from demcal.report.figures import Figure
from demcal.report.html import image, render_page

TEMPLATE = "diagnosis.html.j2"
# The columns of candidates.csv the page's candidate table shows (the rest: below it, or in other sections).
# The notes of verdict.json the page shows (`loop.summary_notes`, and `next`).
NOTES = ("held_out", "units", "not_named", "none_scored", "trend", "too_good", "unreachable_beside_fit", "next",
         "recorded", "inherited", "rules")
CANDIDATE_SCORES = ["rank", "effect", "delta_aicc", "held_out_rmse_z", "held_out_gain", "held_out_gain_se",
                    "excess_explained", "chi2", "dof", "p_value", "clears"]


def _csv(path: Path, missing: list[str] | None = None) -> pd.DataFrame:
    """A table of the diagnosis folder; a file that is not there is an empty table, named in `missing`
    (the page says so instead of reading its absence as "none")."""
    if not path.exists():
        if missing is not None:
            missing.append(path.name)
        return pd.DataFrame()
    read_csv_table(path, "diagnosis table")  # a clear error for a damaged file
    return pd.read_csv(path, dtype={"run_id": str, "effects": str, "model": str})


def write_page(study: Study, base: Path, measurements: Path | None) -> Path:
    """Render base/diagnosis/report.html from the diagnosis folder; DemcalError when there is none."""
    folder = base / "diagnosis"
    if not (folder / "verdict.json").exists():
        raise DemcalError(f"{folder / 'verdict.json'} not found: run `demcal diagnose {study.path}` first")
    verdict = read_json_object(folder / "verdict.json", "verdict")
    misfit = read_json_object(folder / "misfit.json", "misfit record")
    absent: list[str] = []
    residuals = _csv(folder / "residuals.csv", absent)
    candidates = _csv(folder / "candidates.csv", absent).rename(columns=lambda c: c.replace("value:", ""))
    ladder = read_ladder(base)
    if len(ladder):
        ladder["effects"] = ladder["effects"].fillna("none")
        # Each rung's parameters to 4 significant figures, as the page's other tables, not its raw JSON.
        ladder["parameters"] = [", ".join(f"{k} = {v:.4g}" for k, v in json.loads(text).items())
                                for text in ladder["parameters"]]
    # A folder written before a note existed lacks it: the page goes without.
    notes = {**dict.fromkeys(NOTES, ""), "asks": [], **verdict.get("notes", {})}
    if not notes["rules"] and verdict.get("min_delta_aicc") is not None:
        notes["rules"] = rules_words(float(verdict["min_delta_aicc"]))  # a folder from before the note
    fit = {"chi2": misfit["chi2"], "dof": misfit["dof"], "p": misfit["p_value"],
           "held-out RMSE (z)": misfit["held_out_rmse_z"]}
    # Each parameter with its 68 % profile-likelihood interval (a folder written before them has none).
    bounds = misfit.get("intervals", {})
    calibrated = pd.DataFrame([{"parameter": k, "value": v,
                                **({"68 % from": bounds[k][0], "68 % to": bounds[k][1]} if k in bounds else {})}
                               for k, v in misfit["parameters"].items()])
    fit_table = pd.DataFrame([{"statistic": k, "value": v} for k, v in fit.items()])
    figures = {name: image(Figure(path, caption)) if path.exists() else None for name, path, caption in (
        ("residuals_figure", folder / "residuals.png",
         "Measured (mean ± standard error over replicates) and simulated (calibrated model, ± the surrogate's "
         "standard error) against the condition series; below, the z-scores"
         + (". Green: the best candidate." if len(candidates) else ".")),
        ("power_figure", folder / "power.png",
         "The probability that this diagnosis's tests see the misfit each candidate makes, against the value "
         "of its parameter: blue, with these measurements (the band from the 95% lower bound to the estimate); "
         "green, the estimate with 2 and 4 times the measurements per condition (grey dotted line: where the "
         "effect is absent; red dashed: the level the thresholds are read at)."),
        ("ladder_figure", base / "ladder.png",
         "Left: the error rung by rung in noise units (held-out RMSE and sqrt(chi2/dof)); the shaded band is "
         "the noise level. Right: measured vs simulated per condition at the first and the last rung."))}
    context: dict[str, Any] = {
        "study": {"name": study.name, "experiment": study.experiment, "description": study.description,
                  "file": study.path.name},
        # The file the diagnosis judged (verdict.json), else as given, else as the study names them; the
        # file asked for beside it, where its measurements differ.
        "measurements": Path(verdict.get("measurements_file") or measurements or study.measurements or "-").name,
        "asked_measurements": Path(measurements or study.measurements or "-").name,
        # The verdict is of the last diagnosis's measurements, which an add-effect on others does not redo.
        "other_measurements": bool(verdict.get("measurements")) and bool(measurements or study.measurements)
                              and verdict["measurements"] != fingerprint(measured(study, measurements, quiet=True)),
        "model": verdict.get("model"), "current_model": ".".join(read_model(base)) or BASE,
        "last_confirmed": bool(len(ladder)) and _finite(ladder.iloc[-1].get("confirmed_chi2", math.nan)),
        "mixed_measurements": bool(len(ladder)) and "measurements" in ladder
                              and ladder["measurements"].dropna().astype(str).nunique() > 1,
        "runs": misfit.get("engine_runs"), "verdict": verdict,
        "calibrated": frame_table(calibrated), "fit": frame_table(fit_table),
        "residuals": frame_table(residuals, [*study.varied_conditions, "response", "meas_mean", "meas_se", "meas_n",
                                       "sim_mean", "sim_se", "difference", "z_score"]),
        # The scores side by side; why a candidate is no winner reads as a sentence, not a narrow column. Its
        # parameters' values are in "What each candidate asks for".
        "candidates": frame_table(candidates, CANDIDATE_SCORES),
        "short_of": [(r["effect"], r["short_of"]) for _, r in candidates.iterrows()
                     if isinstance(r.get("short_of"), str) and r["short_of"]],
        # The measurements' fingerprint tells rungs apart for the code, not for a reader.
        "ladder": (frame_table(ladder.drop(columns=["noise_z", "measurements"], errors="ignore"))
                   if len(ladder) else None),
        "bias": frame_table(_csv(folder / "bias.csv", absent)),
        "asks": frame_table(_csv(folder / "asks.csv")) if (folder / "asks.csv").exists() else None,
        "reach": frame_table(_csv(folder / "reachability.csv", absent)),
        "detectable": frame_table(pd.DataFrame(verdict.get("detectable") or [])) if verdict.get("detectable") else None,
        "detectable_words": verdict.get("detectable_words", []),
        "surrogates": frame_table(_csv(folder / "surrogates.csv", absent)),
        "missing": MISSING, "version": __version__, "absent": absent, "rungs": len(ladder),
        "coverage": coverage_words() if bounds else "",
        # What summary.md says beyond the verdict (a folder written before them has none); the held-out
        # words only where the fit table has no held-out error to show.
        "notes": {**notes, "held_out": "" if _finite(misfit["held_out_rmse_z"]) else notes.get("held_out", "")},
        "focus": verdict.get("effect") or (str(candidates.iloc[0]["effect"]) if len(candidates) else None),
        "generated": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC"), **figures}
    page = render_page(TEMPLATE, context)
    path = folder / "report.html"
    atomic_write(path, page)
    return path


def _finite(value: Any) -> bool:
    return isinstance(value, int | float) and math.isfinite(value)
