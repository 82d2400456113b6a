"""Where the model fails: statistics on the comparison table (docs/diagnosis.md).

Every function is pure and returns a small frozen dataclass with its number(s) and p-value. The
input is the table `comparison_table` builds (one row per model version, design point, condition and
response), so simulation noise (`sim_se`, over seeds) and measurement noise (`meas_se`, `meas_sd`,
over replicates or as a paper reports them) stay apart: each test says which it uses.

* `chi_square`: is the misfit larger than the two noises explain?
* `lack_of_fit`: is it larger than the measurement's pure error (replicates) explains?
* `residual_trends`: does the residual drift with a condition variable (Holm-corrected)?
  `trends_per_response` runs it on every response with enough levels.
* `reachability`: which measurements lie outside what any parameter set of a design reaches?
* `parameter_drift`: do the best parameters differ between groups of conditions?
* `test_levels`: the levels at which the verdict's global and focused tests share alpha.

The first three judge one model version at one design point (select it first); a table with several
is refused rather than pooled.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd
from scipy import optimize, stats

from demcal.core.samples import pooled_variance
from demcal.diagnosis.compare import COLUMNS, FACTOR_PREFIXES, MODEL_VERSION
from demcal.errors import DemcalError


@dataclass(frozen=True)
class ChiSquare:
    """Sum of squared residual z-scores against a chi-square of `dof` degrees of freedom."""

    statistic: float
    dof: int
    n_residuals: int
    p_value: float
    joint: int = 0  # conditions whose responses were weighed together (`blocks`), not judged alone


@dataclass(frozen=True)
class LackOfFit:
    """F = lack-of-fit mean square / pure-error mean square of one response."""

    f_statistic: float
    df_lack: int
    df_pure: int
    pure_error_sd: float
    p_value: float


@dataclass(frozen=True)
class Trend:
    """Weighted least-squares slope of the residual (sim - meas) against one condition variable."""

    variable: str
    slope: float   # in the response's unit per the condition's unit
    se: float
    p_value: float
    p_holm: float
    significant: bool


@dataclass(frozen=True)
class Trends:
    """The trends of every variable; `p_value` is the smallest Holm-corrected p-value."""

    trends: tuple[Trend, ...]
    alpha: float
    p_value: float

    @property
    def significant(self) -> list[str]:
        return [t.variable for t in self.trends if t.significant]


@dataclass(frozen=True)
class Reachability:
    """Per measurement: the reachable range [low, high], the z-distance beyond it (negative inside),
    its one-sided p-value, Holm-corrected across measurements, and whether it is unreachable."""

    table: pd.DataFrame = field(repr=False)
    alpha: float
    n_unreachable: int
    p_value: float


@dataclass(frozen=True)
class Drift:
    """Likelihood-ratio test of one parameter set for all condition groups against one per group."""

    statistic: float
    dof: int
    p_value: float
    theta_common: np.ndarray
    theta_groups: dict[object, np.ndarray]
    chi2_common: float
    chi2_groups: float


def _one_model(comparison: pd.DataFrame, what: str, points: bool = True) -> None:
    for col in (MODEL_VERSION, "point_index") if points else (MODEL_VERSION,):
        if col in comparison.columns and comparison[col].nunique(dropna=False) > 1:
            raise DemcalError(f"{what}: the table holds {comparison[col].nunique(dropna=False)} values of {col}; "
                              f"select one model version and design point (rows are never pooled across them)")


def _one_response(comparison: pd.DataFrame, response: str | None, what: str) -> pd.DataFrame:
    if response is None:
        names = comparison["response"].unique()
        if len(names) != 1:
            raise DemcalError(f"{what}: the table holds the responses {', '.join(map(str, names))}; name one")
        return comparison
    return comparison[comparison["response"] == response]


def _welch_dof(comparison: pd.DataFrame) -> np.ndarray:
    """Welch-Satterthwaite degrees of freedom (`welch_df`) of each row's combined standard error (inf
    when no standard error is estimated from a sample). The ratio of the two noises is taken from their
    sd pooled over the rows (as in `_residual_variance`), since the Welch formula on one row's own sd
    understates the degrees of freedom and so overcorrects."""
    var, df = {}, {}
    for kind in ("sim", "meas"):
        v = _noise_variance(comparison, kind, pooled=True)
        var[kind] = np.where(np.isfinite(v), v, 0.0)
        df[kind] = np.where(np.isfinite(v), _sampled_df(comparison, kind), np.inf)  # else taken as known
    dof = welch_df(var["meas"], df["meas"], var["sim"], df["sim"])
    if "meas_df" in comparison.columns:
        # A measurement's scatter lent from the row's own runs (`diagnose.lend_seed_scatter`): both noises
        # are then one estimate, and the residual's z a Student t on its n - 1 (Welch's formula, taking
        # them as two, gave a right model a misfit in 11.9 % of 1000 sets at 0.05 with 3 seeds). One
        # lent from many runs (the [diagnosis] surfaces') has no `meas_df`: known.
        own = pd.to_numeric(comparison["meas_df"], errors="coerce").to_numpy(dtype=float)
        dof = np.where(np.isfinite(own) & (own > 0), own, dof)
    return dof


def _sampled_df(rows: pd.DataFrame, kind: str) -> np.ndarray:
    """n - 1 of each row's sd of one noise ("sim" or "meas") where it was sampled, inf (known) where
    not: no sd, a single value, or a measurement's noise lent by the simulations' seed scatter
    (`noise_lent`), which many runs estimate and which has no measured scatter to pool with."""
    n = rows[f"{kind}_n"].to_numpy(dtype=float)
    sd = rows[f"{kind}_sd"].to_numpy(dtype=float) if f"{kind}_sd" in rows.columns else np.full(len(rows), np.nan)
    lent = (rows["noise_lent"].fillna(False).to_numpy(dtype=bool) if kind == "meas" and "noise_lent" in rows.columns
            else np.zeros(len(rows), dtype=bool))
    return np.where(np.isfinite(sd) & (n > 1) & ~lent, n - 1.0, np.inf)


# Degrees of freedom from which a noise estimate counts as known.
KNOWN_DF = 1e6


def welch_df(meas_var: np.ndarray, meas_df: np.ndarray, sim_var: np.ndarray, sim_df: np.ndarray) -> np.ndarray:
    """The Welch-Satterthwaite degrees of freedom of a measured variance (on meas_df) plus a simulated
    one (on sim_df); inf where the sum is as good as known (a million degrees of freedom, or a
    vanishing noise)."""
    total = meas_var + sim_var
    den = meas_var**2 / meas_df + sim_var**2 / sim_df
    with np.errstate(divide="ignore", invalid="ignore"):
        dof = np.where(den > 0, total**2 / den, np.inf)
    return np.where(dof < KNOWN_DF, dof, np.inf)


def normal_scores(z: np.ndarray, dof: np.ndarray) -> np.ndarray:
    """Student-t z-scores on `dof` degrees of freedom (inf: normal already) mapped to the standard
    normal quantile of the same probability."""
    out = np.asarray(z, dtype=float).copy()
    finite = np.isfinite(dof)
    if finite.any():
        p = stats.t.sf(np.abs(out[finite]), dof[finite])
        out[finite] = np.sign(out[finite]) * stats.norm.isf(np.clip(p, 1e-300, 0.5))
    return out


def sample_df(n: np.ndarray) -> np.ndarray:
    """n - 1 of a standard error estimated from n values; inf (known) where n is unknown or 1."""
    return np.where(np.isfinite(n) & (n > 1), n - 1, np.inf)


def chi_square(comparison: pd.DataFrame, n_parameters: int = 0, small_sample: bool = True,
               blocks: Sequence[tuple[np.ndarray, np.ndarray]] = ()) -> ChiSquare:
    """Global test of the residuals z = (sim - meas) / sqrt(se_sim^2 + se_meas^2): sum z^2 against a
    chi-square with (rows with a finite z) - n_parameters degrees of freedom, where n_parameters is
    the number of parameters fitted to these measurements (0 when none was). `blocks`: groups of rows
    whose noise correlates (the responses of one condition: one heap gives its angle, height and
    spread), each (row positions, their correlation matrix); such a group adds z' R^-1 z instead of
    the sum of its z^2, which for correlated z has a heavier tail than its chi-square.

    The standard errors are estimated from a few seeds and replicates, so each z is closer to a
    Student t than to a normal variate and sum z^2 overshoots the chi-square (docs/diagnosis.md
    measures by how much). With `small_sample` each z is first mapped to the normal score of the same
    tail probability under a t with its Welch-Satterthwaite degrees of freedom.
    """
    _one_model(comparison, "chi-square")
    z = comparison["z_score"].to_numpy(dtype=float)
    ok = np.isfinite(z)
    welch = _welch_dof(comparison) if small_sample else np.full(len(z), np.inf)
    dof = int(ok.sum()) - n_parameters
    if dof < 1:
        raise DemcalError(f"chi-square: {int(ok.sum())} residual(s) with a z-score and {n_parameters} fitted "
                          "parameter(s) leave no degree of freedom")
    alone = ok.copy()
    statistic, joint = 0.0, 0
    for rows, corr in blocks:
        rows = np.asarray(rows, dtype=int)
        keep = ok[rows]
        zb = z[rows][keep]
        if not len(zb):
            continue
        nu, size = float(np.min(welch[rows][keep])), len(zb)
        if np.isfinite(nu) and nu - size + 1.0 < 2.0:
            continue  # too few degrees of freedom for the joint law: its rows are judged alone, below
        alone[rows] = False
        joint += size > 1
        q = float(zb @ np.linalg.solve(np.asarray(corr, dtype=float)[np.ix_(keep, keep)], zb))
        # Over a noise estimated on nu degrees of freedom the block's q is Hotelling's T^2, nu p / (nu - p + 1)
        # F(p, nu - p + 1), mapped to the chi-square score of the same tail (`response_blocks` measures
        # the rates of a right model; summed as independent normal scores, three responses correlated at
        # 0.85 had been rejected at 0.05 in 11.5 % of 1500 synthetic sets).
        if np.isfinite(nu):
            q = float(stats.chi2.isf(stats.f.sf(q * (nu - size + 1.0) / (nu * size), size, nu - size + 1.0), size))
        statistic += q
    zs = z[alone]
    statistic += float(np.sum((normal_scores(zs, welch[alone]) if small_sample else zs) ** 2))
    return ChiSquare(statistic, dof, int(ok.sum()), float(stats.chi2.sf(statistic, dof)), joint)


# Within-condition degrees of freedom below which the live runs' response correlation is too loose to
# weigh by: the responses are then summed as independent. Measured by `loop.confirmed_misfit` on a
# right model (three responses, 3 conditions, 10 seeds and 10 lab heaps, 1500 synthetic sets each),
# rejected at 0.05: seeds and lab correlated at 0.85, 1.1 % (with the seeds' correlation taken for the
# lab's too, 4.8 %; summed as independent 11.5 %); lab uncorrelated 1.6 % (57.6 %); nothing correlated
# 2.0 % (3.6 %); with 3 seeds at 4 conditions, where each block falls back to its rows' own t, 5.1 %.
# With the lab's correlation from its replicates (`response_blocks`' `lab`, 500 sets): seeds and lab at
# 0.85, 2.8 % (1.4 % taken as uncorrelated); lab uncorrelated 2.2 % (1.2 %); nothing correlated 2.8 %.
MIN_CORRELATION_DF = 8


def within_correlation(frame: pd.DataFrame, conditions: Sequence[str],
                       responses: Sequence[str]) -> np.ndarray | None:
    """The responses' correlation pooled within conditions over the rows of `frame` (runs of one model,
    or one lab's replicates: one row per heap, a column per response), unshrunk, from the rows that carry
    every response (each pair from its own rows can make a matrix that is no correlation: a negative
    eigenvalue, and a misfit's quadratic form below 0); None where fewer than `MIN_CORRELATION_DF`
    within-condition degrees of freedom (those rows, less one mean per condition) estimate it. A
    response that does not vary is taken as uncorrelated with the others."""
    conditions = [c for c in conditions if c in frame.columns]
    values = frame.reindex(columns=list(responses)).apply(pd.to_numeric, errors="coerce")
    groups = values.groupby([frame[c] for c in conditions]) if conditions else values.groupby(np.zeros(len(values)))
    # A value alone at its condition deviates from its own mean by 0 exactly: no evidence of a correlation.
    spread = (values - groups.transform("mean")).where(groups.transform("count") > 1)
    complete = frame.loc[values.notna().all(axis=1)]
    within = len(complete) - (complete.groupby(conditions).ngroups if conditions else min(1, len(complete)))
    if within < MIN_CORRELATION_DF:
        return None
    corr = spread.dropna().corr().reindex(index=list(responses), columns=list(responses)).to_numpy(dtype=float)
    corr = np.where(np.isfinite(corr), corr, 0.0)
    np.fill_diagonal(corr, 1.0)
    return corr


def response_blocks(runs: pd.DataFrame, table: pd.DataFrame, conditions: Sequence[str],
                    lab: pd.DataFrame | None = None) -> list[tuple[np.ndarray, np.ndarray]]:
    """`chi_square`'s blocks for the rows of `table` (one per condition and response, with `sim_se` and
    `meas_se`): each condition's rows with the correlation of their residuals. Each residual's noise is
    the seeds' (correlated as `within_correlation` pools them over the finished `runs`: unshrunk, as
    Hotelling's T^2 takes it, `chi_square`) plus the lab's: correlated as the lab's own replicates show
    where `lab` gives them (`compare.replicate_table`: one row per tested heap), else taken as
    uncorrelated (a summary of each response cannot show it). None where neither the runs nor the
    lab's replicates estimate a correlation; a condition of one response makes no block."""
    responses = [r for r in dict.fromkeys(table["response"]) if r in runs.columns]
    if len(responses) < 2:
        return []
    seeds_corr = within_correlation(runs, conditions, responses)
    own = within_correlation(lab, conditions, responses) if lab is not None else None
    if seeds_corr is None and own is None:
        return []
    # Either noise whose correlation cannot be estimated is taken as uncorrelated (a deterministic deck's
    # runs have none to estimate, and the lab's is then the whole of it).
    corr = np.eye(len(responses)) if seeds_corr is None else seeds_corr
    lab_corr = np.eye(len(responses)) if own is None else own
    # A response no run gives (a measured one the deck does not write) is left to the rows judged alone.
    keys = [tuple(float(r[c]) for c in conditions) if r["response"] in responses else None
            for _, r in table.iterrows()]
    # Without the lab's replicates its correlation is taken as none, not as the seeds': that errs towards
    # fewer alarms where the lab's heaps correlate too, where the seeds' had rejected a right model with
    # uncorrelated lab noise in about half of the sets at 0.05 (docs/diagnosis.md).
    sim = (table["sim_se"].to_numpy(dtype=float) if "sim_se" in table else np.ones(len(table))) ** 2
    lab_var = (table["meas_se"].to_numpy(dtype=float) if "meas_se" in table else np.zeros(len(table))) ** 2
    sim, lab_var = np.nan_to_num(sim, nan=0.0), np.nan_to_num(lab_var, nan=0.0)
    blocks = []
    for key in dict.fromkeys(k for k in keys if k is not None):
        rows = np.array([i for i, k in enumerate(keys) if k == key])
        idx = [responses.index(r) for r in table["response"].iloc[rows]]
        total = sim[rows] + lab_var[rows]
        if len(rows) < 2 or not (total > 0).all():
            continue  # one response, or a residual without noise (no z): judged alone
        seeds, tests = np.sqrt(sim[rows] / total), np.sqrt(lab_var[rows] / total)  # each noise's share of the sd
        block = (corr[np.ix_(idx, idx)] * np.outer(seeds, seeds)
                 + lab_corr[np.ix_(idx, idx)] * np.outer(tests, tests))
        np.fill_diagonal(block, 1.0)
        blocks.append((rows, block))
    return blocks


