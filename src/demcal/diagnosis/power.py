"""What a fit within noise does not rule out: how likely the diagnosis was to find each candidate
effect with these measurements, as a function of the effect's size (docs/diagnosis.md, "What these
measurements could detect").

For a value phi of a candidate's parameter, the effect's shift d over the measured rows is the
candidate's surrogate at base parameters theta and phi less the same where the effect is absent;
theta is the truth where it is known (a scenario), else where the candidate calibrated to the
measurements with phi held puts the base parameters (`power_table`'s `refit`), a world with the
effect that the measurements allow. Of it the base parameters absorb what they can: refitted to the
shifted predictions, what is left has the size r' M r, with M the misfit metric of the measurements
(`fitting.misfit_weights`: their noise and the base surrogate's); linearised, that is d' Q d,
Q = M - M J (J' M J)^-1 J' M, J the base predictions' derivatives in its parameters. With exact
surfaces it is the non-centrality lambda of the tests.

The candidate's surfaces are fitted on a few runs, and their seed noise (covariance S of the shift's
estimate) makes the shift look larger, and less like what the base absorbs, than it is: E[d' Q d] =
lambda + tr(Q S). So lambda is estimated as d' Q d - tr(Q S), at least 0. The focused test fits the
candidate's noisy direction to the data, whose true shift lies along it only in part, and sees about
lambda^2 / (lambda + tr(Q S)) (the squared projection of the true shift on the estimated one, over
the estimate's length). One design's estimate of lambda is itself uncertain: d' Q d has the variance
2 tr(QSQS) + 4 d' QSQ d, and `power_at_least` is the power at the one-sided 95% lower bound of lambda,
from which the "detectable from" thresholds are read: a fit within noise rules an effect out only
where even that bound finds it. The verdict's two tests then reject with probability
- focused (the effect's likelihood-ratio test at alpha / (1 + m), Bonferroni over every test:
  `misfit.test_levels`, m nested candidates):
  P(chi2_k(lambda_f) > c) for an effect that adds k parameters (its test switches them off together),
  or Phi(sqrt(lambda_f) - sqrt(c)) where its one parameter is absent at an end of its range and its
  p-value is one-sided;
- global (chi2 at alpha / (1 + m) on the current model's dof, against the base surfaces only): P(chi2_dof(lambda) > c);
and a misfit is seen with at least the larger of the two. A switch without a parameter has the global
test only. Measured standard errors come from a few replicates: M then weighs each measured variance
df / (df - 2) times larger (an estimate of 1 / sigma^2 without the bias that agreeing replicates give
it), and the two tests are the noncentral F (t one-sided) on the conditions' pooled degrees of freedom
(`fitting.pooled_noise_df`), as the tests' Student-t likelihood allows for the estimates' looseness.
Where the surfaces at face value (lambda = d' Q d) find the effect and the estimate does
not, their seed noise decides and the candidate's own runs are too few to size it (`describe`). The
same is made with the measurements' standard errors over sqrt(k), as if each condition had been
measured k times as often (`REPLICATES_FACTORS`; `search.detection`): what more heaps would find. Pure.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Collection, Mapping
from dataclasses import dataclass, field

import numpy as np
import pandas as pd
from scipy import optimize, stats

from demcal.diagnosis.fitting import Priors, calibrate, misfit_weights, pooled_noise_df, predictor, row_keys
from demcal.diagnosis.misfit import test_levels
from demcal.diagnosis.surrogate import Surrogate, basis

# The detection probability a "detectable from" threshold is read at.
LEVEL = 0.8
# Values of an effect's parameter tried on each side of its absent value.
STEPS = 8
# How many times as many measurements per condition a diagnosis sizes the candidates for, beside the
# measured ones: what a lab could do about an effect too small to be found.
REPLICATES_FACTORS = (1.0, 2.0, 4.0)

COLUMNS = ["effect", "parameter", "value", "absent_at", "shift_chi2", "surrogate_noise", "spread", "noncentrality",
           "noncentrality_at_least", "focused_power", "global_power", "power", "power_at_least", "power_face_value"]


@dataclass(frozen=True)
class Size:
    """The size of an effect in chi2 units (module text)."""

    shift_chi2: float  # d' Q d of the estimated shift, after the base parameters absorbed what they can
    noise: float       # tr(Q S): what the candidate surfaces' seed noise adds to it on average
    spread: float      # the standard deviation of shift_chi2 from that noise
    # The degrees of freedom of the noise estimates that judge the shift (inf: the noise is known;
    # `fitting.pooled_noise_df`).
    noise_df: float = math.inf

    @property
    def noncentrality(self) -> float:
        """lambda estimated (at least 0)."""
        return max(0.0, self.shift_chi2 - self.noise)

    @property
    def noncentrality_at_least(self) -> float:
        """A one-sided 95% lower bound on lambda: the estimate less 1.645 of its spread."""
        return max(0.0, self.shift_chi2 - self.noise - 1.645 * self.spread)


def noncentrality(base: Surrogate, candidate: Surrogate, obs: pd.DataFrame, theta: Mapping[str, float],
                  effect_values: Mapping[str, float], absent: Mapping[str, float]) -> Size:
    """The size of the effect at base parameters `theta` and effect parameters `effect_values` (module
    text); the absorption is found by refitting the base parameters (the surfaces bend: a large shift
    needs a large change), Q linearised where they land. `absent`: the effect parameters' values where
    it is absent (empty for a switch, whose shift is then the candidate's surrogate against the base's)."""
    point = [theta[p] for p in base.parameters]
    on = [{**theta, **absent, **effect_values}[p] for p in candidate.parameters]
    off = [{**theta, **absent}[p] for p in candidate.parameters] if absent else None
    base_at, candidate_at = predictor(base, obs), predictor(candidate, obs)
    here = base_at(np.array(point))[0]
    shift = candidate_at(np.array(on))[0] - (candidate_at(np.array(off))[0] if off else here)
    m = misfit_weights(base, obs, point, unbiased=True)
    size, landed = _absorb(base, base_at, here + shift, m)
    cov = _shift_cov(candidate, obs, on, off) + (0.0 if off else _shift_cov(base, obs, point, None))
    q = _absorbed_metric(base, base_at, landed, m)
    qs, qd = q @ cov, q @ shift
    # var(d' Q d) = 2 tr(QSQS) + 4 d' QSQ d for d ~ N(true, S); the second from the estimate, less its bias.
    trace2 = float(np.trace(qs @ qs))
    spread = math.sqrt(max(0.0, 2 * trace2 + 4 * max(0.0, float(qd @ cov @ qd) - trace2)))
    # tr(QS) >= 0 for the positive semi-definite Q and S: a rounding below 0 (Q of no degree of freedom)
    # is 0, or lambda^2 / (lambda + noise) would turn negative.
    return Size(size, max(float(np.trace(qs)), 0.0), spread, pooled_noise_df(base, obs, shift * qd))


def _absorb(base: Surrogate, base_at: Callable, target: np.ndarray, m: np.ndarray) -> tuple[float, list[float]]:
    """min over the base parameters (inside their ranges) of r' M r, r = target - the base's predictions
    (`base_at`, its `fitting.predictor`); and where it is reached."""
    if not base.parameters:
        r = target - base_at(np.zeros(0))[0]
        return float(r @ m @ r), []
    lo = np.array([v[0] for v in base.parameters.values()])
    hi = np.array([v[1] for v in base.parameters.values()])

    def misfit(u: np.ndarray) -> np.ndarray:
        r = target - base_at(lo + (np.atleast_2d(u) + 1.0) / 2.0 * (hi - lo))[0]
        r = np.atleast_2d(r)
        return np.einsum("ij,jk,ik->i", r, m, r)

    axis = np.linspace(-1.0, 1.0, 41 if len(lo) <= 2 else 7)
    grid = np.array(np.meshgrid(*([axis] * len(lo)))).reshape(len(lo), -1).T
    start = grid[int(np.argmin(misfit(grid)))]
    best = optimize.minimize(lambda u: float(misfit(u)[0]), start, method="L-BFGS-B", bounds=[(-1.0, 1.0)] * len(lo))
    u = best.x if best.fun <= float(misfit(start)[0]) else start
    return float(misfit(u)[0]), list(lo + (u + 1.0) / 2.0 * (hi - lo))


def _shift_cov(sur: Surrogate, obs: pd.DataFrame, on: list[float], off: list[float] | None) -> np.ndarray:
    """Covariance over the rows of `obs` of the surrogate's estimate of its prediction at `on` less that
    at `off` (None: of the prediction itself). Rows of one condition share their runs: their covariance
    takes the responses' noise correlation."""
    coded = sur.coded(np.array([on, off if off else on], dtype=float)) if sur.parameters else np.zeros((2, 0))
    keys, responses = row_keys(obs, sur), list(obs["response"])
    var = np.empty(len(obs))
    for i, (key, response) in enumerate(zip(keys, responses, strict=True)):
        f = sur.fits[(key, response)]
        x = basis(coded, f.degree)[:, : len(f.coef)]
        dx = x[0] - x[1] if off else x[0]
        var[i] = max(0.0, float(dx @ f.cov_unscaled @ dx) * f.noise_var)
    out = np.diag(var)
    for i in range(len(obs)):
        for j in range(i + 1, len(obs)):
            if keys[i] == keys[j]:
                rho = sur.noise_correlation(keys[i], [responses[i], responses[j]])[0, 1]
                out[i, j] = out[j, i] = rho * math.sqrt(var[i] * var[j])
    return out


