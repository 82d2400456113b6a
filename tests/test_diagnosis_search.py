"""The effect search on designs with known answers: synthetic responses stand in for the engine's
runs over the real design of a real study, so every step (surrogates, joint calibration, held-out
error, AICc, verdict, suggested series) is checked against a truth the test sets."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pandas as pd
import pytest

from demcal.diagnosis import candidates as cand
from demcal.diagnosis import scenarios as sc
from demcal.diagnosis.fitting import Calibration, calibrate
from demcal.diagnosis.search import observations, search
from demcal.diagnosis.settings import read_settings
from demcal.diagnosis.simulations import data_points, label, seeds_for
from demcal.diagnosis.surrogate import Surrogate
from demcal.errors import DemcalError
from demcal.experiments import load_study

RF = "contacts.stalk-stalk.rolling_friction"
CED = "physics.cohesion_energy_density"
PLATE = "physics.plate_friction_ratio"
NOISE = {"repose_angle_deg": 1.0, "heap_height_m": 0.0005}


def truth(params: dict, segments: float, response: str) -> float:
    """A made-up response law: rolling friction raises both responses everywhere; cohesion raises
    them more on small heaps; a slippery plate lowers the angle on large heaps only."""
    rf, ced, plate = params.get(RF, 0.3), params.get(CED, 0.0), params.get(PLATE, 1.0)
    s = segments / 100.0
    if response == "repose_angle_deg":
        return 20 + 20 * rf + 8e-4 * ced / s + 6 * (plate - 1) * s
    return 0.02 + 0.01 * rf + 1.5e-7 * ced / s + 0.002 * (plate - 1)


@pytest.fixture(scope="module")
def setup():
    # Four seeds, whatever the study file says: these known answers are for a design of that size.
    study = dataclasses.replace(load_study("studies/scenarios/heap-size.toml"), seeds=[1, 2, 3, 4])
    # Candidates with as many seeds as the base: with one, a candidate's surfaces carry seed noise of
    # their own that a calibration can exploit (docs/diagnosis.md, "Limits").
    settings = dataclasses.replace(read_settings(study, list(NOISE)), responses=list(NOISE),
                                   candidate_seeds=list(study.seeds))
    rng = np.random.default_rng(1)
    rows, run = [], 0
    for name, effect in settings.candidates.items():
        for lbl, point in data_points(settings, study, [effect]):
            model = label([effect]) if lbl != "base" else "base"
            seeds = seeds_for(settings, study, [] if model == "base" else [effect])
            for segments in study.conditions["segments"]:
                for seed in seeds:
                    run += 1
                    row = {"model": model, **point, "segments": float(segments), "seed": seed, "run_id": f"r{run}"}
                    for response, sd in NOISE.items():
                        law = dict(point)
                        if name == "rolling_model" and model != "base":
                            law[RF] = point[RF] * 1.1  # cdt rolls a little harder everywhere
                        row[response] = truth(law, segments, response) + rng.normal(0, sd)
                    rows.append(row)
    sims = pd.DataFrame(rows).drop_duplicates("run_id")
    return study, settings, sims


def measurements(study, hidden: dict, replicates: int = 4, seed: int = 0, levels=None) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    rows = []
    for segments in levels or study.conditions["segments"]:
        for response, sd in NOISE.items():
            v = truth({RF: 0.25, **hidden}, segments, response) + rng.normal(0, sd, replicates)
            rows.append({"segments": float(segments), "response": response, "meas_mean": v.mean(),
                         "meas_sd": v.std(ddof=1), "meas_se": v.std(ddof=1) / math.sqrt(replicates),
                         "meas_n": replicates})
    return pd.DataFrame(rows)


def test_the_quadratic_surrogate_recovers_a_known_surface():
    x = np.repeat(np.linspace(0.1, 0.5, 5), 3)
    y = 3 + 2 * x - 4 * x**2 + np.random.default_rng(0).normal(0, 0.01, len(x))
    runs = pd.DataFrame({"p": x, "c": 1.0, "r": y})
    sur = Surrogate().fit(runs, {"p": (0.1, 0.5)}, ["c"], ["r"])
    mean, se = sur.predict([0.3], (1.0,), "r")
    assert mean == pytest.approx(3 + 0.6 - 0.36, abs=0.01)
    assert 0 < se < 0.01
    assert sur.noise_sd((1.0,), "r") == pytest.approx(0.01, rel=0.5)


def test_the_surfaces_lack_of_fit_is_tested_on_the_degrees_of_freedom_of_the_noise_it_uses():
    """A cubic fitted by a quadratic, 5 levels x 3 seeds, with the seed noise pooled over more runs
    (15 more seeds at the centre, as a candidate's design adds): the F test takes the pooled noise's
    degrees of freedom (24), not the surface's own pure error's (10). Known answer from numpy's
    polynomial fit and scipy's F."""
    from scipy import stats

    from demcal.diagnosis.surrogate import pooled_noise

    rng = np.random.default_rng(4)

    def law(x):
        return 3 + 2 * x - 4 * x**2 + 40 * (x - 0.3) ** 3 + rng.normal(0, 0.05, len(x))

    x = np.repeat(np.linspace(0.1, 0.5, 5), 3)
    runs = pd.DataFrame({"p": x, "c": 1.0, "r": law(x)})
    more = pd.DataFrame({"p": 0.3, "c": 1.0, "r": law(np.full(15, 0.3))})
    noise = pooled_noise(pd.concat([runs, more]), ["p"], ["c"], ["r"])
    fit = Surrogate().fit(runs, {"p": (0.1, 0.5)}, ["c"], ["r"], noise=noise).fits[((1.0,), "r")]
    y = runs["r"].to_numpy()
    resid_ss = float(((y - np.polyval(np.polyfit(x, y, 2), x)) ** 2).sum())
    pure_ss = float(runs.groupby("p")["r"].apply(lambda v: ((v - v.mean()) ** 2).sum()).sum())
    f_ratio = ((resid_ss - pure_ss) / 2) / fit.noise_var
    assert fit.noise_df == pytest.approx(24)
    assert fit.lack_of_fit_p == pytest.approx(float(stats.f.sf(f_ratio, 2, 24)), rel=1e-6)
    assert fit.lack_of_fit_p != pytest.approx(float(stats.f.sf(f_ratio, 2, 10)), rel=1e-3)


def test_joint_calibration_recovers_the_base_parameter_and_rarely_flags_a_correct_model(setup):
    study, settings, sims = setup
    found = [search(settings, study, measurements(study, {}, seed=r), sims, []) for r in range(20)]
    values = [f.current.calibration.values[RF] for f in found]
    assert float(np.median(values)) == pytest.approx(0.25, abs=0.02)
    # The misfit test at alpha 0.05 on a model that is right: binomial(20, 0.05) exceeds 3 in 1.6% of runs.
    assert sum(f.verdict.status != "fits" for f in found) <= 3
    # Cohesion calibrated to 0 (absent) makes no bias of its shift: the bias table says which are so.
    absent = [bool(f.bias.loc[f.bias["effect"] == "cohesion", "effect_absent"].iloc[0]) for f in found]
    unchanged = [bool(f.asks.loc[f.asks["effect"] == "cohesion", "unchanged"].all()) for f in found]
    assert absent == unchanged and any(absent)


def test_hidden_cohesion_is_found_and_ranked_first(setup):
    study, settings, sims = setup
    found = search(settings, study, measurements(study, {CED: 15000.0}), sims, [])
    assert found.verdict.status == "effect", found.verdict.reason
    assert found.verdict.effect == "cohesion"
    assert found.candidates.iloc[0]["effect"] == "cohesion"
    best = found.scored["cohesion"].calibration
    assert best.values[CED] == pytest.approx(15000.0, rel=0.2)
    assert best.values[RF] == pytest.approx(0.25, abs=0.03)
    # Calibrating without cohesion pushed rolling friction up to make up the heap.
    shift = found.bias[(found.bias["effect"] == "cohesion")]["shift"].iloc[0]
    assert shift < -0.02 and not found.bias.loc[found.bias["effect"] == "cohesion", "effect_absent"].any()


def test_measured_responses_the_study_does_not_compare_are_named_in_the_note(setup):
    study, settings, sims = setup
    summary = measurements(study, {})
    summary = pd.concat([summary, summary.iloc[:1].assign(response="n_particles", meas_mean=720.0)], ignore_index=True)
    obs = observations(summary, study, settings.responses)
    assert sorted(obs["response"].unique()) == sorted(NOISE) and obs.attrs["not_compared"] == ["n_particles"]
    note = search(settings, study, obs, sims, []).noise_note
    assert note.startswith("the measurements of n_particles are not compared: the study's [diagnosis] responses "
                           "are repose_angle_deg, heap_height_m")


def test_a_slippery_plate_is_told_from_cohesion(setup):
    study, settings, sims = setup
    found = search(settings, study, measurements(study, {PLATE: 0.6}), sims, [])
    assert found.verdict.effect == "plate_friction", found.verdict.reason


def test_one_heap_size_cannot_tell_the_candidates_apart(setup):
    study, settings, sims = setup
    found = search(settings, study, measurements(study, {CED: 30000.0}, levels=[80]), sims, [])
    assert found.verdict.status == "tie"
    assert found.verdict.suggested_series == ["segments"]
    assert "add a series in segments" in found.verdict.reason


def test_an_effect_outside_the_candidates_ends_unexplained(setup):
    study, settings, sims = setup
    obs = measurements(study, {})
    # A response law no candidate has: the angle of the middle heap alone is 6 noise units high.
    obs.loc[(obs["segments"] == 80) & (obs["response"] == "repose_angle_deg"), "meas_mean"] += 6 * 0.5
    found = search(settings, study, obs, sims, [])
    assert found.verdict.status in ("unexplained", "tie"), found.verdict.reason


def test_measurements_at_an_unsimulated_condition_are_refused(setup):
    study, settings, sims = setup
    obs = measurements(study, {}, levels=[120])
    with pytest.raises(DemcalError, match=r"no simulations of .* at segments = 120"):
        search(settings, study, obs, sims, [])


def test_a_measured_condition_is_the_studys_level_up_to_rounding(setup):
    # A CSV written by a spreadsheet may carry 80.00000000001 for 80: it is the level (as `compare` matches
    # it); 120 is not, and is refused with the levels that are simulated, before any design runs.
    study, _, _ = setup
    summary = pd.DataFrame({"segments": [80.00000000001, 160.0], "response": "heap_height_m", "meas_mean": 0.02,
                            "meas_se": 0.001, "meas_sd": 0.002, "meas_n": 4})
    obs = observations(summary, study, ["heap_height_m"])
    assert list(obs["segments"]) == [80.0, 160.0]
    with pytest.raises(DemcalError, match=r"segments = 120 is not a level of the study's series \(it simulates "
                                          r"segments = 40, 80, 160\)"):
        observations(summary.assign(segments=[80.0, 120.0]), study, ["heap_height_m"])


def test_a_realisation_draws_distinct_replicates_and_skips_unmeasured_angles():
    pool = pd.DataFrame({"segments": [40.0] * 6 + [80.0] * 6, "seed": list(range(12)),
                         "repose_angle_deg": [np.nan] * 5 + [20.0] + list(np.arange(6.0)),
                         "heap_height_m": np.arange(12.0)})
    obs = sc.realise(pool, ["segments"], ["repose_angle_deg", "heap_height_m"], np.random.default_rng(0), 4)
    assert set(zip(obs["segments"], obs["response"], strict=True)) == {
        (40.0, "heap_height_m"), (80.0, "repose_angle_deg"), (80.0, "heap_height_m")}
    assert (obs["meas_n"] == 4).all()


def test_rates_count_against_the_criteria():
    scenario = sc.Scenario("s", study=None, hidden={}, truth={}, expect="fits")
    rows = pd.DataFrame({"misfit": [True] + [False] * 19, "status": ["fits"] * 20, "named": [None] * 20,
                         "suggested": [""] * 20})
    assert sc.rates(rows, scenario) == [{"scenario": "s", "criterion": "misfit flagged (at most 2/20)", "count": 1,
                                         "of": 20, "passes": True}]
    rows["misfit"] = True
    assert sc.rates(rows, scenario)[0]["passes"] is False
    assert sc.rates(rows, dataclasses.replace(scenario, criteria=False))[0]["passes"] is None  # reported only


def test_the_fit_with_the_true_effect_added_is_held_to_16_of_20():
    scenario = sc.Scenario("s", study=None, hidden={}, truth={}, expect="effect", effect="cohesion")
    rows = pd.DataFrame({"misfit": [True] * 20, "status": ["effect"] * 20, "named": ["cohesion"] * 20,
                         "suggested": [""] * 20, "true_first": [True] * 20,
                         "after_chi2_per_dof": [1.0] * 16 + [2.0] * 4,
                         "after_held_out_rmse_z": [1.0] * 15 + [np.nan] + [2.0] * 4})
    passes = {r["criterion"]: r["passes"] for r in sc.rates(rows, scenario)}
    assert passes["chi2/dof <= 1.5 with it"] is True
    # A realisation whose held-out error could not be computed does not count as within it.
    assert passes["held-out RMSE <= 1.3 x noise with it"] is False


def test_calibration_stays_inside_the_ranges(setup):
    study, settings, sims = setup
    from demcal.diagnosis.search import surrogate

    sur = surrogate(sims, settings, study, [], {})
    obs = measurements(study, {RF: 2.0})  # far beyond the range: the closest point is the upper bound
    cal = calibrate(sur, obs)
    assert cal.values[RF] == pytest.approx(0.5)


@pytest.mark.parametrize(("keys", "match"), [
    ("replicates = 1", "replicates: must be >= 2"),
    ("replicates = 2.5", "replicates: must be a whole number"),
    ("pool_seeds = 5\nreplicates = 10", "pool_seeds: must be >= 10"),
    ("critera = false", "critera: unknown key"),
    ("criteria = 0", "criteria: must be true or false"),
])
def test_a_scenario_draws_no_more_replicates_than_its_pool_holds(tmp_path, keys: str, match: str):
    (tmp_path / "scenarios.toml").write_text(f'[x]\nstudy = "study.toml"\nexpect = "fits"\n{keys}\n')
    with pytest.raises(DemcalError, match=match):
        sc.load_scenarios(tmp_path / "scenarios.toml")
    (tmp_path / "scenarios.toml").write_text('[x]\nstudy = "study.toml"\nexpect = "fits"\npool_seeds = 20\n'
                                             'replicates = 10\n[y]\npool = "x"\nexpect = "tie"\n')
    x, y = sc.load_scenarios(tmp_path / "scenarios.toml")
    assert (x.pool_seeds, x.replicates) == (20, 10)
    assert y.replicates == 10  # a scenario on another's pool measures as many heaps, unless it says
    (tmp_path / "scenarios.toml").write_text('[x]\nstudy = "study.toml"\nexpect = "fits"\npool_seeds = 20\n'
                                             '[y]\npool = "x"\nexpect = "fits"\nreplicates = 20\n'
                                             '[z]\npool = "x"\nexpect = "fits"\nreplicates = 21\n')
    with pytest.raises(DemcalError, match=r"\[z\] replicates \(of x's pool\): must be <= 20"):
        sc.load_scenarios(tmp_path / "scenarios.toml")
    # Another file beside it may draw from its pools (with more heaps, say), and only from those.
    (tmp_path / "scenarios.toml").write_text('[x]\nstudy = "study.toml"\nexpect = "fits"\npool_seeds = 20\n')
    (tmp_path / "more.toml").write_text('[y]\npool = "x"\nexpect = "fits"\nreplicates = 20\n')
    (y,) = sc.load_scenarios(tmp_path / "more.toml")
    assert (y.pool_name, y.replicates, y.study) == ("x", 20, tmp_path / "study.toml")
    (tmp_path / "more.toml").write_text('[y]\npool = "w"\nexpect = "fits"\n')
    with pytest.raises(DemcalError, match="'w' is not a scenario defined above"):
        sc.load_scenarios(tmp_path / "more.toml")


@pytest.mark.parametrize(("text", "match"), [
    ("", "no scenarios"),
    ('[study]\nname = "small"\n[repose]\nsegments = 100\n', "a study file, not a scenarios file"),
    ("[x\nstudy = 1\n", "not valid TOML"),
    ('[x]\nstudy = "study.toml"\nexpect = "fits"\n[y]\npool = "x"\nexpect = "tie"\nlevels = { segments = 80 }\n',
     r"\[y\] levels segments: a list of numbers, e.g. segments = \[80, 160\] \(got 80\)"),
    ('[x]\nstudy = "study.toml"\nexpect = "fits"\n[y]\npool = "x"\nexpect = "tie"\nlevels = [80]\n',
     r"\[y\] levels: a table of condition = \[levels\]"),
])
def test_a_scenario_file_that_cannot_be_read_as_scenarios_says_why(tmp_path, text: str, match: str):
    (tmp_path / "scenarios.toml").write_text(text)
    with pytest.raises(DemcalError, match=match):
        sc.load_scenarios(tmp_path / "scenarios.toml")


def test_a_scenario_is_checked_against_its_study_and_pool(setup):
    # A misspelt hidden or true value would be ignored by the check, and its power prediction made
    # without it; a level the study does not vary, or the pool does not hold, would measure nothing.
    study = setup[0]
    pool = pd.DataFrame({"segments": [40.0, 80.0, 160.0], "seed": [101, 101, 101]})
    good = sc.Scenario("c", study=study.path, hidden={"physics.cohesion": "sjkr",
                                                      "physics.cohesion_energy_density": 5e4},
                       truth={RF: 0.25}, expect="effect", effect="cohesion", levels={"segments": [80.0, 160.0]})
    sc.check_against(good, study, pool)
    for bad, match in [
        ({"hidden": {"physics.cohesion_energy_densty": 5e4}}, r"scenario c \(hidden / truth\).*cohesion_energy_densty"),
        ({"truth": {"contacts.stalk-stalk.rolling_frictio": 0.25}},
         "rolling_frictio: not a parameter of experiment repose \\(did you mean"),
        ({"levels": {"lift_speed": [0.05]}}, "levels: lift_speed is not a condition series of heap-size.toml"),
        ({"levels": {"segments": [100.0]}},
         r"levels segments: 100 is not in the pool of c \(its levels: 40, 80, 160\)"),
    ]:
        with pytest.raises(DemcalError, match=match):
            sc.check_against(dataclasses.replace(good, **bad), study, pool)


def test_a_pool_recorded_at_other_hidden_or_true_values_is_refused(tmp_path, capsys):
    # scenarios.toml's cohesion at 6e4 J/m3 instead of the 5e4 its pool was recorded at, or another true
    # rolling friction: the check had drawn from the old pool and predicted the power of the new values.
    # The pool's ids are planned with the build it names (no LIGGGHTS needed).
    import json
    import shutil
    from pathlib import Path

    from demcal.cli import main

    rec = Path("studies/scenarios/recorded")
    shipped = {s.name: s for s in sc.load_scenarios(Path("studies/scenarios/scenarios.toml"))}
    good = shipped["cohesion-heap-size"]
    study = load_study(good.study)
    pool = pd.read_csv(rec / "cohesion-heap-size-pool.csv", dtype={"run_id": str})
    build = json.loads(sc.pool_build_path(rec, "cohesion-heap-size").read_text())
    sc.check_pool_runs(good, study, pool, build)
    for bad in ({"hidden": {**good.hidden, "physics.cohesion_energy_density": 6e4}}, {"truth": {RF: 0.3}}):
        with pytest.raises(DemcalError, match=r"120 of the 120 runs of the pool of cohesion-heap-size are not runs"):
            sc.check_pool_runs(dataclasses.replace(good, **bad), study, pool, build)
    # Through the command, on a copy of the file with the value edited.
    for name in ("scenarios.toml", "heap-size.toml"):
        shutil.copy(Path("studies/scenarios") / name, tmp_path / name)
    shutil.copytree(rec, tmp_path / "recorded")
    edited = tmp_path / "scenarios.toml"
    edited.write_text(edited.read_text().replace('"physics.cohesion_energy_density" = 50000.0 }',
                                                 '"physics.cohesion_energy_density" = 60000.0 }', 1))
    assert main(["scenarios", "check", str(edited), "--only", "cohesion-heap-size", "--realisations", "1",
                 "--runs-dir", str(tmp_path / "runs")]) == 2
    assert "are not runs of the scenario as its file now gives hidden and truth" in capsys.readouterr().err


def test_a_scenario_whose_effect_the_study_never_tries_is_refused_before_it_is_recorded(setup):
    study, settings, _ = setup
    tried = sc.Scenario("c", study=study.path, hidden={}, truth={}, expect="effect", effect="cohesion")
    sc.scenario_settings(tried, settings)
    untried = dataclasses.replace(tried, name="r", effect="rolling_model")
    with pytest.raises(DemcalError, match="effect 'rolling_model' is not a candidate of heap-size.toml "
                                          r"\(its candidates: cohesion, plate_friction"):
        sc.scenario_settings(untried, settings)


def test_the_simulation_share_weighs_each_residual_alike():
    from demcal.diagnosis.search import simulation_share

    res = pd.DataFrame({"sim_se": [1.0, 0.0, 3.0, np.nan], "meas_se": [1.0, 2.0, 1.0, 1.0]})
    assert simulation_share(res) == pytest.approx((0.5 + 0.0 + 0.9) / 3)
    assert np.isnan(simulation_share(res.iloc[[3]]))


def _misfit_base() -> tuple[cand.Scored, pd.DataFrame]:
    """A current model 3 noise units off at each of three heap sizes, and its residuals."""
    res = pd.DataFrame({"segments": [40.0, 80.0, 160.0], "response": "heap_height_m", "z_score": [3.0, -3.0, 3.0],
                        "difference": [1.0, -1.0, 1.0], "sim_mean": [2.0, 1.0, 2.0], "sim_se": 0.1,
                        "meas_mean": 1.0, "meas_se": 0.3, "meas_sd": 0.6, "meas_n": 4})
    base = cand.Scored("", Calibration({RF: 0.3}, chi2=27.0, n=3, k=1, residuals=res, neg2_log_lik=27.0),
                       pd.DataFrame(columns=["variable", "level", "response", "z"]))
    return base, res


def test_a_winner_must_be_clear_of_a_close_runner_up_even_one_that_fails_the_thresholds():
    base, res = _misfit_base()
    best = Calibration({RF: 0.3}, chi2=1.0, n=3, k=2, residuals=res, neg2_log_lik=1.0)

    def table(second_aicc: float) -> pd.DataFrame:
        return pd.DataFrame({"effect": ["a", "b"], "clears": [True, False], "aicc": [10.0, second_aicc],
                             "delta_aicc": [-17.0, second_aicc - 27.0], "held_out_rmse_z": [1.0, 1.5],
                             "excess_explained": [1.0, 0.9], "lr_p": [1e-6, 1e-5], "k": [2, 2],
                             "chi2": [3.0, 5.0], "dof": [6, 6], "p_value": [0.8, 0.54]})

    far = cand.verdict(base, table(13.0), ["segments"], 0.05, ["lift_speed"], None, best)
    assert (far.status, far.effect) == ("effect", "a")
    # Named, with where the runner-up would part from it: a look-alike can lead by a few by chance.
    assert far.reason.endswith("; to confirm it against the runner-up, b (3 behind in AICc): add a series in one "
                               "of lift_speed")
    assert far.suggested_series == ["lift_speed"]
    near = cand.verdict(base, table(11.0), ["segments"], 0.05, ["lift_speed"], None, best)
    assert (near.status, near.effect, near.runner_up) == ("tie", "a", "b")
    assert "cannot tell a from b" in near.reason
    # A close candidate that fails the thresholds ranks below one that clears them far behind: the rule
    # is held against the close one (a hidden cohesion had been lost behind plate friction so).
    three = pd.DataFrame({"effect": ["a", "c", "b"], "clears": [True, True, False], "aicc": [10.0, 13.0, 11.0],
                          "delta_aicc": [-17.0, -14.0, -16.0], "held_out_rmse_z": [1.0, 1.2, 1.5],
                          "excess_explained": [1.0, 0.9, 0.9], "lr_p": [1e-6, 1e-5, 1e-5], "k": [2, 2, 2]})
    assert cand.rival(three)["effect"] == "b"
    hidden = cand.verdict(base, three, ["segments"], 0.05, ["lift_speed"], None, best)
    assert (hidden.status, hidden.effect, hidden.runner_up) == ("tie", "a", "b")
    # The same winner, when its parameter is a property of the samples (a thinner segment): not named.
    asks = pd.DataFrame({"effect": ["a"], "parameter": ["conditions.sphere_radius"], "calibrated": [0.00207],
                         "absent_at": [0.00215], "measurable": [True], "change": [0.00207 / 0.00215 - 1]})
    sample = cand.verdict(base, table(13.0), ["segments"], 0.05, ["lift_speed"], None, best, asks)
    assert (sample.status, sample.effect, sample.runner_up) == ("unexplained", None, "a")
    assert "conditions.sphere_radius = 0.00207 where the study states 0.00215 (-3.7%)" in sample.reason
    assert sample.reason.endswith("if they are as the study states, the missing effect is not in the library")
    # Another candidate that clears the thresholds is named as next in line instead.
    both = table(13.0).assign(clears=True, chi2=[3.0, 4.0], dof=[6, 6], p_value=[0.8, 0.68])
    beside = cand.verdict(base, both, ["segments"], 0.05, ["lift_speed"], None, best, asks)
    assert beside.reason.endswith("if they are as the study states, the best of the other candidates is b (delta "
                                  "AICc -14, clearing the thresholds and fitting within noise)")
    # Only if it fits within noise itself: one that still misfits had been named next in line.
    misfits = both.assign(chi2=[3.0, 32.8], p_value=[0.8, 1e-5])
    beyond = cand.verdict(base, misfits, ["segments"], 0.05, ["lift_speed"], None, best, asks)
    assert beyond.reason.endswith("no other candidate fits within noise (the best, b, leaves chi2 32.8 on 6 dof): "
                                  "the missing effect is not in the library")
    assert sample.details["explained_if"][0]["parameter"] == "conditions.sphere_radius"
    assert cand.verdict(base, table(13.0), ["segments"], 0.05, [], None, best,
                        asks.assign(measurable=False)).status == "effect"
    # Tied with a candidate that changes the samples: measuring them tells the two apart.
    tied = cand.verdict(base, table(11.0), ["segments"], 0.05, ["lift_speed"], None, best, asks)
    assert tied.status == "tie" and tied.reason.endswith(
        "or measure the samples: a needs conditions.sphere_radius = 0.00207 where the study states 0.00215 (-3.7%); "
        "if they are as stated, that leaves b")
    assert "measure the samples" not in near.reason
    # One calibrated at the stated value (0.002151 against 0.00215) asks nothing of the samples: the clause
    # had said "a needs conditions.sphere_radius = 0.002151 where the study states 0.00215 (+0.0%)".
    unchanged = asks.assign(calibrated=0.002151, change=0.002151 / 0.00215 - 1, unchanged=True)
    stated = cand.verdict(base, table(11.0), ["segments"], 0.05, ["lift_speed"], None, best, unchanged)
    assert stated.status == "tie" and "measure the samples" not in stated.reason
    # Nor does one within the standard error of the study's own measurement of it: a measurement like it
    # cannot tell the two apart.
    within = cand.verdict(base, table(11.0), ["segments"], 0.05, ["lift_speed"], None, best,
                          asks.assign(measured_mean=0.00209, measured_se=3e-5))
    assert within.status == "tie" and "measure the samples" not in within.reason
    beyond = cand.verdict(base, table(11.0), ["segments"], 0.05, ["lift_speed"], None, best,
                          asks.assign(measured_mean=0.00215, measured_se=3e-5))
    assert "or measure the samples: a needs conditions.sphere_radius = 0.00207" in beyond.reason
    # A lone candidate that cannot be scored (no AICc) is tied with the base model, not with "None".
    alone = cand.verdict(base, table(11.0).iloc[:1].assign(clears=False, aicc=math.nan, k=1), ["segments"], 0.05,
                         ["lift_speed"], None, best)
    assert (alone.status, alone.runner_up) == ("tie", None)
    assert alone.reason.startswith("cannot tell a from the base model with these conditions")
    # Three measured values and a candidate of two parameters (one dof left): AICc has no sample-size
    # correction to give, so the verdict asks for more values, not for a new series alone.
    reason = ("too few measured values to judge a candidate: 3 measured condition(s) x response(s), and the model "
              "with a calibrates 2 parameter(s) (AICc needs at least 4 values): measure more levels of segments or "
              "more responses per test")
    few = cand.verdict(base, table(11.0).iloc[:1].assign(clears=False, aicc=math.inf, dof=1), ["segments"],
                       0.05, [], None, best)
    assert (few.status, few.reason) == ("tie", reason)
    # So too where one of the two is measured apart: its term adds a dof but no residual to AICc's sample
    # (the count had been taken from the dof, one parameter short, and the advice left out).
    measured = cand.verdict(base, table(11.0).iloc[:1].assign(clears=False, aicc=math.inf, dof=2, k=2), ["segments"],
                            0.05, [], None, best)
    assert measured.reason == reason
    # With one parameter it is scored as usual (the plain tie above).
    assert cand.verdict(base, table(11.0).iloc[:1].assign(clears=False, aicc=math.nan, dof=2, k=1), ["segments"], 0.05,
                        [], None, best).reason.startswith("cannot tell a from the base model")


def test_two_candidates_not_told_apart_that_both_leave_a_misfit_are_no_tie():
    # A user's heap heights raised by 0, 4 and 8 mm over three heap sizes: plate friction cleared the
    # thresholds, the spread of lengths led it by 15 in AICc, and with either added chi2 was 35 or 14 on
    # 6 dof. The verdict had been "tie", whose next command adds an effect that leaves the misfit.
    base, res = _misfit_base()
    best = Calibration({RF: 0.3}, chi2=35.3, n=3, k=2, residuals=res, neg2_log_lik=35.3)
    table = pd.DataFrame({"effect": ["plate_friction", "length_spread"], "clears": [True, False],
                          "aicc": [-46.2, -61.1], "delta_aicc": [-10.0, -24.9], "held_out_rmse_z": [2.07, 2.30],
                          "excess_explained": [0.53, 0.88], "lr_p": [0.002, 0.002], "chi2": [35.3, 14.0],
                          "dof": [6, 6], "p_value": [3.8e-6, 0.029]})
    v = cand.verdict(base, table, ["segments"], 0.05, ["lift_speed"], None, best)
    assert (v.status, v.effect, v.runner_up) == ("unexplained", None, "plate_friction")
    assert v.reason.endswith("the best candidates leave a misfit once added: plate_friction (chi2 35.3 on 6 dof, "
                             "p = 3.8e-06) and length_spread (chi2 14 on 6 dof, p = 0.029)")
    # When the runner-up fits once added, the two are not told apart: a tie, whose effect (and next
    # command) is the one that fits.
    fits = cand.verdict(base, table.assign(p_value=[3.8e-6, 0.2]), ["segments"], 0.05, ["lift_speed"], None, best)
    assert (fits.status, fits.effect, fits.runner_up) == ("tie", "length_spread", "plate_friction")
    assert fits.reason.startswith("cannot tell length_spread from plate_friction with these conditions")
    assert "; only length_spread fits within noise once added (chi2 14 on 6 dof; plate_friction: 35.3)" in fits.reason


def test_an_unexplained_verdict_says_which_threshold_its_best_candidate_misses():
    base, _ = _misfit_base()
    # Low in AICc, but no better out of sample: the held-out gain is within its standard error.
    short = cand._short_of(-7.2, 0.73, 0.78, 4.0)
    assert short == "held-out gain 0.73 (mean z^2) not above its standard error 0.78"
    assert cand._short_of(-2.0, math.nan, math.nan, 4.0) == "delta AICc -2 above -4; no held-out error"
    assert cand._short_of(-7.2, 0.9, 0.2, 4.0) == ""
    table = pd.DataFrame({"effect": ["a"], "clears": [False], "short_of": [short], "aicc": [20.0],
                          "delta_aicc": [-7.2], "held_out_rmse_z": [1.0], "excess_explained": [1.0],
                          "lr_p": [1e-3]})
    v = cand.verdict(base, table, ["segments"], 0.05, [], None, None)
    assert v.status == "unexplained"
    assert v.reason.endswith("(best: a, delta AICc -7.2; short of them: held-out gain 0.73 (mean z^2) not above "
                             "its standard error 0.78)")


def test_a_pool_refuses_seeds_the_design_also_uses(tmp_path):
    from tests.conftest import small_study_text

    from demcal.experiments import load_study

    (tmp_path / "study.toml").write_text(small_study_text(name="overlap", seeds="[1, 102]"))
    scenario = sc.Scenario("s", study=tmp_path / "study.toml", hidden={}, truth={}, expect="fits")
    with pytest.raises(DemcalError, match="seed 102 is both a design seed and a pool seed"):
        sc.record(load_study(tmp_path / "study.toml"), scenario, tmp_path / "runs", None, None)


def test_a_surface_without_a_noise_estimate_is_not_one_to_compare_with():
    # At 40 segments two heaps at different points held an angle: a surface, but no seed noise.
    rf = [0.1, 0.1, 0.3, 0.3, 0.5, 0.5]
    runs = pd.DataFrame({RF: rf * 2, "segments": [40.0] * 6 + [80.0] * 6,
                         "repose_angle_deg": [10.0, np.nan, np.nan, 12.0, np.nan, np.nan,
                                              18.0, 19.0, 21.0, 22.0, 25.0, 24.0]})
    sur = Surrogate().fit(runs, {RF: (0.1, 0.5)}, ["segments"], ["repose_angle_deg"])
    assert not sur.has((40.0,), "repose_angle_deg")
    assert sur.has((80.0,), "repose_angle_deg")


def test_a_design_without_any_noise_estimate_says_how_to_get_one(setup):
    # One seed per design point and as many rolling-friction levels as the quadratic has terms: no
    # surface leaves a residual to estimate the seeds' scatter from, so nothing can be compared.
    study, settings, sims = setup
    one = sims[sims["seed"] == study.seeds[0]]
    # The fixture writes the base runs once per candidate loop; one copy each, as a design has them.
    base = one["model"] == "base"
    one = pd.concat([one[base].drop_duplicates([RF, "segments"]), one[~base]])
    with pytest.raises(DemcalError, match="two or more seeds, or more levels"):
        search(settings, study, measurements(study, {}), one, [])


def test_an_unexplained_verdict_says_which_test_saw_the_misfit():
    """chi2 within noise, but a candidate's likelihood ratio beyond chance: the verdict had printed
    "chi2 13.2 on 7 dof (p = 0.068)" beside "unexplained" and never the corrected p that decided it."""
    _, res = _misfit_base()
    calm = cand.Scored("", Calibration({RF: 0.3}, chi2=4.0, n=3, k=1, residuals=res.assign(z_score=[1.0, -1.0, 1.0]),
                                       neg2_log_lik=4.0), pd.DataFrame(columns=["variable", "level", "response", "z"]))
    table = pd.DataFrame({"effect": ["a", "b"], "clears": [False, False], "aicc": [10.0, 11.0],
                          "delta_aicc": [-1.0, 0.0], "held_out_rmse_z": [1.0, 1.5], "excess_explained": [0.5, 0.1],
                          "lr_p": [0.004, 0.5], "short_of": ["", ""]})
    v = cand.verdict(calm, table, ["segments"], 0.05, [], None, None)
    assert v.status == "unexplained"
    # Bonferroni over the three tests (the global chi2 and two candidates): the focused p at 2 x 0.05 / 3.
    assert ("misfit by the candidates' focused test, one improving the fit beyond chance: likelihood ratio "
            "p = 0.008 (corrected for 2 candidates) < 0.0333, where chi2 4 on 2 dof alone is within noise "
            "(p = 0.14)") in v.reason
    assert v.details["levels"] == pytest.approx({"global": 0.05 / 3, "focused": 0.1 / 3})
    assert v.details["focused_p"] == pytest.approx(0.008)
    # Where the global test rejects, the reason says so.
    loud, _ = _misfit_base()
    assert "misfit by chi2 27 on 2 dof, p = 1.4e-06 < 0.0167" in cand.verdict(loud, table, ["segments"], 0.05, [], None,
                                                                              None).reason


def test_a_misfit_with_chi2_below_its_dof_never_reads_nan_percent():
    """The focused test can see a misfit while chi2 stays below its dof: there is no excess for the
    best candidate to explain a share of, and the verdict had said "explains nan% of the excess"."""
    res = pd.DataFrame({"c": [1.0, 2.0, 3.0, 4.0], "response": "y", "sim_mean": 0.0, "sim_se": 0.5,
                        "meas_mean": 0.0, "meas_se": 0.5, "meas_sd": 1.0, "meas_n": 4, "difference": 0.0,
                        "z_score": 0.0, "z_normal": 0.0})
    base = Calibration(values={"p": 0.3}, chi2=2.0, n=4, k=1, residuals=res, neg2_log_lik=10.0)
    good = Calibration(values={"p": 0.3, "e": 1.0}, chi2=1.0, n=4, k=2, residuals=res, neg2_log_lik=-40.0)
    held_out = pd.DataFrame({"variable": "c", "level": [1.0, 2.0, 3.0, 4.0], "response": "y", "observation": range(4),
                             "z": [3, 3, 3, 3.1]})
    current = cand.Scored("", base, held_out)
    table = cand.candidate_table(current, [cand.Scored("eff", good, held_out.assign(z=[0.1, 0.2, 0.1, 0.3]),
                                                       lr_drop=50.0, lr_p=0.001)], 4.0)
    worse = dataclasses.replace(good, chi2=30.0)
    v = cand.verdict(current, table, ["c"], 0.05, [], None, worse)
    assert v.status == "unexplained" and "nan" not in v.reason
    assert "lowers chi2 (from 2 to 1)" in v.reason


def test_an_observation_held_out_under_two_variables_counts_once_in_the_held_out_gain():
    # Four observations on a 2 x 2 grid of (a, b), each held out once per variable: eight rows, four
    # samples. Paired by variable, level and response alone, the two observations of each level were
    # crossed (16 rows), and the standard error came out 2.2 times too small here.
    grid = pd.DataFrame({"variable": ["a"] * 4 + ["b"] * 4, "level": [1.0, 1.0, 2.0, 2.0, 1.0, 2.0, 1.0, 2.0],
                         "response": "y", "observation": [0, 1, 2, 3, 0, 2, 1, 3]})
    res = pd.DataFrame({"response": ["y"], "z_score": [0.0]})
    cal = Calibration(values={"p": 0.3}, chi2=1.0, n=4, k=1, residuals=res, neg2_log_lik=1.0)
    z_current = np.array([2.0, 3.0, 1.0, 2.5])
    current = cand.Scored("", cal, grid.assign(z=z_current[grid["observation"]]))
    other = cand.Scored("e", cal, grid.assign(z=0.0))
    gain, se = cand.held_out_gain(current, other)
    assert gain == pytest.approx(np.mean(z_current**2))
    assert se == pytest.approx(np.std(z_current**2, ddof=1) / 2)


def test_the_share_of_the_excess_explained_is_capped_at_all_of_it_but_not_at_none():
    # A candidate whose chi2 rises had read "0%" of the excess explained, as one that changes nothing.
    res = pd.DataFrame({"c": [1.0, 2.0, 3.0, 4.0], "response": "y", "sim_mean": 0.0, "sim_se": 0.5,
                        "meas_mean": 0.0, "meas_se": 0.5, "meas_sd": 1.0, "meas_n": 4, "difference": 0.0,
                        "z_score": 0.0, "z_normal": 0.0})
    base = Calibration(values={"p": 0.3}, chi2=12.0, n=4, k=1, residuals=res, neg2_log_lik=30.0)
    held_out = pd.DataFrame({"variable": "c", "level": [1.0, 2.0, 3.0, 4.0], "response": "y", "observation": range(4),
                             "z": 2.0})
    current = cand.Scored("", base, held_out)
    scored = [cand.Scored(name, dataclasses.replace(base, values={"p": 0.3, "e": 1.0}, k=2, chi2=chi2), held_out)
              for name, chi2 in (("worse", 15.0), ("half", 7.5), ("all", 1.0))]
    table = cand.candidate_table(current, scored, 4.0).set_index("effect")
    # The excess is chi2 - dof = 12 - 3 = 9.
    assert table.loc["worse", "excess_explained"] == pytest.approx(-3 / 9)
    assert table.loc["half", "excess_explained"] == pytest.approx(0.5)
    assert table.loc["all", "excess_explained"] == 1.0
    # One that clears the thresholds on the likelihood (Student t) while its chi2 (normal scores) rises.
    better = cand.Scored("t", dataclasses.replace(scored[0].calibration, neg2_log_lik=0.0),
                         held_out.assign(z=0.5), lr_drop=30.0, lr_p=1e-6)
    v = cand.verdict(current, cand.candidate_table(current, [better], 4.0), ["c"], 0.05, [], None,
                     better.calibration)
    assert v.status == "unexplained" and "t, does not lower chi2 (from 12 to 15) and leaves a misfit" in v.reason


def test_a_model_with_no_degree_of_freedom_is_refused_before_any_run():
    from types import SimpleNamespace

    from demcal.diagnosis.loop import check_freedom

    obs = pd.DataFrame({"response": ["repose_angle_deg"], "meas_mean": [39.08], "meas_se": [0.5]})
    settings = SimpleNamespace(parameters={"contacts.stalk-stalk.rolling_friction": (0.1, 0.5)}, measured={})
    with pytest.raises(DemcalError, match=r"1 measured value\(s\) and 1 calibrated parameter\(s\) leave no degree "
                                          "of freedom to test the fit"):
        check_freedom(obs, settings, [])
    check_freedom(pd.concat([obs, obs]), settings, [])
    # A parameter measured apart is one value more.
    check_freedom(obs, SimpleNamespace(parameters=settings.parameters, measured={
        "contacts.stalk-stalk.rolling_friction": (0.3, 0.05)}), [])


def test_a_pool_of_one_condition_is_drawn_as_a_lab_and_a_realisation_alike():
    # A study without condition series: the measurements file's draw had stopped on a groupby of no keys.
    pool = pd.DataFrame({"seed": range(101, 107), "repose_angle_deg": [20.0, 22.0, 24.0, 21.0, 23.0, 25.0]})
    table = sc.measurements_table(pool, "repose", [], ["repose_angle_deg"], np.random.default_rng(0), 4)
    assert list(table["replicate"]) == [1, 2, 3, 4] and set(table["value"]) <= set(pool["repose_angle_deg"])
    obs = sc.realise(pool, [], ["repose_angle_deg"], np.random.default_rng(0), 4)
    assert obs.loc[0, "meas_mean"] == pytest.approx(table["value"].mean()) and obs.loc[0, "meas_n"] == 4
    with pytest.raises(DemcalError, match=r"pool has 6 runs at \{\}, fewer than 8 replicates"):
        sc.measurements_table(pool, "repose", [], ["repose_angle_deg"], np.random.default_rng(0), 8)


def test_a_candidate_without_a_held_out_error_is_a_tie_not_an_unexplained_discrepancy():
    # Two levels of a series: each left out leaves too few values, so no candidate has a held-out error;
    # one that lowers AICc by 49 had been reported as an unexplained discrepancy.
    base, _ = _misfit_base()
    table = pd.DataFrame({"effect": ["cohesion", "plate_friction"], "clears": [False, False],
                          "aicc": [-22.5, -10.0], "delta_aicc": [-49.5, -37.0],
                          "held_out_rmse_z": [np.nan, np.nan], "excess_explained": [0.9, 0.5],
                          "lr_p": [1e-6, 1e-4], "k": [2, 2], "short_of": ["no held-out error"] * 2})
    v = cand.verdict(base, table, ["segments"], 0.05, ["lift_speed"], None, None)
    assert (v.status, v.effect, v.runner_up) == ("tie", "cohesion", "plate_friction")
    assert ("cohesion lowers AICc by 49.5, but no held-out error can be had: each level of segments left out "
            "leaves too few measured values to calibrate on; measure more levels of it, or a series in lift_speed "
            "to judge it") in v.reason


def test_a_fit_beside_candidates_none_could_score_claims_nothing_of_their_test():
    # Two values and two parameters per candidate: "no candidate improves it beyond chance (p = 1)" had
    # been said of tests that could not be made.
    _, res = _misfit_base()
    calm = cand.Scored("", Calibration({RF: 0.3}, chi2=1.0, n=3, k=1, residuals=res, neg2_log_lik=1.0),
                       pd.DataFrame(columns=["variable", "level", "response", "z"]))
    table = pd.DataFrame({"effect": ["a", "b"], "clears": [False, False], "aicc": [np.inf, np.inf],
                          "delta_aicc": [np.nan, np.nan], "held_out_rmse_z": [np.nan, np.nan],
                          "excess_explained": [np.nan, np.nan], "lr_p": [1.0, 1.0], "k": [2, 2]})
    v = cand.verdict(calm, table, ["segments"], 0.05, [], None, None)
    assert v.status == "fits" and "beyond chance" not in v.reason
    # They make no test, so the global chi2 has all of alpha.
    assert cand.focused_p(table) == (pytest.approx(np.nan, nan_ok=True), 0)
    assert v.details["levels"] == {"global": 0.05, "focused": 0.0} and "judged at 0.05)" in v.reason
    scored = cand.verdict(calm, table.assign(aicc=[5.0, 6.0]), ["segments"], 0.05, [], None, None)
    assert "no candidate improves it beyond chance (likelihood ratio p = 1, corrected for 2 candidates)" in \
        scored.reason


def test_scenarios_check_refuses_the_options_of_runs_it_never_makes(capsys):
    from demcal.cli import main

    assert main(["scenarios", "check", "studies/scenarios/scenarios.toml", "--only", "negative-control",
                 "--backend", "slurm", "--partition", "nope"]) == 2
    assert "--backend slurm, --partition: `scenarios check` runs no engine" in capsys.readouterr().err
