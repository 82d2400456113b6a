"""The likelihood-ratio test of a candidate effect switched off against on: its drawn null distribution,
checked by simulation on a known linear response with exact and with noisy surfaces, and which effects
are absent at an end of their range."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from demcal.diagnosis.effect_library import library
from demcal.diagnosis.fitting import LR_DRAWS, likelihood_ratio_test
from demcal.diagnosis.surrogate import Surrogate
from demcal.experiments import load_study

SLOPES = {1.0: 1.0, 2.0: 0.5, 3.0: -0.3}  # response change per unit of the effect's parameter, per condition
MEAS_SE = 0.1


def effect_surrogate(rng: np.random.Generator, run_sd: float, seeds: int) -> Surrogate:
    """A model with an effect p in [0, 1], absent at p = 0, fitted on runs with seed noise `run_sd`
    (`seeds` runs at each of 5 levels of p, per condition)."""
    rows = [{"p": p, "c": c, "r": 10 + slope * p + rng.normal(0, run_sd)}
            for c, slope in SLOPES.items() for p in np.repeat(np.linspace(0, 1, 5), seeds)]
    return Surrogate().fit(pd.DataFrame(rows), {"p": (0.0, 1.0)}, ["c"], ["r"])


def measured(rng: np.random.Generator, p: float = 0.0) -> pd.DataFrame:
    """Measured means at each condition of a truth with the effect at `p`, their standard error known."""
    return pd.DataFrame({"c": list(SLOPES), "response": "r",
                         "meas_mean": [10 + s * p for s in SLOPES.values()] + rng.normal(0, MEAS_SE, 3),
                         "meas_se": MEAS_SE})


def measured_on_replicates(rng: np.random.Generator, n: int) -> pd.DataFrame:
    """Measured means of a truth without the effect from `n` replicates per condition, each standard
    error estimated from them as a lab's is (its true value MEAS_SE)."""
    values = 10 + rng.normal(0, MEAS_SE * np.sqrt(n), (3, n))
    return pd.DataFrame({"c": list(SLOPES), "response": "r", "meas_mean": values.mean(axis=1),
                         "meas_se": values.std(axis=1, ddof=1) / np.sqrt(n), "meas_n": n})


@pytest.mark.parametrize(("run_sd", "seeds"), [(0.01, 3), (0.2, 3), (1.898, 20)])
def test_the_test_rejects_a_correct_model_at_its_nominal_rate(run_sd, seeds):
    # Measurements without the effect, surfaces nearly exact (0.01) or as noisy as two measurement
    # standard errors per run (0.2, three seeds): each trial fits new surfaces and draws new
    # measurements. The third case has surfaces four times as uncertain as the measurements at the off
    # value, on 20 seeds: the draws about the surfaces fitted on their runs alone rejected 68 of 300
    # there (the surfaces' error that made a drop large was handed to every draw as truth); refitted
    # on the measurements too, 38 (docs/diagnosis.md, item 4). Reading the drop from chi2 tables (half
    # chi2_1, the effect absent at an end of its range) holds for exact surfaces only: with the noisy
    # ones the effect's fit follows its surfaces' own error, and it rejected 37 % of the trials at 0.1
    # when this test was written (the drawn null 9 %). The standard errors are known here; estimated
    # ones are the next test's. Each trial seeds its own draws, so the rate is not that of one draw of
    # the null distribution shared by every trial (measured: 19 and 27 of 300 at 0.1, exact and noisy
    # surfaces; with seed 0 throughout, 29 and 27; with each set's seed variance redrawn too, 20 and 26;
    # with the draws' surfaces refitted on the measurements too, 20 and 25).
    rng = np.random.default_rng(5)
    drawn, tabled = [], []
    for trial in range(300):
        drop, p = likelihood_ratio_test(effect_surrogate(rng, run_sd, seeds), measured(rng), {"p": 0.0},
                                        seed=trial)
        drawn.append(p)
        tabled.append(0.5 * stats.chi2.sf(drop, 1) if drop > 0 else 1.0)
    rate = float(np.mean(np.array(drawn) < 0.1))
    # binomial(300, 0.1): sd 0.017.
    assert 0.05 <= rate <= 0.15, rate
    if run_sd > 0.1:
        assert float(np.mean(np.array(tabled) < 0.1)) > 0.2


def test_the_test_holds_its_rate_when_the_standard_errors_come_from_four_replicates():
    # Each condition's standard error estimated from 4 replicates (3 degrees of freedom): a condition
    # whose replicates happen to agree looks far more certain than it is. When the likelihood took the
    # standard errors as known and the draws kept them, this rejected 17 % at 0.1 (binomial sd 1.7 %);
    # with the Student-t likelihood and the variances redrawn in each set, 8 % (docs/diagnosis.md, item 4;
    # 24 of 300 with each trial's draws seeded apart, 22 with the surfaces' seed variance redrawn too, 21
    # with the draws' surfaces refitted on the measurements too).
    rng = np.random.default_rng(5)
    ps = [likelihood_ratio_test(effect_surrogate(rng, 0.01, 3), measured_on_replicates(rng, 4), {"p": 0.0},
                                seed=trial)[1]
          for trial in range(300)]
    assert 0.05 <= float(np.mean(np.array(ps) < 0.1)) <= 0.15


