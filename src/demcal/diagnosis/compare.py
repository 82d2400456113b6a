"""Comparing simulated responses with measurements, condition by condition.

A measurements CSV has the columns `experiment, <condition columns>, replicate, response, value`
(values in the units of the response name, e.g. repose_angle_deg in degrees). For every measured
condition and response, the comparison gives the simulated mean and standard error over seeds (done
runs only), the measured mean and standard error over replicates, their difference and its z-score
z = (sim - meas) / sqrt(se_sim^2 + se_meas^2). A standard error needs two or more values; where one
is missing the z-score uses the other alone.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from demcal.core.errors import DemcalError
from demcal.core.files import read_csv_table

FIXED = ("experiment", "replicate", "response", "value")
COLUMNS = ["response", "sim_mean", "sim_se", "sim_n", "meas_mean", "meas_se", "meas_n", "difference",
           "z_score"]


def load_measurements(path: Path, experiment: str, conditions: Sequence[str],
                      responses: Sequence[str]) -> pd.DataFrame:
    """Read and validate a measurements CSV; keep the rows of `experiment`.

    The index of the returned table is each row's line number in the file. Errors name the file and
    the line: a cell that is not a finite number (value and conditions), a replicate that is not a
    whole number, an unknown response, and a measurement given twice (same conditions, replicate and
    response), which would otherwise be counted twice.
    """
    table = read_csv_table(Path(path), "measurements file")
    missing = [c for c in FIXED if c not in table.columns]
    if missing:
        raise DemcalError(f"{path}: missing column {missing[0]!r} (need {', '.join(FIXED)})")
    extra = [c for c in table.columns if c not in FIXED and c not in conditions]
    if extra:
        raise DemcalError(f"{path}: column {extra[0]!r} is not a condition of experiment {experiment} "
                          f"(conditions: {', '.join(conditions)})")
    table = table[table["experiment"] == experiment].copy()
    if table.empty:
        raise DemcalError(f"{path}: no rows for experiment {experiment!r}")
    for line, response in table["response"].items():
        if response not in responses:
            raise DemcalError(f"{path} line {line} response: unknown response {response!r} "
                              f"(known: {', '.join(responses)})")
    for col in ["value", "replicate", *[c for c in table.columns if c in conditions]]:
        values = pd.to_numeric(table[col], errors="coerce")
        bad = ~np.isfinite(values.to_numpy(dtype=float))
        if col == "replicate":
            bad |= values.to_numpy(dtype=float) % 1 != 0
        if bad.any():
            line = table.index[int(np.flatnonzero(bad)[0])]
            kind = "a whole number" if col == "replicate" else "a finite number"
            raise DemcalError(f"{path} line {line} {col}: not {kind} ({table.at[line, col]!r})")
        table[col] = values.astype(float)
    key = [c for c in table.columns if c not in ("experiment", "value")]
    repeated = table[table.duplicated(key, keep=False)]
    if not repeated.empty:
        first = repeated.iloc[0]
        lines = repeated.index[(repeated[key] == first[key]).all(axis=1)]
        where = ", ".join(f"{c}={first[c]:g}" for c in key if c not in ("replicate", "response"))
        raise DemcalError(f"{path} lines {' and '.join(map(str, lines))}: the same measurement twice "
                          f"(replicate {first['replicate']:g} of {first['response']}"
                          f"{' at ' + where if where else ''}); give each replicate once")
    table.attrs["source"] = str(path)
    return table


def _mean_se(values: pd.Series) -> tuple[float, float, int]:
    v = values.dropna().astype(float)
    n = len(v)
    se = float(v.std(ddof=1) / np.sqrt(n)) if n > 1 else float("nan")
    return (float(v.mean()) if n else float("nan")), se, n


def _warn(message: str) -> None:
    print(f"demcal: warning: {message}", file=sys.stderr)


def comparison_table(results: pd.DataFrame, measurements: pd.DataFrame,
                     warn: Callable[[str], None] = _warn) -> pd.DataFrame:
    """Simulated vs measured per condition and response (see the module docstring).

    A measured condition without a finished run keeps its row (simulated values NaN, sim_n 0) and is
    reported through `warn`, one line each, naming the measurements' line(s) and the condition: either
    no run of the study has that condition, or none of its runs there is done.
    """
    conds = [c for c in measurements.columns if c not in FIXED]
    source = measurements.attrs.get("source", "measurements")
    done = results["status"] == "done"
    rows = []
    keys = [*conds, "response"]
    for key, meas in measurements.groupby(keys, sort=True):
        key = key if isinstance(key, tuple) else (key,)
        cond_values = dict(zip(conds, key[:-1], strict=True))
        response = key[-1]
        mask = np.ones(len(results), dtype=bool)
        for c, v in cond_values.items():
            mask &= np.isclose(results[c].astype(float), float(v), rtol=1e-9, atol=0.0)
        sim_mean, sim_se, sim_n = _mean_se(results.loc[mask & done, response])
        if sim_n == 0:
            lines = ", ".join(map(str, meas.index))
            at = ", ".join(f"{c}={v:g}" for c, v in cond_values.items()) or "the study's conditions"
            why = ("no run of the study has this condition" if not mask.any()
                   else f"none of its {int(mask.sum())} run(s) there is done")
            warn(f"{source} line{'s' if len(meas) > 1 else ''} {lines}: no simulated {response} at {at} "
                 f"({why}); its comparison row has no simulated values")
        meas_mean, meas_se, meas_n = _mean_se(meas["value"])
        diff = sim_mean - meas_mean
        se = np.sqrt(np.nansum([sim_se**2, meas_se**2])) if not (np.isnan(sim_se) and np.isnan(meas_se)) \
            else float("nan")
        rows.append({**cond_values, "response": response, "sim_mean": sim_mean, "sim_se": sim_se,
                     "sim_n": sim_n, "meas_mean": meas_mean, "meas_se": meas_se, "meas_n": meas_n,
                     "difference": diff, "z_score": diff / se if se and np.isfinite(se) else float("nan")})
    return pd.DataFrame(rows, columns=[*conds, *COLUMNS])
