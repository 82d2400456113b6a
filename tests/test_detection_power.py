"""How likely the diagnosis was to find each candidate (`diagnosis.power`): checked against a case
with a closed form, and against the likelihood-ratio test's own rejection rate over many simulated
designs and measurement sets of a known truth (synthetic responses over the real design of the
heap-size study, no engine)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from demcal.diagnosis import power
from demcal.diagnosis.fitting import calibrate, likelihood_ratio_test
from demcal.diagnosis.search import all_noise, surrogate
from demcal.diagnosis.settings import read_settings
from demcal.diagnosis.simulations import data_points, label, seeds_for
from demcal.diagnosis.surrogate import Surrogate
from demcal.errors import DemcalError
from demcal.experiments import load_study

RF = "contacts.stalk-stalk.rolling_friction"
CED = "physics.cohesion_energy_density"
NOISE = {"repose_angle_deg": 3.0, "heap_height_m": 0.0015}  # one heap's seed scatter, as the engine's


def law(params: dict, segments: float, response: str) -> float:
    """Rolling friction raises both responses everywhere; cohesion raises them more on small heaps,
    by about one measurement standard error at the end of its range."""
    rf, ced = params.get(RF, 0.3), params.get(CED, 0.0) / 6e4
    s = segments / 100.0
    if response == "repose_angle_deg":
        return 20 + 20 * rf + 1.5 * ced / s
    return 0.02 + 0.01 * rf + 0.0008 * ced / s


@pytest.fixture(scope="module")
def world():
    study = dataclasses.replace(load_study("studies/scenarios/heap-size.toml"), seeds=list(range(1, 31)))
    settings = read_settings(study, list(NOISE))
    settings = dataclasses.replace(settings, responses=list(NOISE), candidate_seeds=[1],
                                   candidates={"cohesion": settings.candidates["cohesion"]})
    return study, settings, settings.candidates["cohesion"]


def design(world, rng: np.random.Generator, scale: float = 1.0, law=law) -> pd.DataFrame:
    study, settings, effect = world
    rows, run = [], 0
    for lbl, point in data_points(settings, study, [effect]):
        model = "base" if lbl == "base" else label([effect])
        for segments in study.conditions["segments"]:
            for seed in seeds_for(settings, study, [] if model == "base" else [effect]):
                run += 1
                row = {"model": model, **point, "segments": float(segments), "seed": seed, "run_id": f"r{run}"}
                row.update({r: law(point, segments, r) + scale * rng.normal(0, sd) for r, sd in NOISE.items()})
                rows.append(row)
    return pd.DataFrame(rows).drop_duplicates("run_id")


def measure(world, rng: np.random.Generator, ced: float, replicates: int = 10) -> pd.DataFrame:
    study = world[0]
    rows = []
    for segments in study.conditions["segments"]:
        for response, sd in NOISE.items():
            v = law({RF: 0.25, CED: ced}, segments, response) + rng.normal(0, sd, replicates)
            rows.append({"segments": float(segments), "response": response, "meas_mean": v.mean(),
                         "meas_sd": v.std(ddof=1), "meas_se": v.std(ddof=1) / math.sqrt(replicates),
                         "meas_n": replicates})
    return pd.DataFrame(rows)


def surrogates(world, sims: pd.DataFrame) -> tuple[Surrogate, Surrogate]:
    study, settings, effect = world
    noise = all_noise(sims, study, settings, [effect])
    return surrogate(sims, settings, study, [], noise), surrogate(sims, settings, study, [effect], noise)


def closed_form() -> tuple[Surrogate, Surrogate, pd.DataFrame]:
    """One response at three heap sizes with equal noise s = 1 mm and exact surfaces; rolling friction
    moves all three alike, the effect moves the first by c * phi (c = 2e-7 m per J/m3): what rolling
    friction cannot absorb is 2/3 of (c phi / s)^2."""
    runs = pd.DataFrame([{RF: rf, CED: ced, "segments": seg, "heap_height_m": 0.02 + 0.01 * rf
                          + (2e-7 * ced if seg == 40.0 else 0.0) + 1e-9 * k, "run_id": f"{rf}-{ced}-{seg}-{k}"}
                         for rf in (0.1, 0.3, 0.5) for ced in (0.0, 3e4, 6e4) for seg in (40.0, 80.0, 160.0)
                         for k in (-1, 1)])
    base = Surrogate().fit(runs[runs[CED] == 0.0], {RF: (0.1, 0.5)}, ["segments"], ["heap_height_m"])
    both = Surrogate().fit(runs, {RF: (0.1, 0.5), CED: (0.0, 6e4)}, ["segments"], ["heap_height_m"])
    obs = pd.DataFrame({"segments": [40.0, 80.0, 160.0], "response": "heap_height_m", "meas_mean": 0.0225,
                        "meas_se": 0.001, "meas_n": np.inf})
    return base, both, obs


# One-sided focused test at 0.05 / 2 over one candidate: found in 80% where sqrt(lambda) = z_0.975 + z_0.8
# (the global test on 2 dof is weaker); lambda grows as ced^2, so the threshold is read between grid
# values and must lie near the closed form.
NEED = (stats.norm.isf(0.025) + stats.norm.isf(0.2)) ** 2
THRESHOLD = math.sqrt(NEED * 1.5) * 0.001 / 2e-7


def test_the_effects_size_is_what_the_base_cannot_absorb():
    base, both, obs = closed_form()
    size = power.noncentrality(base, both, obs, {RF: 0.25}, {CED: 2e4}, {CED: 0.0})
    assert size.shift_chi2 == pytest.approx(2 / 3 * (2e-7 * 2e4 / 0.001) ** 2, rel=1e-3)
    assert size.noise == pytest.approx(0.0, abs=1e-6) and size.spread == pytest.approx(0.0, abs=1e-3)
    assert size.noncentrality_at_least == pytest.approx(size.shift_chi2, rel=1e-3)
    table = power.power_table(base, {"cohesion": (both, {CED: 0.0}, True)}, obs, {RF: 0.25}, 0.05, dof=2)
    assert list(table["value"]) == pytest.approx(np.linspace(0, 6e4, 9)[1:])
    assert np.all(np.diff(table["power"]) > 0)
    (row,) = power.thresholds(table).to_dict("records")
    assert row["side"] == "above" and row["detectable_from"] == pytest.approx(THRESHOLD, rel=0.03)
    assert "seen with probability 80% or more" in power.describe(power.thresholds(table))[0]


def test_four_times_the_measurements_halve_the_effect_that_exact_surfaces_can_find():
    from demcal.diagnosis.search import more_replicates

    base, both, obs = closed_form()
    more = more_replicates(obs, 4.0)
    assert list(more["meas_se"]) == pytest.approx([0.0005] * 3) and list(obs["meas_se"]) == [0.001] * 3
    with pytest.raises(DemcalError, match="must be > 0"):
        more_replicates(obs, 0.0)
    table = pd.concat([power.power_table(base, {"cohesion": (both, {CED: 0.0}, True)}, o, {RF: 0.25}, 0.05, dof=2)
                       .assign(replicates_factor=k) for k, o in ((1.0, obs), (4.0, more))], ignore_index=True)
    one, four = power.thresholds(table).to_dict("records")
    assert (one["replicates_factor"], four["replicates_factor"]) == (1.0, 4.0)
    assert four["detectable_from"] == pytest.approx(THRESHOLD / 2, rel=0.03)
    (line,) = power.describe(power.thresholds(table))
    more = f"with more measurements per condition (estimate), 4 x: >= {four['detectable_from_estimate']:.3g}"
    assert line.endswith(more)


@pytest.mark.parametrize("ced", [3e4, 6e4])
def test_the_predicted_power_is_the_likelihood_ratio_tests_own_rate(world, ced):
    # 20 designs of the study (30 base seeds, one seed for the candidate) x 10 measurement sets each, of
    # a truth with cohesion `ced`: over the designs, the predicted probability that the effect's own
    # likelihood-ratio test (one-sided, alpha 0.05, uncorrected) rejects is compared with the rate it
    # rejects at. The estimate follows the rate; its lower bound stays below it (one-seed surfaces make
    # it nearly vacuous, which is the point); taking the candidate's surfaces as exact predicts far more
    # than the test achieves.
    rng = np.random.default_rng(11)
    crit = math.sqrt(stats.chi2.isf(0.1, 1))

    def found(lam: float, noise: float) -> float:
        return float(stats.norm.sf(crit - math.sqrt(lam**2 / (lam + noise) if lam > 0 else 0.0)))

    predicted, at_least, exact, rejected = [], [], [], []
    for d in range(20):
        base, cs = surrogates(world, design(world, rng))
        size = power.noncentrality(base, cs, measure(world, np.random.default_rng(100 + d), ced), {RF: 0.25},
                                   {CED: ced}, {CED: 0.0})
        predicted.append(found(size.noncentrality, size.noise))
        at_least.append(found(size.noncentrality_at_least, size.noise))
        exact.append(found(size.shift_chi2, 0.0))
        for _ in range(10):
            obs = measure(world, rng, ced)
            rejected.append(likelihood_ratio_test(cs, obs, {CED: 0.0})[1] < 0.05)
    rate, pred = float(np.mean(rejected)), float(np.mean(predicted))
    assert abs(pred - rate) <= 0.2, (rate, pred)
    assert float(np.mean(at_least)) <= rate + 0.05
    assert float(np.mean(exact)) > rate + 0.3


def test_the_summary_asks_for_candidate_seeds_only_where_their_noise_decides():
    def row(side, face, estimate):
        return {"effect": "cohesion", "parameter": CED, "side": side, "absent_at": 0.0, "detectable_from": math.nan,
                "detectable_from_estimate": math.nan, "end": 6e4, "power_at_end": estimate,
                "power_at_least_at_end": 0.05, "power_face_value_at_end": face, "shift_chi2_at_end": 20.0,
                "noncentrality_at_end": 4.0, "surrogate_noise_at_end": 16.0}

    # At face value found, by the estimate not: only more candidate runs can tell.
    (noisy,) = power.describe(pd.DataFrame([row("above", 0.99, 0.3)]))
    assert "too few to size it" in noisy and "16 of the 20" in noisy
    assert "seed noise" in noisy and noisy.endswith("more candidate_seeds would tell")
    # A deterministic deck's surfaces have no seed noise: their error between the points stands in for
    # it, and more levels, not more seeds (which repeat the same runs), would shrink it.
    (exact,) = power.describe(pd.DataFrame([row("above", 0.99, 0.3)]), deterministic=True)
    assert "their error between the design points (16 of the 20" in exact
    assert exact.endswith("more levels (`levels` in [diagnosis]) would tell")
    # Neither promises it: nothing more seeds of the candidate would change.
    (quiet,) = power.describe(pd.DataFrame([row("above", 0.4, 0.1)]))
    assert "too few" not in quiet and "not seen reliably above 0" in quiet


def test_a_switch_without_degrees_of_freedom_left_cannot_be_sized():
    # A switch has the global test only, which needs residual degrees of freedom.
    assert power.detection_power(0.0, 5.0, 0.05, 0, 0, False, False) == (pytest.approx(math.nan, nan_ok=True),
                                                                         pytest.approx(math.nan, nan_ok=True))
    row = {"effect": "rolling_model", "parameter": "", "side": "switch", "absent_at": math.nan,
           "detectable_from": math.nan, "detectable_from_estimate": math.nan, "end": math.nan,
           "power_at_end": math.nan, "power_at_least_at_end": math.nan, "power_face_value_at_end": math.nan,
           "shift_chi2_at_end": 3.0, "noncentrality_at_end": 3.0, "surrogate_noise_at_end": 0.0}
    (line,) = power.describe(pd.DataFrame([row]))
    assert "cannot be sized" in line
    # Nor can more measurements of the same conditions size it.
    (line,) = power.describe(pd.DataFrame([{**row, "replicates_factor": k} for k in (1.0, 2.0, 4.0)]))
    assert "cannot be sized" in line and "x the measurements" not in line


def test_a_two_sided_effect_found_on_neither_side_reads_as_one_clause():
    def row(side, end, factor):
        return {"effect": "seed_shape", "parameter": "conditions.seed_length", "side": side, "absent_at": 0.007,
                "detectable_from": math.nan, "detectable_from_estimate": math.nan, "end": end,
                "power_at_end": 0.04, "power_at_least_at_end": 0.02, "power_face_value_at_end": 0.05,
                "shift_chi2_at_end": 1.0, "noncentrality_at_end": 0.5, "surrogate_noise_at_end": 0.1,
                "replicates_factor": factor}

    rows = pd.DataFrame([row(s, e, k) for k in (1.0, 2.0, 4.0) for s, e in (("below", 0.0055), ("above", 0.0085))])
    (line,) = power.describe(rows)
    assert line == ("- seed_shape: not seen reliably on either side of 0.007 within the range (probability 0.02 "
                    "to 0.04 at 0.0055; 0.02 to 0.04 at 0.0085); nor within the range even with 4 x the "
                    "measurements per condition")
    # A bound and an estimate that agree read as one probability, not "0.03 to 0.03".
    (line,) = power.describe(rows.assign(power_at_least_at_end=0.03, power_at_end=0.031))
    assert "(probability 0.03 at 0.0055; 0.03 at 0.0085)" in line
    # Found on one side: each side keeps its own clause.
    rows.loc[rows["side"] == "above", "detectable_from_estimate"] = 0.008
    (line,) = power.describe(rows)
    assert "either side" not in line and "not seen reliably below 0.007" in line and ">= 0.008" in line


def test_a_power_that_falls_back_before_the_range_end_reads_as_a_window():
    # Where the surfaces bend the base parameters absorb more of a large change, so the power can rise
    # and fall again over the range: the words give the window, not "from here on".
    values = np.linspace(0.0625, 0.5, 8)
    power_at = [0.16, 0.48, 0.73, 0.84, 0.85, 0.79, 0.59, 0.20]
    table = pd.DataFrame({"effect": "length_spread", "parameter": "physics.segment_length_spread", "value": values,
                          "absent_at": 0.0, "shift_chi2": 10.0, "surrogate_noise": 1.0, "noncentrality": 9.0,
                          "power": power_at, "power_at_least": 0.02, "power_face_value": 0.9})
    (row,) = power.thresholds(table).to_dict("records")
    assert 0.1875 < row["detectable_from_estimate"] < 0.25 < 0.3125 < row["detectable_until_estimate"] < 0.375
    assert math.isnan(row["detectable_from"]) and math.isnan(row["detectable_until"])
    (line,) = power.describe(power.thresholds(table))
    assert (f"from {row['detectable_from_estimate']:.3g} to {row['detectable_until_estimate']:.3g} only by the "
            "estimate") in line
    # One that comes back above the level before the end says so, and a missing value beside the drop
    # does not read as "stays above".
    back = table.assign(power=[0.16, 0.48, 0.85, 0.84, 0.59, 0.70, 0.86, 0.9])
    (row,) = power.thresholds(back).to_dict("records")
    assert 0.25 < row["detectable_until_estimate"] < 0.3125 < row["detectable_again_estimate"] < 0.4375
    assert ", and again from " in power.describe(power.thresholds(back))[0]
    gap = table.assign(power=[0.16, 0.48, 0.85, float("nan"), 0.59, 0.5, 0.4, 0.3])
    (row,) = power.thresholds(gap).to_dict("records")
    assert row["detectable_until_estimate"] == pytest.approx(0.25)
    # A power that stays above the level to the end has no window.
    rising = table.assign(power=np.linspace(0.2, 0.95, 8))
    (row,) = power.thresholds(rising).to_dict("records")
    assert math.isnan(row["detectable_until_estimate"]) and ">= " in power.describe(power.thresholds(rising))[0]


def test_the_power_counts_only_the_tests_the_verdict_makes():
    """A candidate the verdict cannot score (no AICc: too few values beside its parameters) makes no
    focused test, and the global chi2 then takes the whole alpha; the power analysis had credited the
    focused test that never ran and judged the global one at alpha / 2."""
    base, both, obs = closed_form()
    cands = {"cohesion": (both, {CED: 0.0}, True)}
    tested = power.power_table(base, cands, obs, {RF: 0.3}, 0.05, 2)
    untested = power.power_table(base, cands, obs, {RF: 0.3}, 0.05, 2, tested=[])
    assert tested["focused_power"].notna().all() and untested["focused_power"].isna().all()
    assert (untested["global_power"] > tested["global_power"]).all()


def uniform_law(params: dict, segments: float, response: str) -> float:
    """Cohesion raising every heap alike, as rolling friction does: the base model absorbs it wholly
    while the rolling friction stays inside its range."""
    rf, ced = params.get(RF, 0.3), params.get(CED, 0.0) / 6e4
    if response == "repose_angle_deg":
        return 20 + 20 * rf + 1.6 * ced
    return 0.02 + 0.01 * rf + 0.0008 * ced


def test_an_effect_the_base_model_absorbed_is_not_promised_to_be_seen(world):
    """Measurements made with cohesion 6e4 (rolling friction 0.42) that the base model fits exactly, at
    a rolling friction of 0.495. Sized on top of that calibration, cohesion 6e4 had needed 0.575, beyond
    the range, and the analysis promised to see it with probability 0.72 (0.67 by the lower bound): a fit
    within noise read as ruling out the effect that was there. Sized where the candidate calibrated with
    it puts the rolling friction, it cannot be seen at all."""
    study, settings, _ = world
    world3 = (study, dataclasses.replace(settings, candidate_seeds=[1, 2, 3]), world[2])
    base, cand = surrogates(world3, design(world3, np.random.default_rng(1), scale=0.3, law=uniform_law))
    rows = [{"segments": float(seg), "response": r, "meas_mean": uniform_law({RF: 0.42, CED: 6e4}, seg, r),
             "meas_sd": sd, "meas_se": sd / math.sqrt(10), "meas_n": 10}
            for seg in study.conditions["segments"] for r, sd in NOISE.items()]
    obs = pd.DataFrame(rows)
    cal = calibrate(base, obs)
    assert cal.values[RF] > 0.48 and cal.chi2 < 1
    cands = {"cohesion": (cand, {CED: 0.0}, True)}
    on_top = power.power_table(base, cands, obs, cal.values, 0.05, cal.dof).set_index("value")
    profiled = power.power_table(base, cands, obs, cal.values, 0.05, cal.dof, refit=power.Refit(obs)).set_index("value")
    assert on_top.loc[6e4, "power_at_least"] > 0.5
    assert profiled["power"].max() < 0.05


def test_an_effect_of_two_parameters_is_sized_by_a_test_on_two_degrees_of_freedom():
    # Its own test switches both off together: at lambda 10 and level 0.025, chi2 on 1 dof would find
    # it with probability 0.82, on 2 dof with 0.73.
    one, _ = power.detection_power(10.0, 10.0, 0.05, 1, 5, False, True)
    two, _ = power.detection_power(10.0, 10.0, 0.05, 1, 5, False, True, added=2)
    level = power.test_levels(0.05, 1)[1]  # the focused test's share of alpha (one candidate)
    assert one == pytest.approx(stats.ncx2.sf(stats.chi2.isf(level, 1), 1, 10.0))
    assert two == pytest.approx(stats.ncx2.sf(stats.chi2.isf(level, 2), 2, 10.0))
    assert two < one
    # One-sided applies to one parameter only.
    assert power.detection_power(10.0, 10.0, 0.05, 1, 5, True, True, added=2)[0] == pytest.approx(two)
