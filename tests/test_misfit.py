"""The misfit statistics on synthetic comparisons with known answers, and their error rates over
seeded noise realisations (the rates quoted in docs/diagnosis.md come from `python -m tests.test_misfit`)."""

from __future__ import annotations

import math
import sys

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from demcal.diagnosis.compare import comparison_table
from demcal.diagnosis.misfit import (
    chi_square,
    design_ranges,
    holm,
    lack_of_fit,
    parameter_drift,
    reachability,
    residual_trends,
    select,
)
from demcal.errors import DemcalError

RESPONSE = "repose_angle_deg"
SPEEDS = (0.02, 0.05, 0.08, 0.11)
DIAMETERS = (0.04, 0.05, 0.06, 0.07)


def synthetic(rng: np.random.Generator, seeds: int = 5, replicates: int = 5, sigma_sim: float = 1.0,
              sigma_meas: float = 1.0, bias=lambda speed, diameter: 0.0, via_compare: bool = False) -> pd.DataFrame:
    """A comparison on a 4 x 4 grid of two conditions: the true angle 35 + 40 speed + 50 diameter,
    simulated with `seeds` seeds (sd sigma_sim) plus `bias`, measured `replicates` times (sd sigma_meas).
    The table is built directly (fast) or, with `via_compare`, by comparison_table from runs and
    measurements (the same numbers; a test checks it)."""
    speed, diameter = (a.ravel() for a in np.meshgrid(SPEEDS, DIAMETERS, indexing="ij"))
    truth = 35.0 + 40.0 * speed + 50.0 * diameter
    sim = (truth + np.vectorize(bias)(speed, diameter))[:, None] + sigma_sim * rng.standard_normal((16, seeds))
    meas = truth[:, None] + sigma_meas * rng.standard_normal((16, replicates))
    if via_compare:
        runs = [{"run_id": f"{i}-{k}", "status": "done", "point_index": 0, "replicate": k + 1, "seed": k + 1,
                 "lift_speed": speed[i], "cylinder_inner_diameter": diameter[i], RESPONSE: sim[i, k]}
                for i in range(16) for k in range(seeds)]
        rows = [{"experiment": "repose", "lift_speed": speed[i], "cylinder_inner_diameter": diameter[i],
                 "replicate": k + 1, "response": RESPONSE, "value": meas[i, k]}
                for i in range(16) for k in range(replicates)]
        return comparison_table(pd.DataFrame(runs), pd.DataFrame(rows))
    sim_sd, meas_sd = sim.std(axis=1, ddof=1), meas.std(axis=1, ddof=1)
    sim_se, meas_se = sim_sd / math.sqrt(seeds), meas_sd / math.sqrt(replicates)
    diff = sim.mean(axis=1) - meas.mean(axis=1)
    return pd.DataFrame({
        "point_index": 0, "lift_speed": speed, "cylinder_inner_diameter": diameter, "response": RESPONSE,
        "sim_mean": sim.mean(axis=1), "sim_sd": sim_sd, "sim_se": sim_se, "sim_n": seeds,
        "meas_mean": meas.mean(axis=1), "meas_sd": meas_sd, "meas_se": meas_se, "meas_n": replicates,
        "difference": diff, "z_score": diff / np.sqrt(sim_se**2 + meas_se**2)})


def test_the_fast_synthetic_table_is_what_comparison_table_gives():
    direct = synthetic(np.random.default_rng(7))
    compared = synthetic(np.random.default_rng(7), via_compare=True)
    pd.testing.assert_frame_equal(direct[compared.columns], compared, check_dtype=False)