def lack_of_fit(comparison: pd.DataFrame, response: str | None = None, n_parameters: int = 0) -> LackOfFit:
    """Lack of fit of one response against the measurements' pure error.

    Pure error: s_p^2 = sum (n_i - 1) sd_i^2 / sum (n_i - 1) over the conditions measured with two or
    more replicates (or a given sd and n >= 2). Lack of fit: sum w_i n_i d_i^2 / (m - n_parameters)
    over the m conditions with a difference d_i and a number of tests n_i, where w_i = 1 / (1 + n_i se_sim,i^2 / s_p^2)
    discounts the simulation noise of the simulated mean (w_i = 1 without it: the textbook F test;
    with it the F distribution is an approximation). F = lack / pure against F(m - p, sum (n_i - 1)).
    """
    _one_model(comparison, "lack of fit")
    rows = _one_response(comparison, response, "lack of fit")
    n = rows["meas_n"].to_numpy(dtype=float)
    sd = rows["meas_sd"].to_numpy(dtype=float)
    s2, df_pure = pooled_variance(sd**2, np.where(np.isfinite(sd) & np.isfinite(n), n - 1, 0.0))
    if df_pure < 1:
        raise DemcalError("lack of fit: no condition has replicated measurements (pure error needs n >= 2 "
                          "and a standard deviation)")
    d = rows["difference"].to_numpy(dtype=float)
    sim_se = np.nan_to_num(rows["sim_se"].to_numpy(dtype=float), nan=0.0)
    used = np.isfinite(d) & np.isfinite(n) & (n >= 1)  # a mean given without its number of tests weighs nothing
    df_lack = int(used.sum()) - n_parameters
    if df_lack < 1:
        raise DemcalError(f"lack of fit: {int(used.sum())} condition(s) and {n_parameters} fitted parameter(s) "
                          "leave no degree of freedom")
    w = 1.0 / (1.0 + n[used] * sim_se[used] ** 2 / s2)
    f_stat = float(np.sum(w * n[used] * d[used] ** 2) / df_lack / s2)
    return LackOfFit(f_stat, df_lack, df_pure, float(np.sqrt(s2)), float(stats.f.sf(f_stat, df_lack, df_pure)))