def _absorbed_metric(base: Surrogate, base_at: Callable, point: list[float], m: np.ndarray) -> np.ndarray:
    """Q = M - M J (J' M J)^-1 J' M: the misfit metric M (`fitting.misfit_weights`) of what the base
    parameters cannot absorb, J the derivatives of the base predictions (`base_at`) at `point`."""
    if not base.parameters:
        return m
    cols = []
    for k, (low, high) in enumerate(base.parameters.values()):
        h = 1e-3 * (high - low)
        up, down = list(point), list(point)
        up[k], down[k] = min(high, point[k] + h), max(low, point[k] - h)
        cols.append((base_at(np.array(up))[0] - base_at(np.array(down))[0]) / (up[k] - down[k]))
    jac = np.column_stack(cols)
    mj = m @ jac
    return m - mj @ np.linalg.pinv(jac.T @ mj) @ mj.T


def detection_power(lam_focused: float, lam: float, alpha: float, tests: int, dof: int, one_sided: bool,
                    nested: bool, noise_df: float = math.inf, added: int = 1) -> tuple[float, float]:
    """(focused, global) rejection probabilities at non-centralities `lam_focused` and `lam` (module
    text); `tests` is the number of nested candidates the focused p-value is corrected for, `dof` the
    current model's, `added` the number of parameters the effect adds, which its own test switches off
    together (its degrees of freedom; one-sided only for one parameter). With the noise estimated on
    `noise_df` degrees of freedom the tests' statistics are F (t one-sided) rather than chi2 (normal)
    distributed: the same non-centrality is found less often, as the tests, which allow for the
    estimate's looseness, find it."""
    focused = math.nan
    at_global, at_focused = test_levels(alpha, tests)
    if nested and tests > 0:
        level = at_focused / tests
        if one_sided and added == 1:
            focused = _one_sided_sf(level, math.sqrt(lam_focused), noise_df)
        else:
            focused = _noncentral_sf(level, added, lam_focused, noise_df)
    glob = _noncentral_sf(at_global, dof, lam, noise_df) if dof > 0 else math.nan
    return focused, glob