def rates(realisations: int, seed: int = 2026, alpha: float = 0.05, seeds: int = 5,
          replicates: int = 5) -> dict[str, int]:
    """Counts of rejections at `alpha` over seeded noise realisations: the chi-square test (with and
    without the small-sample correction) and the Holm-corrected trend test when the model is right,
    and the trend test when the residual grows linearly with lift_speed by 3 noise sd across its range."""
    rng = np.random.default_rng(seed)
    noise = math.sqrt(1.0 / seeds + 1.0 / replicates)  # sd of one residual: seeds and replicates of sd 1
    span = SPEEDS[-1] - SPEEDS[0]
    counts = {"realisations": realisations, "chi2": 0, "chi2_uncorrected": 0, "trend_any": 0, "trend_any_rows": 0,
              "trend_detect": 0, "trend_detect_rows": 0}
    both = ["lift_speed", "cylinder_inner_diameter"]
    for _ in range(realisations):
        right = synthetic(rng, seeds, replicates)
        counts["chi2"] += chi_square(right).p_value < alpha
        counts["chi2_uncorrected"] += chi_square(right, small_sample=False).p_value < alpha
        counts["trend_any"] += bool(residual_trends(right, both, alpha=alpha).significant)
        counts["trend_any_rows"] += bool(residual_trends(right, both, alpha=alpha, pooled=False).significant)
        wrong = synthetic(rng, seeds, replicates, bias=lambda speed, diameter: 3 * noise * (speed - SPEEDS[0]) / span)
        counts["trend_detect"] += "lift_speed" in residual_trends(wrong, both, alpha=alpha).significant
        counts["trend_detect_rows"] += "lift_speed" in residual_trends(wrong, both, alpha=alpha,
                                                                       pooled=False).significant
    return {k: int(v) for k, v in counts.items()}


def drift_and_reach_rates(realisations: int, seed: int = 2026, alpha: float = 0.05) -> dict[str, int]:
    """False alarms of parameter_drift (a quadratic surrogate in two parameters, the same parameters in
    both condition groups of 6 conditions) and of reachability (every true value exactly on the upper
    edge of the range of 5 design points, the worst case), and detections of a drift of the first
    parameter by 0.03 between the groups."""
    rng = np.random.default_rng(seed)
    x = np.linspace(0.0, 1.0, 6)
    a, b, c = np.tile(30 + 5 * x, 2), np.tile(8 + 4 * x, 2), np.tile(-3 + 6 * x, 2)
    groups = ["slow"] * 6 + ["fast"] * 6
    se = np.full(12, 0.3)

    def predict(th):
        return a + b * th[0] + c * th[0] ** 2 + 2.0 * np.tile(x, 2) * th[1]

    counts = {"realisations": realisations, "drift": 0, "drift_detect": 0, "reach": 0}
    truth = np.array([0.5, 1.0])
    shifted = np.where(np.array(groups) == "fast", 0.03, 0.0)
    for _ in range(realisations):
        y = predict(truth) + se * rng.standard_normal(12)
        counts["drift"] += parameter_drift(predict, y, se, groups, [0.4, 0.8]).p_value < alpha
        y = predict([truth[0] + shifted, truth[1]]) + se * rng.standard_normal(12)
        counts["drift_detect"] += parameter_drift(predict, y, se, groups, [0.4, 0.8]).p_value < alpha
        levels = np.array([30.0, 32.0, 34.0, 36.0, 38.0])  # true means of 5 design points, 8 conditions
        sims = levels[:, None] + 0.5 * rng.standard_normal((5, 8))
        comparison = pd.DataFrame({"point_index": np.repeat(np.arange(5), 8), "lift_speed": np.tile(SPEEDS * 2, 5),
                                   "cylinder_inner_diameter": np.tile(np.repeat(DIAMETERS[:2], 4), 5),
                                   "response": RESPONSE, "sim_mean": sims.ravel(), "sim_se": 0.5,
                                   "meas_mean": np.tile(38.0 + 0.5 * rng.standard_normal(8), 5), "meas_se": 0.5})
        counts["reach"] += reachability(comparison, alpha=alpha).n_unreachable > 0
    return {k: int(v) for k, v in counts.items()}


def table(z, **extra) -> pd.DataFrame:
    n = len(z)
    base = {"point_index": [0] * n, "lift_speed": np.arange(n, dtype=float), "response": [RESPONSE] * n,
            "sim_mean": np.zeros(n), "sim_sd": np.nan, "sim_se": np.nan, "sim_n": 0, "meas_mean": np.zeros(n),
            "meas_sd": np.nan, "meas_se": np.nan, "meas_n": 1, "difference": np.zeros(n), "z_score": z}
    base.update(extra)
    return pd.DataFrame(base)


def test_chi_square_known_answer():
    result = chi_square(table([1.0, 2.0, 2.0]))
    assert (result.statistic, result.dof, result.n_residuals) == (9.0, 3, 3)
    assert result.p_value == pytest.approx(stats.chi2.sf(9.0, 3))
    assert chi_square(table([1.0, 2.0, 2.0, np.nan]), n_parameters=1).dof == 2  # the row without z is left out
    with pytest.raises(DemcalError, match="no degree of freedom"):
        chi_square(table([1.0]), n_parameters=1)


