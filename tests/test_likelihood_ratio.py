"""The likelihood-ratio test of a candidate effect against the current model: its null distribution,
checked by simulation on a known linear response, and which effects are absent at an end of their range."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from demcal.diagnosis import candidates as cand
from demcal.diagnosis.effects import library
from demcal.diagnosis.fitting import Calibration, calibrate
from demcal.diagnosis.surrogate import Surrogate
from demcal.experiments import load_study

SLOPES = {1.0: 1.0, 2.0: 0.5, 3.0: -0.3}  # response change per unit of the effect's parameter, per condition
MEAS_SE = 0.1


def surrogates() -> tuple[Surrogate, Surrogate]:
    """The current model (no parameter) and one with an effect p in [0, 1], absent at p = 0, fitted on
    nearly exact runs, so the test's noise is the measurements'."""
    rng = np.random.default_rng(0)
    rows = [{"p": p, "c": c, "r": 10 + slope * p + rng.normal(0, 0.01)}
            for c, slope in SLOPES.items() for p in np.repeat(np.linspace(0, 1, 5), 4)]
    runs = pd.DataFrame(rows)
    return (Surrogate().fit(runs[runs["p"] == 0], {}, ["c"], ["r"]),
            Surrogate().fit(runs, {"p": (0.0, 1.0)}, ["c"], ["r"]))


def test_the_one_sided_test_rejects_a_correct_model_at_its_nominal_rate():
    # Measurements without the effect: the fitted p sits on 0 half the time and the drop of -2 log
    # likelihood is then 0, so chi2 on 1 dof alone would reject at half the nominal rate.
    base, effect = surrogates()
    rng = np.random.default_rng(1)
    n, alpha = 600, 0.1
    p = []
    for _ in range(n):
        obs = pd.DataFrame({"c": list(SLOPES), "response": "r", "meas_mean": 10 + rng.normal(0, MEAS_SE, 3),
                            "meas_se": MEAS_SE, "meas_sd": MEAS_SE * math.sqrt(10), "meas_n": 10})
        p.append(cand.likelihood_ratio_p(calibrate(base, obs), calibrate(effect, obs), one_sided=True))
    rate = float(np.mean(np.array(p) < alpha))
    # binomial(600, 0.1): sd 0.012; the two-sided reading would give about 0.05.
    assert 0.07 <= rate <= 0.13, rate


def _cal(neg2_log_lik: float, k: int) -> Calibration:
    return Calibration({}, chi2=neg2_log_lik, n=6, k=k, residuals=pd.DataFrame(), neg2_log_lik=neg2_log_lik)


def test_the_one_sided_p_value_is_half_the_two_sided_one_and_one_for_no_drop():
    assert cand.likelihood_ratio_p(_cal(10.0, 1), _cal(6.0, 2), one_sided=True) == pytest.approx(
        0.5 * cand.likelihood_ratio_p(_cal(10.0, 1), _cal(6.0, 2)))
    assert cand.likelihood_ratio_p(_cal(10.0, 1), _cal(10.5, 2), one_sided=True) == 1.0
    # Two parameters more: the mixture depends on the geometry; chi2 on 2 dof is kept (conservative).
    assert cand.likelihood_ratio_p(_cal(10.0, 1), _cal(6.0, 3), one_sided=True) == pytest.approx(math.exp(-2.0))


def test_effects_absent_at_an_end_of_their_range_are_one_sided():
    study = load_study("studies/scenarios/heap-size.toml")
    effects = library("repose")
    assert {n for n, e in effects.items() if e.absent_at_bound(study)} == {"cohesion", "length_spread"}
