"""The diagnosis on the recorded hidden-effect scenarios (studies/scenarios/, docs/scenarios.md):
measurement sets LIGGGHTS made with an effect switched on, diagnosed over 20 noise realisations each
on the recorded simulation designs, against the pass criteria `make scenarios-check` prints.

Where the shipped scale falls short of a criterion the test says so as a strict expected failure with
the measured count (docs/scenarios.md, "Measured"): it turns into a failure the day the criterion is
met, so the shortfall cannot be forgotten and the documentation cannot go stale."""

from __future__ import annotations

import os
from pathlib import Path

import pandas as pd
import pytest

from demcal.diagnosis import scenarios as sc
from demcal.diagnosis.loop import read_recorded, settings_for
from demcal.experiments import load_study

SCEN = Path(__file__).resolve().parents[1] / "studies" / "scenarios"
SCENARIOS = {s.name: s for s in sc.load_scenarios(SCEN / "scenarios.toml")}
# Other magnitudes and another library effect, held to no pass criteria but to the power analysis's
# prediction (docs/scenarios.md, "Other magnitudes, another effect").
GENERAL = {s.name: s for s in sc.load_scenarios(SCEN / "general.toml")}
ALL = {**SCENARIOS, **GENERAL}
EFFECTS = sorted(n for n, s in ALL.items() if s.expect == "effect")
REALISATIONS = 20
WORKERS = os.cpu_count() or 1  # realisations diagnosed side by side; the rows do not depend on it
# Criteria the recorded scale does not meet (docs/scenarios.md): scenario -> the measured shortfall.
SHORTFALLS = {
    "cohesion-heap-size": ("misfit detected 9/20 (needs 18), cohesion ranked first 14/20 (needs 16), held-out "
                           "RMSE <= 1.3 x noise with it 8/20 (needs 16)"),
    "plate-friction-tube": "misfit detected 0/20 (needs 18), plate friction ranked first 12/20 (needs 16)",
}


def inputs(scenario: sc.Scenario) -> tuple:
    """The study, settings, recorded simulations and pool a scenario is checked on."""
    study = load_study(scenario.study)
    sims = read_recorded(SCEN / "recorded" / f"{study.name}-simulations.csv")
    pool = pd.read_csv(SCEN / "recorded" / f"{scenario.pool_name}-pool.csv")
    settings = settings_for(study, pd.DataFrame({"response": list(study.extra["diagnosis"]["responses"])}))
    return study, settings, sims, pool


@pytest.fixture(scope="module")
def outcomes():
    out = {}
    for name, scenario in ALL.items():
        rows = sc.check(scenario, *inputs(scenario), REALISATIONS, scenario.replicates, workers=WORKERS)
        out[name] = (rows, sc.rates(rows, scenario))
    return out


def test_realisations_diagnosed_one_at_a_time_give_the_rows_of_those_diagnosed_side_by_side():
    scenario = ALL["negative-control"]
    alone, side_by_side = (sc.check(scenario, *inputs(scenario), 3, scenario.replicates, workers=w) for w in (1, 2))
    pd.testing.assert_frame_equal(alone, side_by_side)


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_each_scenario_meets_its_pass_criteria(name, outcomes, request):
    if name in SHORTFALLS:
        request.applymarker(pytest.mark.xfail(strict=True, reason=f"measured: {SHORTFALLS[name]}"))
    _, rates = outcomes[name]
    failed = [f"{r['criterion']}: {r['count']}/{r['of']}" for r in rates if r["passes"] is False]
    assert not failed, f"{name}: {failed}"


# Scenarios in which a realisation names a wrong library effect (docs/scenarios.md): scenario -> what.
# The one there was on the tubes' cohesion (plate friction, once) went with the drawn null distribution
# of the misfit test (docs/scenarios.md, "The focused test's null distribution"); cohesion named for
# the spread of lengths at rolling friction 0.4 (2 of 20) went when the heap's mean height became a
# response (docs/scenarios.md, "The heap's mean height").
MISNAMED: dict[str, str] = {}