def test_chi_square_small_sample_maps_t_to_normal_scores():
    # One residual whose only standard error comes from 5 seeds: z ~ t(4), so z = 2 counts less.
    row = table([2.0], sim_sd=[math.sqrt(5.0)], sim_se=[1.0], sim_n=[5])
    expected = stats.norm.isf(stats.t.sf(2.0, 4)) ** 2
    assert chi_square(row).statistic == pytest.approx(expected)
    assert chi_square(row, small_sample=False).statistic == 4.0
    # A standard error given with n = 1 (a documented sd) counts as known: no correction.
    assert chi_square(table([2.0], meas_se=[1.0], meas_n=[1])).statistic == pytest.approx(4.0)


def test_design_points_and_model_versions_are_not_pooled():
    two = table([1.0, 1.0], point_index=[0, 1])
    with pytest.raises(DemcalError, match="2 values of point_index"):
        chi_square(two)
    assert chi_square(select(two, point_index=1)).n_residuals == 1
    with pytest.raises(DemcalError, match="model_version"):
        residual_trends(table([1.0, 1.0, 1.0], model_version=["", "", "cohesion"]), ["lift_speed"])


def test_lack_of_fit_is_the_textbook_f_test_without_simulation_noise():
    rng = np.random.default_rng(1)
    groups = [rng.normal(mu, 1.0, size=k) for mu, k in ((0.0, 3), (1.0, 4), (3.0, 2), (0.5, 5))]
    model = [0.2, 0.8, 2.0, 1.0]  # exact simulated means (one seed each: no simulation se)
    results = pd.DataFrame({"run_id": list("abcd"), "status": "done", "point_index": 0, "lift_speed": [1, 2, 3, 4.0],
                            RESPONSE: model})
    meas = pd.DataFrame([{"experiment": "repose", "lift_speed": float(i + 1), "replicate": k + 1, "response": RESPONSE,
                          "value": v} for i, g in enumerate(groups) for k, v in enumerate(g)])
    result = lack_of_fit(comparison_table(results, meas), n_parameters=1)
    ss_pure = sum(((g - g.mean()) ** 2).sum() for g in groups)
    ss_lack = sum(len(g) * (g.mean() - m) ** 2 for g, m in zip(groups, model, strict=True))
    f = (ss_lack / 3) / (ss_pure / 10)
    assert (result.df_lack, result.df_pure) == (3, 10)
    assert result.f_statistic == pytest.approx(f)
    assert result.p_value == pytest.approx(stats.f.sf(f, 3, 10))


def test_lack_of_fit_needs_replicates():
    with pytest.raises(DemcalError, match="no condition has replicated"):
        lack_of_fit(table([1.0, 2.0]))


def test_lack_of_fit_leaves_out_a_mean_given_without_its_number_of_tests():
    rows = table([0.0] * 4, meas_sd=[1.0, 1.0, 1.0, 1.0], meas_n=[4, 4, 4, np.nan], difference=[0.5, -0.5, 1.0, 9.0])
    result = lack_of_fit(rows, n_parameters=1)
    assert (result.df_lack, result.df_pure) == (2, 9)
    assert result.f_statistic == pytest.approx(4 * (0.25 + 0.25 + 1.0) / 2)


def test_trend_recovers_an_exact_slope_and_holm_corrects():
    x = np.linspace(0.0, 1.0, 8)
    noise = np.random.default_rng(3).normal(0, 1e-3, 8)
    t = table(np.zeros(8), lift_speed=x, segments=np.tile([1.0, 2.0], 4), difference=1.0 + 2.0 * x + noise,
              sim_se=np.full(8, 1e-3), meas_se=np.full(8, 1e-3))
    result = residual_trends(t, ["lift_speed", "segments"])
    speed, segments = result.trends
    assert speed.slope == pytest.approx(2.0, abs=0.01) and speed.p_value < 1e-6 and speed.significant
    assert segments.p_holm == pytest.approx(min(1.0, 2 * min(segments.p_value, speed.p_value))
                                            if segments.p_value < speed.p_value
                                            else max(segments.p_value, 2 * speed.p_value))
    assert result.significant[0] == "lift_speed"
    # Residuals that scatter about the line by less than their stated noise do not shrink the slope's
    # standard error below what that noise gives (variance 0.5 a residual here).
    stated = residual_trends(t.assign(sim_se=0.5, meas_se=0.5), ["lift_speed"]).trends[0]
    assert stated.se == pytest.approx(math.sqrt(0.5 / np.sum((x - x.mean()) ** 2)))
    assert stated.p_value == pytest.approx(2 * stats.norm.sf(stated.slope / stated.se))


