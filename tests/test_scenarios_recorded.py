"""The diagnosis on the recorded hidden-effect scenarios (studies/scenarios/, docs/scenarios.md):
measurement sets LIGGGHTS made with an effect switched on, diagnosed over 20 noise realisations each
on the recorded simulation designs, against the pass criteria `make scenarios-check` prints.

Where the shipped scale falls short of a criterion the test says so as a strict expected failure with
the measured count (docs/scenarios.md, "Measured"): it turns into a failure the day the criterion is
met, so the shortfall cannot be forgotten and the documentation cannot go stale."""

from __future__ import annotations

from pathlib import Path

import pandas as pd
import pytest

from demcal.diagnosis import scenarios as sc
from demcal.diagnosis.loop import read_recorded, settings_for
from demcal.experiments import load_study

SCEN = Path(__file__).resolve().parents[1] / "studies" / "scenarios"
SCENARIOS = {s.name: s for s in sc.load_scenarios(SCEN / "scenarios.toml")}
REALISATIONS = 20
# Criteria the recorded scale does not meet (docs/scenarios.md): scenario -> the measured shortfall.
SHORTFALLS = {
    "cohesion-heap-size": "misfit detected 12/20 (needs 18), cohesion ranked first 10/20 (needs 16)",
    "plate-friction-tube": "misfit detected 0/20 (needs 18), plate friction ranked first 13/20 (needs 16)",
    "wall-adhesion": "ends unexplained 15/20 (needs 16): misfit detected 15/20, all of them end unexplained",
}


@pytest.fixture(scope="module")
def outcomes():
    out = {}
    for name, scenario in SCENARIOS.items():
        study = load_study(scenario.study)
        sims = read_recorded(SCEN / "recorded" / f"{study.name}-simulations.csv")
        pool = pd.read_csv(SCEN / "recorded" / f"{scenario.pool_name}-pool.csv")
        settings = settings_for(study, pd.DataFrame({"response": list(study.extra["diagnosis"]["responses"])}))
        rows = sc.check(scenario, study, settings, sims, pool, REALISATIONS, scenario.replicates)
        out[name] = (rows, sc.rates(rows, scenario))
    return out


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_each_scenario_meets_its_pass_criteria(name, outcomes, request):
    if name in SHORTFALLS:
        request.applymarker(pytest.mark.xfail(strict=True, reason=f"measured: {SHORTFALLS[name]}"))
    _, rates = outcomes[name]
    failed = [f"{r['criterion']}: {r['count']}/{r['of']}" for r in rates if r["passes"] is False]
    assert not failed, f"{name}: {failed}"


@pytest.mark.parametrize("name", sorted(n for n, s in SCENARIOS.items() if s.expect == "effect"))
def test_no_realisation_of_a_hidden_library_effect_names_another_one(name, outcomes):
    """Where a library effect is hidden the diagnosis may miss it, but must not name a different one.
    (Where none is, or one outside the library, a named effect counts against the scenario's own
    criterion: the negative control's flags, the out-of-library effect's "unexplained".)"""
    rows, _ = outcomes[name]
    named = set(rows.loc[rows["status"] == "effect", "named"])
    assert named <= {SCENARIOS[name].effect}, f"{name}: named {named}"


def test_the_single_level_design_names_the_heap_size_series(outcomes):
    rows, _ = outcomes["single-level"]
    assert (rows["status"] == "tie").all()
    assert (rows["suggested"] == "segments").all()