@pytest.mark.parametrize("name", EFFECTS)
def test_no_realisation_of_a_hidden_library_effect_names_another_one(name, outcomes, request):
    """Where a library effect is hidden the diagnosis may miss it, but must not name a different one.
    (Where none is, or one outside the library, a named effect counts against the scenario's own
    criterion: the negative control's flags, the out-of-library effect's "unexplained".)"""
    if name in MISNAMED:
        request.applymarker(pytest.mark.xfail(strict=True, reason=f"measured: {MISNAMED[name]}"))
    rows, _ = outcomes[name]
    named = set(rows.loc[rows["status"] == "effect", "named"])
    assert named <= {ALL[name].effect}, f"{name}: named {named}"


@pytest.mark.parametrize("name", sorted(n for n, s in GENERAL.items() if s.expect == "fits"))
def test_a_negative_control_on_another_series_flags_no_more_than_the_criteria_allow(name, outcomes):
    # The tube series' negative control: 1 of 20 flagged (5 when the focused test read chi2 tables, 2
    # with the Gaussian likelihood); the heap sizes' at a true rolling friction of 0.15: none; with 5
    # heaps per condition, 1 and 2 of 20 (heap sizes, tubes) since alpha is shared by every test (none
    # and none before; 2 and 3 with the Gaussian likelihood).
    rows, _ = outcomes[name]
    assert int(rows["misfit"].sum()) <= 2 * REALISATIONS // 20


def test_the_single_level_design_names_the_heap_size_series(outcomes):
    rows, _ = outcomes["single-level"]
    assert (rows["status"] == "tie").all()
    assert (rows["suggested"] == "segments").all()
    # A tie is a misfit only where the tests reject the model: most of these fit within noise (none of 20
    # on 2026-12-22, against at least 2.3 predicted).
    assert rows["misfit"].sum() < len(rows) // 2


@pytest.fixture(scope="module")
def predicted(outcomes):
    """Each hidden library effect's `predictions`, the chances Holm-adjusted over all of them."""
    return sc.family_chances({name: sc.predictions(outcomes[name][0]) for name in EFFECTS})


@pytest.mark.parametrize("name", EFFECTS)
def test_the_power_analysis_does_not_promise_more_than_the_tests_deliver(name, predicted):
    """Summed over the realisations, the power analysis's probabilities at the truth predict how often the
    effect's own uncorrected test fires and (a lower bound) how often the verdict sees a misfit. A "fits"
    verdict rules out what that analysis says would have been found, so it must not promise more than the
    tests deliver: no count is so far below its prediction that the realisations' probabilities give it
    less than a 2.5 % chance (the exact law of a sum of unequal Bernoulli draws: two standard deviations
    of a normal approximation, which is wrong where the probabilities are near 1), Holm-adjusted over
    the 42 counts of the 21 scenarios judged (`scenarios.family_chances`): held at 2.5 % each, a right
    analysis would fail one of the 42 in up to two checks of three. (Below, a prediction may be low: at
    small effects the estimate is often nothing, and the test still fires at its false-alarm rate;
    docs/scenarios.md, "Predicted and measured". With one candidate seed per tube it
    had promised 11.3 of 20 where the test fired twice, and with three per point on the segment lengths
    14.2 where it fired 4 times, both of which this fails: 20 realisations predicted alike fail at 3 or
    fewer of 11.3 and 6 or fewer of 14.2.)"""
    said = predicted[name]
    assert [p["count_of"] for p in said] == ["misfit", "oracle"]
    for p in said:
        assert p["chance_holm"] >= 0.025, f"{name}: {p}"


@pytest.mark.parametrize("count_of", ["misfit", "oracle"])
def test_over_all_hidden_effects_the_power_analysis_does_not_promise_more_than_the_tests_deliver(count_of, outcomes):
    # One count over the 420 realisations of the 21 scenarios, against the sum of their probabilities: a
    # power analysis that promised a little too much everywhere would pass each scenario's gate and fail
    # here. Measured (2026-12-25, the heap's mean height a response on the heap sizes): misfit 188 against
    # 167.3 predicted, own test 229 against 216.6 (2026-12-24, 400 realisations: 163 against 123.4, 198
    # against 181.1).
    said = {p["count_of"]: p for p in sc.predictions(pd.concat([outcomes[name][0] for name in EFFECTS]))}
    assert said[count_of]["chance_of_at_most"] >= 0.025, said[count_of]


