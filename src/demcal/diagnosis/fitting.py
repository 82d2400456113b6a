"""Calibration of a model version on its surrogate, jointly over every measured condition.

The parameters are shared by all conditions; the conditions vary. The misfit of a parameter set is

    chi2 = sum over measured conditions c of z_c' R_c^-1 z_c,
    z_cr = (f(theta, c, r) - m_cr) / sqrt(s_cr^2 + e_cr(theta)^2)

with m and s the measured mean and its standard error (measurement noise, over replicates), f, e
the surrogate's prediction and its standard error (simulation noise, over seeds), and R_c the
correlation of the responses' noise at condition c (the responses of one heap share its randomness;
both noises are heap-to-heap scatter, so the seeds' correlation stands for both). A parameter
measured apart (mean mu, standard error s; `Priors`) adds ((theta - mu) / s)^2. `calibrate`
maximises the likelihood inside the parameter ranges (grid, then bounded quasi-Newton). A measured
standard error comes from a few replicates, so each condition's term of the likelihood is the
multivariate Student t of its noise estimate's degrees of freedom, (df + size) log(1 + q_c / df) for
q_c = z_c' R_c^-1 z_c and its normalising constant, which is q_c for a known noise: one condition
whose replicates happen to agree cannot carry a fit or a naming alone. `held_out` calibrates
without one whole level of a condition variable and predicts that level. Pure.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd
from scipy import optimize, special, stats

from demcal.diagnosis.misfit import holm, normal_scores, pooled_variance_of_mean, sample_df, welch_df
from demcal.diagnosis.surrogate import Surrogate, basis
from demcal.errors import DemcalError

MEAS = ("meas_mean", "meas_se")
# Parameters measured apart from the experiment (a segment's thickness on the samples): path -> (mean,
# standard error), SI.
Priors = Mapping[str, tuple[float, float]]
# Points per parameter of the starting grid of a calibration, for 1, 2, 3 or more parameters.
GRID = (41, 21, 11, 7)


@dataclass(frozen=True)
class Calibration:
    """The best parameters of a model version and its misfit there."""

    values: dict[str, float]       # parameter path -> value (SI)
    chi2: float                    # the residuals' z as normal deviates (`_Terms.normal_z`), decorrelated
    n: int                         # residuals (measured conditions x responses)
    k: int                         # calibrated parameters
    residuals: pd.DataFrame        # conditions, response, sim_mean, sim_se, meas_mean, meas_se, difference, z_score
    neg2_log_lik: float = math.nan  # Student-t deviance + sum of log residual variances (up to a constant)
    # Terms of parameters measured apart (`Priors`) in chi2: each one degree of freedom more, but not a
    # residual, so AICc's sample size stays that of every model of the same measurements.
    measured: int = 0

    @property
    def dof(self) -> int:
        return self.n + self.measured - self.k

    @property
    def p_value(self) -> float:
        return float(stats.chi2.sf(self.chi2, self.dof)) if self.dof > 0 else math.nan

    @property
    def aicc(self) -> float:
        """Akaike's criterion with the small-sample correction, from the -2 log likelihood (module
        text; up to a constant shared by every model of the same measurements). Infinite when
        n - k - 1 <= 0: too few residuals to judge."""
        n, k = self.n, self.k
        return self.neg2_log_lik + 2 * k + 2 * k * (k + 1) / (n - k - 1) if n - k - 1 > 0 else math.inf


def row_keys(obs: pd.DataFrame, surrogate: Surrogate) -> list[tuple[float, ...]]:
    """The condition of each row of `obs`: its values of the surrogate's condition columns."""
    cols = [obs[c].to_numpy(dtype=float) for c in surrogate.conditions]
    return [tuple(float(col[i]) for col in cols) for i in range(len(obs))]


def check_covered(obs: pd.DataFrame, surrogate: Surrogate, model: str) -> None:
    """Refuse measurements at a condition and response the surrogate of `model` has no surface for,
    naming them and what the simulations hold."""
    for key, response in zip(row_keys(obs, surrogate), obs["response"], strict=True):
        if not surrogate.has(key, response):
            at = ", ".join(f"{c} = {v:.12g}" for c, v in zip(surrogate.conditions, key, strict=True)) or "the study"
            simulated = "; ".join(", ".join(f"{c} = {v:.12g}" for c, v in zip(surrogate.conditions, k, strict=True))
                                  for k in surrogate.condition_keys() if surrogate.has(k, response))
            raise DemcalError(f"model {model}: no simulations of {response} at {at} (simulated at: "
                              f"{simulated or 'none'}); measure at the simulated conditions, or run the study's "
                              "designs at this one (a level of its condition series; a recorded simulations "
                              "table holds only the levels it was recorded at)")