def test_levels(alpha: float, candidates: int) -> tuple[float, float]:
    """The levels of the verdict's two misfit tests, Bonferroni over every test they make: the global chi2
    is one test and the focused test one per nested candidate, so the global chi2 is judged at
    alpha / (1 + m) and the focused p-value (the smallest candidate's, already multiplied by the m
    candidates) at alpha m / (1 + m). Together they reject a right model at most alpha of the time."""
    m = max(int(candidates), 0)
    return alpha / (1 + m), alpha * m / (1 + m)


def holm(p_values: Sequence[float]) -> np.ndarray:
    """Holm's step-down adjusted p-values (family-wise error control without assumptions) of a 1-D
    sequence. A NaN p-value (a test that could not be formed) stays NaN and does not count in the
    family."""
    p = np.asarray(p_values, dtype=float)
    if p.ndim != 1:
        raise ValueError(f"holm: p-values must be a 1-D sequence (got shape {p.shape})")
    out = np.full(len(p), np.nan)
    known = np.flatnonzero(~np.isnan(p))
    order = known[np.argsort(p[known])]
    m = len(order)
    out[order] = np.maximum.accumulate(np.minimum(1.0, (m - np.arange(m)) * p[order]))
    return out


def pooled_variance_of_mean(se2: np.ndarray, df: np.ndarray, groups: Sequence[Any]) -> np.ndarray:
    """Each row's squared standard error (... x rows, in the response's unit squared) with the variance
    of one replicate pooled over the sampled rows of its group (finite `df` = n - 1 > 0, weighted by
    it), over the row's n. Rows of a known noise (`df` inf) or none keep their own. A row's own sd,
    where its few replicates happen to agree, makes its noise small exactly where its estimate is
    poorest; pooled over one response (an angle's scatter says nothing of a height's) it is steadier.
    Measured on a right model (4 levels x 2 responses, 300 measurement sets each), the calibrated chi2
    rejected at 0.025 in 21.0 % of sets with 2 replicates a condition and 7.3 % with 3 when each row's
    own sd weighed its Welch degrees of freedom; 1.0 % and 3.3 % pooled."""
    se2 = np.asarray(se2, dtype=float)
    out = se2.copy()
    df = np.asarray(df, dtype=float)
    names = np.asarray(list(groups))
    for group in dict.fromkeys(names.tolist()):
        rows = (names == group) & np.isfinite(df) & (df > 0)
        if rows.any():
            pooled, _ = pooled_variance(se2[..., rows] * (df[rows] + 1.0), df[rows])  # s^2 = se^2 n
            out[..., rows] = np.asarray(pooled)[..., None] / (df[rows] + 1.0)
    return out


