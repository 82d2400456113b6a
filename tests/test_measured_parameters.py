"""Parameters measured apart from the experiment ([diagnosis] measured): each is one observation more
of its parameter in every calibration, checked in closed form on a known linear response; the misfit
test still looks along the effect's free direction; bad entries are refused; scenario realisations
draw the measured means."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from demcal.diagnosis import candidates as cand
from demcal.diagnosis import scenarios as sc
from demcal.diagnosis.fitting import LR_DRAWS, calibrate, held_out, reachability
from demcal.diagnosis.loop import confirmed_misfit
from demcal.diagnosis.settings import read_settings, with_measured
from demcal.diagnosis.surrogate import Surrogate
from demcal.errors import DemcalError
from demcal.experiments import load_study

SLOPE = 2.0     # response per unit of p, at both conditions
MEAS_SE = 0.1


def _surrogates() -> tuple[Surrogate, Surrogate]:
    """The current model (no parameter) and one with p in [0, 1], r = 10 + SLOPE p, fitted on nearly
    exact runs: the simulations' noise (1e-4) is negligible beside the measurements' (0.1)."""
    rng = np.random.default_rng(0)
    rows = [{"p": p, "c": c, "r": 10 + SLOPE * p + rng.normal(0, 1e-4)}
            for c in (1.0, 2.0) for p in np.repeat(np.linspace(0, 1, 5), 3)]
    runs = pd.DataFrame(rows)
    return (Surrogate().fit(runs[runs["p"] == 0], {}, ["c"], ["r"]),
            Surrogate().fit(runs, {"p": (0.0, 1.0)}, ["c"], ["r"]))


def _obs(p_true: float) -> pd.DataFrame:
    """Exact measurements of r at p_true at both conditions (noise known: no meas_n)."""
    return pd.DataFrame({"c": [1.0, 2.0], "response": "r", "meas_mean": 10 + SLOPE * p_true, "meas_se": MEAS_SE})


def test_a_measured_parameter_is_one_observation_more_in_closed_form():
    _, sur = _surrogates()
    obs = _obs(0.5)
    free = calibrate(sur, obs)
    assert free.values["p"] == pytest.approx(0.5, abs=1e-3)
    assert free.chi2 == pytest.approx(0.0, abs=1e-3) and free.n == 2
    # Each measurement of r gives p with se MEAS_SE / SLOPE = 0.05, both together 0.05 / sqrt(2); the
    # measurement of p itself says 0.3 +- 0.05. The calibration is their precision-weighted mean.
    prior_mean, prior_se = 0.3, 0.05
    data_var, prior_var = (MEAS_SE / SLOPE) ** 2 / 2, prior_se**2
    expect = (0.5 / data_var + prior_mean / prior_var) / (1 / data_var + 1 / prior_var)
    cal = calibrate(sur, obs, {"p": (prior_mean, prior_se)})
    assert cal.values["p"] == pytest.approx(expect, abs=2e-3)
    chi2 = 2 * (SLOPE * (expect - 0.5) / MEAS_SE) ** 2 + ((expect - prior_mean) / prior_se) ** 2
    assert cal.chi2 == pytest.approx(chi2, rel=0.02)
    assert (cal.n, cal.measured, cal.k, cal.dof) == (2, 1, 1, 2)
    # AICc counts the measured residuals only, as for every model of the same measurements: one
    # residual more than parameters leaves it undefined with or without the measurement.
    assert math.isinf(cal.aicc) and math.isinf(free.aicc)
    # A measurement of a parameter the model does not have changes nothing.
    other = calibrate(sur, obs, {"q": (0.0, 1.0)})
    assert other.values["p"] == pytest.approx(free.values["p"]) and other.n == 2


def test_the_held_out_fit_keeps_the_measurement():
    _, sur = _surrogates()
    obs = _obs(0.5)
    # One condition left to train on cannot both fit p and leave a residual: no held-out error without
    # a measurement. With one, p is pulled to 0.3 and misses the other condition by SLOPE * 0.2 /
    # MEAS_SE = 4 noise units; a loose one leaves the data in charge.
    assert held_out(sur, obs, ["c"]).empty
    tight = held_out(sur, obs, ["c"], {"p": (0.3, 1e-4)})
    assert np.abs(tight["z"].to_numpy(dtype=float)) == pytest.approx([4.0, 4.0], rel=0.02)
    loose = held_out(sur, obs, ["c"], {"p": (0.3, 10.0)})
    assert np.abs(loose["z"].to_numpy(dtype=float)).max() < 0.05


def test_the_misfit_test_looks_along_the_effects_free_direction():
    base, sur = _surrogates()
    obs = _obs(0.5)
    # Measured at 0 +- 0.02 (the effect absent): the measured fit can barely move, but the data lie
    # 10 noise units from the current model, and the misfit test must still see it.
    scored = cand.score("p", sur, obs, ["c"], one_sided=True, priors={"p": (0.0, 0.02)}, added=["p"], off={"p": 0.0})
    assert scored.calibration.values["p"] < 0.2
    current = cand.score("", base, obs, ["c"], priors={"p": (0.0, 0.02)})
    table = cand.candidate_table(current, [scored], min_delta_aicc=4.0)
    # Tested free of the measurement (switched off, then calibrated without it): the smallest p-value
    # its draws resolve.
    assert table.loc[0, "lr_p"] == scored.lr_p == pytest.approx(1 / (1 + LR_DRAWS))
    assert scored.lr_drop > 0
    # The ranking scores the measured fit: its chi2 carries the measurement's term.
    assert table.loc[0, "chi2"] == pytest.approx(scored.calibration.chi2)


@pytest.mark.parametrize("measured, match", [
    ('"nope.x" = [1.0, 0.1]', "neither a calibrated parameter nor a candidate's"),
    ('"conditions.sphere_radius" = [0.00215]', r"give \[mean, standard error\] as two numbers"),
    ('"conditions.sphere_radius" = ["a", 0.1]', r"give \[mean, standard error\] as two numbers"),
    ('"conditions.sphere_radius" = [0.00215, 0.0]', "standard error must be above 0"),
    ('"conditions.sphere_radius" = [0.003, 1e-5]', r"outside the range .* varies it over \[0.0018, 0.0024\]"),
])
def test_bad_measured_entries_are_refused(tmp_path, measured, match):
    text = Path("studies/scenarios/heap-size.toml").read_text()
    start = text.index("measured = ")
    end = text.index("\n", start)
    path = tmp_path / "heap-size.toml"
    path.write_text(text[:start] + f"measured = {{ {measured} }}" + text[end:])
    with pytest.raises(DemcalError, match=match):
        read_settings(load_study(path), ["repose_angle_deg"])


def test_the_shipped_study_states_its_segments_measured_thickness():
    settings = read_settings(load_study("studies/scenarios/heap-size.toml"), ["repose_angle_deg"])
    mean, se = settings.measured["conditions.sphere_radius"]
    # The reference paper's 300 stalks: diameter sd 1.07 mm, so the mean radius to 1.07 / 2 / sqrt(300) mm.
    assert mean == 0.00215 and se == pytest.approx(1.07e-3 / 2 / math.sqrt(300), rel=0.01)


def test_a_realisation_draws_the_measured_means_around_the_values_the_pool_was_made_with():
    rng = np.random.default_rng(3)
    measured = {"a": (1.0, 0.1), "b": (5.0, 0.5)}
    draws = [sc.measured_draw(measured, {"b": 6.0, "c": "sjkr"}, rng) for _ in range(2000)]
    a = np.array([d["a"][0] for d in draws])
    b = np.array([d["b"][0] for d in draws])
    # 2000 draws: the mean's sd is 0.0022 (a) and 0.011 (b); the sd's relative sd about 1.6 %.
    assert a.mean() == pytest.approx(1.0, abs=0.01) and a.std() == pytest.approx(0.1, rel=0.08)
    assert b.mean() == pytest.approx(6.0, abs=0.05) and b.std() == pytest.approx(0.5, rel=0.08)
    assert all(d["a"][1] == 0.1 and d["b"][1] == 0.5 for d in draws)


def _live(sd: float, seeds: int = 4) -> pd.DataFrame:
    """Live runs at two conditions whose mean is 10.8 with sd `sd` over `seeds` seeds (symmetric values)."""
    half = np.linspace(-1.0, 1.0, seeds)
    spread = half * sd / half.std(ddof=1)
    return pd.DataFrame({"c": np.repeat([1.0, 2.0], seeds), "r": np.tile(10.8 + spread, 2)})


def test_the_live_confirmation_counts_the_measurement_as_the_calibration_does():
    # Two conditions run live at p = 0.4 (four seeds of sd 0.1: means 10.8 +- 0.05) against
    # measurements of 11.0 +- 0.1 taken as known: each residual is 0.2 / sqrt(0.0125) = 1.79 noise
    # units, its t tail (3 dof from the seeds, Welch) mapped to a normal score a little smaller.
    runs, obs = _live(0.1), _obs(0.5)
    plain = confirmed_misfit(runs, obs, ["c"], {"p": 0.4})
    z = 0.2 / math.sqrt(0.0125)
    nu = 0.0125**2 / (0.05**4 / 3)
    mapped = stats.norm.isf(stats.t.sf(z, nu))
    assert plain["confirmed_chi2"] == pytest.approx(2 * mapped**2)
    assert plain["confirmed_chi2"] < 2 * z**2
    assert plain["confirmed_dof"] == 1
    assert plain["confirmed_p"] == pytest.approx(stats.chi2.sf(2 * mapped**2, 1))
    # p measured at 0.3 +- 0.05 adds (0.1 / 0.05)^2 = 4 and a degree of freedom.
    both = confirmed_misfit(runs, obs, ["c"], {"p": 0.4}, {"p": (0.3, 0.05), "q": (1.0, 1.0)})
    assert both["confirmed_chi2"] == pytest.approx(2 * mapped**2 + 4.0)
    assert both["confirmed_dof"] == 2
    # A condition run on one seed against a measurement of unknown noise has no z: it adds to neither.
    one = pd.concat([runs, pd.DataFrame({"c": [3.0], "r": [10.8]})], ignore_index=True)
    third = pd.concat([obs, pd.DataFrame({"c": [3.0], "response": ["r"], "meas_mean": [11.0],
                                          "meas_se": [math.nan]})], ignore_index=True)
    assert confirmed_misfit(one, third, ["c"], {"p": 0.4}) == plain


def test_a_true_model_confirmed_against_few_replicates_reads_as_within_noise_on_average():
    """Measurements of 6 replicates whose sd is estimated from them, a deterministic deck (one run
    each, no seed noise) exactly at the truth: the plain sum of z^2 overshoots its dof by about (n - 1) / (n - 3) =
    1.67 x; the confirmation's mapped z keep the chi2 at its dof. 400 noise realisations."""
    rng = np.random.default_rng(5)
    conditions, n, sd = np.arange(8.0), 6, 0.04
    runs = pd.DataFrame({"c": conditions, "r": 1.0})
    chi2, plain = [], []
    for _ in range(400):
        values = 1.0 + sd * rng.standard_normal((len(conditions), n))
        obs = pd.DataFrame({"c": conditions, "response": "r", "meas_mean": values.mean(axis=1),
                            "meas_sd": values.std(axis=1, ddof=1), "meas_n": n})
        obs["meas_se"] = obs["meas_sd"] / math.sqrt(n)
        chi2.append(confirmed_misfit(runs, obs, ["c"], {})["confirmed_chi2"])
        plain.append(float((((obs["meas_mean"] - 1.0) / obs["meas_se"]) ** 2).sum()))
    assert np.mean(plain) / len(conditions) == pytest.approx(5 / 3, rel=0.12)
    assert np.mean(chi2) / len(conditions) == pytest.approx(1.0, rel=0.12)