def noise_df(obs: pd.DataFrame, fits: Sequence[Any]) -> tuple[np.ndarray, np.ndarray]:
    """The degrees of freedom of each row's noise estimates: n - 1 of its replicates (a measurement
    whose sd is given without its n, or lent by the simulation, `noise_lent`, counts as known: inf), and the
    seeds' pooled df of its surface (`fits`, one per row)."""
    n = obs["meas_n"].to_numpy(dtype=float) if "meas_n" in obs else np.full(len(obs), np.inf)
    lent = obs["noise_lent"].to_numpy(dtype=bool) if "noise_lent" in obs else np.zeros(len(obs), dtype=bool)
    return (np.where(lent, np.inf, sample_df(n)),
            np.array([f.noise_df if f.noise_df > 0 else np.inf for f in fits], dtype=float))


class _Terms:
    """The residual terms of a set of observations under one surrogate, vectorised over rows, and the
    terms of the parameters measured apart (`priors`)."""

    def __init__(self, surrogate: Surrogate, obs: pd.DataFrame, priors: Priors | None = None):
        self.surrogate = surrogate
        names = list(surrogate.parameters)
        known = {p: v for p, v in (priors or {}).items() if p in surrogate.parameters}
        self.prior_idx = np.array([names.index(p) for p in known], dtype=int)
        self.prior_mean = np.array([v[0] for v in known.values()], dtype=float)
        self.prior_se = np.array([v[1] for v in known.values()], dtype=float)
        self.fits = [surrogate.fits[(k, r)] for k, r in zip(row_keys(obs, surrogate), obs["response"], strict=True)]
        self.measured = obs["meas_mean"].to_numpy(dtype=float)
        self.meas_var = obs["meas_se"].to_numpy(dtype=float) ** 2
        self.meas_df, self.sim_df = noise_df(obs, self.fits)
        self.responses = list(obs["response"])
        # The rows of each measured condition and the inverse correlation of their responses' noise.
        keys = row_keys(obs, surrogate)
        responses = list(obs["response"])
        self.blocks = []
        for key in dict.fromkeys(keys):
            idx = np.array([i for i, k in enumerate(keys) if k == key])
            corr = surrogate.noise_correlation(key, [responses[i] for i in idx])
            self.blocks.append((idx, np.linalg.inv(corr)))
        # The simulation noise at the centre of the ranges stands for it everywhere in the likelihood's
        # degrees of freedom: held fixed, they keep the likelihood one function of the parameters.
        centre = np.array([(lo + hi) / 2.0 for lo, hi in surrogate.parameters.values()], dtype=float)
        self.centre_var = self(centre)[1]
        self.block_df = self.likelihood_df(self.meas_var)

    def block_matrix(self, block: Callable[[np.ndarray, np.ndarray], np.ndarray]) -> np.ndarray:
        """A rows x rows matrix holding `block(idx, inv)` on each condition's rows (`inv`: the inverse
        noise correlation of its responses), zero between conditions."""
        out = np.zeros((len(self.measured), len(self.measured)))
        for idx, inv in self.blocks:
            out[np.ix_(idx, idx)] = block(idx, inv)
        return out

    def block_quadratic(self, z: np.ndarray) -> np.ndarray:
        """z_c' R_c^-1 z_c of each condition c, for z over the rows (or ... x rows): ... x conditions."""
        z = np.asarray(z, dtype=float)
        return np.stack([np.einsum("...i,ij,...j->...", z[..., idx], inv, z[..., idx]) for idx, inv in self.blocks],
                        axis=-1)

    def quadratic(self, z: np.ndarray) -> np.ndarray | float:
        """sum over conditions of z_c' R_c^-1 z_c, for z over the rows (or m x rows)."""
        out = self.block_quadratic(z).sum(axis=-1)
        return out if out.ndim else float(out)

    def welch_df(self, meas_var: np.ndarray, sim_var: np.ndarray) -> np.ndarray:
        """`welch_df` of each row's residual noise: the measured variance `meas_var` plus the simulated
        `sim_var`, on the rows' degrees of freedom."""
        pooled = pooled_variance_of_mean(meas_var, self.meas_df, self.responses)
        return welch_df(pooled, self.meas_df, sim_var, self.sim_df)

    def likelihood_df(self, meas_var: np.ndarray, sim_scale: np.ndarray | float = 1.0) -> np.ndarray:
        """The degrees of freedom of each condition's noise estimate (... x conditions; inf: known):
        the fewest of its rows' `welch_df`, for measurement variances `meas_var` (... x rows) and the
        simulation noise at the ranges' centre, times `sim_scale` (... x rows: a drawn set's own)."""
        dof = self.welch_df(meas_var, self.centre_var * sim_scale)
        return np.stack([dof[..., idx].min(axis=-1) for idx, _ in self.blocks], axis=-1)

    @staticmethod
    def t_deviance(q: np.ndarray, dof: np.ndarray, size: np.ndarray) -> np.ndarray:
        """-2 log likelihood (up to the scale's log determinant and size log 2 pi) of conditions whose
        quadratic forms are `q`, their noise estimated on `dof` degrees of freedom over `size` responses:
        the multivariate Student t, (dof + size) log(1 + q / dof) and its normalising constant, which is
        q for a known noise. A few replicates estimate a noise so loosely that one condition whose heaps
        happen to agree would otherwise carry a fit, or a naming, alone. The constant depends on dof,
        and two model versions' surfaces give two dof: without it their -2 log likelihoods, and so
        their AICc, were off by 0.71 from each other per condition of four responses at dof 3 against 12."""
        finite = np.isfinite(dof)
        safe = np.where(finite, dof, 1.0)
        log_norm = special.gammaln((safe + size) / 2) - special.gammaln(safe / 2) - size / 2 * np.log(safe * np.pi)
        const = -2.0 * log_norm - size * np.log(2 * np.pi)
        return np.where(finite, (safe + size) * np.log1p(q / safe) + const, q)

    def deviance(self, z: np.ndarray, dof: np.ndarray | None = None) -> np.ndarray:
        """The Student-t -2 log likelihood of residuals z (... x rows) summed over conditions, less the
        log determinant of their scale."""
        sizes = np.array([len(idx) for idx, _ in self.blocks])
        return self.t_deviance(self.block_quadratic(z), self.block_df if dof is None else dof, sizes).sum(axis=-1)

    def __call__(self, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Predicted means and their variances (simulation noise) at parameter `values` (SI): one
        point (p,) gives arrays over the rows; m points (m, p) give (m, rows) arrays."""
        values = np.asarray(values, dtype=float)
        single = values.ndim == 1
        pts = np.atleast_2d(values)
        coded = self.surrogate.coded(pts) if self.surrogate.parameters else np.zeros((len(pts), 0))
        bases = {d: basis(coded, d) for d in {f.degree for f in self.fits}}
        mean = np.empty((len(pts), len(self.fits)))
        var = np.empty_like(mean)
        for j, f in enumerate(self.fits):
            x = bases[f.degree][:, : len(f.coef)]
            mean[:, j] = x @ f.coef
            var[:, j] = np.einsum("ij,jk,ik->i", x, f.cov_unscaled, x) * f.noise_var
        var = np.maximum(var, 0.0)
        return (mean[0], var[0]) if single else (mean, var)

    def normal_z(self, z: np.ndarray, sim_var: np.ndarray) -> np.ndarray:
        """The residual z-scores as standard normal ones: z over an estimated noise is Student-t
        distributed with the Welch-Satterthwaite degrees of freedom of the two noise estimates (a few
        replicates make heavy tails), and is mapped to the normal quantile of the same probability."""
        return normal_scores(z, self.welch_df(self.meas_var, sim_var))

    def prior(self, values: np.ndarray) -> np.ndarray | float:
        """The measured parameters' share of chi2: sum of ((value - measured) / its se)^2."""
        values = np.asarray(values, dtype=float)
        out = np.sum(((values[..., self.prior_idx] - self.prior_mean) / self.prior_se) ** 2, axis=-1)
        return out if np.ndim(out) else float(out)

    def misfit(self, values: np.ndarray) -> tuple[np.ndarray | float, np.ndarray | float]:
        """chi2 and -2 log likelihood (Student t, `deviance`; up to a constant) at `values` (one point
        or m points), the measured parameters' terms included."""
        mean, var = self(values)
        total = self.meas_var + var
        z = (mean - self.measured) / np.sqrt(total)
        prior = self.prior(values)
        chi2 = self.quadratic(z) + prior
        nll = self.deviance(z) + np.sum(np.log(total), axis=-1) + prior
        return (float(chi2), float(nll)) if np.ndim(chi2) == 0 else (chi2, nll)


def predictor(surrogate: Surrogate, obs: pd.DataFrame) -> Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]:
    """A function of parameter values (SI, in the order of `surrogate.parameters`; one point or m x p)
    giving the surrogate's means and their variances (simulation noise) for every row of `obs` (its
    conditions and response). Built once, it serves many points."""
    return _Terms(surrogate, obs)