def test_three_residuals_near_a_line_make_no_trend_beyond_their_noise():
    # Heights untouched beside an angle misfit: z -0.27, -0.02, 0.38 over 40, 80, 160 segments. The
    # scale estimated on one degree of freedom (0.0007) had made the slope 68 of its standard errors
    # and "the heap_height_m residual grows with segments"; on the noise the slope is 0.46 of its se.
    t = table(np.zeros(3), segments=[40.0, 80.0, 160.0], difference=[-0.27, -0.02, 0.38],
              sim_se=np.full(3, 0.5**0.5), meas_se=np.full(3, 0.5**0.5))
    calm = residual_trends(t, ["segments"]).trends[0]
    assert calm.slope / calm.se == pytest.approx(0.46, abs=0.01) and not calm.significant
    # A trend of 6 noise sd across the three levels is still seen.
    steep = residual_trends(t.assign(difference=[-2.0, -0.4, 4.0]), ["segments"]).trends[0]
    assert steep.significant


def three_level_rates(realisations: int, seed: int = 2026, alpha: float = 0.05) -> dict[str, int]:
    """The trend test on three levels (40, 80, 160) with unit residual noise: false alarms of a right
    model, and detections of a trend of 3 noise sd across the levels."""
    rng = np.random.default_rng(seed)
    x = np.array([40.0, 80.0, 160.0])
    counts = {"realisations": realisations, "false_alarms": 0, "detections": 0}
    for key, size in (("false_alarms", 0.0), ("detections", 3.0)):
        for _ in range(realisations):
            d = size * (x - x[0]) / (x[-1] - x[0]) + rng.standard_normal(3)
            t = table(np.zeros(3), segments=x, difference=d, sim_se=np.full(3, 0.5**0.5),
                      meas_se=np.full(3, 0.5**0.5))
            counts[key] += bool(residual_trends(t, ["segments"], alpha=alpha).significant)
    return counts


def test_on_three_levels_the_trend_test_keeps_its_level_and_sees_a_steep_trend_often():
    """Over 400 realisations: at most the nominal 20 false alarms (the scale's floor makes the test
    conservative: 117 of 4000 measured), and a trend of 3 noise sd found in about 39 % (1553 of 4000;
    with the scale estimated on one degree of freedom it had been 545)."""
    counts = three_level_rates(400)
    assert counts["false_alarms"] <= 31, counts
    assert counts["detections"] >= 120, counts


def test_holm_matches_the_textbook_step_down():
    from statsmodels.stats.multitest import multipletests

    p = [0.01, 0.04, 0.03, 0.2, 0.005]
    assert holm(p) == pytest.approx(multipletests(p, method="holm")[1])


def test_holm_leaves_a_missing_p_value_out_of_the_family():
    from statsmodels.stats.multitest import multipletests

    p = [0.01, np.nan, 0.03, 0.2]
    adjusted = holm(p)
    assert np.isnan(adjusted[1])
    assert adjusted[[0, 2, 3]] == pytest.approx(multipletests([0.01, 0.03, 0.2], method="holm")[1])
    assert np.isnan(holm([np.nan, np.nan])).all() and len(holm([])) == 0


def test_reachability_flags_a_measurement_outside_every_design_point():
    rows = []
    for point, (a, b) in enumerate([(30.0, 20.0), (35.0, 24.0)]):
        rows += [{"point_index": point, "lift_speed": 0.05, "response": RESPONSE, "sim_mean": a, "sim_se": 0.3,
                  "meas_mean": 40.0, "meas_se": 1.0},
                 {"point_index": point, "lift_speed": 0.1, "response": RESPONSE, "sim_mean": b, "sim_se": 0.3,
                  "meas_mean": 24.5, "meas_se": 1.0}]
    comparison = pd.DataFrame(rows)
    ranges = design_ranges(comparison)
    assert list(ranges["low"]) == [30.0, 20.0] and list(ranges["high"]) == [35.0, 24.0]
    result = reachability(comparison)
    far, near = result.table.iloc[0], result.table.iloc[1]
    assert far["gap"] == 5.0 and far["z"] == pytest.approx(5.0 / math.sqrt(1.09)) and far["unreachable"]
    assert near["z"] == pytest.approx(0.5 / math.sqrt(1.09)) and not near["unreachable"]  # within its noise
    assert result.n_unreachable == 1
    # A surrogate's range without edge errors: the measurement's noise alone.
    surrogate = pd.DataFrame({"lift_speed": [0.05], "response": [RESPONSE], "low": [38.0], "high": [42.0]})
    inside = reachability(comparison, surrogate).table.iloc[0]
    assert inside["gap"] == -2.0 and inside["p_value"] == pytest.approx(stats.norm.sf(-2.0))