def test_a_scenario_may_know_more_parameters_apart_checked_as_the_studys_own():
    known = {s.name: s for s in sc.load_scenarios(Path("studies/scenarios/general.toml"))}
    scenario = known["plate-friction-tube-rf-known"]
    settings = read_settings(load_study(scenario.study), ["repose_angle_deg"])
    rf = "contacts.stalk-stalk.rolling_friction"
    more = with_measured(settings, scenario.measured, "scenario measured")
    assert more.measured[rf] == (0.25, 0.036)
    assert more.measured["conditions.sphere_radius"] == settings.measured["conditions.sphere_radius"]
    # Checked before anything is recorded (`scenario_settings` runs first in `scenarios record`).
    wrong = dataclasses.replace(scenario, measured={"nope": [1.0, 0.1]})
    with pytest.raises(DemcalError, match="scenario plate-friction-tube-rf-known measured nope: neither"):
        sc.scenario_settings(wrong, settings)
    assert sc.scenario_settings(scenario, settings).measured == more.measured
    with pytest.raises(DemcalError, match='scenario plate-friction-tube-rf-known measured: give an inline table'):
        sc.scenario_settings(dataclasses.replace(scenario, measured=[0.25, 0.036]), settings)
    with pytest.raises(DemcalError, match=r"scenario measured contacts.stalk-stalk.rolling_friction: the measured "
                                          r"mean 0.9 lies outside"):
        with_measured(settings, {rf: [0.9, 0.1]}, "scenario measured")