def misfit_weights(surrogate: Surrogate, obs: pd.DataFrame, values: Sequence[float],
                   unbiased: bool = False) -> np.ndarray:
    """The matrix M with chi2 = d' M d for differences d (simulated - measured) over the rows of `obs`
    at parameter `values`: the inverse noise correlation of each condition's responses, scaled by each
    residual's noise (measured and simulated). `unbiased`: each measured variance estimated on df
    degrees of freedom is taken df / (df - 2) times larger, so that M is about right on average rather
    than inflated where the replicates happen to agree (E[1 / s^2] = df / (df - 2) / sigma^2; held at
    df = 3 for fewer)."""
    terms = _Terms(surrogate, obs)
    _, var = terms(np.asarray(values, dtype=float))
    meas_var = terms.meas_var
    if unbiased:
        df = np.maximum(terms.meas_df, 3.0)
        finite = np.isfinite(df)
        meas_var = meas_var.copy()
        meas_var[finite] *= df[finite] / (df[finite] - 2.0)
    scale = 1.0 / np.sqrt(meas_var + var)
    return terms.block_matrix(lambda idx, inv: inv * np.outer(scale[idx], scale[idx]))


def pooled_noise_df(surrogate: Surrogate, obs: pd.DataFrame, share: np.ndarray) -> float:
    """The Satterthwaite degrees of freedom of the noise estimates of the measured conditions, each
    weighted by its rows' share of a shift's size (`share`, per row of `obs`; negative shares count as
    none): a shift seen in one condition is judged on that condition's few replicates, one spread over
    several on all of theirs. inf when every weighted condition's noise is known."""
    terms = _Terms(surrogate, obs)
    weight = np.array([max(0.0, float(np.sum(share[idx]))) for idx, _ in terms.blocks])
    finite = np.isfinite(terms.block_df) & (weight > 0)
    if not finite.any():
        return math.inf
    # A condition whose noise is known adds weight but no uncertainty.
    return float(weight.sum() ** 2 / np.sum(weight[finite] ** 2 / terms.block_df[finite]))


