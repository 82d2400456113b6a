"""Surrogates of the simulation: a quadratic response surface per condition and response.

`Surrogate.fit(runs, parameters, conditions, responses)` takes one model version's engine runs (one
row per run: parameter values, condition values, responses) and fits, for every condition and
response, a full quadratic polynomial in the coded parameters (each range mapped to [-1, 1]) by least
squares on the single runs. The seed-to-seed noise at a condition is pooled over every design point
(runs of one point differ only by their seeds), so a point's prediction standard error is the
polynomial's: sqrt(x' (X'X)^-1 x) times that noise. Scikit-learn style: `fit`, then `predict`.

Pure: no files, no engine.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from demcal.core.samples import by_condition
from demcal.errors import DemcalError


def basis(coded: np.ndarray, degree: int) -> np.ndarray:
    """Columns 1, x_i, and (degree 2) x_i x_j for i <= j, of coded points (n x p)."""
    n, p = coded.shape
    cols = [np.ones(n)] + [coded[:, i] for i in range(p)]
    if degree >= 2:
        cols += [coded[:, i] * coded[:, j] for i, j in itertools.combinations_with_replacement(range(p), 2)]
    return np.column_stack(cols)


@dataclass
class _Fit:
    coef: np.ndarray
    cov_unscaled: np.ndarray  # (X'X)^-1
    noise_var: float          # seed-to-seed variance of one run at this condition
    noise_df: float           # its degrees of freedom
    degree: int
    n_runs: int
    n_points: int
    lack_of_fit_p: float      # F test of the polynomial's lack of fit against the seed noise (nan: no df)


@dataclass
class Surrogate:
    """Quadratic response surfaces of one model version, one per (condition, response)."""

    parameters: dict[str, tuple[float, float]] = field(default_factory=dict)
    conditions: list[str] = field(default_factory=list)
    responses: list[str] = field(default_factory=list)
    fits: dict[tuple[tuple[float, ...], str], _Fit] = field(default_factory=dict)
    # condition -> correlation of the responses' seed noise (order of `responses`)
    correlation: dict[tuple[float, ...], np.ndarray] = field(default_factory=dict)
    # the design points (parameter path -> value, SI) with no run to fit on: the surfaces go around them
    holes: list[dict[str, float]] = field(default_factory=list)

    def coded(self, values: np.ndarray) -> np.ndarray:
        """Parameter values (SI, ... x parameters) in coded units: -1 at each range's low end, +1 at its high."""
        lo = np.array([r[0] for r in self.parameters.values()])
        hi = np.array([r[1] for r in self.parameters.values()])
        return (np.atleast_2d(values) - (lo + hi) / 2.0) / ((hi - lo) / 2.0)

    def fit(self, runs: pd.DataFrame, parameters: Mapping[str, tuple[float, float]], conditions: Sequence[str],
            responses: Sequence[str],
            noise: SeedNoise | None = None, deterministic: bool = False) -> Surrogate:
        """Fit every surface; `noise`, pooled over more runs than this model's (`pooled_noise`),
        replaces the model's own estimate of the seed noise and of its correlation. `deterministic`:
        the runs hold no random element (`Experiment.deterministic`), so a surface that no replicates
        or residual degrees of freedom give a noise estimate has none (zero), not an unknown one."""
        self.parameters = dict(parameters)
        self.conditions, self.responses = list(conditions), list(responses)
        names = list(parameters)
        noise = noise or pooled_noise(runs, names, self.conditions, self.responses)
        self.correlation = dict(noise.correlation)
        for key, part in by_condition(runs, self.conditions):
            for response in self.responses:
                y = pd.to_numeric(part[response], errors="coerce").to_numpy(dtype=float)
                ok = np.isfinite(y)
                if ok.sum() < 2:
                    continue
                x = part.loc[ok, names].to_numpy(dtype=float)
                self.fits[(key, response)] = _fit_one(self.coded(x) if names else np.zeros((ok.sum(), 0)),
                                                      y[ok], x, noise.variance.get((key, response)),
                                                      deterministic)
        return self

    def condition_keys(self) -> list[tuple[float, ...]]:
        """The conditions (values of `conditions`, in order) the surrogate has a surface at, sorted."""
        return sorted({k for k, _ in self.fits})

    def has(self, condition: tuple[float, ...], response: str) -> bool:
        """Whether the surface exists and knows its noise: a few runs that carried the response (an
        angle where most heaps are too flat for one) can give a surface whose seed noise nothing
        estimates, and its predictions no standard error to weigh a residual by."""
        f = self.fits.get((condition, response))
        return f is not None and math.isfinite(f.noise_var)

    def predict(self, values: Sequence[float], condition: tuple[float, ...], response: str
                ) -> tuple[float, float]:
        """Mean and standard error (the surface's, from the seed noise) at parameter `values` (SI)."""
        f = self.fits.get((condition, response))
        if f is None:
            raise DemcalError(f"no simulations of {response} at {dict(zip(self.conditions, condition, strict=True))}")
        x = basis(self.coded(np.asarray(values, dtype=float)) if self.parameters else np.zeros((1, 0)), f.degree)[0]
        x = x[: len(f.coef)]
        mean = float(x @ f.coef)
        var = float(x @ f.cov_unscaled @ x) * f.noise_var
        return mean, math.sqrt(max(var, 0.0))

    def noise_correlation(self, condition: tuple[float, ...], responses: Sequence[str]) -> np.ndarray:
        """Correlation matrix of the seed noise of `responses` at a condition (identity if unknown)."""
        full = self.correlation.get(condition)
        if full is None:
            return np.eye(len(responses))
        idx = [self.responses.index(r) for r in responses]
        return full[np.ix_(idx, idx)]

    def noise_sd(self, condition: tuple[float, ...], response: str) -> float:
        """Seed-to-seed standard deviation of one run (the simulation noise) at a condition."""
        return math.sqrt(self.fits[(condition, response)].noise_var)

    def table(self) -> pd.DataFrame:
        """One row per surface: condition, response, degree, runs, points, noise sd, lack-of-fit p."""
        rows = []
        for (cond, response), f in sorted(self.fits.items()):
            rows.append({**dict(zip(self.conditions, cond, strict=True)), "response": response, "degree": f.degree,
                         "runs": f.n_runs, "points": f.n_points, "noise_sd": math.sqrt(f.noise_var),
                         "lack_of_fit_p": f.lack_of_fit_p})
        return pd.DataFrame(rows)


