"""Comparing simulated responses with measurements, condition by condition.

A measurements CSV comes in one of two forms (values in the units of the response name, e.g.
repose_angle_deg in degrees):

* replicates: `experiment, <condition columns>, replicate, response, value`, one row per measured
  replicate;
* summary, as papers report it: `experiment, <condition columns>, response, mean, sd, n`, one row per
  condition and response: the mean of n tests and their standard deviation (`sd` empty when the
  source gives none, meaning unknown).

The comparison is made separately for every model version and design point of the simulations, and
for every measured condition and response within them: simulated runs are never pooled across
design points or model versions. `results.csv` gives the design point of a run (`point_index` and
the factor values, in columns named by the factor path) and, when present, its model version (the
column `model_version`, a label; a step that changes the model, e.g. adds an effect, labels its runs
with it; a missing or empty label is the unlabelled base model).

Each row gives the simulated mean, standard deviation and standard error over seeds (done runs only,
the simulation noise), the measured mean, standard deviation and standard error over replicates (the
measurement noise), their difference and its z-score z = (sim - meas) / sqrt(se_sim^2 + se_meas^2).
A standard error needs two or more values (or a given sd); where one is missing the z-score uses the
other alone.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Callable, Sequence, Sized
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from scipy import stats

from demcal.core.samples import sample_stats
from demcal.core.study import Study
from demcal.errors import DemcalError
from demcal.files import read_csv_table

FIXED = ("experiment", "replicate", "response", "value")
SUMMARY = ("experiment", "response", "mean", "sd", "n")
MODEL_VERSION = "model_version"
FACTOR_PREFIXES = ("materials.", "contacts.", "physics.", "conditions.")
COLUMNS = ["response", "sim_mean", "sim_sd", "sim_se", "sim_n", "meas_mean", "meas_sd", "meas_se", "meas_n",
           "difference", "z_score"]


def load_measurements(path: Path, experiment: str, conditions: Sequence[str],
                      responses: Sequence[str], series: Sequence[str] = (),
                      check: Callable[[str, float, str], float] | None = None, quiet: bool = False) -> pd.DataFrame:
    """Read and validate a measurements CSV (either form); keep the rows of `experiment`, with a
    warning that names the experiments of the rows left out.

    The index of the returned table is each row's line number in the file; `attrs["form"]` is
    "replicates" or "summary". Errors name the file and the line: a cell that is not a finite number
    (value, mean, sd and conditions; sd may be empty, and must not be negative), a replicate that is
    not a whole number, an n that is not a whole number >= 1, an unknown response, and a measurement
    given twice (same conditions, replicate and response; in the summary form, same conditions and
    response), which would otherwise be counted twice, and a missing column of a condition the study
    varies (`series`), without which its levels could not be told apart. `check` (an experiment's
    `Experiment.check_response`) refuses a value or mean outside its response's physical range (a
    negative force, an angle of 120 deg), since a sign convention or a unit would otherwise read as a
    misfit. An angle response (`_deg`, not a spread `_sd_deg`) whose every value is at most pi / 2
    gets a warning: radians.
    """
    table = read_csv_table(Path(path), "measurements file")
    summary = "mean" in table.columns or "sd" in table.columns or "n" in table.columns
    if summary and ("value" in table.columns or "replicate" in table.columns):
        raise DemcalError(f"{path}: give either one row per replicate ({', '.join(FIXED)}) or the "
                          f"summary form ({', '.join(SUMMARY)}), not columns of both")
    need = SUMMARY if summary else FIXED
    missing = [c for c in need if c not in table.columns]
    as_se = _sd_hint(missing, table.columns)
    if missing:
        raise DemcalError(f"{path}: missing column {missing[0]!r} (need {', '.join(need)}, or the "
                          f"{'replicate' if summary else 'summary'} form {', '.join(FIXED if summary else SUMMARY)})"
                          f"{as_se}")
    extra = [c for c in table.columns if c not in need and c not in conditions]
    if extra:
        raise DemcalError(f"{path}: column {extra[0]!r} is not a condition of experiment {experiment} "
                          f"(conditions: {', '.join(conditions)}): remove it, or rename it to one of them")
    absent = [c for c in series if c not in table.columns]
    if absent:
        raise DemcalError(f"{path}: missing column {absent[0]!r}: the study varies it as a condition series, so "
                          "every row must say at which of its levels it was measured")
    if table.empty:
        raise DemcalError(f"{path}: a header and no rows of measurements")
    others = table.loc[table["experiment"] != experiment, "experiment"].fillna("(blank)")
    table = table[table["experiment"] == experiment].copy()
    if table.empty:
        raise DemcalError(f"{path}: no rows for experiment {experiment!r} (the file's experiments: "
                          f"{', '.join(repr(e) for e in dict.fromkeys(others))})")
    for line, response in table["response"].items():
        if response not in responses:
            raise DemcalError(f"{path} line {line} response: unknown response {response!r} "
                              f"(known: {', '.join(responses)})")
    # A replicate left blank is a test that measured nothing there (a heap without a flank for an angle),
    # as the scenario pools leave it: no value, and no row, rather than a refused file.
    blank = (table["value"].astype(str).str.strip() == "") if not summary else pd.Series(False, index=table.index)
    if blank.all():
        raise DemcalError(f"{path}: every value of experiment {experiment!r} is blank")
    table = table[~blank].copy()
    numeric = ["mean", "sd", "n"] if summary else ["value", "replicate"]
    for col in [*numeric, *[c for c in table.columns if c in conditions]]:
        values = pd.to_numeric(table[col], errors="coerce").to_numpy(dtype=float)
        bad = ~np.isfinite(values)
        whole = np.where(bad, 0.0, values) % 1 == 0  # inf % 1 warns (and is nan): judged bad already
        kind = "a finite number"
        if col == "sd":
            bad &= (table[col] != "").to_numpy()
            bad |= values < 0
            kind = "a finite number >= 0 (or empty: unknown)"
        elif col == "replicate":
            bad |= ~whole
            kind = "a whole number"
        elif col == "n":
            bad |= ~whole | (values < 1)
            kind = "a whole number >= 1"
        if bad.any():
            line = table.index[int(np.flatnonzero(bad)[0])]
            raise DemcalError(f"{path} line {line} {col}: not {kind} ({table.at[line, col]!r})")
        table[col] = values
    if check is not None:
        column = "mean" if summary else "value"
        for line, response, value in zip(table.index, table["response"], table[column], strict=True):
            check(response, value, f"{path} line {line} {column}")
    key = [c for c in table.columns if c not in ("experiment", "value", "mean", "sd", "n")]
    repeated = table[table.duplicated(key, keep=False)]
    if not repeated.empty:
        first = repeated.iloc[0]
        lines = repeated.index[(repeated[key] == first[key]).all(axis=1)]
        where = ", ".join(f"{c}={first[c]:g}" for c in key if c not in ("replicate", "response"))
        what = f"replicate {first['replicate']:g} of " if not summary else ""
        hint = "give each replicate once" if not summary else "give each condition and response once"
        if not summary and table.loc[lines, "value"].nunique() > 1:
            # Two tests under one number (the numbering restarted), not one test given twice.
            raise DemcalError(f"{path} lines {' and '.join(map(str, lines))}: replicate {first['replicate']:g} of "
                              f"{first['response']}{' at ' + where if where else ''} is numbered more than once, "
                              "with different values; number the replicates of each condition 1, 2, 3, ... once each")
        raise DemcalError(f"{path} lines {' and '.join(map(str, lines))}: the same measurement twice "
                          f"({what}{first['response']}{' at ' + where if where else ''}); {hint}")
    # An angle in radians lies inside the degrees' range, so the range check above cannot catch it. (A
    # spread of angles, `_sd_deg`, may well be that small.)
    column = "mean" if summary else "value"
    for response, values in table.groupby("response")[column]:
        name = str(response)
        if name.endswith("_deg") and not name.endswith("_sd_deg") and values.abs().max() <= math.pi / 2:
            _warn(f"{path}: every {response} is at most {math.pi / 2:.3g}: in radians? The column is in "
                  f"degrees (39.08 deg is 0.682 rad)", table, quiet)
    table.attrs["source"] = str(path)
    table.attrs["form"] = "summary" if summary else "replicates"
    # Said once the file has passed its checks, so that a bad file gives its one error line alone.
    if blank.any():
        _warn(f"{path}: {int(blank.sum())} replicate row(s) without a value are left out, as tests that measured "
              f"nothing there (first: line {blank.index[blank.to_numpy()][0]})", table, quiet)
    if len(others):
        _warn(f"{path}: {len(others)} row(s) of experiment {', '.join(repr(e) for e in dict.fromkeys(others))} "
              f"are left out: this study is experiment {experiment!r} (first: line {others.index[0]})", table, quiet)
    return table


def load_study_measurements(study: Study, path: Path | None = None, every_series: bool = False,
                            quiet: bool = False) -> pd.DataFrame:
    """The measurements of a study (`path`, else its `[study] measurements`), read by
    `load_measurements` with its experiment's conditions, responses and physical ranges; with
    `every_series`, a column for each condition the study varies is required (the diagnosis
    calibrates across them; a comparison pools the levels of one not given, and warns)."""
    path = path or study.measurements
    if path is None:
        raise DemcalError(f"{study.path}: no measurements; set [study] measurements or --measurements")
    spec = study.spec
    table = load_measurements(Path(path), study.experiment, list(spec.conditions), list(spec.responses),
                              study.varied_conditions if every_series else (), spec.check_response, quiet)
    # A condition outside its field's limits (a fraction given in percent) is an input error, not a level.
    for c in measurement_conditions(table):
        field = spec.conditions[c]
        for line, value in table[c].items():
            field.check_scalar(int(value) if field.kind is int and float(value).is_integer() else float(value),
                               f"{path} line {line} {c}")
    if table.attrs.get("form") == "summary":
        _check_spread(Path(path), table, spec.response_limits, quiet)
    else:
        _check_outliers(Path(path), table, spec.response_limits, quiet)
    return table


# Level of the test of each replicate against the others of its condition, Bonferroni over the file's
# replicates: a file of normal replicates is warned of once in a thousand.
OUTLIER_ALPHA = 1e-3


def outlying_replicates(table: pd.DataFrame, alpha: float = OUTLIER_ALPHA) -> pd.DataFrame:
    """The replicates (one row per replicate, `value`) that lie beyond the others of their condition and
    response: each against the mean and sd of the other n - 1 (n >= 4), t = (x - m) / (s sqrt(1 + 1 /
    (n - 1))) on n - 2 degrees of freedom, two-sided, at `alpha` over every replicate tested. Their
    lines (the index), response, value, the others' mean and sd, and t. Two slips in one condition
    can hide each other (each widens the others' sd): the test finds a single slip, not every one."""
    conds = measurement_conditions(table)
    found, tested = [], 0
    for _, group in table.groupby([*conds, "response"], sort=False):
        values = group["value"].to_numpy(dtype=float)
        n = len(values)
        if n < 4:
            continue
        tested += n
        for i, line in enumerate(group.index):
            others = np.delete(values, i)
            sd = float(others.std(ddof=1))
            mean = float(others.mean())
            if sd > 0 or values[i] != mean:  # others all alike: any other value stands out
                t = (values[i] - mean) / (sd * math.sqrt(1.0 + 1.0 / (n - 1))) if sd > 0 else math.inf
                found.append({"line": line, "response": group.at[line, "response"], "value": values[i],
                              "others_mean": mean, "others_sd": sd, "n": n, "t": t})
    out = pd.DataFrame(found, columns=["line", "response", "value", "others_mean", "others_sd", "n", "t"])
    if out.empty:
        return out
    p = 2.0 * stats.t.sf(out["t"].abs().to_numpy(), out["n"].to_numpy() - 2)
    return out[p < alpha / max(tested, 1)].set_index("line")


def _non_negative(limits: Callable[[str], tuple[float, float] | None], response: str) -> bool:
    """Whether `response` cannot be negative: its documented range starts at 0."""
    return (limits(response) or (math.nan,))[0] == 0


def _more(found: Sized) -> str:
    """The words " (and k more)" after the first of `found`, for a warning that quotes one case of several."""
    return f" (and {len(found) - 1} more)" if len(found) > 1 else ""


def _check_outliers(path: Path, table: pd.DataFrame, limits: Callable[[str], tuple[float, float] | None],
                    quiet: bool = False) -> None:
    """Warn of replicates far outside the others of their condition (`outlying_replicates`), and of
    zeros of a response that cannot be negative: a value typed in the wrong unit, or a failed heap
    entered as 0, enters the mean and sd unnoticed otherwise."""
    zeros = [(line, response) for line, response, value in zip(table.index, table["response"], table["value"],
                                                                strict=True)
             if value == 0 and _non_negative(limits, response)]
    if zeros:
        more = _more(zeros)
        _warn(f"{path} line {zeros[0][0]} value: {zeros[0][1]} is 0{more}: a test that failed (no heap to measure) "
              "is left out of the file, not entered as 0; it is taken as given", table, quiet)
    far = outlying_replicates(table)
    if len(far):
        line, row = next(iter(far.iterrows()))
        more = _more(far)
        far_words = (f"lies {abs(row['t']):.0f} times the scatter of" if math.isfinite(row["t"]) else "differs from")
        _warn(f"{path} line {line} value: {row['value']:g} {far_words} the other {int(row['n']) - 1} replicates of "
              f"{row['response']} there (their mean {row['others_mean']:.4g}){more}: a typing slip, a unit, or a "
              "failed test entered as a value? It is taken as given", table, quiet)


def _check_spread(path: Path, table: pd.DataFrame, limits: Callable[[str], tuple[float, float] | None],
                  quiet: bool = False) -> None:
    """Warn where a stated sd exceeds the mean of a response that cannot be negative: no repeated lab test
    scatters that much, a relative sd typed as an absolute one does, and such a measurement tests little."""
    wide = [(line, response, mean, sd)
            for line, response, mean, sd in zip(table.index, table["response"], table["mean"], table["sd"], strict=True)
            if _non_negative(limits, response) and mean > 0 and sd > mean]
    if wide:
        line, response, mean, sd = wide[0]
        more = _more(wide)
        _warn(f"{path} line {line} sd: {sd:g} is {100 * sd / mean:.0f} % of the mean {mean:g} of {response}{more}: "
              "a relative sd given as an absolute one? It is taken as given, and so wide a scatter tests little",
              table, quiet)


def same_level(values: np.ndarray, level: float) -> np.ndarray:
    """Which of `values` are the condition level `level`: equal up to float rounding (relative 1e-9),
    so that 0.01 and 0.011 are two levels however small."""
    return np.isclose(values, level, rtol=1e-9, atol=0.0)


def z_scores(difference: Any, sim_se: Any, meas_se: Any) -> np.ndarray:
    """(sim - meas) / sqrt(se_sim^2 + se_meas^2), elementwise. A noise of unknown size (NaN) is left
    out, the other used alone; NaN where both are unknown or the combined se is zero."""
    sim2, meas2 = np.asarray(sim_se, dtype=float) ** 2, np.asarray(meas_se, dtype=float) ** 2
    se = np.sqrt(np.where(np.isnan(sim2), 0.0, sim2) + np.where(np.isnan(meas2), 0.0, meas2))
    se = np.where(np.isnan(sim2) & np.isnan(meas2), np.nan, se)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(se > 0, np.asarray(difference, dtype=float) / se, np.nan)


def measurement_conditions(measurements: pd.DataFrame) -> list[str]:
    """The condition columns of a loaded measurements table."""
    return [c for c in measurements.columns if c not in {*FIXED, *SUMMARY}]


def without_scatter(table: pd.DataFrame) -> np.ndarray:
    """Which rows' measurement gives no scatter of its own: no standard error (one replicate and no sd),
    or one of 0 (replicates that all agree, which no repeated physical test does)."""
    se = table["meas_se"].to_numpy(dtype=float)
    return ~(np.isfinite(se) & (se > 0))


def lend_scatter(table: pd.DataFrame, rows: np.ndarray, sd: np.ndarray) -> pd.DataFrame:
    """A copy of `table` whose `rows` (a mask) take `sd` (per row: the seed scatter of one run) as their
    measurement's sd, with se = sd / sqrt(n), marked `noise_lent`. The sd is the rows' too: the trend
    test pools sds, and an sd of 0 left in place would count as a measured scatter of none."""
    out = table.copy()
    n = np.maximum(pd.to_numeric(out["meas_n"], errors="coerce").fillna(1.0).to_numpy(dtype=float), 1.0)
    out.loc[rows, "meas_se"] = sd[rows] / np.sqrt(n[rows])
    if "meas_sd" in out:
        out.loc[rows, "meas_sd"] = sd[rows]
    out["noise_lent"] = rows
    return out


def replicate_table(measurements: pd.DataFrame) -> pd.DataFrame | None:
    """One row per tested heap (its conditions and replicate number), a column per response, from a
    measurements table of the replicate form: the responses of one test side by side, whose correlation
    `misfit.response_blocks` weighs. None for the summary form, which cannot show it."""
    if measurements.attrs.get("form") == "summary" or "replicate" not in measurements.columns:
        return None
    conds = measurement_conditions(measurements)
    wide = measurements.pivot_table(index=[*conds, "replicate"], columns="response", values="value",
                                    aggfunc="first")
    wide.columns.name = None
    return wide.reset_index()


def measurement_summary(measurements: pd.DataFrame) -> pd.DataFrame:
    """One row per measured condition and response: meas_mean, meas_sd, meas_se, meas_n (measurement
    noise only) and `lines`, the line numbers in the file. A replicate table is summarised (sd with
    ddof = 1, NaN for a single replicate); a summary table is taken as given (se = sd / sqrt(n))."""
    conds = measurement_conditions(measurements)
    rows = []
    for key, meas in measurements.groupby([*conds, "response"], sort=True):
        key = key if isinstance(key, tuple) else (key,)
        row = dict(zip([*conds, "response"], key, strict=True))
        if measurements.attrs.get("form") == "summary":
            mean, sd, n = (float(meas[c].iloc[0]) for c in ("mean", "sd", "n"))
            se = sd / np.sqrt(n)
        else:
            mean, sd, se, n = sample_stats(meas["value"])
        rows.append({**row, "meas_mean": mean, "meas_sd": sd, "meas_se": se, "meas_n": int(n),
                     "lines": list(meas.index)})
    return pd.DataFrame(rows, columns=[*conds, "response", "meas_mean", "meas_sd", "meas_se", "meas_n", "lines"])


def _sd_hint(missing: Sequence[str], columns: Sequence[str]) -> str:
    """Where the sd column is missing beside one that papers use instead (a standard error, or the sd
    under another name), what to give."""
    if missing[:1] != ["sd"]:
        return ""
    named = [c for c in columns if str(c).lower() in ("std", "stdev", "stddev", "sd_deg", "standard_deviation")]
    if named:
        return f" (is {named[0]!r} the standard deviation? name the column sd)"
    errors = [c for c in columns if str(c).lower() in ("se", "sem", "std_error", "standard_error")]
    if errors:
        return f" (is {errors[0]!r} a standard error? give the standard deviation, sd = se x sqrt(n))"
    return ""


def _warn(message: str, table: pd.DataFrame | None = None, quiet: bool = False) -> None:
    """Say `message` on stderr (unless `quiet`: a file read again, its warnings said already); kept in
    `table.attrs["warnings"]` too, for the files that report on the measurements (the diagnosis's
    summary) to say it again."""
    if not quiet:
        print(f"demcal: warning: {message}", file=sys.stderr)
    if table is not None:
        table.attrs.setdefault("warnings", []).append(message)


def model_groups(results: pd.DataFrame) -> list[tuple[dict[str, object], pd.DataFrame]]:
    """The runs of each model version and design point: (labels, runs) pairs, sorted. The labels are
    `model_version` (only when results has that column; empty for unlabelled runs), `point_index` and
    the factor values of the point. A point a design repeats (the centre points of a CCD, each with
    seeds of its own) is one group, its runs pooled as the replicates they are, under the index of its
    first occurrence."""
    results = results.copy()
    if MODEL_VERSION in results.columns:
        results[MODEL_VERSION] = results[MODEL_VERSION].fillna("").astype(str)
    if "point_index" not in results.columns:
        results["point_index"] = 0
    factors = [c for c in results.columns if c.startswith(FACTOR_PREFIXES)]
    keys = [*([MODEL_VERSION] if MODEL_VERSION in results.columns else []), *(factors or ["point_index"])]
    out = []
    for _, runs in results.groupby(keys, sort=False, dropna=False):
        labels = {MODEL_VERSION: runs[MODEL_VERSION].iloc[0]} if MODEL_VERSION in results.columns else {}
        labels["point_index"] = int(runs["point_index"].min())
        labels.update({c: runs[c].iloc[0] for c in factors})
        out.append((labels, runs))
    return sorted(out, key=lambda group: (str(group[0].get(MODEL_VERSION, "")), group[0]["point_index"]))


def comparison_table(results: pd.DataFrame, measurements: pd.DataFrame,
                     warn: Callable[[str], None] = _warn, varied: Sequence[str] = ()) -> pd.DataFrame:
    """Simulated vs measured per model version, design point, condition and response (see the module
    docstring).

    A measured condition without a finished run keeps its row (simulated values NaN, sim_n 0) and is
    reported through `warn`, one line per measured condition and reason, naming the measurements'
    line(s), the condition and (when the study has several) the design points: either no run there has
    that condition, or none of its runs there is done. `varied` names the conditions the study
    varies as a series; one the measurements do not give is warned about, since each row then pools
    the runs at all its values.
    """
    conds = measurement_conditions(measurements)
    source = measurements.attrs.get("source", "measurements")
    measured = measurement_summary(measurements)
    groups = model_groups(results)
    label_cols = list(groups[0][0]) if groups else ["point_index"]
    for name in varied:
        if name not in conds and name in results.columns and results[name].nunique() > 1:
            warn(f"{source}: no column {name}, so each comparison row pools the simulated runs at its "
                 f"{results[name].nunique()} values; add a {name} column to compare them apart")
    rows = []
    for _, meas in measured.iterrows():
        cond_values = {c: meas[c] for c in conds}
        response = meas["response"]
        missing: dict[str, list[str]] = {}
        for labels, runs in groups:
            mask = np.ones(len(runs), dtype=bool)
            for c, v in cond_values.items():
                mask &= same_level(runs[c].to_numpy(dtype=float), float(v))
            done = (runs["status"] == "done").to_numpy()
            sim_mean, sim_sd, sim_se, sim_n = sample_stats(runs.loc[mask & done, response]) \
                if response in runs.columns else (np.nan, np.nan, np.nan, 0)
            if sim_n == 0:
                why = ("no run of the study has this condition" if not mask.any()
                       else f"none of its {int(mask.sum())} run(s) there is done" if not (mask & done).any()
                       else f"its {int((mask & done).sum())} done run(s) there have no {response}")
                if len(groups) > 1:
                    why = why.replace("no run of the study has", "no run there has")
                missing.setdefault(why, []).append(_group_name(labels))
            diff = sim_mean - meas["meas_mean"]
            rows.append({**{c: labels[c] for c in label_cols}, **cond_values, "response": response,
                         "sim_mean": sim_mean, "sim_sd": sim_sd, "sim_se": sim_se, "sim_n": sim_n,
                         "meas_mean": meas["meas_mean"], "meas_sd": meas["meas_sd"], "meas_se": meas["meas_se"],
                         "meas_n": meas["meas_n"], "difference": diff,
                         "z_score": float(z_scores(diff, sim_se, meas["meas_se"]))})
        lines = meas["lines"]
        at = ", ".join(f"{c}={v:g}" for c, v in cond_values.items()) or "the study's conditions"
        for why, names in missing.items():
            where = f" of {', '.join(names)}" if len(groups) > 1 else ""
            warn(f"{source} line{'s' if len(lines) > 1 else ''} {', '.join(map(str, lines))}: no simulated "
                 f"{response} at {at}{where} ({why}); its comparison row has no simulated values")
    table = pd.DataFrame(rows, columns=[*label_cols, *conds, *COLUMNS])
    order = [c for c in (MODEL_VERSION, "point_index") if c in label_cols]
    return table.sort_values([*order, *conds, "response"], kind="stable", ignore_index=True)


def _group_name(labels: dict[str, object]) -> str:
    version = labels.get(MODEL_VERSION)
    point = f"design point {labels['point_index']}"
    return f"model version {version!r} {point}" if version is not None else point