BASE_SLOPES = {1.0: 2.0, 2.0: 1.0, 3.0: 1.5, 4.0: -0.5}  # response change per unit of the base parameter t


def base_and_effect_surrogate(rng: np.random.Generator) -> Surrogate:
    """A model with a base parameter t in [0, 1] and the effect p in [0, 1] (absent at 0), four
    conditions, fitted on nearly exact runs (3 seeds at each of 5 x 5 levels)."""
    rows = [{"t": t, "p": p, "c": c, "r": 10 + BASE_SLOPES[c] * t + SLOPES.get(c, 0.8) * p + rng.normal(0, 0.01)}
            for c in BASE_SLOPES for t in np.linspace(0, 1, 5) for p in np.repeat(np.linspace(0, 1, 5), 3)]
    return Surrogate().fit(pd.DataFrame(rows), {"t": (0.0, 1.0), "p": (0.0, 1.0)}, ["c"], ["r"])


def test_with_a_base_parameter_the_drop_is_never_negative_and_the_rate_is_nominal():
    # Calibrating the effect too can only lower -2 log L, so the drop is >= 0. When the null and the
    # alternative were calibrated on two unrelated grids (101 levels of t against 44 x 44 of t and p),
    # the null's finer grid often found a lower minimum than the alternative could: the drop fell below
    # 0 in 49 % of these right models (truth t = 0.37, between grid levels), by up to 0.09. On nested
    # grids none is, and the test rejected 18 of 200 at 0.1 (the unrelated grids 20; 22 with the
    # surfaces' seed variance redrawn in each set, and with the draws' surfaces refitted on the
    # measurements too).
    rng = np.random.default_rng(11)
    drops, ps = [], []
    for trial in range(200):
        truth = {c: 10 + slope * 0.37 for c, slope in BASE_SLOPES.items()}
        obs = pd.DataFrame({"c": list(truth), "response": "r", "meas_se": MEAS_SE,
                            "meas_mean": np.array(list(truth.values())) + rng.normal(0, MEAS_SE, len(truth))})
        drop, p = likelihood_ratio_test(base_and_effect_surrogate(rng), obs, {"p": 0.0}, draws=200, seed=trial)
        drops.append(drop)
        ps.append(p)
    assert min(drops) >= -1e-9
    # binomial(200, 0.1): sd 0.021.
    assert 0.05 <= float(np.mean(np.array(ps) < 0.1)) <= 0.15


def test_with_two_base_parameters_precise_measurements_are_calibrated_between_grid_levels():
    # Three parameters leave 12 grid levels each within the test's budget of points, and a measurement
    # three times as precise as a grid spacing moves a response then sits a grid step from any level.
    # Calibrated on the levels alone, right models gave a drop of exactly 0 in 98.7 % of 150 (2
    # rejected at 0.1), and in all 100 here: blind. Refined between the levels, 0 in 61 % here (in 59 %
    # of the 150, 9 of them rejected at 0.1), near the half of a boundary's chi-bar law.
    a = {1.0: 2.0, 2.0: 1.0, 3.0: 1.5, 4.0: -0.5, 5.0: 0.3, 6.0: 1.2}
    t = {1.0: 0.5, 2.0: -1.0, 3.0: 1.0, 4.0: 2.0, 5.0: -0.8, 6.0: 0.2}
    p = {1.0: 1.0, 2.0: 0.5, 3.0: -0.3, 4.0: 0.8, 5.0: 0.8, 6.0: 0.6}
    levels = np.linspace(0, 1, 4)
    rows = [{"a": x, "t": y, "p": z, "c": c, "r": 10 + a[c] * x + t[c] * y + p[c] * z}
            for c in a for x in levels for y in levels for z in levels]
    sur = Surrogate().fit(pd.DataFrame(rows), {"a": (0.0, 1.0), "t": (0.0, 1.0), "p": (0.0, 1.0)}, ["c"], ["r"])
    truth = np.array([10 + a[c] * 0.37 + t[c] * 0.61 for c in a])  # off every level of a 12-level grid
    rng = np.random.default_rng(7)
    drops = [likelihood_ratio_test(sur, pd.DataFrame({"c": list(a), "response": "r", "meas_se": 0.03,
                                                      "meas_mean": truth + rng.normal(0, 0.03, len(truth))}),
                                   {"p": 0.0}, draws=1)[0]
             for _ in range(100)]
    assert min(drops) >= 0.0
    # binomial(100, 0.5): sd 0.05.
    assert 0.35 <= float(np.mean(np.array(drops) <= 1e-9)) <= 0.75