def _noncentral_sf(level: float, df: int, lam: float, noise_df: float) -> float:
    """P(a test at `level` on `df` degrees of freedom rejects) at non-centrality `lam`: chi2, or F
    with a noise estimated on `noise_df`."""
    if not math.isfinite(noise_df):
        x = stats.chi2.isf(level, df)
        return float(stats.chi2.sf(x, df)) if lam <= 0 else float(stats.ncx2.sf(x, df, lam))
    x = stats.f.isf(level, df, noise_df)
    return float(stats.f.sf(x, df, noise_df)) if lam <= 0 else float(stats.ncf.sf(x, df, noise_df, lam))


def _one_sided_sf(level: float, shift: float, noise_df: float) -> float:
    """P(a one-sided test at `level` rejects) for a shift of `shift` standard errors: normal, or t with
    a noise estimated on `noise_df`."""
    if not math.isfinite(noise_df):
        return float(stats.norm.sf(stats.norm.isf(level) - shift))
    return float(stats.nct.sf(stats.t.isf(level, noise_df), noise_df, shift))


@dataclass
class Refit:
    """The world an effect is sized in where the truth is not known (`power_table`): the base parameters
    of a candidate calibrated to the observations `obs` (and `priors`) with its effect held at a value.
    Each calibration is kept, so the tables of several replicates factors, whose means are the same,
    calibrate once."""

    obs: pd.DataFrame
    priors: Priors | None = None
    kept: dict[tuple[str, tuple[tuple[str, float], ...]], dict[str, float]] = field(default_factory=dict)

    def base_at(self, name: str, candidate: Surrogate, held: Mapping[str, float],
                base: Surrogate) -> dict[str, float]:
        key = (name, tuple(sorted(held.items())))
        if key not in self.kept:
            self.kept[key] = calibrate(candidate, self.obs, self.priors, fixed=held).values
        return {p: self.kept[key][p] for p in base.parameters}