def _noise_variance(rows: pd.DataFrame, kind: str, pooled: bool) -> np.ndarray:
    """Squared standard error of one noise ("sim" or "meas") per row: the row's own, or with `pooled`
    `pooled_variance_of_mean` over the rows of the same response. A row without a sampled sd keeps its
    own standard error (e.g. a documented sd of n = 1)."""
    se2 = rows[f"{kind}_se"].to_numpy(dtype=float) ** 2
    if not pooled:
        return se2
    responses = rows["response"].to_numpy() if "response" in rows.columns else np.zeros(len(rows))
    return pooled_variance_of_mean(se2, _sampled_df(rows, kind), responses)


def _residual_variance(rows: pd.DataFrame, pooled: bool) -> np.ndarray:
    """Variance of each residual: se_sim^2 + se_meas^2, each noise pooled over the rows with
    `pooled` (so that weights do not inherit the scatter of sd estimated from a few values)."""
    return sum(np.nan_to_num(_noise_variance(rows, kind, pooled), nan=0.0) for kind in ("sim", "meas"))


def residual_trends(comparison: pd.DataFrame, variables: Sequence[str], response: str | None = None,
                    alpha: float = 0.05, pooled: bool = True) -> Trends:
    """Slope of the residual d = sim - meas of one response against each condition variable, by
    weighted least squares (d ~ 1 + x, weights 1 / variance of d, see `_residual_variance`). The scale
    is estimated where the residuals scatter about the line by more than their noise (so a noise
    understated by a common factor does not by itself make a trend; two-sided t p-values on n - 2
    degrees of freedom), and is the noise's own where they scatter less (normal p-values): on three
    levels the estimate rests on one degree of freedom, and three residuals that happen to lie on a
    line had made a slope of half its standard error "significant". Holm-corrected across the
    variables. Each variable is tested on its own (one regressor at a time)."""
    from statsmodels.regression.linear_model import WLS

    _one_model(comparison, "residual trends")
    rows = _one_response(comparison, response, "residual trends")
    if not variables:
        raise DemcalError("residual trends: name at least one condition variable")
    var = _residual_variance(rows, pooled)
    d = rows["difference"].to_numpy(dtype=float)
    ok = np.isfinite(d) & (var > 0)
    found = []
    for name in variables:
        if name not in rows.columns:
            raise DemcalError(f"residual trends: no condition column {name!r}")
        x = rows[name].to_numpy(dtype=float)[ok]
        if len(np.unique(x)) < 2 or ok.sum() < 3:
            raise DemcalError(f"residual trends: {name} needs at least two values and three residuals")
        model = WLS(d[ok], np.column_stack([np.ones(len(x)), x]), weights=1.0 / var[ok])
        fit = model.fit()
        if not fit.scale > 1.0:
            fit = model.fit(cov_type="fixed scale")  # scale 1: the noise's own, normal p-values
        found.append((name, float(fit.params[1]), float(fit.bse[1]), float(fit.pvalues[1])))
    p_holm = holm([f[3] for f in found])
    trends = tuple(Trend(name, slope, se, p, float(ph), bool(ph < alpha))
                   for (name, slope, se, p), ph in zip(found, p_holm, strict=True))
    return Trends(trends, alpha, float(np.nanmin(p_holm)) if np.isfinite(p_holm).any() else math.nan)