def test_parameter_drift_linear_model_known_answer():
    rng = np.random.default_rng(5)
    x = np.tile(np.linspace(0, 1, 6), 2)
    design = np.column_stack([np.ones(12), x])
    groups = ["slow"] * 6 + ["fast"] * 6
    se = np.full(12, 0.1)
    y = design @ [1.0, 2.0] + np.where(np.array(groups) == "fast", 0.5, 0.0) + rng.normal(0, 0.1, 12)
    result = parameter_drift(lambda th: design @ th, y, se, groups, [0.0, 0.0])
    rss = lambda a, b: float(np.sum(((b - a @ np.linalg.lstsq(a, b, rcond=None)[0]) / 0.1) ** 2))  # noqa: E731
    expected = rss(design, y) - rss(design[:6], y[:6]) - rss(design[6:], y[6:])
    assert result.dof == 2 and result.statistic == pytest.approx(expected, rel=1e-6)
    assert result.p_value < 1e-6 and result.theta_groups["fast"][0] == pytest.approx(1.5, abs=0.2)
    same = parameter_drift(lambda th: design @ th, design @ [1.0, 2.0] + rng.normal(0, 0.1, 12), se, groups, [0, 0])
    assert same.p_value > 0.001
    with pytest.raises(DemcalError, match="fewer than the 2 parameters"):
        parameter_drift(lambda th: design @ th, y, se, ["a"] + ["b"] * 11, [0, 0])


def test_error_rates_over_seeded_realisations():
    """Over 400 seeded realisations at alpha = 0.05: about 20 false alarms expected when the model is
    right (9 to 31 is 20 +- 2.5 binomial sd); the uncorrected chi-square is far above; the trend test,
    whose scale has a floor, at most at its level (3.2 % of 2000 measured); a linear trend of 3 noise
    sd across lift_speed is found nearly always."""
    counts = rates(400)
    assert 9 <= counts["chi2"] <= 31, counts
    assert counts["chi2_uncorrected"] > 60, counts
    assert counts["trend_any"] <= 31, counts
    assert counts["trend_detect"] >= 0.9 * 400, counts


def test_drift_and_reachability_false_alarms_over_seeded_realisations():
    """Over 200 realisations at alpha = 0.05 about 10 false alarms are expected (2 to 18 is 10 +- 2.5
    binomial sd); the reachability case is the worst one, so it may well stay below."""
    counts = drift_and_reach_rates(200)
    assert 2 <= counts["drift"] <= 18, counts
    assert counts["reach"] <= 18, counts
    assert counts["drift_detect"] > counts["drift"], counts


def _two_units(rng: np.random.Generator) -> pd.DataFrame:
    """A right model of two responses in different units, 6 conditions, 4 seeds and 4 replicates: the
    angle (deg) with seeds and lab scattering alike, the height (m) with the lab's scatter alone."""
    rows = []
    for c in range(6):
        for response, sigma_sim, sigma_meas in (("repose_angle_deg", 1.0, 1.0), ("heap_height_m", 1e-4, 4e-3)):
            sim, meas = rng.normal(0, sigma_sim, 4), rng.normal(0, sigma_meas, 4)
            sim_se, meas_se = sim.std(ddof=1) / 2, meas.std(ddof=1) / 2
            diff = sim.mean() - meas.mean()
            rows.append({"point_index": 0, "lift_speed": 0.01 * (c + 1), "response": response,
                         "sim_mean": sim.mean(), "sim_sd": sim.std(ddof=1), "sim_se": sim_se, "sim_n": 4,
                         "meas_mean": meas.mean(), "meas_sd": meas.std(ddof=1), "meas_se": meas_se, "meas_n": 4,
                         "difference": diff, "z_score": diff / math.hypot(sim_se, meas_se)})
    return pd.DataFrame(rows)