def power_table(base: Surrogate, candidates: Mapping[str, tuple[Surrogate, Mapping[str, float], bool]],
                obs: pd.DataFrame, theta: Mapping[str, float], alpha: float, dof: int,
                steps: int = STEPS, tested: Collection[str] | None = None,
                refit: Refit | None = None) -> pd.DataFrame:
    """Detection power over each candidate's range (`COLUMNS`, one row per value tried). `candidates`:
    name -> (its surrogate, its parameters' absent values, one-sided); a candidate whose surrogate adds
    no parameter is a switch, tried once. Each parameter is varied alone, the others absent. `tested`:
    the candidates whose likelihood-ratio test the verdict makes (`candidates.tested`; default every
    one that adds a parameter): the focused test's Bonferroni count, and no focused power for the others.

    The base parameters of the world an effect is sized in: `theta` (the truth, where it is known), or,
    given `refit` (`Refit`), at each value tried those of the candidate calibrated to the observations
    with its effect held there. Taking the base model's own calibration instead
    sizes the effect in a world the measurements rule out: where the effect is present, that calibration
    has absorbed it (a rolling friction pushed towards its range end), the effect on top of it cannot be
    absorbed again, and a fit within noise read as ruling out the very effect that was there."""
    names = [n for n, (sur, _, _) in candidates.items() if len(sur.parameters) > len(base.parameters)]
    focus = set(names if tested is None else tested)
    tests = len(focus)
    rows = []
    for name, (sur, absent, one_sided) in candidates.items():
        added = [p for p in sur.parameters if p not in base.parameters]
        trials = [(None, math.nan, math.nan)] if not added else [
            (p, float(v), absent[p]) for p in added for v in _values(sur.parameters[p], absent[p], steps)]
        for path, value, off in trials:
            here = dict(theta)
            if refit is not None:
                held = {**{p: absent[p] for p in added}, **({path: value} if path else {})}
                here.update(refit.base_at(name, sur, held, base))
            size = noncentrality(base, sur, obs, here, {path: value} if path else {}, absent)
            rows.append({"effect": name, "parameter": path or "", "value": value, "absent_at": off,
                         "shift_chi2": size.shift_chi2, "surrogate_noise": size.noise, "spread": size.spread,
                         "noncentrality": size.noncentrality, "noncentrality_at_least": size.noncentrality_at_least,
                         **powers(size, alpha, tests, dof, one_sided, bool(added) and name in focus,
                                  len(added))})
    return pd.DataFrame(rows, columns=COLUMNS)


def replicates_factor(frame: pd.DataFrame) -> pd.Series:
    """The `replicates_factor` column of a power or threshold table (1 where it has none)."""
    return frame["replicates_factor"] if "replicates_factor" in frame else pd.Series(1.0, index=frame.index)


def powers(size: Size, alpha: float, tests: int, dof: int, one_sided: bool, nested: bool,
           added: int = 1) -> dict[str, float]:
    """The detection probabilities of an effect of `size` (`detection_power`'s arguments): the focused and
    global tests' and the larger of the two (`power`) by the estimate, and that larger one at the lower
    bound of the size (`power_at_least`) and with the surfaces taken as exact (`power_face_value`)."""
    out = {}
    for key, lam, noise in (("power", size.noncentrality, size.noise),
                            ("power_at_least", size.noncentrality_at_least, size.noise),
                            ("power_face_value", size.shift_chi2, 0.0)):
        lam_f = lam**2 / (lam + max(noise, 0.0)) if lam > 0 else 0.0
        focused, glob = detection_power(lam_f, lam, alpha, tests, dof, one_sided, nested, size.noise_df, added)
        if key == "power":
            out.update(focused_power=focused, global_power=glob)
        out[key] = float(np.nanmax([focused, glob])) if np.isfinite([focused, glob]).any() else math.nan
    return out