# A trend needs this many levels of its condition (two points always lie on a line).
MIN_LEVELS = 3


def trends_per_response(comparison: pd.DataFrame, variables: Sequence[str], alpha: float = 0.05
                        ) -> list[dict[str, Any]]:
    """`residual_trends` of every response against the variables it has `MIN_LEVELS` levels of, as
    rows (response, variable, slope, se, p_value, p_holm, significant), Holm-corrected across every
    response and variable tested (one chance of a false trend in all of them); a response whose test
    cannot be formed gives a row with its `error` instead. Responses with fewer finite residuals are
    left out."""
    out: list[dict[str, Any]] = []
    for response, part in comparison.groupby("response", sort=True):
        usable = [v for v in variables if part[v].nunique() >= MIN_LEVELS]
        if not usable or np.isfinite(part["difference"].to_numpy(dtype=float)).sum() < MIN_LEVELS:
            continue
        try:
            result = residual_trends(part, usable, alpha=alpha)
        except DemcalError as err:
            out.append({"response": response, "error": str(err)})
            continue
        out += [{"response": response, "variable": t.variable, "slope": t.slope, "se": t.se,
                 "p_value": t.p_value} for t in result.trends]
    tested = [row for row in out if "p_value" in row]
    for row, p in zip(tested, holm([row["p_value"] for row in tested]), strict=True):
        row.update(p_holm=float(p), significant=bool(p < alpha))
    return out


