"""Effects a deck does not resolve, and decks without a random element, in the diagnosis.

The bonded stalk is built of whole layers of particles, so its wall thickness changes the deck only in
steps of a particle diameter: over the library's 0.3-0.8 mm every level renders the same run. Such a
candidate is left out of the diagnosis with that reason, not a stop of the whole diagnosis. The
bending deck has no random element, so one run per point is exact: its surfaces have zero simulation
noise, not an unknown one. A condition series can be inert too: with automatic mass scaling every
loading speed runs the same quasi-static test, so the diagnosis never asks for a speed series."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pandas as pd
import pytest
from tests.conftest import SHORT_BENDING, demcal_cli

from demcal.diagnosis.loop import measured
from demcal.diagnosis.search import _suggest, fill_measurement_noise, observations
from demcal.diagnosis.settings import read_settings
from demcal.diagnosis.simulations import design_problem
from demcal.diagnosis.surrogate import Surrogate
from demcal.errors import DemcalError
from demcal.execution import runner
from demcal.experiments import load_study

KN = "conditions.bond_normal_stiffness"
SPANS = [0.030, 0.040, 0.050]
STUDY = SHORT_BENDING.replace("span = 0.040\nlength = 0.050", f"span = {SPANS}\nlength = 0.060") + """
outer_diameter = 0.00445
wall_thickness = 0.0005
bond_normal_stiffness = 2.5e9
bond_tangential_stiffness = 2.5e9

