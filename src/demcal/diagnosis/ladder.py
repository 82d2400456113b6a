"""The model ladder of a study: each calibration with one more effect is a rung.

`runs/<study>/diagnosis/model.json` holds the effects of the current model version (added by
`demcal add-effect`, in order); `runs/<study>/ladder.csv` one row per rung: version, effects,
calibrated parameters, chi2, dof, held-out RMSE (z units: 1 is the measurement and surrogate noise,
without the refitted parameters' uncertainty), the RMSE of each
response against its measurement noise (response units), the engine runs behind it, and the chi2 of
the live engine runs that confirm it.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from demcal.diagnosis.fitting import Calibration
from demcal.errors import DemcalError
from demcal.files import atomic_write, read_csv_table, read_text_file

LADDER_COLUMNS = ["rung", "model", "effects", "parameters", "chi2", "dof", "chi2_per_dof", "p_value",
                  "held_out_rmse_z", "noise_z", "engine_runs", "confirmed_chi2", "confirmed_dof", "confirmed_p",
                  "confirmed_runs",
                  "measurements"]


def model_file(base: Path) -> Path:
    """Where a study's current model version is recorded (`base`: its runs folder)."""
    return base / "diagnosis" / "model.json"


def read_model(base: Path) -> list[str]:
    """The effects of the study's current model version ([] for the base model)."""
    path = model_file(base)
    if not path.exists():
        return []
    try:
        raw = json.loads(read_text_file(path, "model file"))
    except json.JSONDecodeError as err:
        raise DemcalError(f"{path}: not JSON ({err.msg}); delete it to start from the base model") from None
    effects = raw.get("effects") if isinstance(raw, dict) else None
    if not isinstance(effects, list) or not all(isinstance(e, str) for e in effects):
        raise DemcalError(f"{path}: must hold {{\"effects\": [names]}}")
    return effects


def write_model(base: Path, effects: Sequence[str]) -> Path:
    """Record the current model version's effects, in the order added; returns the file."""
    path = model_file(base)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, json.dumps({"effects": list(effects)}, indent=2) + "\n")
    return path


def read_ladder(base: Path) -> pd.DataFrame:
    """The study's ladder.csv, one row per rung (empty when none is written yet); DemcalError naming a
    damaged file. A model, its effects and the measurements' fingerprint stay text (an effect or a
    fingerprint of digits only is not a number)."""
    path = base / "ladder.csv"
    if not path.exists():
        return pd.DataFrame(columns=LADDER_COLUMNS)
    read_csv_table(path, "ladder")
    return pd.read_csv(path, dtype={"model": str, "effects": str, "measurements": str})


def rung_row(rung: int, model: str, effects: Sequence[str], cal: Calibration, held_out_rmse: float,
             engine_runs: int, confirmed: Mapping[str, Any] | None = None, measurements: str = "") -> dict[str, Any]:
    """One ladder.csv row: the rung's model, effects, parameters (SI), chi2, dof, held-out RMSE (z units),
    engine runs, the live confirmation's figures where there is one, and the measurements' fingerprint."""
    row = {"rung": rung, "model": model, "effects": ";".join(effects),
           "parameters": json.dumps({k: round(v, 10) for k, v in cal.values.items()}, sort_keys=True),
           "chi2": cal.chi2, "dof": cal.dof, "chi2_per_dof": cal.chi2 / cal.dof if cal.dof > 0 else math.nan,
           "p_value": cal.p_value, "held_out_rmse_z": held_out_rmse, "noise_z": 1.0, "engine_runs": engine_runs,
           "confirmed_chi2": math.nan, "confirmed_dof": math.nan, "confirmed_p": math.nan, "confirmed_runs": 0,
           "measurements": measurements}
    res = cal.residuals
    for response, part in res.groupby("response", sort=True):
        row[f"{response}_rmse"] = float(np.sqrt(np.mean(part["difference"] ** 2)))
        row[f"{response}_noise"] = float(np.sqrt(np.mean(part["meas_se"] ** 2)))
    if confirmed:
        row.update(confirmed)
    return row


def fingerprint(summary: pd.DataFrame) -> str:
    """A short hash of a measurement summary (`compare.measurement_summary`: conditions, response, mean,
    sd, n): which measurements a rung was calibrated on."""
    cols = [c for c in summary.columns if c != "lines"]
    text = summary[cols].sort_values(cols[:-4] or cols, kind="stable").to_csv(index=False)
    return hashlib.sha256(text.encode()).hexdigest()[:12]


def same_measurements(ladder: pd.DataFrame, row: Mapping[str, Any]) -> bool:
    """Whether `ladder` holds the rung of `row`'s model version calibrated on the same measurements (its
    `measurements` fingerprint): a diagnosis repeated on them keeps that row, and the live runs that
    confirmed it, though other runs on disk move its pooled seed noise a little. A row written before
    rungs had fingerprints counts as the same."""
    if not len(ladder):
        return False
    same = ladder[ladder["model"] == row["model"]]
    if not len(same):
        return False
    had = same["measurements"].iloc[0] if "measurements" in same else None
    return not isinstance(had, str) or had == row.get("measurements")


def write_rung(base: Path, row: Mapping[str, Any]) -> pd.DataFrame:
    """Put a rung into ladder.csv, replacing an earlier row of the same model version."""
    ladder = read_ladder(base)
    ladder = ladder[ladder["model"] != row["model"]] if len(ladder) else ladder
    ladder = pd.concat([ladder, pd.DataFrame([row])], ignore_index=True).sort_values("rung", kind="stable")
    atomic_write(base / "ladder.csv", ladder.to_csv(index=False))
    return ladder