def test_an_off_value_outside_the_range_is_one_point_not_an_extrapolation():
    # The effect fitted over [0.5, 1] and absent at 0: the refinement had searched between 0 and 0.5,
    # where no surface was fitted, and found a drop of 0.46 (p = 0.04) for a truth at 0.2.
    rng = np.random.default_rng(1)
    rows = [{"p": p, "c": c, "r": 10 + s * p + rng.normal(0, 0.01)}
            for c, s in SLOPES.items() for p in np.repeat(np.linspace(0.5, 1, 5), 3)]
    sur = Surrogate().fit(pd.DataFrame(rows), {"p": (0.5, 1.0)}, ["c"], ["r"])
    obs = pd.DataFrame({"c": list(SLOPES), "response": "r", "meas_se": MEAS_SE,
                        "meas_mean": [10 + s * 0.2 for s in SLOPES.values()]})
    assert likelihood_ratio_test(sur, obs, {"p": 0.0}, draws=50) == (0.0, 1.0)


def test_a_clear_effect_gets_the_smallest_p_value_the_draws_resolve_and_the_same_one_each_time():
    rng = np.random.default_rng(2)
    sur, obs = effect_surrogate(rng, 0.01, 3), measured(rng, p=0.5)
    drop, p = likelihood_ratio_test(sur, obs, {"p": 0.0})
    # 0.5 x slopes of 1, 0.5, -0.3 over 0.1: a drop of about 25 + 6 + 2 units.
    assert drop > 20
    assert p == pytest.approx(1 / (1 + LR_DRAWS))
    assert likelihood_ratio_test(sur, obs, {"p": 0.0}) == (drop, p)
    # No effect at all in the data: p far from small, and the draws stop early.
    assert likelihood_ratio_test(sur, measured(rng), {"p": 0.0})[1] > 0.01


def test_a_surface_without_a_noise_estimate_gives_no_p_value_rather_than_a_small_one():
    # Its residual has no weight, so the drop is not a number; the draws had counted none of theirs as
    # reaching it, a p-value of 1 / 501.
    import copy

    rng = np.random.default_rng(1)
    sur = copy.deepcopy(effect_surrogate(rng, 0.2, 3))
    next(iter(sur.fits.values())).noise_var = float("nan")
    drop, p = likelihood_ratio_test(sur, measured(rng), {"p": 0.0})
    assert np.isnan(drop) and np.isnan(p)


def test_effects_absent_at_an_end_of_their_range_are_one_sided():
    study = load_study("studies/scenarios/heap-size.toml")
    effects = library("repose")
    assert {n for n, e in effects.items() if e.absent_at_bound(study)} == {"cohesion", "length_spread"}


def test_the_draws_root_is_the_unique_symmetric_one_whatever_basis_the_eigensolver_returns():
    # The draws map seeded normals through a square root of each covariance. V sqrt(W) depends on the
    # signs of the eigenvectors (and, for a repeated eigenvalue, on the basis), which LAPACK builds pick
    # differently; the symmetric root does not, so a p-value is the same on every machine.
    from scipy import linalg

    from demcal.diagnosis.fitting import _sqrt_psd

    rng = np.random.default_rng(5)
    a = rng.normal(size=(4, 4))
    cov = a @ a.T
    root = _sqrt_psd(cov)
    assert np.allclose(root, root.T) and np.allclose(root @ root, cov)
    assert np.allclose(root, linalg.sqrtm(cov).real)
    # Repeated eigenvalues (two independent responses of equal noise) and a singular covariance.
    twice = np.diag([4.0, 4.0, 1.0])
    assert np.allclose(_sqrt_psd(twice), np.diag([2.0, 2.0, 1.0]))
    flat = np.outer([1.0, 2.0], [1.0, 2.0])
    assert np.allclose(_sqrt_psd(flat) @ _sqrt_psd(flat), flat)
    # Any eigenbasis gives the same root: flip the signs of the solver's vectors and rebuild.
    w, v = np.linalg.eigh(cov)
    flipped = v * np.array([1.0, -1.0, -1.0, 1.0])
    assert np.allclose((flipped * np.sqrt(w)) @ flipped.T, root)


@pytest.mark.parametrize("dof", [3.0, 12.0])
def test_the_student_t_deviance_is_a_density_whatever_its_degrees_of_freedom(dof):
    # Two model versions' surfaces give two dof, so AICc compares their deviances only if each is a
    # normalised -2 log density (here of one response on a unit scale, up to log 2 pi as for a normal).
    from scipy import integrate

    from demcal.diagnosis.fitting import _Terms

    def density(z: float) -> float:
        return float(np.exp(-0.5 * _Terms.t_deviance(np.array(z * z), np.array(dof), np.array(1))) / np.sqrt(2 * np.pi))

    assert integrate.quad(density, -np.inf, np.inf)[0] == pytest.approx(1.0, rel=1e-6)
    assert density(0.7) == pytest.approx(stats.t.pdf(0.7, dof))