def _values(rng: tuple[float, float], off: float, steps: int) -> list[float]:
    """`steps` values from the absent value to each end of the range it does not sit on."""
    low, high = rng
    out = []
    for end in (low, high):
        if not math.isclose(end, off, rel_tol=1e-9, abs_tol=1e-300):
            out += list(np.linspace(off, end, steps + 1)[1:])
    return sorted(out)


def thresholds(table: pd.DataFrame, level: float = LEVEL) -> pd.DataFrame:
    """Per effect, parameter and side of its absent value: the smallest change found with probability
    `level`, by the power's lower bound (`detectable_from`: what a fit within noise rules out) and by
    its estimate (`detectable_from_estimate`), each NaN when not within the range; and at the range's
    end the power (estimate, lower bound, and at face value: the surfaces taken as exact), lambda and
    tr(Q S); per `replicates_factor` where the table has one (`search.detection`). Columns: effect,
    parameter, side (below / above / switch), replicates_factor, absent_at, detectable_from,
    detectable_from_estimate, detectable_until and detectable_again (each also _estimate: where the power
    falls below `level` again before the range's end and where it comes back, `_falls_back`; NaN where
    it does not), end, power_at_end, power_at_least_at_end, power_face_value_at_end,
    shift_chi2_at_end, noncentrality_at_end, surrogate_noise_at_end."""
    table = table.assign(replicates_factor=replicates_factor(table))
    # Each effect's rows together, the measured replicates first.
    rows = [row for (name, path), by_factor in table.groupby(["effect", "parameter"], sort=False)
            for factor, part in by_factor.groupby("replicates_factor")
            for row in _sides(name, path, float(factor), part, level)]
    return pd.DataFrame(rows, columns=["effect", "parameter", "side", "replicates_factor", "absent_at",
                                       "detectable_from", "detectable_from_estimate", "detectable_until",
                                       "detectable_until_estimate", "detectable_again", "detectable_again_estimate",
                                       "end", "power_at_end",
                                       "power_at_least_at_end", "power_face_value_at_end", "shift_chi2_at_end",
                                       "noncentrality_at_end", "surrogate_noise_at_end"])


def _sides(name: str, path: str, factor: float, part: pd.DataFrame, level: float) -> list[dict[str, float]]:
    """The `thresholds` rows of one effect parameter at one replicates factor: one per side of its absent
    value (one for a switch)."""
    if not path:
        return [{"effect": name, "parameter": "", "side": "switch", "replicates_factor": factor, "absent_at": math.nan,
                 "detectable_from": math.nan, "detectable_from_estimate": math.nan, "detectable_until": math.nan,
                 "detectable_until_estimate": math.nan, "detectable_again": math.nan,
                 "detectable_again_estimate": math.nan, "end": math.nan,
                 **_end(part.iloc[0])}]
    off = float(part["absent_at"].iloc[0])
    rows = []
    for side, sel in (("below", part["value"] < off), ("above", part["value"] > off)):
        s = part[sel]
        if s.empty:
            continue
        s = s.assign(d=(s["value"] - off).abs()).sort_values("d")
        sign = -1.0 if side == "below" else 1.0
        rows.append({"effect": name, "parameter": path, "side": side, "replicates_factor": factor, "absent_at": off,
                     "detectable_from": off + sign * _crossing(s["d"], s["power_at_least"], level),
                     "detectable_from_estimate": off + sign * _crossing(s["d"], s["power"], level),
                     **{f"{key}{suffix}": off + sign * value for suffix, column in (("", "power_at_least"),
                                                                                 ("_estimate", "power"))
                        for key, value in zip(("detectable_until", "detectable_again"),
                                              _falls_back(s["d"], s[column], level), strict=True)},
                     "end": float(s["value"].iloc[-1]), **_end(s.iloc[-1])})
    return rows


def _falls_back(distance: pd.Series, power: pd.Series, level: float) -> tuple[float, float]:
    """The distance beyond the first crossing of `level` (`_crossing`) at which `power` falls below it
    again, and the one beyond that at which it reaches it once more (each NaN: not within the range).
    The base parameters absorb more of a large change where the surfaces bend, so the power need not
    grow with the change."""
    d, p = distance.to_numpy(dtype=float), power.to_numpy(dtype=float)
    hit = np.flatnonzero(p >= level)
    if not len(hit):
        return math.nan, math.nan
    below = np.flatnonzero(~(p[hit[0]:] >= level))
    if not len(below):
        return math.nan, math.nan
    j = int(hit[0] + below[0])
    again = np.flatnonzero(p[j:] >= level)
    return _between(d, p, j, level), (_between(d, p, int(j + again[0]), level) if len(again) else math.nan)


