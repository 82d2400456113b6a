"""The model ladder of a study: each calibration with one more effect is a rung.

`runs/<study>/diagnosis/model.json` holds the effects of the current model version (added by
`demcal add-effect`, in order); `runs/<study>/ladder.csv` one row per rung: version, effects,
calibrated parameters, chi2, dof, held-out RMSE (z units, where 1 is the noise), the RMSE of each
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
from demcal.files import atomic_write, read_text_file

LADDER_COLUMNS = ["rung", "model", "effects", "parameters", "chi2", "dof", "chi2_per_dof", "p_value",
                  "held_out_rmse_z", "noise_z", "engine_runs", "confirmed_chi2", "confirmed_dof", "confirmed_p",
                  "confirmed_runs",
                  "measurements"]


def model_file(base: Path) -> Path:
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
    path = model_file(base)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, json.dumps({"effects": list(effects)}, indent=2) + "\n")
    return path


def read_ladder(base: Path) -> pd.DataFrame:
    path = base / "ladder.csv"
    if not path.exists():
        return pd.DataFrame(columns=LADDER_COLUMNS)
    return pd.read_csv(path, keep_default_na=True)


def rung_row(rung: int, model: str, effects: Sequence[str], cal: Calibration, held_out_rmse: float,
             engine_runs: int, confirmed: Mapping[str, Any] | None = None, measurements: str = "") -> dict[str, Any]:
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


def plot_ladder(ladder: pd.DataFrame, before: pd.DataFrame | None, after: pd.DataFrame | None,
                conditions: Sequence[str], path: Path) -> None:
    """Left: chi2/dof and held-out RMSE (z units) rung by rung against the noise level (1) and the
    1.3 band; right: measured vs simulated per condition, first and last rung."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    responses = sorted(before["response"].unique()) if before is not None else []
    fig, axes = plt.subplots(1, 1 + len(responses), figsize=(5.0 * (1 + len(responses)), 4.2), squeeze=False)
    ax = axes[0][0]
    x = np.arange(len(ladder))
    ax.axhspan(0, 1.0, color="0.92", zorder=0, label="noise level")
    ax.axhline(1.3, color="0.6", ls="--", lw=1, label="1.3 x noise")
    ax.plot(x, ladder["held_out_rmse_z"], "o-", color="tab:red", label="held-out RMSE / noise")
    ax.plot(x, np.sqrt(ladder["chi2_per_dof"].astype(float)), "s--", color="tab:blue", label="sqrt(chi2 / dof)")
    if "confirmed_chi2" in ladder and ladder["confirmed_chi2"].notna().any():
        conf = np.sqrt(ladder["confirmed_chi2"].astype(float) / ladder["confirmed_dof"].astype(float))
        ax.plot(x, conf, "D", color="k", mfc="none", label="confirmed by live runs")
    ax.set_xticks(x)
    ax.set_xticklabels([m.replace(".", "\n+ ") for m in ladder["model"]], fontsize=8)
    ax.set_ylabel("error in noise units")
    ax.set_title("model ladder: the error rung by rung")
    ax.legend(fontsize=7)
    cond = next((c for c in conditions if before is not None and before[c].nunique() > 1), None)
    for i, response in enumerate(responses):
        ax = axes[0][1 + i]
        for table, colour, name, dx in ((before, "tab:blue", ladder["model"].iloc[0], -0.01),
                                        (after, "tab:green", ladder["model"].iloc[-1], 0.01)):
            if table is None:
                continue
            part = table[table["response"] == response]
            xs = part[cond].to_numpy(dtype=float) if cond else np.zeros(len(part))
            span = (xs.max() - xs.min()) or 1.0
            ax.errorbar(xs + dx * span, part["sim_mean"], yerr=part["sim_se"], fmt="o", color=colour, capsize=3,
                        label=f"simulated, {name}")
        part = before[before["response"] == response]
        xs = part[cond].to_numpy(dtype=float) if cond else np.zeros(len(part))
        ax.errorbar(xs, part["meas_mean"], yerr=part["meas_se"], fmt="s", color="k", capsize=4,
                    label="measured (mean ± se)")
        if cond:  # ticks at the measured levels only: matplotlib's own ran together on small metric spans
            levels = sorted(set(xs))
            ax.set_xticks(levels, [f"{v:g}" for v in levels], fontsize=8)
        ax.set_xlabel(cond or "condition")
        ax.set_ylabel(response)
        ax.set_title(f"{response}: first and last rung")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