def test_noise_is_pooled_within_a_response_never_across_units():
    """The small-sample correction pools each noise's sd over the rows of one response: pooled over an
    angle and a height together, the height rows took the angle's ratio of the two noises (in deg^2).
    Over 600 realisations of a right model at alpha 0.05 about 30 false alarms are expected (14 to 46
    is 30 +- 3 binomial sd); pooled within each response there were 23, across the units 58."""
    alarms = sum(chi_square(_two_units(np.random.default_rng(5000 + i))).p_value < 0.05 for i in range(600))
    assert 14 <= alarms <= 46, alarms


def test_the_pooled_variance_of_a_mean_weighs_each_sampled_row_by_its_degrees_of_freedom():
    """One pooling serves the misfit tests and the calibration's Welch degrees of freedom: rows of one
    response pool s^2 weighted by n - 1 and divide by their own n; a known noise (df inf), a row of one
    replicate (df 0) and another response keep theirs; a leading axis of drawn sets is kept apart."""
    from demcal.diagnosis.misfit import pooled_variance_of_mean

    n = np.array([3.0, 5.0, 4.0, 1.0, 4.0])
    s2 = np.array([4.0, 1.0, 9.0, 7.0, 2.0])
    df = np.array([2.0, 4.0, np.inf, 0.0, 3.0])
    groups = ["angle", "angle", "angle", "angle", "height"]
    out = pooled_variance_of_mean(s2 / n, df, groups)
    pooled = (2 * 4.0 + 4 * 1.0) / 6
    assert out == pytest.approx([pooled / 3, pooled / 5, 9.0 / 4, 7.0, 2.0 / 4])
    both = pooled_variance_of_mean(np.stack([s2 / n, 2 * s2 / n]), df, groups)
    assert both == pytest.approx(np.stack([out, 2 * out]))


def test_one_pooled_variance_serves_lack_of_fit_stage_pure_error_and_the_mean_pooling():
    """`core.samples.pooled_variance` weighs by n - 1 and leaves out groups without a degree of freedom
    (n = 1, an sd not measured: dof 0 or nan); with none left it says nan on 0 dof, not 0."""
    from demcal.core.samples import pooled_variance

    var, dof = pooled_variance([4.0, 1.0, np.nan, 7.0], [2.0, 4.0, 0.0, np.nan])
    assert (var, dof) == (pytest.approx((2 * 4.0 + 4 * 1.0) / 6), 6)
    none, zero = pooled_variance([np.nan], [0.0])
    assert math.isnan(none) and zero == 0
    drawn, _ = pooled_variance(np.array([[4.0, 1.0], [8.0, 2.0]]), [2.0, 4.0])
    assert drawn == pytest.approx([2.0, 4.0])


def test_holm_corrects_across_every_response_a_diagnosis_tests():
    """Three responses against two condition variables, no trend: one chance in twenty of any
    "significant" trend in all six tests, not in each response's pair (14 % when Holm ran per response).
    Over 300 realisations about 15 expected or fewer (Holm is conservative); 30 is 15 + 4 binomial sd."""
    from demcal.diagnosis.misfit import trends_per_response

    rng = np.random.default_rng(11)
    grid = [(x1, x2) for x1 in range(4) for x2 in range(4)]
    hits = 0
    for _ in range(300):
        rows = [{"point_index": 0, "x1": x1, "x2": x2, "response": r, "sim_se": 0.5, "sim_sd": np.nan, "sim_n": 1,
                 "meas_se": 0.5, "meas_sd": np.nan, "meas_n": 1, "difference": rng.normal()}
                for x1, x2 in grid for r in ("a", "b", "c")]
        found = trends_per_response(pd.DataFrame(rows), ["x1", "x2"])
        assert len(found) == 6 and all(0 <= t["p_value"] <= t["p_holm"] <= 1 for t in found)
        hits += any(t["significant"] for t in found)
    assert hits <= 30, hits