def calibrate(surrogate: Surrogate, obs: pd.DataFrame, priors: Priors | None = None,
              fixed: Mapping[str, float] | None = None) -> Calibration:
    """The parameters inside their ranges that maximise the likelihood of the observations `obs`
    (rows: the surrogate's condition columns, response, meas_mean, meas_se, optionally meas_n): the
    Student-t deviance of the residuals (module text) plus the log of each residual's variance, which
    keeps a model from buying a small chi2 with an uncertain surrogate.
    `priors`: parameters measured apart (path -> mean, standard error; SI), each one observation more
    of its parameter: a term of chi2 and a degree of freedom. `fixed`: parameters held at a value
    (the others fitted around it; they still count in `k`)."""
    names = list(surrogate.parameters)
    held = dict(fixed or {})
    lo = np.array([held.get(n, surrogate.parameters[n][0]) for n in names], dtype=float)
    hi = np.array([held.get(n, surrogate.parameters[n][1]) for n in names], dtype=float)
    terms = _Terms(surrogate, obs, priors)

    def objective(u: np.ndarray) -> float:
        return terms.misfit(lo + (u + 1.0) / 2.0 * (hi - lo))[1]

    best_u = np.zeros(len(names))
    if names:
        # A coarse grid finds the basin (the surfaces are quadratic, a grid point lies near the best),
        # one bounded quasi-Newton run polishes it.
        axis = np.linspace(-1.0, 1.0, GRID[min(len(names), len(GRID)) - 1])
        grid = np.array(list(itertools.product(*([axis] * len(names)))))
        start = grid[int(np.argmin(terms.misfit(lo + (grid + 1.0) / 2.0 * (hi - lo))[1]))]
        best = optimize.minimize(objective, start, method="L-BFGS-B", bounds=[(-1.0, 1.0)] * len(names))
        best_u = np.clip(best.x, -1.0, 1.0) if best.fun <= objective(start) else start
    values = lo + (best_u + 1.0) / 2.0 * (hi - lo)
    mean, var = terms(values)
    res = obs[[c for c in obs.columns if c in (*surrogate.conditions, "response", *MEAS, "meas_sd", "meas_n")]].copy()
    res["sim_mean"], res["sim_se"] = mean, np.sqrt(var)
    res["difference"] = mean - terms.measured
    res["z_score"] = res["difference"] / np.sqrt(terms.meas_var + var)
    # The misfit test's z: the same, as a normal deviate given how few replicates estimate the noise.
    res["z_normal"] = terms.normal_z(res["z_score"].to_numpy(dtype=float), var)
    _, nll = terms.misfit(values)
    fitted = dict(zip(names, map(float, values), strict=True))
    prior_chi2, measured = measured_chi2(fitted, priors)
    return Calibration(values=fitted,
                       chi2=float(terms.quadratic(res["z_normal"].to_numpy(dtype=float))) + prior_chi2,
                       n=len(obs), k=len(names), measured=measured,
                       residuals=res,
                       neg2_log_lik=nll)


# The coverage of a profile-likelihood interval: that of +- one standard error of a normal estimate.
PROFILE_LEVEL = float(stats.norm.cdf(1.0) - stats.norm.cdf(-1.0))


def profile_rise(level: float, dof: float) -> float:
    """The rise of -2 log likelihood that bounds an interval of coverage `level` when the measured
    standard errors are estimated on `dof` degrees of freedom: the squared t quantile (an F(1, dof)
    quantile) times (dof + 1) / dof, the Student-t deviance's extra curvature at its minimum
    (`_Terms.t_deviance`); chi2_1's quantile (1 at 68.3 %) for a known noise. Checked by simulation
    (`tests/test_parameter_intervals.py`)."""
    if not math.isfinite(dof):
        return float(stats.chi2.ppf(level, 1))
    return float(stats.f.ppf(level, 1, dof) * (dof + 1.0) / dof)