def _between(d: np.ndarray, p: np.ndarray, j: int, level: float) -> float:
    """Where `p` crosses `level` between points j - 1 and j, linear in its probit (at point j where that
    cannot be told: a value missing)."""
    if not (math.isfinite(p[j - 1]) and math.isfinite(p[j])) or p[j] == p[j - 1]:
        return float(d[j])
    z = stats.norm.ppf(np.clip([p[j - 1], p[j], level], 1e-9, 1 - 1e-9))
    return float(d[j - 1] + (z[2] - z[0]) / (z[1] - z[0]) * (d[j] - d[j - 1]))


def _crossing(distance: pd.Series, power: pd.Series, level: float) -> float:
    """The distance from the absent value at which `power` first reaches `level` (NaN: never), between
    the values tried linear in the probit of the power (about linear in the change)."""
    d, p = distance.to_numpy(dtype=float), power.to_numpy(dtype=float)
    hit = np.flatnonzero(p >= level)
    if not len(hit):
        return math.nan
    i = int(hit[0])
    return float(d[i]) if i == 0 else _between(d, p, i, level)


def _end(row: pd.Series) -> dict[str, float]:
    return {"power_at_end": float(row["power"]), "power_at_least_at_end": float(row["power_at_least"]),
            "power_face_value_at_end": float(row["power_face_value"]), "shift_chi2_at_end": float(row["shift_chi2"]),
            "noncentrality_at_end": float(row["noncentrality"]),
            "surrogate_noise_at_end": float(row["surrogate_noise"])}


def describe(rows: pd.DataFrame, level: float = LEVEL, deterministic: bool = False) -> list[str]:
    """One plain line per effect from `thresholds`: from where it is found with probability `level`
    (surely, by the lower bound; or by the estimate only), and whether the candidate's own runs are
    too few to size it (at face value its surfaces find it at the range's end, the estimate does not);
    and, where `rows` has replicates factors above 1, from where it would be found with more measurements.
    `deterministic`: the deck has no random element (`Experiment.deterministic`), so what stands in for
    the surfaces' seed noise is their error between their points, which more levels shrink and more
    seeds do not."""
    out = []
    factor = replicates_factor(rows)
    more = rows[factor > 1]
    for name, part in rows[factor == 1].groupby("effect", sort=False):
        words = []
        # Not found on either side of a two-sided effect (a shape measured apart): one clause, not two.
        both = _nowhere(part)
        if both:
            words.append(both)
            part = part.iloc[0:0]
        for _, r in part.iterrows():
            sign = "<=" if r["side"] == "below" else ">="
            at = _probability_at_end(r)
            until = (r.get("detectable_until", math.nan), r.get("detectable_again", math.nan))
            until_estimate = (r.get("detectable_until_estimate", math.nan),
                              r.get("detectable_again_estimate", math.nan))
            if not math.isfinite(r["power_at_end"]):
                words.append("cannot be sized: no test has degrees of freedom left (measure more conditions)")
            elif r["side"] == "switch":
                words.append(f"switched on, seen with probability {at}")
            elif math.isfinite(r["detectable_from"]):
                words.append(f"seen with probability {level:.0%} or more at {r['parameter']} "
                             f"{_span(sign, r['detectable_from'], until)} (by the estimate "
                             f"{_span(sign, r['detectable_from_estimate'], until_estimate)})")
            elif math.isfinite(r["detectable_from_estimate"]):
                words.append(f"seen with probability {level:.0%} or more at {r['parameter']} "
                             f"{_span(sign, r['detectable_from_estimate'], until_estimate)} by the estimate, not "
                             f"surely within the range (probability {at} at {r['end']:.3g})")
            else:
                words.append(f"not seen reliably {r['side']} {r['absent_at']:.3g} within the range (probability "
                             f"{at} at {r['end']:.3g})")
        # At face value its surfaces promise to find it, and only their seed noise says otherwise.
        noisy = part[(part["power_face_value_at_end"] >= level) & (part["power_at_end"] < level)]
        if len(noisy):
            worst = noisy.loc[(noisy["surrogate_noise_at_end"] - noisy["noncentrality_at_end"]).idxmax()]
            noise, remedy = (
                ("their error between the design points", "more levels (`levels` in [diagnosis]) would tell")
                if deterministic else ("their seed noise", "more candidate_seeds would tell"))
            words.append(f"its own runs are too few to size it: at face value its surfaces show it (probability "
                         f"{worst['power_face_value_at_end']:.2f} at {worst['end']:.3g}), but {noise} "
                         f"({worst['surrogate_noise_at_end']:.3g} of the {worst['shift_chi2_at_end']:.3g} they show, "
                         f"in chi2 units) may be much of it; {remedy}")
        words += _with_more(more[more["effect"] == name])
        out.append(f"- {name}: {'; '.join(words)}")
    return out