# Shrinkage of the responses' noise correlation halfway towards none. The measured standard errors come
# from a few replicates each, so two strongly correlated responses are scaled by different noisy
# factors and their difference, which the full correlation weighs heavily, is inflated: with a
# correlation of 0.9 and 4 replicates a right model is flagged at alpha 0.05 in 17 % of 300 draws with
# the full correlation, 8 % with none and 5 % halfway (tests/test_noise_correlation.py).
CORRELATION_SHRINKAGE = 0.5


@dataclass(frozen=True)
class SeedNoise:
    """The seed-to-seed noise of one run, pooled over design points: per (condition, response) its
    variance and degrees of freedom, and per condition the correlation matrix of the responses'
    noise (order of `responses`; identity where too few runs carry both)."""

    variance: dict[tuple[tuple[float, ...], str], tuple[float, float]]
    correlation: dict[tuple[float, ...], np.ndarray]


def pooled_noise(runs: pd.DataFrame, point_columns: Sequence[str], conditions: Sequence[str],
                 responses: Sequence[str]) -> SeedNoise:
    """The seed noise per condition, pooled over every design point with two or more runs in `runs`
    (runs of one point, e.g. of one model at one parameter set, differ only by seed).

    The responses of one heap share its randomness (a heap that came out tall is also narrow), so
    their noise is correlated; the correlation is the pooled within-point one, shrunk by
    `CORRELATION_SHRINKAGE` towards zero."""
    variance, correlation = {}, {}
    for key, part in by_condition(runs, conditions):
        # Each run's deviation from its point's mean, per response (nan where not measured).
        y = part.reindex(columns=list(responses)).apply(pd.to_numeric, errors="coerce").to_numpy(dtype=float)
        dev = np.full_like(y, np.nan)
        df = np.zeros(len(responses))
        point_ids = (part.groupby(list(point_columns), sort=False, dropna=False).ngroup().to_numpy()
                     if len(point_columns) else np.zeros(len(part), dtype=int))
        for i in np.unique(point_ids):
            rows = point_ids == i
            block = y[rows]
            ok = np.isfinite(block)
            counts = ok.sum(axis=0)
            means = np.where(counts > 0, np.nansum(block, axis=0) / np.maximum(counts, 1), np.nan)
            dev[rows] = np.where(counts > 1, block - means, np.nan)
            df += np.where(counts > 1, counts - 1, 0)
        for j, response in enumerate(responses):
            if df[j]:
                variance[(key, response)] = (float(np.nansum(dev[:, j] ** 2) / df[j]), float(df[j]))
        correlation[key] = _correlation(dev)
    return SeedNoise(variance, correlation)