def profile_intervals(surrogate: Surrogate, obs: pd.DataFrame, values: Mapping[str, float],
                      priors: Priors | None = None, level: float = PROFILE_LEVEL) -> dict[str, tuple[float, float]]:
    """The profile-likelihood interval of each calibrated parameter (path -> (low, high), SI): the
    values at which -2 log likelihood (`calibrate`'s, the others re-optimised) has risen over its
    minimum at `values` by `profile_rise`, on the degrees of freedom of the conditions' noise
    estimates: a few replicates widen it as a t quantile does. A bound that the likelihood does not
    reach inside the parameter's range is the range's end: the measurements do not bound it there. Pure."""
    names = list(surrogate.parameters)
    lo = np.array([surrogate.parameters[n][0] for n in names])
    hi = np.array([surrogate.parameters[n][1] for n in names])
    terms = _Terms(surrogate, obs, priors)
    best = np.array([values[n] for n in names], dtype=float)
    floor = float(terms.misfit(best)[1])
    total = terms.meas_var + terms(best)[1]
    out = {}
    for i, name in enumerate(names):
        others = [j for j in range(len(names)) if j != i]
        step = np.zeros(len(names))
        step[i] = 1e-3 * (hi[i] - lo[i])
        slope = (terms(best + step)[0] - terms(best - step)[0]) / (2.0 * step[i])
        # The conditions' degrees of freedom, averaged (as 1 / df) by their share of the parameter's
        # information: each condition's weight in the fit is its own estimated variance, so the
        # estimate's tails are those of one condition's t, not of the pooled ones.
        share = slope**2 / total
        weight = np.array([float(np.sum(share[idx])) for idx, _ in terms.blocks])
        inverse = float(np.sum(weight / terms.block_df) / weight.sum()) if weight.sum() > 0 else 0.0
        rise = profile_rise(level, 1.0 / inverse if inverse > 0 else math.inf)

        def profile(v: float, i: int = i, others: list[int] = others, rise: float = rise) -> float:
            point = best.copy()
            point[i] = v
            if others:
                def inner(u: np.ndarray) -> float:
                    point[others] = u
                    return float(terms.misfit(point)[1])
                fit = optimize.minimize(inner, best[others], method="L-BFGS-B",
                                        bounds=list(zip(lo[others], hi[others], strict=True)))
                point[others] = fit.x
            return float(terms.misfit(point)[1]) - floor - rise

        bounds = []
        for end in (lo[i], hi[i]):
            if end == best[i] or profile(end) <= 0:
                bounds.append(float(end))
            else:
                bounds.append(float(optimize.brentq(profile, best[i], end, xtol=1e-6 * (hi[i] - lo[i]))))
        out[name] = (bounds[0], bounds[1])
    return out


# Draws of the likelihood-ratio test's null distribution (`likelihood_ratio_test`), the points of the
# grid it starts its calibrations on (about, spread over the calibrated parameters), and the rounds that
# refine each grid's best point (`LR_ROUNDS` halvings of a step from one grid spacing).
LR_DRAWS = 500
LR_GRID = 2000
LR_ROUNDS = 8
LR_BATCH, LR_EXCEED = 50, 10


def _levels(surrogate: Surrogate) -> int:
    """Levels per parameter of the likelihood-ratio test's grid: about `LR_GRID` points in all."""
    return max(5, min(101, int(LR_GRID ** (1.0 / max(1, len(surrogate.parameters))))))


def _grids(surrogate: Surrogate, fixed: Mapping[str, float]) -> dict[str, np.ndarray]:
    """The likelihood-ratio test's two starting grids of parameter values (SI; m x parameters): `alt`,
    regular over the ranges (`_levels` per parameter) with each fixed value among its parameter's
    levels, and `null`, its slice at the fixed values."""
    levels = _levels(surrogate)
    axes = []
    for name, (low, high) in surrogate.parameters.items():
        axis = np.linspace(low, high, levels)
        axes.append(np.union1d(axis, [fixed[name]]) if name in fixed else axis)
    alt = np.array(list(itertools.product(*axes)), dtype=float).reshape(-1, len(surrogate.parameters))
    null = np.ones(len(alt), dtype=bool)
    for i, name in enumerate(surrogate.parameters):
        if name in fixed:
            null &= alt[:, i] == fixed[name]
    return {"null": alt[null], "alt": alt}


