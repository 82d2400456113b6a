"""A scenario's signal-to-noise ratio and the standard error of its shift (docs/scenarios.md)."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from demcal.diagnosis.scenarios import signal_to_noise
from demcal.diagnosis.surrogate import Surrogate


def test_the_shift_carries_the_standard_errors_of_the_surrogate_and_of_the_pool_mean():
    rng = np.random.default_rng(3)
    # Base runs: response 10 + 4 k at three levels of k, 6 seeds each, seed sd 1.
    k = np.repeat([0.0, 0.5, 1.0], 6)
    runs = pd.DataFrame({"k": k, "c": 1.0, "y": 10 + 4 * k + rng.normal(0, 1, k.size)})
    base = Surrogate().fit(runs, {"k": (0.0, 1.0)}, ["c"], ["y"])
    # The pool: the truth k = 0.5 with a hidden shift of +2, 20 heaps of sd 1.
    pool = pd.DataFrame({"c": 1.0, "y": 14 + rng.normal(0, 1, 20)})
    row = signal_to_noise(pool, base, {"k": 0.5}, ["y"], replicates=10).iloc[0]
    ref, ref_se = base.predict([0.5], (1.0,), "y")
    sd = pool["y"].std(ddof=1)
    assert row["shift"] == pytest.approx(pool["y"].mean() - ref)
    assert row["shift_se"] == pytest.approx(math.hypot(ref_se, sd / math.sqrt(20)))
    assert row["noise"] == pytest.approx(sd / math.sqrt(10))
    assert row["snr"] == pytest.approx(abs(row["shift"]) / row["noise"])
    # The shift is the hidden +2 within a few of its own standard errors.
    assert abs(row["shift"] - 2.0) < 4 * row["shift_se"]
