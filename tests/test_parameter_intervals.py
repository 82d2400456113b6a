"""The calibrated parameters' profile-likelihood intervals (`fitting.profile_intervals`): their
coverage, checked by simulation on a known linear response whose standard errors are known or
estimated from a few replicates, and their ends where the measurements do not bound a parameter."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from demcal.diagnosis.fitting import PROFILE_LEVEL, calibrate, profile_intervals, profile_rise
from demcal.diagnosis.surrogate import Surrogate

SLOPES = {1.0: 1.0, 2.0: 0.5, 3.0: -0.3}  # response change per unit of the parameter, per condition
MEAS_SE = 0.1
TRUTH = 0.5


def surrogate(rng: np.random.Generator) -> Surrogate:
    """Nearly exact surfaces of r = 10 + slope p over p in [0, 1] at three conditions."""
    rows = [{"p": p, "c": c, "r": 10 + s * p + rng.normal(0, 0.01)}
            for c, s in SLOPES.items() for p in np.repeat(np.linspace(0, 1, 5), 3)]
    return Surrogate().fit(pd.DataFrame(rows), {"p": (0.0, 1.0)}, ["c"], ["r"])


def measured(rng: np.random.Generator, n: int, p: float = TRUTH) -> pd.DataFrame:
    """Means of `n` replicates per condition at the truth `p`; the standard error known (n = 1: an sd
    given without replicates) or estimated from the replicates as a lab's is."""
    values = 10 + np.array(list(SLOPES.values()))[:, None] * p + rng.normal(0, MEAS_SE * np.sqrt(n), (3, n))
    se = values.std(axis=1, ddof=1) / np.sqrt(n) if n > 1 else np.full(3, MEAS_SE)
    return pd.DataFrame({"c": list(SLOPES), "response": "r", "meas_mean": values.mean(axis=1), "meas_se": se,
                         "meas_n": n})


@pytest.mark.parametrize("replicates", [1, 4])
def test_the_interval_covers_the_truth_as_often_as_it_says(replicates):
    # 400 trials: binomial sd 2.3 % about 68.3 %. With the standard errors from 4 replicates, a rise of
    # 1 in the Student-t deviance (the textbook rule for a known noise) covered the truth in 58 % of
    # these trials when this was written: the t quantile and the t deviance's curvature widen it.
    rng = np.random.default_rng(11)
    hits = []
    for _ in range(400):
        sur, obs = surrogate(rng), measured(rng, replicates)
        low, high = profile_intervals(sur, obs, calibrate(sur, obs).values)["p"]
        hits.append(low <= TRUTH <= high)
    assert abs(float(np.mean(hits)) - PROFILE_LEVEL) <= 0.07, np.mean(hits)


def test_a_known_noise_gives_one_standard_error_each_side():
    # One parameter, known noise, nearly exact surfaces: the interval is +- 1 / sqrt(sum (slope / se)^2).
    rng = np.random.default_rng(2)
    sur, obs = surrogate(rng), measured(rng, 1)
    best = calibrate(sur, obs).values["p"]
    low, high = profile_intervals(sur, obs, {"p": best})["p"]
    se = 1.0 / np.sqrt(sum((s / MEAS_SE) ** 2 for s in SLOPES.values()))
    assert (best - low, high - best) == pytest.approx((se, se), rel=0.05)
    assert profile_rise(PROFILE_LEVEL, np.inf) == pytest.approx(1.0)
    assert profile_rise(PROFILE_LEVEL, 3.0) > profile_rise(PROFILE_LEVEL, 9.0) > 1.0


def test_a_bound_the_measurements_do_not_reach_is_the_range_end():
    # The truth at the lower end of the range and measurements that barely move with p: the likelihood
    # does not rise by enough before the range ends, so the interval ends there.
    rng = np.random.default_rng(3)
    sur = surrogate(rng)
    obs = measured(rng, 1, p=0.0).assign(meas_se=3.0)
    low, high = profile_intervals(sur, obs, calibrate(sur, obs).values)["p"]
    assert low == 0.0 and high == 1.0