def likelihood_ratio_test(surrogate: Surrogate, obs: pd.DataFrame, fixed: Mapping[str, float],
                          priors: Priors | None = None, draws: int = LR_DRAWS, seed: int = 0) -> tuple[float, float]:
    """The drop of -2 log likelihood from holding the parameters `fixed` (an effect switched off, on
    the effect's own surrogate) to calibrating them too, on the observations `obs`, and its p-value.

    The drop's distribution without the effect is drawn, not taken from chi2 tables: the surfaces are
    fitted on noisy runs, and an effect whose surfaces carry their own seed noise fits some of the
    gap between the current model's surfaces and the truth (the off-value and the slope of one fitted
    polynomial are estimated together), more so at an end of a range (cohesion at 0) where chi2 on 1
    dof, or half of it, is no longer the law. Each draw is a measurement set drawn about the
    effect-free fit (its measurement noise and the responses' correlation) judged by surfaces drawn
    from their fits' uncertainty (coefficients ~ N(fit, (X'X)^-1 sigma^2)), the fit of both being the
    surfaces refitted at the null's optimum on their runs and the measurements; the p-value is the share
    of draws whose drop reaches the observed one, (1 + count) / (1 + draws). Observed and drawn drops
    are calibrated alike, all sets at once: the best point of a grid (`_grids`; the null's is the
    alternative's slice at the fixed values) refined by a pattern search over the free parameters
    (`LR_ROUNDS` rounds of a 3^k stencil, the step halving from one grid spacing), the alternative
    started from the better of its own grid's best and the null's optimum, so the drop is never
    negative. Both likelihoods are the Student t of `calibrate`, and each drawn set also redraws its
    measured variances from their replicates' degrees of freedom, as the lab's were estimated, and its
    surfaces' seed variance from the seeds' degrees of freedom.
    Seeded: the same inputs give the same p-value."""
    fixed = {p: float(v) for p, v in fixed.items() if p in surrogate.parameters}
    terms = _Terms(surrogate, obs, priors)
    names = list(surrogate.parameters)
    low = np.array([surrogate.parameters[n][0] for n in names], dtype=float)
    high = np.array([surrogate.parameters[n][1] for n in names], dtype=float)
    step = (high - low) / (_levels(surrogate) - 1)
    free = {"null": np.array([n not in fixed for n in names]), "alt": np.ones(len(names), dtype=bool)}

    def surfaces(points: np.ndarray) -> tuple[list[np.ndarray], np.ndarray, np.ndarray]:
        """At points (sets or 1, m, parameters): each row's basis (.., m, terms), the simulation
        variances (.., m, rows) and the measured parameters' terms (.., m)."""
        flat = points.reshape(-1, len(names))
        coded = surrogate.coded(flat)
        xs = [basis(coded, f.degree)[:, : len(f.coef)].reshape(*points.shape[:2], -1) for f in terms.fits]
        return xs, terms(flat)[1].reshape(*points.shape[:2], -1), np.asarray(terms.prior(points), dtype=float)

    def nll(at: tuple[list[np.ndarray], np.ndarray, np.ndarray], coefs: list[np.ndarray], measured: np.ndarray,
            meas_var: np.ndarray, sim_scale: np.ndarray) -> np.ndarray:
        """-2 log likelihood per measurement set and point (sets x m) of `surfaces` `at`, each set with
        its coefficients (per row: sets x terms), measured means and variances (sets x rows), and the
        factor on its surfaces' seed variance (sets x rows)."""
        xs, sim_var, prior = at
        means = np.concatenate([x @ c[:, :, None] for c, x in zip(coefs, xs, strict=True)], axis=-1)
        total = meas_var[:, None, :] + sim_var * sim_scale[:, None, :]
        z = (means - measured[:, None, :]) / np.sqrt(total)
        dof = terms.likelihood_df(meas_var, sim_scale)[:, None, :]
        return terms.deviance(z, dof) + np.sum(np.log(total), axis=-1) + prior

    grids = {k: g[None] for k, g in _grids(surrogate, fixed).items()}
    on_grid = {k: surfaces(g) for k, g in grids.items()}

    def refine(kind: str, points: np.ndarray, values: np.ndarray, *data: Any) -> tuple[np.ndarray, np.ndarray]:
        """The pattern search from each set's `points` (sets x parameters) of -2 log L `values`."""
        if not free[kind].any():
            return points, values
        stencil = np.array(list(itertools.product(*[(-1.0, 0.0, 1.0) if f else (0.0,) for f in free[kind]])))
        h = step.copy()
        rows = np.arange(len(points))
        for _ in range(LR_ROUNDS):
            moved = points[:, None, :] + stencil[None] * h
            # A move lands inside the ranges, where the surfaces were fitted; a coordinate at an off value
            # outside its range (a level of the alternative's grid, `_grids`) stays there only unmoved.
            moved = np.where(stencil[None] != 0, np.clip(moved, low, high), moved)
            vals = nll(surfaces(moved), *data)
            best = np.argmin(vals, axis=1)
            points, values = moved[rows, best], vals[rows, best]
            h = h / 2.0
        return points, values

    def optima(*data: Any) -> tuple[np.ndarray, np.ndarray]:
        """Each set's refined null optimum (sets x parameters) and its drop (sets)."""
        out = {}
        for kind in ("null", "alt"):
            vals = nll(on_grid[kind], *data)
            best = np.argmin(vals, axis=1)
            start, start_val = grids[kind][0][best], vals[np.arange(len(best)), best]
            if kind == "alt":
                better = out["null"][1] < start_val
                start = np.where(better[:, None], out["null"][0], start)
                start_val = np.where(better, out["null"][1], start_val)
            out[kind] = refine(kind, start, start_val, *data)
        return out["null"][0], out["null"][1] - out["alt"][1]

    fitted = [f.coef[None] for f in terms.fits]
    null_best, observed_drop = optima(fitted, terms.measured[None], terms.meas_var[None],
                                      np.ones((1, len(terms.fits))))
    observed = float(observed_drop[0])
    if not math.isfinite(observed):
        # A surface without a seed-noise estimate (`Surrogate.has`) weighs no residual: no test.
        return observed, math.nan
    sd = np.sqrt(terms.meas_var)
    meas_cov = terms.block_matrix(lambda idx, inv: np.linalg.inv(inv) * np.outer(sd[idx], sd[idx]))
    coef_covs = [f.cov_unscaled * f.noise_var for f in terms.fits]
    # The effect-free truth of the draws: the surfaces refitted at the null's optimum on their runs and
    # the measurements together (one generalised least-squares step), the null fit of the model the
    # draws come from. The runs' fit alone is not: a surface's error at the off value and its error in
    # the effect's direction correlate, so surfaces that make the observed drop large handed that error
    # to every draw as truth, and the drawn drops came out too small (surfaces twice as uncertain as the
    # measurements: 15.9 % of 1500 right models rejected at 0.1, refitted 10.7 %; docs/diagnosis.md).
    x0 = [basis(surrogate.coded(null_best), f.degree)[0, : len(f.coef)] for f in terms.fits]
    mean0, sim0 = terms(null_best[0])
    gain = np.linalg.pinv(meas_cov + np.diag(sim0)) @ (terms.measured - mean0)
    truth_coefs = [f.coef + cov @ x * g for f, cov, x, g in zip(terms.fits, coef_covs, x0, gain, strict=True)]
    truth = mean0 + sim0 * gain
    rng = np.random.default_rng(seed)
    meas_root = _sqrt_psd(meas_cov)
    coef_roots = [_sqrt_psd(cov) for cov in coef_covs]
    count = done = 0
    # Draws in batches until LR_EXCEED of them reach the observed drop (its p-value is then clearly
    # large; Besag & Clifford 1991, Biometrika 78:301) or all are drawn.
    while done < draws and count < LR_EXCEED:
        n = min(LR_BATCH, draws - done)
        measured = truth + rng.standard_normal((n, len(truth))) @ meas_root.T
        # Each set's variances are estimated on its replicates as the lab's were (s^2 ~ sigma^2
        # chi2_df / df), so the draws carry the noise estimate's looseness that the t likelihood allows for.
        meas_var = terms.meas_var * _variance_factors(rng, terms.meas_df, n)
        coefs = [c + rng.standard_normal((n, len(c))) @ root.T for c, root in zip(truth_coefs, coef_roots, strict=True)]
        # The surfaces' seed variance is an estimate too, independent of their coefficients' error (the
        # residual and the fit of a least-squares problem): each set's likelihood takes its own, s^2 ~
        # sigma^2 chi2_df / df, while its surfaces scatter with the fitted sigma^2. Two responses of one
        # condition share runs, so their estimates correlate (by rho^2); drawn apart here. The likelihood's
        # degrees of freedom (`_Terms.likelihood_df`) weigh the set's own seed variance too.
        sim_scale = _variance_factors(rng, terms.sim_df, n)
        count += int(np.sum(optima(coefs, measured, meas_var, sim_scale)[1] >= observed - 1e-9))
        done += n
    return observed, (count / done if count >= LR_EXCEED else (1 + count) / (1 + done))