[diagnosis]
parameters = { "conditions.bond_normal_stiffness" = [1e9, 4e9] }
responses = ["slope_force_N"]
candidates = ["bond_damping", "wall_thickness"]
levels = 3
"""


@pytest.fixture()
def study(tmp_path):
    path = tmp_path / "bend.toml"
    path.write_text(STUDY)
    return load_study(path)


def test_runs_that_render_the_same_deck_are_refused_naming_what_they_differ_in(study):
    thin_and_thick = study.with_points([{"conditions.wall_thickness": 3e-4}, {"conditions.wall_thickness": 8e-4}])
    with pytest.raises(DemcalError) as err:
        runner.render(thin_and_thick)
    assert "conditions.wall_thickness 0.0003 vs 0.0008)" in str(err.value)  # named once
    assert "the bending experiment does not resolve that difference" in str(err.value)


def test_a_candidate_the_deck_does_not_resolve_has_a_design_problem_and_the_others_none(study):
    settings = read_settings(study, ["slope_force_N"])
    assert design_problem(settings, study, []) == ""
    assert design_problem(settings, study, [settings.candidates["bond_damping"]]) == ""
    why = design_problem(settings, study, [settings.candidates["wall_thickness"]])
    assert why.startswith("model wall_thickness: two runs of its design have identical inputs")
    assert why.endswith("does not resolve that difference over the effect's range")  # not a user's study's advice


def test_a_deterministic_surface_without_residual_freedom_has_zero_noise_not_unknown():
    runs = pd.DataFrame({"k": [1.0, 2.0, 3.0], "f": [1.0, 4.1, 9.0]})
    exact = Surrogate().fit(runs, {"k": (1.0, 3.0)}, [], ["f"], deterministic=True)
    assert exact.has((), "f") and exact.noise_sd((), "f") == 0.0
    mean, se = exact.predict([2.0], (), "f")
    assert mean == pytest.approx(4.1) and se == 0.0
    # A random deck with three runs of three points leaves its noise unknown: no surface to compare with.
    assert not Surrogate().fit(runs, {"k": (1.0, 3.0)}, [], ["f"]).has((), "f")
    # Where the surface has residual freedom, its scatter stands in either way.
    more = pd.DataFrame({"k": np.linspace(1, 3, 5), "f": [1.0, 2.3, 4.1, 6.1, 9.0]})
    assert Surrogate().fit(more, {"k": (1.0, 3.0)}, [], ["f"], deterministic=True).noise_sd((), "f") > 0


def test_a_speed_series_under_automatic_mass_scaling_is_inert_and_never_asked_for(study):
    # Automatic mass scaling (the default) runs every speed as the same quasi-static test; a fixed
    # scaling lets the speed change the number of first-mode periods to the target, so it is a series.
    assert list(study.spec.inert_series(study.conditions)) == ["speed"]
    assert study.spec.inert_series({**study.conditions, "mass_scaling": 20.0}) == {}
    obs = pd.DataFrame({"span": SPANS, "response": "slope_force_N"})
    assert _suggest(obs, study, None) == []
    fixed = dataclasses.replace(study, conditions={**study.conditions, "mass_scaling": 20.0})
    assert _suggest(obs, fixed, None) == ["speed"]
    # Measured at several speeds, the summary says why they cannot show anything in this model.
    speeds = dataclasses.replace(study, conditions={**study.conditions, "span": 0.04, "speed": [0.01, 0.02]})
    assert list(speeds.inert_varied) == ["speed"] and study.inert_varied == {}


def _lab(tmp_path, study, rows: str):
    path = tmp_path / "lab.csv"
    path.write_text("experiment,span,response,mean,sd,n\n" + rows)
    return measured(study, path)


@pytest.mark.parametrize(("rows", "message"), [
    # The paper's bending force is a mean alone: a deterministic deck has no seed noise to lend it,
    # which had been said only after the whole design had run.
    ("bending,0.03,slope_force_N,0.5,,10\nbending,0.04,slope_force_N,0.4,,10\n",
     r"lab.csv lines 2, 3: 2 measurement\(s\) give no scatter \(slope_force_N at span = 0.03 m: no sd\), and the "
     r"bending runs have no seed noise"),
    ("bending,0.03,slope_force_N,0.5,0.02,10\nbending,0.045,slope_force_N,0.4,0.02,10\n",
     r"lab.csv line 3: span = 0.045 is not a level of the study's series"),
])
def test_measurements_a_bending_diagnosis_cannot_use_are_named_with_their_lines(study, tmp_path, rows, message):
    with pytest.raises(DemcalError, match=message):
        observations(_lab(tmp_path, study, rows), study, ["slope_force_N"])


@pytest.mark.parametrize(("column", "value", "message"), [
    # A held condition in mm, and a lab speed (mm/min) the model does not respond to.
    ("target_deflection", "0.5", r"target_deflection = 0.5 and the rest are each 1000 x a level .*give "
                                 r"target_deflection in m"),
    ("speed", "0.000166667", r"lab.csv lines 2, 3: speed = 0.000166667 is not simulated \(the study holds speed = "
                             r"0.01\); the model's responses do not depend on it \(with automatic mass scaling"),
    ("length", "0.25", r"lab.csv lines 2, 3: length = 0.25 is not simulated .*make it a condition series"),
])
def test_a_held_condition_measured_otherwise_is_named_with_what_to_do(study, tmp_path, column, value, message):
    path = tmp_path / "lab.csv"
    path.write_text(f"experiment,span,{column},response,mean,sd,n\n"
                    f"bending,0.03,{value},slope_force_N,0.5,0.02,10\nbending,0.04,{value},slope_force_N,0.4,0.02,10\n")
    with pytest.raises(DemcalError, match=message):
        observations(measured(study, path), study, ["slope_force_N"])


@pytest.mark.engine
def test_two_loading_speeds_give_one_force_under_automatic_mass_scaling_and_two_under_a_fixed_one(study, tmp_path,
                                                                                                  engine):
    forces = {}
    for scaling in (0.0, 20.0):
        one = dataclasses.replace(study, name=f"bend-speed-{scaling:g}", conditions={
            **study.conditions, "span": 0.04, "speed": [0.01, 0.04], "mass_scaling": scaling})
        res = runner.run_study(one, engine, tmp_path / "runs").sort_values("speed")
        forces[scaling] = res["force_at_deflection_N"].to_numpy()
        assert len(forces[scaling]) == 2 and np.isfinite(forces[scaling]).all(), res.get("reason")
    auto, fixed = forces[0.0], forces[20.0]
    assert auto[1] == pytest.approx(auto[0], rel=1e-6)
    assert abs(fixed[1] / fixed[0] - 1) > 0.01


@pytest.mark.engine
def test_a_bending_diagnosis_on_the_engine_calibrates_and_leaves_the_unresolved_effect_out(study, tmp_path,
                                                                                            engine):
    # Measurements: the engine's own forces at kn = kt = 2.5e9 N/m3, off by a little less than their noise.
    truth = runner.run_study(dataclasses.replace(study, name="bend-truth"), engine, tmp_path / "truth")
    force = truth.sort_values("span")["slope_force_N"].to_numpy()
    assert len(force) == 3 and np.isfinite(force).all(), truth.get("reason")
    offsets = np.array([1.005, 0.99, 1.005])
    pd.DataFrame({"experiment": "bending", "span": SPANS, "response": "slope_force_N",
                  "mean": force * offsets, "sd": 0.03 * force, "n": 5}).to_csv(tmp_path / "meas.csv", index=False)
    out = demcal_cli("diagnose", str(study.path), "--measurements", str(tmp_path / "meas.csv"),
                 "--runs-dir", str(tmp_path / "runs"), "--workers", "2")
    assert out.returncode == 0, out.stderr[-2000:]
    assert "diagnose: candidate wall_thickness left out" in out.stderr
    folder = tmp_path / "runs" / study.name / "diagnosis"
    verdict = json.loads((folder / "verdict.json").read_text())
    assert verdict["status"] == "fits", verdict["reason"]
    misfit = json.loads((folder / "misfit.json").read_text())
    # kn enters the force nearly in proportion: the joint calibration finds the truth within its noise.
    assert misfit["parameters"][KN] == pytest.approx(2.5e9, rel=0.05)
    summary = (folder / "summary.md").read_text()
    assert "not judged: wall_thickness" in summary and "does not resolve" in summary
    assert pd.read_csv(folder / "candidates.csv")["effect"].tolist() == ["bond_damping"]


@pytest.mark.engine
@pytest.mark.slow
def test_hidden_damping_behind_a_span_series_is_named_and_adding_it_brings_the_error_to_the_noise(study, tmp_path,
                                                                                                   engine):
    # Damping drags on the stalk's overhangs, which the span changes: the force at 0.5 mm rises with it
    # by 15 % at 30 mm and 7 % at 50 mm (0.8 against 0.3), the slope force by 2 % or less, while the
    # stiffness scales both alike. So the two responses over the spans tell damping from stiffness.
    hidden = dataclasses.replace(study, name="bend-damped", conditions={**study.conditions, "damping_ratio": 0.8})
    truth = runner.run_study(hidden, engine, tmp_path / "truth").sort_values("span")
    rows = []
    for offset, (_, run) in zip([0.5, -0.5, 0.3], truth.iterrows(), strict=True):
        for response in ("force_at_deflection_N", "slope_force_N"):
            sd = 0.05 * run[response]  # a lab's 5 % scatter, 10 tests per span
            rows.append({"experiment": "bending", "span": run["span"], "response": response,
                         "mean": run[response] + offset * sd / 10**0.5, "sd": sd, "n": 10})
    pd.DataFrame(rows).to_csv(tmp_path / "meas.csv", index=False)
    path = tmp_path / "bend-both.toml"
    path.write_text(STUDY.replace('responses = ["slope_force_N"]',
                                  'responses = ["force_at_deflection_N", "slope_force_N"]'))
    args = ["--measurements", str(tmp_path / "meas.csv"), "--runs-dir", str(tmp_path / "runs"), "--workers", "2"]
    out = demcal_cli("diagnose", str(path), *args)
    assert out.returncode == 0, out.stderr[-2000:]
    folder = tmp_path / "runs" / study.name / "diagnosis"
    verdict = json.loads((folder / "verdict.json").read_text())
    assert (verdict["status"], verdict["effect"]) == ("effect", "bond_damping"), verdict["reason"]
    assert "speed" not in verdict["suggested_series"] and verdict["inert_series"] == {}
    asks = pd.read_csv(folder / "asks.csv").set_index("effect")
    assert asks.loc["bond_damping", "calibrated"] == pytest.approx(0.8, abs=0.1)
    out = demcal_cli("add-effect", str(path), "bond_damping", *args)
    assert out.returncode == 0, out.stderr[-2000:]
    ladder = pd.read_csv(tmp_path / "runs" / study.name / "ladder.csv")
    assert ladder["model"].tolist() == ["base", "bond_damping"]
    base, damped = ladder.iloc[0], ladder.iloc[1]
    assert base["chi2_per_dof"] > 3 and damped["chi2_per_dof"] <= 1.5
    # Confirmed by live engine runs at the calibrated values, not only by the surrogate.
    assert damped["confirmed_runs"] == 3 and damped["confirmed_chi2"] / damped["confirmed_dof"] <= 1.5


def test_measurements_without_a_scatter_borrow_the_seed_noise_and_a_deterministic_deck_refuses_them(study):
    # A random deck lends its seed scatter of one run, over sqrt(n), to a measurement that gives none;
    # an sd of 0, which no repeated test gives, is taken as none given, and the note says which.
    rng = np.random.default_rng(3)
    k = np.repeat([1.0, 2.0, 3.0], 4)
    runs = pd.DataFrame({"k": k, "f": k**2 + rng.normal(0.0, 0.2, len(k))})
    noisy = Surrogate().fit(runs, {"k": (1.0, 3.0)}, [], ["f"])
    obs = pd.DataFrame({"response": ["f", "f"], "meas_mean": [4.0, 4.1], "meas_se": [np.nan, 0.0],
                        "meas_sd": [np.nan, 0.0], "meas_n": [1, 4]})
    obs.attrs["source"] = "lab.csv"
    filled, note = fill_measurement_noise(obs, noisy, study)
    assert filled["meas_se"].tolist() == pytest.approx([noisy.noise_sd((), "f"), noisy.noise_sd((), "f") / 2])
    # The lent scatter is their sd as well: an sd of 0 left beside it would count, where sds are
    # pooled (the residual trend test), as a measured scatter of none.
    assert filled["meas_sd"].tolist() == pytest.approx([noisy.noise_sd((), "f")] * 2)
    # Estimated on the seeds, not on the row's replicates: known, for the likelihood's degrees of freedom.
    from demcal.diagnosis.fitting import noise_df

    assert noise_df(filled, [noisy.fits[((), "f")]] * 2)[0].tolist() == [np.inf, np.inf]
    assert noise_df(filled.drop(columns="noise_lent"), [noisy.fits[((), "f")]] * 2)[0].tolist() == [np.inf, 3.0]
    assert "1 measurement(s) give no scatter (no sd; f)" in note
    assert "1 measurement(s) give a standard deviation of 0, which no repeated test gives (f)" in note
    # Each asks for its own mend (the replicates that agree had been asked for replicates).
    assert note.endswith("to judge the fit properly, give the tests' sd (or one row per replicate, and two or "
                         "more replicates) and check that those replicates are the tests' own values, not one "
                         "value copied")
    # A deterministic deck (bending) has no seed noise to lend: every residual would be infinite.
    exact = Surrogate().fit(runs.groupby("k", as_index=False).mean(), {"k": (1.0, 3.0)}, [], ["f"],
                            deterministic=True)
    with pytest.raises(DemcalError, match=r"^lab.csv: 2 measurement\(s\) give no scatter .*bending runs have no "
                                          r"seed noise"):
        fill_measurement_noise(obs, exact, study)
    # With their sd given, the measurements are taken as they are.
    kept, note = fill_measurement_noise(obs.assign(meas_se=[0.1, 0.1]), exact, study)
    assert note == "" and kept["meas_se"].tolist() == [0.1, 0.1]