def design_ranges(comparison: pd.DataFrame) -> pd.DataFrame:
    """Per condition and response, the range of the simulated means over the design points of one
    model version: low, high, the standard errors of the points that give them (low_se, high_se) and
    the seeds behind those (low_n, high_n)."""
    _one_model(comparison, "design ranges", points=False)
    keys = [*_condition_columns(comparison), "response"]
    rows = []
    for key, group in comparison.dropna(subset=["sim_mean"]).groupby(keys, sort=True):
        lo, hi = group["sim_mean"].idxmin(), group["sim_mean"].idxmax()
        rows.append({**dict(zip(keys, key if isinstance(key, tuple) else (key,), strict=True)),
                     "low": group.at[lo, "sim_mean"], "high": group.at[hi, "sim_mean"],
                     "low_se": group.at[lo, "sim_se"], "high_se": group.at[hi, "sim_se"],
                     "low_n": group.get("sim_n", {}).get(lo, math.nan),
                     "high_n": group.get("sim_n", {}).get(hi, math.nan)})
    return pd.DataFrame(rows, columns=[*keys, "low", "high", "low_se", "high_se", "low_n", "high_n"])


def _condition_columns(comparison: pd.DataFrame) -> list[str]:
    return [c for c in comparison.columns
            if c not in (*COLUMNS, MODEL_VERSION, "point_index") and not c.startswith(FACTOR_PREFIXES)]