def _correlation(dev: np.ndarray) -> np.ndarray:
    k = dev.shape[1]
    out = np.eye(k)
    for a, b in itertools.combinations(range(k), 2):
        both = np.isfinite(dev[:, a]) & np.isfinite(dev[:, b])
        if both.sum() < 5:
            continue  # too few runs carry both: taken as uncorrelated
        xa, xb = dev[both, a], dev[both, b]
        den = math.sqrt(float((xa**2).sum() * (xb**2).sum()))
        if den > 0:
            out[a, b] = out[b, a] = (1.0 - CORRELATION_SHRINKAGE) * float((xa * xb).sum()) / den
    return out


def _fit_one(coded: np.ndarray, y: np.ndarray, actual: np.ndarray,
             noise: tuple[float, float] | None = None, deterministic: bool = False) -> _Fit:
    # Design points are the distinct parameter rows; their replicate runs give the pure (seed) error.
    _, point = np.unique(np.round(actual, 12), axis=0, return_inverse=True) if actual.size else (
        None, np.zeros(len(y), dtype=int))
    point = np.asarray(point).ravel()
    n_points = int(point.max()) + 1
    pure_ss = sum(float(((y[point == i] - y[point == i].mean()) ** 2).sum()) for i in range(n_points))
    pure_df = len(y) - n_points
    p = coded.shape[1]
    degree = 2
    # A quadratic needs 3 levels per parameter and at least as many points as terms; else fall back.
    if n_points < 1 + p + p * (p + 1) // 2 or any(len(np.unique(np.round(coded[:, i], 9))) < 3 for i in range(p)):
        degree = 1
    if n_points < 1 + p:
        degree = 0
    x = basis(coded, degree)[:, : (1 if degree == 0 else None)]
    xtx_inv = np.linalg.pinv(x.T @ x)
    coef = xtx_inv @ x.T @ y
    resid_ss = float(((y - x @ coef) ** 2).sum())
    terms = x.shape[1]
    lack_ss, lack_df = resid_ss - pure_ss, n_points - terms
    # The seed noise is the one pooled over the model's points (`pooled_noise`, the same pure error
    # where only this surface's runs are pooled); without replicates, the residual scatter stands in
    # (for a deterministic deck it is the surface's own error between its points).
    if noise is not None:
        noise_var, noise_df = noise
    elif len(y) > terms:
        noise_var, noise_df = resid_ss / (len(y) - terms), float(len(y) - terms)
    elif deterministic:
        noise_var, noise_df = 0.0, math.inf
    else:
        noise_var, noise_df = math.nan, 0.0
    # Lack of fit against the pooled seed noise on its own degrees of freedom; without one, against
    # this surface's pure error (the residual scatter above includes the lack of fit it is to test).
    lof_var, lof_df = (noise_var, noise_df) if noise is not None else (
        pure_ss / pure_df if pure_df > 0 else math.nan, float(pure_df))
    lof_p = math.nan
    if lack_df > 0 and lof_df > 0 and lof_var > 0:
        from scipy import stats

        ratio = (lack_ss / lack_df) / lof_var
        lof_p = float(stats.f.sf(ratio, lack_df, lof_df) if math.isfinite(lof_df)
                      else stats.chi2.sf(ratio * lack_df, lack_df))
    return _Fit(coef=coef, cov_unscaled=xtx_inv, noise_var=noise_var, noise_df=noise_df, degree=degree,
                n_runs=len(y),
                n_points=n_points, lack_of_fit_p=lof_p)