def test_a_single_seed_leaves_the_seed_scatter_out_and_a_right_model_reads_as_misfit():
    """Why `demcal diagnose` warns of a misfit on one seed (docs/diagnosis.md): its seed scatter is
    unknown and left out of each z. Over 100 realisations of a right model (16 conditions, seed sd
    2 deg, 5 lab replicates of sd 1 deg) the chi-square flags nearly every one; with 5 seeds about 5."""
    rng = np.random.default_rng(2026)
    one = sum(chi_square(synthetic(rng, seeds=1, replicates=5, sigma_sim=2.0, via_compare=True)).p_value < 0.05
              for _ in range(100))
    five = sum(chi_square(synthetic(rng, seeds=5, replicates=5, sigma_sim=2.0)).p_value < 0.05 for _ in range(100))
    assert one >= 90 and five <= 12, (one, five)


def test_a_measurement_of_unknown_noise_is_not_judged_reachable_or_not():
    # One replicate, no sd: 5.5 against a design maximum of 4 (se 0.3) had read as z = 5, "unreachable".
    table = pd.DataFrame({"point_index": [0, 1, 2], "lift_speed": 0.05, "response": RESPONSE,
                          "sim_mean": [2.0, 3.0, 4.0], "sim_se": 0.3, "meas_mean": 5.5, "meas_se": np.nan})
    row = reachability(table).table.iloc[0]
    assert math.isnan(row["p_value"]) and not row["unreachable"]
    assert reachability(table.assign(meas_se=0.5)).table.iloc[0]["unreachable"]


if __name__ == "__main__":
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 2000
    k = int(sys.argv[2]) if len(sys.argv) > 2 else 5
    print(rates(n, seeds=k, replicates=k))
    print(drift_and_reach_rates(n))
    print(three_level_rates(2 * n))


def test_a_parameter_calibrated_to_an_end_of_its_range_is_said_to_be_there():
    from demcal.diagnosis.fitting import at_range_ends
    from demcal.diagnosis.search import range_end_note

    ranges = {"a": (0.1, 0.5), "b": (0.0, 6e4), "c": (1.0, 2.0)}
    ends = at_range_ends({"a": 0.5, "b": 1000.0, "c": 1.5}, ranges)
    assert ends == [{"parameter": "a", "value": 0.5, "low": 0.1, "high": 0.5, "end": "upper"}]
    # Within half a per cent of the span counts as the end; the rest is inside.
    assert [e["end"] for e in at_range_ends({"a": 0.1015, "b": 400.0}, ranges)] == ["lower"]
    assert range_end_note({"c": 1.5}, ranges) == ""
    assert range_end_note({"a": 0.5}, ranges).startswith(
        "a calibrates to the upper end of its range (0.5 in [0.1, 0.5]): the measurements pull it further")
    # Unless they do not bound it at all: its interval spans the range (it had read as a pull beside it).
    assert range_end_note({"a": 0.5}, ranges, intervals={"a": (0.3, 0.5)}).endswith("pull it further, so the "
                                                                                   "range is too narrow or the model "
                                                                                   "lacks an effect that this "
                                                                                   "parameter stands in for")
    assert range_end_note({"a": 0.5}, ranges, intervals={"a": (0.1, 0.5)}) == (
        "a calibrates to the upper end of its range (0.5 in [0.1, 0.5]), but its 68 % interval spans the whole "
        "range: the measurements do not bound it, and where it ends says nothing")


def test_the_misfit_tests_share_alpha_one_part_per_test():
    from demcal.diagnosis import misfit

    # The global chi2 is one test, each nested candidate's likelihood ratio one more.
    assert misfit.test_levels(0.05, 0) == (0.05, 0.0)
    assert misfit.test_levels(0.05, 1) == pytest.approx((0.025, 0.025))
    assert misfit.test_levels(0.05, 4) == pytest.approx((0.01, 0.04))
    assert sum(misfit.test_levels(0.05, 7)) == pytest.approx(0.05)