def _probability_at_end(r: pd.Series) -> str:
    """"0.02 to 0.04": the detection probability at a range's end, its lower bound to its estimate (one
    number where the two agree to the digits shown)."""
    low, high = f"{r['power_at_least_at_end']:.2f}", f"{r['power_at_end']:.2f}"
    return low if low == high else f"{low} to {high}"


def _nowhere(part: pd.DataFrame) -> str:
    """The clause for an effect with a side below and one above its absent value, found reliably on
    neither (by the lower bound or the estimate); empty otherwise."""
    sides = set(part["side"])
    lost = (~np.isfinite(part["detectable_from"].to_numpy(dtype=float))
            & ~np.isfinite(part["detectable_from_estimate"].to_numpy(dtype=float))
            & np.isfinite(part["power_at_end"].to_numpy(dtype=float)))
    if sides != {"below", "above"} or len(part) != 2 or not lost.all():
        return ""
    ends = "; ".join(f"{_probability_at_end(r)} at {r['end']:.3g}"
                     for _, r in part.sort_values("end").iterrows())
    return (f"not seen reliably on either side of {part['absent_at'].iloc[0]:.3g} within the range "
            f"(probability {ends})")


def _with_more(rows: pd.DataFrame) -> list[str]:
    """What more measurements per condition would find, by the estimate (the rows' detectable_from
    columns already hold the power level's crossings): a clause per side."""
    out = []
    # More replicates do not give a test the degrees of freedom it lacks: nothing to say there.
    rows = rows[np.isfinite(rows["power_at_end"].to_numpy(dtype=float))]
    sided = rows[rows["side"] != "switch"]
    if set(sided["side"]) == {"below", "above"} and not np.isfinite(
            sided["detectable_from_estimate"].to_numpy(dtype=float)).any():
        out.append(f"nor within the range even with {sided['replicates_factor'].max():g} x the measurements "
                   "per condition")
        rows = rows[rows["side"] == "switch"]
    for (_, side), part in rows.groupby(["parameter", "side"], sort=False):
        times = " / ".join(f"{k:g} x" for k in part["replicates_factor"])
        if side == "switch":
            out.append(f"with {times} the measurements per condition, probability "
                       f"{' / '.join(f'{v:.2f}' for v in part['power_at_end'])}")
            continue
        found = part["detectable_from_estimate"].to_numpy(dtype=float)
        if not np.isfinite(found).any():
            out.append(f"not within the range {side} {part['absent_at'].iloc[0]:.3g} even with "
                       f"{part['replicates_factor'].max():g} x the measurements per condition")
            continue
        sign = "<=" if side == "below" else ">="
        none = pd.Series(math.nan, index=part.index)
        until = zip(part.get("detectable_until_estimate", none), part.get("detectable_again_estimate", none),
                    strict=True)
        spans = [f"{k:g} x: {_span(sign, v, u) if math.isfinite(v) else 'not within the range'}"
                 for k, v, u in zip(part["replicates_factor"], found, until, strict=True)]
        # A two-sided effect gives a clause per side: say which.
        where = f" {side} {part['absent_at'].iloc[0]:.3g}" if set(sided["side"]) == {"below", "above"} else ""
        out.append(f"with more measurements per condition (estimate){where}, {'; '.join(spans)}")
    return out


def _span(sign: str, start: float, until: tuple[float, float]) -> str:
    """">= 0.226"; "from 0.226 to 0.36 only" where the power falls back before the range's end
    (`_falls_back`); "... and again from 0.45" where it comes back."""
    end, again = until
    if not math.isfinite(end):
        return f"{sign} {start:.3g}"
    return f"from {start:.3g} to {end:.3g}" + (f", and again from {again:.3g}" if math.isfinite(again) else " only")
