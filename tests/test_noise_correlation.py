"""The responses of one heap share its randomness: the misfit test must weigh correlated residuals
as one piece of evidence, not two (diagnosis.surrogate.pooled_noise, diagnosis.fitting)."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from demcal.diagnosis.fitting import calibrate
from demcal.diagnosis.surrogate import CORRELATION_SHRINKAGE, Surrogate, pooled_noise

RHO = 0.9           # correlation of the two responses' noise
SD = (1.0, 0.5)     # noise of one run, per response
CONDITIONS = (1.0, 2.0, 3.0)


def law(p: np.ndarray, c: float) -> tuple[np.ndarray, np.ndarray]:
    return 10 + 5 * p * c, 2 + 3 * p + 0.5 * c


def noise(rng: np.random.Generator, n: int) -> np.ndarray:
    cov = np.array([[SD[0] ** 2, RHO * SD[0] * SD[1]], [RHO * SD[0] * SD[1], SD[1] ** 2]])
    return rng.multivariate_normal([0, 0], cov, n)


def simulations(seeds: int = 30) -> pd.DataFrame:
    rng = np.random.default_rng(0)
    rows = []
    for c in CONDITIONS:
        for p in (0.1, 0.3, 0.5):
            a, b = law(np.array(p), c)
            for e in noise(rng, seeds):
                rows.append({"p": p, "c": c, "a": a + e[0], "b": b + e[1]})
    return pd.DataFrame(rows)


def observations(rng: np.random.Generator, replicates: int = 4) -> pd.DataFrame:
    rows = []
    for c in CONDITIONS:
        a, b = law(np.array(0.25), c)
        e = noise(rng, replicates) + np.array([a, b])
        for j, name in enumerate("ab"):
            sd = float(e[:, j].std(ddof=1))
            rows.append({"c": c, "response": name, "meas_mean": float(e[:, j].mean()), "meas_sd": sd,
                         "meas_se": sd / math.sqrt(replicates), "meas_n": replicates})
    return pd.DataFrame(rows)


def test_the_pooled_correlation_is_the_seeds_one_shrunk():
    sims = simulations()
    found = pooled_noise(sims, ["p"], ["c"], ["a", "b"])
    for c in CONDITIONS:
        assert found.correlation[(c,)][0, 1] == pytest.approx((1 - CORRELATION_SHRINKAGE) * RHO, abs=0.04)
        assert found.variance[((c,), "a")][0] == pytest.approx(SD[0] ** 2, rel=0.2)
        assert found.variance[((c,), "a")][1] == 3 * 29


def test_a_correct_model_with_correlated_responses_is_flagged_at_the_nominal_rate():
    sur = Surrogate().fit(simulations(), {"p": (0.1, 0.5)}, ["c"], ["a", "b"])
    rng = np.random.default_rng(1)
    p = np.array([calibrate(sur, observations(rng)).p_value for _ in range(300)])
    flagged = int((p < 0.05).sum())
    # binomial(300, 0.05): 15 expected, more than 27 in under 0.2 % of draws (measured: 14; with the
    # full correlation 52, with none 23).
    assert flagged <= 27, flagged
    # ... and keeps its power: one response at one condition off by 8 of its standard errors (the other
    # not: a break of the correlation) is seen in nearly every draw (measured: 48 of 50; 39 at 6).
    shifted = [observations(rng) for _ in range(50)]
    for obs in shifted:
        obs.loc[(obs["c"] == 3.0) & (obs["response"] == "a"), "meas_mean"] += 8 * SD[0] / 2
    hits = sum(calibrate(sur, obs).p_value < 0.05 for obs in shifted)
    assert hits >= 42, hits