def reachability(comparison: pd.DataFrame, ranges: pd.DataFrame | None = None, alpha: float = 0.05) -> Reachability:
    """Measurements that no parameter set inside the ranges reaches within their noise.

    `ranges` gives per condition and response the reachable `low` and `high` (and optionally the
    standard errors `low_se`, `high_se` of those edges): the min/max of the simulated means over a
    calibration design (`design_ranges`, the default) or a surrogate's predicted range. For each
    measurement, z = (distance beyond the nearer edge, negative inside) / sqrt(se_meas^2 + se_edge^2)
    and p = P(N(0, 1) > z'), z' the normal score of z as a Student t on the Welch degrees of freedom of
    the two noises (`normal_scores`, as `chi_square` takes a residual; `low_n`, `high_n` give the
    seeds behind an edge, else its noise counts as known): the largest probability of so large a
    distance when the truth is inside;
    Holm-corrected across measurements. An unreachable measurement is a structural failure of the
    model over that range, not a matter of tuning inside it. A measurement whose own noise is unknown
    (a single replicate without a stated sd) gets no p-value and is not flagged.
    """
    if ranges is None:
        ranges = design_ranges(comparison)
    keys = [*_condition_columns(comparison), "response"]
    meas = comparison[[*keys, "meas_mean", "meas_se", *(["meas_n"] if "meas_n" in comparison else [])]
                      ].drop_duplicates(subset=keys)
    table = meas.merge(ranges, on=keys, how="inner", validate="one_to_one")
    if table.empty:
        raise DemcalError("reachability: no measured condition and response has a range")
    m = table["meas_mean"].to_numpy(dtype=float)
    low, high = table["low"].to_numpy(dtype=float), table["high"].to_numpy(dtype=float)
    below = (low - m) >= (m - high)
    gap = np.where(below, low - m, m - high)
    edge_se = np.where(below, table.get("low_se", pd.Series(np.nan, index=table.index)),
                       table.get("high_se", pd.Series(np.nan, index=table.index))).astype(float)
    meas_se = table["meas_se"].to_numpy(dtype=float)
    se = np.sqrt(np.nansum([meas_se**2, edge_se**2], axis=0))
    # A measurement of unknown noise (one replicate, no sd; or an sd of 0, which no repeated test gives
    # and which counts as none given) is no exact value: it cannot be judged.
    se[~(np.isfinite(meas_se) & (meas_se > 0))] = np.nan
    with np.errstate(divide="ignore", invalid="ignore"):
        z = gap / se
    edge_n = np.where(below, table.get("low_n", pd.Series(np.nan, index=table.index)),
                      table.get("high_n", pd.Series(np.nan, index=table.index))).astype(float)
    meas_n = table["meas_n"].to_numpy(dtype=float) if "meas_n" in table else np.full(len(table), np.nan)
    dof = welch_df(meas_se**2, sample_df(meas_n), np.nan_to_num(edge_se, nan=0.0)**2, sample_df(edge_n))
    p = stats.norm.sf(normal_scores(z, dof))
    p_holm = holm(p)
    flagged = p_holm < alpha  # NaN compares False: an unjudged measurement is never flagged
    table = table.assign(gap=gap, z=z, p_value=p, p_holm=p_holm, unreachable=flagged)
    return Reachability(table, alpha, int(flagged.sum()),
                        float(np.nanmin(p_holm)) if np.isfinite(p_holm).any() else float("nan"))