def _variance_factors(rng: np.random.Generator, df: np.ndarray, n: int) -> np.ndarray:
    """n draws (n x rows) of s^2 / sigma^2 ~ chi2_df / df for variance estimates on `df` degrees of
    freedom per row; 1 where a variance is known (df inf)."""
    out = np.ones((n, len(df)))
    finite = np.isfinite(df)
    out[:, finite] = rng.chisquare(np.broadcast_to(df[finite], (n, int(finite.sum())))) / df[finite]
    return out


def _sqrt_psd(cov: np.ndarray) -> np.ndarray:
    """The symmetric square root S (S S' = S^2 = cov) of a covariance that may be singular. It is unique,
    unlike V sqrt(W) from the eigenvectors, whose signs (and bases of repeated eigenvalues) differ
    between LAPACK builds and CPUs: the seeded draws, and so the drawn p-values, are then the same on
    every machine (measured: with V sqrt(W), one of 20 realisations of a scenario changed its verdict
    between two OpenBLAS kernels of one machine)."""
    w, v = np.linalg.eigh(np.nan_to_num(cov))
    return (v * np.sqrt(np.clip(w, 0.0, None))) @ v.T


def measured_chi2(values: Mapping[str, float], priors: Priors | None) -> tuple[float, int]:
    """The share of chi2 of the parameters measured apart at parameter `values` (SI), and how many of
    them `values` has: sum of ((value - mean) / se)^2 over those."""
    terms = [((values[p] - mean) / se) ** 2 for p, (mean, se) in (priors or {}).items() if p in values]
    return float(sum(terms)), len(terms)


# A calibrated value within this share of its range's span from an end sits at that end.
EDGE = 0.005