def test_the_family_of_counts_is_holm_adjusted():
    # A count of 3 where 20 realisations promised 0.565 each (11.3) has a chance of 0.017 %: among
    # 39 counts that met their predictions, it fails the gate; a chance of 1.6 % among them passes.
    low = {"count_of": "oracle", "count": 3, "predicted": 11.3,
           "chance_of_at_most": sc.chance_of_at_most([0.565] * 20, 3)}
    fine = {"count_of": "misfit", "count": 10, "predicted": 10.0, "chance_of_at_most": 0.6}
    family = sc.family_chances({"bad": [low], **{f"s{i}": [fine] for i in range(39)}})
    assert low["chance_of_at_most"] == pytest.approx(1.67e-4, rel=0.01)
    assert family["bad"][0]["chance_holm"] == pytest.approx(40 * low["chance_of_at_most"])
    assert family["bad"][0]["chance_holm"] < 0.025
    family = sc.family_chances({"edge": [{**low, "chance_of_at_most": 0.016}], **{f"s{i}": [fine] for i in range(39)}})
    assert family["edge"][0]["chance_holm"] == pytest.approx(0.64) and family["s0"][0]["chance_holm"] == 1.0


def test_the_chance_of_a_count_that_low():
    # Two fair coins and a certain event: at most 1 happens with 0, at most 2 with 1/4.
    assert sc.chance_of_at_most([0.5, 0.5, 1.0], 0) == 0.0
    assert sc.chance_of_at_most([0.5, 0.5, 1.0], 1) == pytest.approx(0.25)
    assert sc.chance_of_at_most([0.5, 0.5, 1.0], 3) == 1.0
    # 19 of 20 where each was predicted at 0.995: 1 - 0.995^20 = 9.5 %, where the normal approximation
    # (19.9 less 2 x 0.31 = 19.28) had called it a failure.
    assert sc.chance_of_at_most([0.995] * 20, 19) == pytest.approx(1 - 0.995**20)
    rows = pd.DataFrame({"misfit": [True, False], "predicted_misfit": [0.9, 0.8],
                         "oracle": [True, True], "predicted_oracle": [0.9, 0.9]})
    assert sc.predictions(rows) == [
        {"count_of": "misfit", "count": 1, "predicted": pytest.approx(1.7), "chance_of_at_most": pytest.approx(0.28)},
        {"count_of": "oracle", "count": 2, "predicted": pytest.approx(1.8), "chance_of_at_most": 1.0}]


def test_one_seeds_heaps_at_two_design_points_are_unrelated():
    # The designs run the same seeds at every point; docs/diagnosis.md reports that this buys nothing:
    # a seed's responses at two rolling frictions correlate at 0.06 on average over the recorded base
    # design. A deck whose seeds did carry over would show it here.
    sims = pd.read_csv(SCEN / "recorded" / "heap-size-simulations.csv")
    base = sims[sims["model"] == "base"]
    corr = []
    for _, runs in base.groupby("segments"):
        for response in ("repose_angle_deg", "heap_height_m", "heap_spread_m"):
            table = runs.pivot_table(index="seed", columns="point", values=response)
            if table.shape[1] == 3:  # the 40-segment angle has too few heaps at one point
                c = table.corr().to_numpy()
                corr += [c[0, 1], c[0, 2], c[1, 2]]
    assert len(corr) == 24
    mean = sum(corr) / len(corr)
    # One correlation of 30 pairs scatters by 0.19; the mean of 24 (not independent) by about 0.05.
    assert abs(mean - 0.055) < 0.01 and abs(mean) < 0.2


def test_the_heap_size_series_calibrates_rolling_friction_to_the_precision_a_scenario_assumes(outcomes):
    # plate-friction-tube-rf-known (general.toml) knows the rolling friction apart to +-0.036: the
    # scatter of its calibration on the heap-size series with nothing hidden, 10 heaps per condition.
    rows, _ = outcomes["negative-control"]
    rf = rows["calibrated:contacts.stalk-stalk.rolling_friction"]
    assert len(rf) == REALISATIONS
    # 20 realisations (of one 40-heap pool): the sd is known to about 16 %, and the doc gives 0.036.
    assert 0.030 <= rf.std(ddof=1) <= 0.042, rf.std(ddof=1)
    assert GENERAL["plate-friction-tube-rf-known"].measured["contacts.stalk-stalk.rolling_friction"][1] == 0.036