def parameter_drift(predict: Callable[[np.ndarray], np.ndarray], measured: Sequence[float], se: Sequence[float],
                    groups: Sequence[object], theta0: Sequence[float],
                    bounds: tuple[Sequence[float], Sequence[float]] | None = None) -> Drift:
    """Do the best parameters drift between condition groups?

    `predict(theta)` gives the response model's prediction (e.g. a linear or quadratic surrogate of
    the design, in the calibrated parameters theta) at every measured row; `measured` and `se` are
    the measured means and their standard errors (the measurement noise: the model is taken as
    exact), `groups` the condition group of each row. The parameters are fitted once to all rows and
    once per group (weighted least squares, i.e. maximum likelihood with known variances); the
    likelihood-ratio statistic chi2_common - sum chi2_group is compared with a chi-square of
    p (G - 1) degrees of freedom (exact for a model linear in theta, asymptotic otherwise). Each group
    needs at least p rows.
    """
    y = np.asarray(measured, dtype=float)
    s = np.asarray(se, dtype=float)
    g = np.asarray(groups, dtype=object)
    theta0 = np.asarray(theta0, dtype=float)
    if not (len(y) == len(s) == len(g)) or not np.all(np.isfinite(s) & (s > 0)) or not np.all(np.isfinite(y)):
        raise DemcalError("parameter drift: measured and se must be finite, se > 0, one per row of groups")
    labels = list(dict.fromkeys(g.tolist()))
    p = len(theta0)
    if len(labels) < 2:
        raise DemcalError("parameter drift: needs two or more condition groups")
    for label in labels:
        if np.sum(g == label) < p:
            raise DemcalError(f"parameter drift: group {label!r} has {int(np.sum(g == label))} row(s), fewer "
                              f"than the {p} parameters")
    bnd = (-np.inf, np.inf) if bounds is None else bounds

    def fit(mask: np.ndarray) -> tuple[np.ndarray, float]:
        res = optimize.least_squares(lambda th: (np.asarray(predict(th), dtype=float)[mask] - y[mask]) / s[mask],
                                     theta0, bounds=bnd, method="trf" if bounds is not None else "lm")
        return res.x, float(np.sum(res.fun**2))

    theta_all, chi2_all = fit(np.ones(len(y), dtype=bool))
    per = {label: fit(g == label) for label in labels}
    chi2_sep = float(sum(c for _, c in per.values()))
    statistic = max(chi2_all - chi2_sep, 0.0)
    dof = p * (len(labels) - 1)
    return Drift(statistic, dof, float(stats.chi2.sf(statistic, dof)), theta_all,
                 {label: th for label, (th, _) in per.items()}, chi2_all, chi2_sep)


def select(comparison: pd.DataFrame, point_index: int | None = None, model_version: str | None = None,
           **conditions: float) -> pd.DataFrame:
    """The rows of one design point and/or model version (and condition values) of a comparison."""
    mask = np.ones(len(comparison), dtype=bool)
    if point_index is not None:
        mask &= comparison["point_index"].to_numpy() == point_index
    if model_version is not None:
        mask &= comparison[MODEL_VERSION].fillna("").astype(str).to_numpy() == model_version
    for name, value in conditions.items():
        mask &= np.isclose(comparison[name].astype(float), value)
    return comparison[mask]


__all__ = [
    "MIN_LEVELS",
    "ChiSquare",
    "Drift",
    "LackOfFit",
    "Reachability",
    "Trend",
    "Trends",
    "chi_square",
    "design_ranges",
    "holm",
    "lack_of_fit",
    "parameter_drift",
    "pooled_variance_of_mean",
    "reachability",
    "residual_trends",
    "response_blocks",
    "select",
    "trends_per_response",
    "within_correlation",
]