def test_correlated_responses_of_one_condition_are_weighed_together():
    # One heap's angle, height and spread move together: their z^2 summed had rejected a right model in
    # 12 % of sets at 0.05 (measured with three responses correlated at 0.85).
    from demcal.diagnosis import misfit

    rows = pd.DataFrame({"response": ["a", "h"], "z_score": [2.0, 2.0], "sim_sd": np.nan, "sim_n": 1,
                         "meas_sd": np.nan, "meas_n": 1, "sim_se": 1.0, "meas_se": 1.0})
    corr = np.array([[1.0, 0.8], [0.8, 1.0]])
    plain = misfit.chi_square(rows)
    assert plain.statistic == pytest.approx(8.0)
    # Known noises: z' R^-1 z, which for two equal z is 2 z^2 / (1 + r).
    joint = misfit.chi_square(rows, blocks=[(np.array([0, 1]), corr)])
    assert joint.statistic == pytest.approx(8.0 / 1.8) and joint.dof == plain.dof
    # Estimated on a few values each, the block is Hotelling's T^2 mapped to the chi-square of its tail:
    # a smaller score than the known noises give.
    sampled = rows.assign(sim_sd=1.0 * np.sqrt(5), sim_n=5, meas_sd=1.0 * np.sqrt(5), meas_n=5)
    loose = misfit.chi_square(sampled, blocks=[(np.array([0, 1]), corr)])
    # Welch: nu = (1 + 1)^2 / (1/4 + 1/4) = 8 for p = 2 responses: T^2 = nu p / (nu - p + 1) F(p, nu - p + 1).
    from scipy import stats

    expected = stats.chi2.isf(stats.f.sf((8.0 / 1.8) * 7 / 16, 2, 7), 2)
    assert loose.statistic == pytest.approx(expected) and loose.statistic < joint.statistic


def test_the_live_runs_weigh_their_responses_together_only_where_enough_runs_estimate_their_correlation():
    from demcal.diagnosis.misfit import MIN_CORRELATION_DF, response_blocks

    rng = np.random.default_rng(0)
    table = pd.DataFrame({"segments": np.repeat([40.0, 80.0, 160.0], 2), "response": ["a", "h"] * 3})

    def runs(seeds: int) -> pd.DataFrame:
        a = rng.normal(size=3 * seeds)
        return pd.DataFrame({"segments": np.repeat([40.0, 80.0, 160.0], seeds), "a": a,
                             "h": a + 0.3 * rng.normal(size=3 * seeds)})

    # 3 seeds at 3 conditions: 6 within-condition degrees of freedom, too few to weigh by.
    assert MIN_CORRELATION_DF > 3 * 3 - 3 and response_blocks(runs(3), table, ["segments"]) == []
    blocks = response_blocks(runs(10), table, ["segments"])
    assert [list(rows) for rows, _ in blocks] == [[0, 1], [2, 3], [4, 5]]
    assert all(corr.shape == (2, 2) and corr[0, 1] > 0.8 for _, corr in blocks)


def test_the_responses_correlation_is_a_correlation_and_the_labs_serves_a_deck_without_seed_noise():
    """Each pair from its own rows (replicates missing a response) had made a matrix with a negative
    eigenvalue, and a block's quadratic form below 0 hid a misfit; and a deterministic deck's runs
    estimate no correlation, so the lab's, given by its replicates, had been dropped with them."""
    from demcal.diagnosis.misfit import response_blocks, within_correlation

    rng = np.random.default_rng(1)
    rows = []
    for segments in (1.0, 2.0, 3.0, 4.0):
        for rep in range(1, 13):
            x = rng.standard_normal()
            pair = ({"a": x, "b": x} if rep <= 3 else {"b": x, "c": x} if rep <= 6 else {"a": x, "c": -x}
                    if rep <= 9 else dict(zip("abc", rng.standard_normal(3), strict=True)))
            rows.append({"segments": segments, "replicate": rep, **pair})
    corr = within_correlation(pd.DataFrame(rows), ["segments"], ["a", "b", "c"])
    assert corr is not None and np.linalg.eigvalsh(corr).min() > -1e-12
    # One run per span (no seed noise), ten specimens each whose two forces correlate at about 0.95.
    spans = [0.1, 0.2, 0.3, 0.4]
    runs = pd.DataFrame([{"span": s, "f": 1.0 + s, "p": 2.0 + s} for s in spans])
    noise = rng.standard_normal((len(spans), 10, 2))
    lab = pd.DataFrame([{"span": s, "replicate": k, "f": 1 + s + e[0], "p": 2 + s + 0.95 * e[0] + 0.3 * e[1]}
                        for s, block in zip(spans, noise, strict=True) for k, e in enumerate(block)])
    table = pd.DataFrame([{"span": s, "response": r, "sim_se": np.nan, "meas_se": 0.3} for s in spans for r in "fp"])
    blocks = response_blocks(runs, table, ["span"], lab)
    assert len(blocks) == 4 and all(block[0, 1] > 0.9 for _, block in blocks)