def test_a_measurement_between_the_grid_points_of_a_steep_surface_is_reached():
    """A deterministic deck's surface has almost no error of its own, so against a small measurement
    noise the nearest of 21 grid levels can sit several noise units away; the surface passes through
    every value between its grid predictions, so such a measurement is reached (closest_z 0). One
    beyond the range is not."""
    _, sur = _surrogates()
    obs = pd.DataFrame({"c": [1.0, 2.0], "response": "r", "meas_mean": [10 + SLOPE * 0.525, 10 + SLOPE * 1.5],
                        "meas_se": 1e-3})
    reach = reachability(sur, obs, levels=21)
    z_grid = SLOPE * 0.025 / 1e-3  # the nearest grid level, 0.5 or 0.55, in noise units
    assert z_grid > 10
    assert reach["closest_z"].iloc[0] == 0.0 and not reach["unreachable"].iloc[0]
    assert reach["unreachable"].iloc[1] and reach["closest_z"].iloc[1] < -100


def test_reachability_over_many_measurements_is_holm_corrected():
    """Six measurements each 2.1 noise units beyond the surface's reach: one alone would be flagged
    (one-sided p 0.018), but six such are what chance gives among six (Holm p 0.11). Each had been
    flagged on its own at |z| > 1.96, so a right model with nine measurements at the edge of its range
    read as "unreachable" in one case of five."""
    _, sur = _surrogates()
    beyond = 10 + SLOPE + 2.1 * MEAS_SE
    reach = reachability(sur, pd.DataFrame({"c": [1.0, 2.0] * 3, "response": "r", "meas_mean": beyond,
                                            "meas_se": MEAS_SE}))
    assert reach["closest_z"].to_numpy() == pytest.approx(-2.1, abs=0.01)
    assert reach["p_value"].to_numpy() == pytest.approx(stats.norm.sf(2.1), abs=1e-3)
    assert not reach["unreachable"].any() and reach["p_holm"].min() == pytest.approx(6 * stats.norm.sf(2.1), abs=5e-3)
    one = reachability(sur, pd.DataFrame({"c": [1.0], "response": "r", "meas_mean": [beyond], "meas_se": MEAS_SE}))
    assert one["unreachable"].iloc[0]


def test_with_two_varied_variables_each_observation_is_held_out_once_per_variable():
    rng = np.random.default_rng(1)
    rows = [{"p": p, "c": c, "w": w, "r": 10 + SLOPE * p + c + 2 * w + rng.normal(0, 1e-4)}
            for c in (1.0, 2.0) for w in (1.0, 2.0) for p in np.repeat(np.linspace(0, 1, 5), 3)]
    sur = Surrogate().fit(pd.DataFrame(rows), {"p": (0.0, 1.0)}, ["c", "w"], ["r"])
    grid = [(c, w) for c in (1.0, 2.0) for w in (1.0, 2.0)]
    obs = pd.DataFrame({"c": [c for c, _ in grid], "w": [w for _, w in grid], "response": "r",
                        "meas_mean": [10 + SLOPE * 0.5 + c + 2 * w + 0.1 * k for k, (c, w) in enumerate(grid)],
                        "meas_se": MEAS_SE})
    rows = held_out(sur, obs, ["c", "w"])
    assert len(rows) == 8 and (rows.groupby("observation").size() == 2).all()
    # Each row predicts the observation it names: at its variable's level.
    for _, row in rows.iterrows():
        assert obs.iloc[int(row["observation"])][row["variable"]] == row["level"]