def at_range_ends(values: Mapping[str, float], ranges: Mapping[str, tuple[float, float]]) -> list[dict[str, Any]]:
    """The calibrated parameters that sit at an end of the range they were calibrated over: path,
    value, low, high and which end ("lower" or "upper"). The measurements pull such a parameter
    further than its range allows."""
    out = []
    for path, value in values.items():
        if path not in ranges:
            continue
        low, high = ranges[path]
        span = high - low
        end = "lower" if value - low <= EDGE * span else "upper" if high - value <= EDGE * span else None
        if end:
            out.append({"parameter": path, "value": float(value), "low": float(low), "high": float(high),
                        "end": end})
    return out


def held_out(surrogate: Surrogate, obs: pd.DataFrame, variables: Sequence[str],
             priors: Priors | None = None) -> pd.DataFrame:
    """Leave-one-level-out predictions: for every level of every variable in `variables`, calibrate on
    the other levels (and the measured parameters, `priors`) and predict this one. One row per
    held-out observation and variable: variable, level, response, observation (its row number in
    `obs`: with two varied variables each observation is held out twice), z (prediction error over
    its noise). Empty when no variable has two levels."""
    rows = []
    obs = obs.reset_index(drop=True)
    measured = sum(p in surrogate.parameters for p in (priors or {}))
    for var in variables:
        levels = sorted(obs[var].unique())
        if len(levels) < 2:
            continue
        for level in levels:
            train, test = obs[obs[var] != level], obs[obs[var] == level]
            if len(train) + measured < len(surrogate.parameters) + 1:
                continue
            cal = calibrate(surrogate, train, priors)
            terms = _Terms(surrogate, test)
            mean, v = terms(np.array(list(cal.values.values())))
            z = terms.normal_z((mean - terms.measured) / np.sqrt(terms.meas_var + v), v)
            rows += [{"variable": var, "level": level, "response": r, "observation": int(i), "z": float(zi)}
                     for i, r, zi in zip(test.index, test["response"], z, strict=True)]
    return pd.DataFrame(rows, columns=["variable", "level", "response", "observation", "z"])


def reachability(surrogate: Surrogate, obs: pd.DataFrame, alpha: float = 0.05, levels: int = 21) -> pd.DataFrame:
    """Per observation, the closest any parameter set inside the ranges comes to it (a grid scan of
    `levels` per parameter) in units of its noise (closest_z: nearest simulated minus measured, so
    negative for a measurement above all the model reaches), the one-sided p-value of so large a
    distance when the truth is reachable (from its normal score, as the misfit tests take a
    residual), that p Holm-corrected across the observations (as `misfit.reachability`: one chance
    of a false "unreachable" in all of them, not in each), and whether it is unreachable (p_holm <
    alpha): a structural failure, since no tuning reaches the measurement. A measurement between the
    grid's lowest and highest prediction is reached exactly (closest_z 0): the surrogate is continuous
    on the connected parameter box, so it passes through every value between, however steep it is
    between grid points against a small noise."""
    names = list(surrogate.parameters)
    axes = [np.linspace(*surrogate.parameters[n], levels) for n in names]
    grid = np.array(list(itertools.product(*axes))) if names else np.zeros((1, 0))
    rows, sim_var = [], []
    for key, (_, row) in zip(row_keys(obs, surrogate), obs.iterrows(), strict=True):
        pred = np.array([surrogate.predict(v, key, row["response"]) for v in grid])
        z = (pred[:, 0] - row["meas_mean"]) / np.sqrt(row["meas_se"] ** 2 + pred[:, 1] ** 2)
        lo, hi = float(pred[:, 0].min()), float(pred[:, 0].max())
        at = int(np.argmin(np.abs(z)))
        closest = 0.0 if lo <= row["meas_mean"] <= hi else float(z[at])
        sim_var.append(float(pred[at, 1] ** 2))
        rows.append({**{c: row[c] for c in surrogate.conditions}, "response": row["response"],
                     "closest_z": closest, "sim_min": lo, "sim_max": hi, "meas_mean": float(row["meas_mean"])})
    table = pd.DataFrame(rows)
    if table.empty:
        return table.assign(p_value=[], p_holm=[], unreachable=[])
    # Judged as the misfit tests judge a residual: its normal score, the Student t of a noise estimated
    # on a few replicates mapped to the normal quantile of the same probability (`_Terms.normal_z`).
    meas_df, sim_df = noise_df(obs, [surrogate.fits[(k, r)] for k, r in
                                     zip(row_keys(obs, surrogate), obs["response"], strict=True)])
    dof = welch_df(pooled_variance_of_mean(obs["meas_se"].to_numpy(dtype=float) ** 2, meas_df, list(obs["response"])),
                   meas_df, np.array(sim_var), sim_df)
    score = normal_scores(table["closest_z"].to_numpy(dtype=float), dof)
    table["p_value"] = stats.norm.sf(np.abs(score))
    p_holm = holm(table["p_value"].to_numpy(dtype=float))
    return table.assign(p_holm=p_holm, unreachable=p_holm < alpha)
