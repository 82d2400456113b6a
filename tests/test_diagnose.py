"""`demcal diagnose`: the misfit tests on a study's comparison, in numbers and in words."""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from tests.conftest import small_study_text

from demcal.cli import main
from demcal.diagnosis.compare import comparison_table, load_measurements, replicate_table
from demcal.diagnosis.diagnose import diagnose
from demcal.experiments import EXPERIMENTS

SERIES = EXPERIMENTS["repose"].series


def results_for(angles: dict[int, list[float]]) -> pd.DataFrame:
    rows = []
    for segments, values in angles.items():
        for seed, angle in enumerate(values, start=1):
            rows.append({"run_id": f"r{segments}-{seed}", "status": "done", "point_index": 0, "replicate": seed,
                         "seed": seed, "segments": segments, "repose_angle_deg": angle})
    return pd.DataFrame(rows)


def measured(tmp_path, rows: list[tuple[int, float, float, int]]):
    path = tmp_path / "m.csv"
    path.write_text("experiment,segments,response,mean,sd,n\n"
                    + "".join(f"repose,{s},repose_angle_deg,{m},{sd},{n}\n" for s, m, sd, n in rows))
    return load_measurements(path, "repose", list(EXPERIMENTS["repose"].conditions),
                             list(EXPERIMENTS["repose"].responses))


def test_one_condition_shows_a_gap_but_not_its_cause(tmp_path):
    path = tmp_path / "m.csv"
    path.write_text("experiment,response,mean,sd,n\nrepose,repose_angle_deg,39.08,1.5,10\n")
    meas = load_measurements(path, "repose", list(EXPERIMENTS["repose"].conditions),
                             list(EXPERIMENTS["repose"].responses))
    comparison = comparison_table(results_for({350: [20.1, 22.9, 18.5]}).drop(columns="segments"), meas)
    found = diagnose(comparison, [], SERIES)
    group = found.misfit["groups"][0]
    assert group["chi_square"]["misfit"] and group["trends"] == []
    assert found.misfit["trend_variables"] == []
    assert "**the study**: misfit: chi2" in found.summary and "cannot be told apart" in found.summary
    assert "`segments` (heap size)" in found.summary and "`lift_speed`" in found.summary


def test_measurements_at_conditions_without_runs_say_so_not_ask_for_seeds(tmp_path):
    # A heap size the study never ran had been told "more seeds (and measured replicates) are needed".
    meas = measured(tmp_path, [(80, 30.0, 2.0, 10)])
    found = diagnose(comparison_table(results_for({350: [20.1, 22.9, 18.5]}), meas), ["segments"], SERIES)
    assert found.misfit["groups"][0]["note"].startswith("no finished run at the measured conditions")
    assert "segments (1 level)" in found.summary
    # One seed against one replicate: runs there are, but no noise is known.
    path = tmp_path / "one.csv"
    path.write_text("experiment,segments,replicate,response,value\nrepose,80,1,repose_angle_deg,30.0\n")
    one = load_measurements(path, "repose", list(EXPERIMENTS["repose"].conditions),
                            list(EXPERIMENTS["repose"].responses))
    one_seed = diagnose(comparison_table(results_for({80: [20.1]}), one), ["segments"], SERIES)
    assert one_seed.misfit["groups"][0]["note"].startswith("no residual has a standard error")


def test_a_residual_growing_with_heap_size_is_named(tmp_path):
    rng = np.random.default_rng(7)
    sizes = [80, 160, 240, 320, 400]
    # The model misses an effect that grows with the heap: the measurement rises, the simulation not.
    sim = {s: list(25.0 + rng.normal(0.0, 1.0, 4)) for s in sizes}
    meas = measured(tmp_path, [(s, 25.0 + 0.02 * (s - 80), 1.0, 10) for s in sizes])
    found = diagnose(comparison_table(results_for(sim), meas), ["segments"], SERIES)
    trend = found.misfit["groups"][0]["trends"][0]
    assert trend["variable"] == "segments" and trend["significant"] and trend["slope"] < 0
    assert "residual falls with segments" in found.summary
    assert "Trends were tested against segments" in found.summary


def test_a_model_within_noise_fits(tmp_path):
    rng = np.random.default_rng(3)
    sizes = [80, 160, 240, 320]
    sim = {s: list(30.0 + rng.normal(0.0, 1.0, 4)) for s in sizes}
    meas = measured(tmp_path, [(s, 30.0 + float(rng.normal(0.0, 0.3)), 1.0, 10) for s in sizes])
    found = diagnose(comparison_table(results_for(sim), meas), ["segments"], SERIES)
    assert not found.misfit["groups"][0]["chi_square"]["misfit"]
    assert "fits within noise" in found.summary and "misfit:" not in found.summary


def test_a_measurement_without_a_scatter_of_its_own_is_not_judged_exact():
    """One replicate a condition (no sd) had its z made of the simulations' noise alone: a right model
    (3 heap sizes, 10 seeds, lab and seed sd 1) read as a misfit in 173 of 200 sets at 0.05. The runs'
    seed scatter is lent to it, on their n - 1 degrees of freedom, and the summary says so: 57 of
    1000 (42 of 1000 with 3 seeds), against 51 of 1000 with 5 measured replicates. Over 300 sets 15
    are expected; 27 is 15 + 3 binomial sd."""
    rng = np.random.default_rng(7)
    alarms = 0
    for _ in range(300):
        runs = results_for({s: list(rng.normal(30.0, 1.0, 10)) for s in (40, 80, 160)})
        lab = pd.DataFrame([{"experiment": "repose", "segments": s, "replicate": 1, "response": "repose_angle_deg",
                             "value": rng.normal(30.0, 1.0)} for s in (40, 80, 160)])
        found = diagnose(comparison_table(runs, lab, warn=lambda _: None), ["segments"], SERIES, runs=runs)
        alarms += found.misfit["groups"][0]["chi_square"]["misfit"]
    assert alarms <= 27, alarms
    assert found.residuals["noise_lent"].all() and (found.residuals["meas_df"] == 9).all()
    assert found.misfit["noise_lent"] == {"no_sd": 3, "zero_sd": 0}
    assert "3 measurement(s) give no scatter (one replicate, or a mean without its sd)" in found.summary
    # Reachability judges a measurement by its own noise: with none it is not judged (the lent one had
    # flagged all three below of two design points on 9 degrees of freedom where the seeds give 2).
    rows = [{"point_index": p, "segments": s, "response": "repose_angle_deg", "sim_mean": mu, "sim_sd": 1.0,
             "sim_se": 3**-0.5, "sim_n": 3, "meas_mean": 28.0, "meas_sd": np.nan, "meas_se": np.nan, "meas_n": 10,
             "difference": mu - 28.0, "z_score": np.nan} for p, mu in ((0, 31.0), (1, 33.0)) for s in (40, 80, 160)]
    reach = diagnose(pd.DataFrame(rows), ["segments"], SERIES).misfit["reachability"]
    assert len(reach) == 3 and not any(r["unreachable"] for r in reach)
    # An sd of 0 (replicates that all agree) counts as none given: not an exact value either.
    zero = [{**r, "meas_sd": 0.0, "meas_se": 0.0} for r in rows]
    reach = diagnose(pd.DataFrame(zero), ["segments"], SERIES).misfit["reachability"]
    assert len(reach) == 3 and not any(r["unreachable"] for r in reach)


def _one_heap_two_responses(rng: np.random.Generator, seeds: int, replicates: int,
                            lab_correlation: float = 0.9, shift: float = 0.0) -> tuple[pd.DataFrame, pd.DataFrame]:
    """A right model on four heap sizes (with `shift`, the lab's angle that many sd higher and its height
    half as many lower at the smallest: a misfit against the responses' correlation): each simulated
    heap gives an angle (deg) and a height (m, here in units of its noise) whose noise correlates at
    0.9, as one heap's do; the lab's correlate at `lab_correlation` (0: the two responses measured on
    different heaps)."""
    def cov(rho: float) -> np.ndarray:
        return np.array([[1.0, 0.5 * rho], [0.5 * rho, 0.25]])

    runs, rows = [], []
    for segments in (80, 160, 320, 640):
        truth = np.array([30.0 + segments / 100, 0.02 * segments])
        sim = truth + rng.multivariate_normal([0.0, 0.0], cov(0.9), seeds)
        lab = (truth + np.array([shift, -0.5 * shift]) * (segments == 80)
               + rng.multivariate_normal([0.0, 0.0], cov(lab_correlation), replicates))
        runs += [{"run_id": f"{segments}-{k}", "status": "done", "point_index": 0, "replicate": k + 1, "seed": k + 1,
                  "segments": segments, "repose_angle_deg": a, "heap_height_m": h} for k, (a, h) in enumerate(sim)]
        names = ("repose_angle_deg", "heap_height_m")
        rows += [{"experiment": "repose", "segments": segments, "replicate": k + 1, "response": r, "value": v}
                 for k, heap in enumerate(lab) for r, v in zip(names, heap, strict=True)]
    return pd.DataFrame(runs), pd.DataFrame(rows)


@pytest.mark.parametrize("lab_correlation", [0.9, 0.0])
def test_the_responses_of_one_heap_are_weighed_together_not_summed_as_independent(lab_correlation):
    """Without a [diagnosis] section too, one heap's correlated responses are one piece of evidence
    (`misfit.response_blocks`), the seeds' noise correlated as the runs show and the lab's taken as
    uncorrelated (a summary cannot show its correlation). A right model, 4 heap sizes, 5 seeds and 5
    lab heaps each, rejected at 0.05 in 1000 sets, weighed together against summed as independent: lab
    correlated like the seeds 0.8 % against 9.4 % (10 and 10: 1.3 %, 8.5 %); lab uncorrelated 2.0 %
    against 6.0 % (10 and 10: 3.7 %, 6.4 %). Taking the seeds' correlation for the lab's too had
    rejected the uncorrelated lab in 51 % of sets (10 and 10: 62 %). With the lab's correlation from its
    replicates (400 sets): correlated like the seeds 2.0 % (10 and 10: 4.0 %), uncorrelated 3.0 % (4.3
    %). Over 300 sets 15 are expected; 27 is 15 + 3 binomial sd."""
    rng = np.random.default_rng(1)
    alarms = {"weighed": 0, "summed": 0, "lab": 0}
    for _ in range(300):
        runs, lab = _one_heap_two_responses(rng, seeds=5, replicates=5, lab_correlation=lab_correlation)
        comparison = comparison_table(runs, lab, warn=lambda _: None)
        weighed = diagnose(comparison, ["segments"], SERIES, runs=runs).misfit["groups"][0]["chi_square"]
        summed = diagnose(comparison, ["segments"], SERIES).misfit["groups"][0]["chi_square"]
        own = diagnose(comparison, ["segments"], SERIES, runs=runs, lab=replicate_table(lab))
        assert weighed["joint_conditions"] == 4 and summed["joint_conditions"] == 0
        alarms["weighed"] += weighed["misfit"]
        alarms["summed"] += summed["misfit"]
        alarms["lab"] += own.misfit["groups"][0]["chi_square"]["misfit"]
    assert alarms["weighed"] <= 27 and alarms["weighed"] < alarms["summed"] and alarms["lab"] <= 27, alarms


def test_the_labs_own_correlation_sees_a_misfit_against_the_responses_correlation():
    """The lab's angle 1 sd higher and its height 0.5 sd lower at one heap size, lab heaps correlated
    like the simulated ones: with the lab taken as uncorrelated the joint weighing had found it in 11 %
    of 400 sets (5 seeds and 5 lab heaps), with the lab's correlation from its replicates in 75 %. Over
    60 sets 45 and 7 are expected."""
    rng = np.random.default_rng(2)
    found = {"lab": 0, "uncorrelated": 0}
    for _ in range(60):
        runs, lab = _one_heap_two_responses(rng, seeds=5, replicates=5, lab_correlation=0.9, shift=1.0)
        comparison = comparison_table(runs, lab, warn=lambda _: None)
        for key, given in (("lab", replicate_table(lab)), ("uncorrelated", None)):
            found[key] += diagnose(comparison, ["segments"], SERIES, runs=runs,
                                   lab=given).misfit["groups"][0]["chi_square"]["misfit"]
    assert found["lab"] >= 30 and found["uncorrelated"] <= 20, found


def test_diagnose_command_writes_its_folder_and_json(write_study, tmp_path, capsys):
    study = write_study(small_study_text(seeds="[1, 2, 3]"))
    base = tmp_path / "runs" / "small"
    base.mkdir(parents=True)
    table = results_for({100: [20.0, 22.0, 21.0]}).drop(columns="segments")
    table.to_csv(base / "results.csv", index=False)
    meas = tmp_path / "m.csv"
    meas.write_text("experiment,replicate,response,value\nrepose,1,repose_angle_deg,39.08\n"
                    "repose,2,repose_angle_deg,38.0\n")
    argv = ["diagnose", str(study), "--runs-dir", str(tmp_path / "runs"), "--measurements", str(meas)]
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert out.startswith("# Diagnosis") and "What these measurements can show" in out
    folder = base / "diagnosis"
    for name in ("residuals.csv", "misfit.json", "summary.md", "residuals.png"):
        assert (folder / name).is_file(), name
    assert (folder / "residuals.png").read_bytes()[:4] == b"\x89PNG"
    assert pd.read_csv(folder / "residuals.csv")["sim_mean"].iloc[0] == pytest.approx(21.0)
    assert main([*argv, "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["groups"][0]["chi_square"]["misfit"] is True
    assert data["written"]["summary"].endswith("summary.md")


def test_a_design_whose_every_run_fails_says_so(write_study, tmp_path):
    """Every run failed (a broken engine): the search had then said 'no simulations on disk; run
    demcal diagnose', the very command that had just run them."""
    from demcal.diagnosis.simulations import evaluator_for
    from demcal.engine.binary import Engine
    from demcal.errors import DemcalError
    from demcal.experiments import load_study

    broken = tmp_path / "broken-liggghts"
    broken.write_text("#!/bin/sh\necho 'ERROR: the engine is broken' > log.liggghts\nexit 1\n")
    broken.chmod(0o755)
    evaluate = evaluator_for(Engine(binary=str(broken), version="LIGGGHTS (Version LIGGGHTS-PUBLIC 0.0 broken)"),
                             tmp_path / "simulations", stream=io.StringIO())
    study = load_study(write_study(small_study_text(seeds="[1, 2]")))
    with pytest.raises(DemcalError, match=r"all 2 design run\(s\) failed, even after a retry with a new seed "
                                          r"\(first: .*the engine is broken"):
        evaluate(study, [{}])


@pytest.mark.engine
def test_a_recorded_table_of_another_study_is_named(engine, tmp_path):
    """A recorded design table had been taken for any study: another tube's, or one of another series
    (which ended in a KeyError)."""
    from demcal.diagnosis.loop import recorded_for, settings_for
    from demcal.errors import DemcalError
    from demcal.experiments import load_study

    def read_settings(study):
        return settings_for(study, pd.DataFrame({"response": list(study.extra["diagnosis"]["responses"])}))

    scen = Path(__file__).resolve().parents[1] / "studies" / "scenarios"
    text = (scen / "heap-size.toml").read_text()
    (tmp_path / "same.toml").write_text(text)
    (tmp_path / "wide.toml").write_text(text.replace("cylinder_inner_diameter = 0.045",
                                                     "cylinder_inner_diameter = 0.06"))
    recorded = scen / "recorded" / "heap-size-simulations.csv"
    for name, foreign in (("same", False), ("wide", True)):
        study = load_study(tmp_path / f"{name}.toml")
        stream = io.StringIO()
        recorded_for(recorded, read_settings(study), study, engine, tmp_path / "runs" / study.name, stream)
        assert ("none of 9 base design runs this study renders" in stream.getvalue()) == foreign, name
    assert not (tmp_path / "runs").exists()  # rendered, never written
    with pytest.raises(DemcalError, match=r"length-series-simulations\.csv: no column 'segments', which .*same\.toml "
                                          r"varies as a condition series"):
        same = load_study(tmp_path / "same.toml")
        recorded_for(scen / "recorded" / "length-series-simulations.csv", read_settings(same), same, None,
                     tmp_path / "runs" / "x")


def test_a_recorded_table_without_a_compared_response_is_refused_by_name(tmp_path, capsys):
    """A table made before a response was added to [diagnosis] responses had ended in a KeyError."""
    root = Path(__file__).resolve().parents[1] / "studies" / "scenarios"
    sims = pd.read_csv(root / "recorded" / "heap-size-simulations.csv", nrows=50)
    sims.drop(columns="heap_spread_m").to_csv(tmp_path / "sims.csv", index=False)
    assert main(["diagnose", str(root / "heap-size.toml"), "--measurements",
                 str(root / "recorded" / "cohesion-heap-size-measurements.csv"), "--simulations",
                 str(tmp_path / "sims.csv"), "--no-run", "--runs-dir", str(tmp_path / "runs")]) == 2
    assert "no column 'heap_spread_m', a response that the [diagnosis] section" in capsys.readouterr().err


def test_a_recorded_table_of_other_calibration_levels_is_refused_not_fitted_flat(tmp_path):
    """A recorded table of rolling frictions 0.1, 0.3 and 0.5 under a study calibrating over [0.1, 0.4]
    shared one level with the design: the surfaces were fitted on it alone (degree 0), and the
    diagnosis calibrated to the range's end with a confident verdict and no warning."""
    from demcal.diagnosis.loop import read_recorded, settings_for
    from demcal.diagnosis.search import model_runs
    from demcal.errors import DemcalError
    from demcal.experiments import load_study

    scen = Path(__file__).resolve().parents[1] / "studies" / "scenarios"
    text = (scen / "heap-size.toml").read_text()
    path = "contacts.stalk-stalk.rolling_friction"
    assert f'"{path}" = [0.1, 0.5]' in text
    (tmp_path / "narrow.toml").write_text(text.replace(f'"{path}" = [0.1, 0.5]', f'"{path}" = [0.1, 0.4]'))
    sims = read_recorded(scen / "recorded" / "heap-size-simulations.csv")
    for study, refused in ((load_study(scen / "heap-size.toml"), False), (load_study(tmp_path / "narrow.toml"), True)):
        settings = settings_for(study, pd.DataFrame({"response": list(study.extra["diagnosis"]["responses"])}))
        if refused:
            with pytest.raises(DemcalError, match=r"model base: 2 of its 3 design points have no run in the "
                                                  r"simulations, which hold 180 run\(s\) at other points \(first "
                                                  r"missing: contacts\.stalk-stalk\.rolling_friction = 0\.25\)"):
                model_runs(sims, settings, study, [])
        else:
            assert model_runs(sims, settings, study, [])[path].nunique() == 3
            # A point whose every run failed is a hole in a live design, fitted around, not a refusal.
            base = sims[sims["model"] == "base"]
            holed = sims.drop(base.index[np.isclose(base[path], 0.3)])
            assert sorted(model_runs(holed, settings, study, [])[path].unique()) == [0.1, 0.5]
            # ... and said: its surfaces lose a degree, which had changed the calibration without a word.
            from demcal.diagnosis.search import holes_note, surrogate

            assert holes_note({"base": surrogate(sims, settings, study, [], None)}) == ""
            note = holes_note({"base": surrogate(holed, settings, study, [], None)})
            assert ("fitted around design points the simulations hold no run at" in note
                    and "model base: 1 design point(s) without a run (first: " + path + " = 0.3)" in note)


@pytest.mark.parametrize(("old", "new", "message"), [
    ("levels = 3", "levels = 3\nfoo = 1", r"unknown key 'foo' \(known: levels, alpha, min_delta_aicc, parameters, "
                                          r"responses, candidates, candidate_seeds, measured\)"),
    ('candidates = ["cohesion", "plate_friction", "segment_thickness", "length_spread"]', "candidates = []",
     r"candidates: an empty list names none; leave the key out for every effect of the library"),
    ('responses = ["repose_angle_deg", "heap_height_m", "heap_spread_m", "heap_mean_height_m"]', "responses = []",
     r"responses: an empty list names none; leave the key out for the measured ones"),
    ('"heap_height_m", "heap_spread_m",', '"heap_heigth_m", "heap_spread_m",',
     r"responses: 'heap_heigth_m' is not a response of experiment repose \(did you mean 'heap_height_m'\?\)"),
    ('candidates = ["cohesion",', 'candidates = ["cohesoin",',
     r"candidates: unknown effect 'cohesoin' \(did you mean 'cohesion'\?\)"),
    # A repeated candidate had been taken, and counted twice in the focused test's correction.
    ('candidates = ["cohesion", "plate_friction",', 'candidates = ["cohesion", "cohesion",',
     r"candidates: 'cohesion' is listed twice; list each effect once"),
])
def test_a_bad_diagnosis_section_is_refused_with_every_key_it_knows(tmp_path, old, new, message):
    # The list of known keys had held 3 of the 8, and an empty candidates list had meant every effect.
    from demcal.diagnosis.loop import settings_for
    from demcal.errors import DemcalError
    from demcal.experiments import load_study

    text = (Path(__file__).resolve().parents[1] / "studies" / "scenarios" / "heap-size.toml").read_text()
    assert old in text
    (tmp_path / "bad.toml").write_text(text.replace(old, new))
    study = load_study(tmp_path / "bad.toml")
    with pytest.raises(DemcalError, match=message):
        settings_for(study, pd.DataFrame({"response": ["repose_angle_deg"]}))


def test_a_studys_own_effect_no_candidate_names_is_refused_with_the_name_it_likely_meant(tmp_path):
    # A misspelt [effects.cohesoin] had been defined for nothing: the library's range was used.
    from demcal.diagnosis.loop import settings_for
    from demcal.errors import DemcalError
    from demcal.experiments import load_study

    text = (Path(__file__).resolve().parents[1] / "studies" / "scenarios" / "heap-size.toml").read_text()
    (tmp_path / "bad.toml").write_text(text + '\n[effects.cohesoin]\nparameters = { '
                                       '"physics.cohesion_energy_density" = [0, 3e4] }\n')
    with pytest.raises(DemcalError, match=r"bad\.toml \[effects\.cohesoin\]: not among the \[diagnosis\] candidates "
                                          r"\(.*\); did you mean \[effects\.cohesion\]\?"):
        settings_for(load_study(tmp_path / "bad.toml"), pd.DataFrame({"response": ["repose_angle_deg"]}))


def test_a_bad_diagnosis_section_stops_a_dry_run_before_the_studys_runs(tmp_path, capsys):
    # `run --dry-run`, the documented check of a study, had passed it: only `diagnose` read the section.
    text = (Path(__file__).resolve().parents[1] / "studies" / "scenarios" / "heap-size.toml").read_text()
    (tmp_path / "bad.toml").write_text(text.replace("levels = 3", "levels = 2"))
    assert main(["run", str(tmp_path / "bad.toml"), "--dry-run", "--runs-dir", str(tmp_path / "runs")]) == 2
    assert "bad.toml [diagnosis] levels: must be >= 3 (got 2)" in capsys.readouterr().err
    assert not (tmp_path / "runs").exists()


def test_a_fit_on_two_seeds_at_one_measured_level_says_how_little_it_could_see(tmp_path):
    """A gap on two seeds had read "fits within noise" with no word on the seeds (a 9 deg one beside a
    compare z of -5.3), and the series advice had left out the one condition the user had measured."""
    meas = measured(tmp_path, [(160, 30.0, 3.0, 10)])
    found = diagnose(comparison_table(results_for({160: [21.0, 27.0]}), meas), ["segments"], SERIES)
    chi = found.misfit["groups"][0]["chi_square"]
    assert not chi["misfit"] and found.misfit["groups"][0]["fewest_seeds"] == 2
    assert "rest on as few as 2 seed(s)" in found.summary and "run 5 or more seeds" in found.summary
    assert "`segments` (heap size)" in found.summary  # measured at one level: a series of it is the advice


def test_a_misfit_on_a_single_seed_says_the_seed_scatter_is_left_out(tmp_path):
    """With one seed the simulation's scatter is unknown and left out of each z: a right model then
    reads as a misfit nearly always (tests/test_misfit.py), and the summary
    had stated the misfit without a word on it. A deterministic deck's single seed leaves nothing out."""
    meas = measured(tmp_path, [(s, 30.0, 1.0, 5) for s in (80, 160, 240, 320)])
    comparison = comparison_table(results_for({80: [27.0], 160: [33.5], 240: [28.0], 320: [32.0]}), meas)
    found = diagnose(comparison, ["segments"], SERIES)
    assert found.misfit["groups"][0]["chi_square"]["misfit"]
    assert "rest on a single seed" in found.summary and "Run 5 or more seeds" in found.summary
    assert "single seed" not in diagnose(comparison, ["segments"], SERIES, deterministic=True).summary


@pytest.mark.engine
def test_the_designs_cost_is_counted_before_any_run(engine, tmp_path):
    """The heap-size study's designs, as docs/scenarios.md counts them: 3 rolling frictions x 3 heap sizes
    x 30 seeds for the base; 2 levels x 3 x 3 x 6 seeds for a candidate that reuses the base runs."""
    from demcal.diagnosis.loop import settings_for
    from demcal.diagnosis.simulations import own_jobs
    from demcal.experiments import load_study

    study = load_study(Path(__file__).resolve().parents[1] / "studies" / "scenarios" / "heap-size.toml")
    settings = settings_for(study, pd.DataFrame({"response": list(study.extra["diagnosis"]["responses"])}))
    base = own_jobs(settings, study, [], engine, tmp_path)
    cohesion = own_jobs(settings, study, [settings.candidates["cohesion"]], engine, tmp_path)
    assert (len(base), len(cohesion)) == (270, 108)
    assert all(j.run.status()["status"] == "pending" for j in base) and not any(tmp_path.iterdir())


@pytest.mark.engine
def test_a_studys_own_effect_range_that_cannot_run_is_an_error_not_a_left_out_candidate(engine, tmp_path):
    """A range of the study's own [effects.NAME] given in mm had only left the candidate out with a note
    naming [repose] cylinder_inner_diameter, and the diagnosis went on: the section is the user's to mend."""
    from demcal.diagnosis.loop import settings_for, simulate_all
    from demcal.errors import DemcalError
    from demcal.experiments import load_study

    text = (Path(__file__).resolve().parents[1] / "studies" / "scenarios" / "heap-size.toml").read_text()
    (tmp_path / "h.toml").write_text(text.replace('"conditions.sphere_radius" = [0.0018, 0.0024]',
                                                  '"conditions.sphere_radius" = [0.0018, 0.0032]'))
    study = load_study(tmp_path / "h.toml")
    settings = settings_for(study, pd.DataFrame({"response": list(study.extra["diagnosis"]["responses"])}))
    with pytest.raises(DemcalError, match=r"h\.toml \[effects\.segment_thickness\]: its design cannot run: "):
        simulate_all(settings, study, [], tmp_path / "runs", engine, None, io.StringIO())
    assert not (tmp_path / "runs").exists()


def test_a_studys_own_effect_is_an_error_on_a_recorded_table_too(tmp_path):
    """With a recorded table the study's own [effects.NAME] that cannot run (a misspelt switch value) or
    whose range the table was not recorded with had been left out as "not judged", exit 0."""
    from demcal.diagnosis import scenarios as sc
    from demcal.diagnosis.loop import read_recorded, settings_for
    from demcal.diagnosis.search import search
    from demcal.errors import DemcalError
    from demcal.experiments import load_study

    scen = Path(__file__).resolve().parents[1] / "studies" / "scenarios"
    text = (scen / "heap-size.toml").read_text()
    sims = read_recorded(scen / "recorded" / "heap-size-simulations.csv")
    pool = pd.read_csv(scen / "recorded" / "cohesion-heap-size-pool.csv")
    radius = '"conditions.sphere_radius" = '
    wider = text.replace(f"{radius}[0.0018, 0.0024]", f"{radius}[0.0018, 0.0026]")
    misspelt = text.replace("[diagnosis]", '[effects.sticky]\nset = { "physics.cohesion" = "sjk" }\n'
                            'parameters = { "physics.cohesion_energy_density" = [0, 40000] }\n'
                            'off = { "physics.cohesion_energy_density" = 0 }\n\n[diagnosis]')
    misspelt = misspelt.replace('candidates = ["cohesion",', 'candidates = ["sticky", "cohesion",')
    for name, changed, message in (("wider", wider, r"\[effects\.segment_thickness\]: model segment_thickness: 3 "
                                                    r"of its \d+ design points have no run"),
                                   ("misspelt", misspelt, r"\[effects\.sticky\]: its design cannot run: .*sjk")):
        assert changed != text, name
        (tmp_path / f"{name}.toml").write_text(changed)
        study = load_study(tmp_path / f"{name}.toml")
        settings = settings_for(study, pd.DataFrame({"response": list(study.extra["diagnosis"]["responses"])}))
        obs = sc.realise(pool, study.varied_conditions, settings.responses, np.random.default_rng(0))
        with pytest.raises(DemcalError, match=message):
            search(settings, study, obs, sims, [])


def test_reachability_that_cannot_be_tested_says_why_instead_of_nothing(tmp_path):
    # Two design points, neither with a simulated angle at the measured heap: no range to test against.
    meas = measured(tmp_path, [(160, 30.0, 1.0, 5)])
    runs = results_for({80: [27.0, 28.0]})
    runs = pd.concat([runs, runs.assign(point_index=1, run_id=runs["run_id"] + "b")], ignore_index=True)
    found = diagnose(comparison_table(runs, meas), ["segments"], SERIES)
    assert found.misfit["reachability"] == [{"model_version": None, "error": "reachability: no measured condition "
                                             "and response has a range"}]
    assert "Reachability not tested: reachability: no measured condition and response has a range." in found.summary


def test_a_comparison_of_one_unlabelled_model_is_diagnosed_as_the_study(tmp_path):
    # A table without point_index or model_version (one built by hand) had stopped on a zip of one key
    # against no labels.
    meas = measured(tmp_path, [(s, 30.0, 1.0, 5) for s in (80, 160, 240)])
    comparison = comparison_table(results_for({80: [27.0, 28.0], 160: [30.5, 31.0], 240: [29.0, 30.0]}), meas)
    found = diagnose(comparison.drop(columns="point_index"), ["segments"], SERIES)
    assert [g["label"] for g in found.misfit["groups"]] == ["the study"]


def test_a_condition_without_runs_does_not_hide_the_single_seed_warning(tmp_path):
    meas = measured(tmp_path, [(s, 30.0, 1.0, 5) for s in (80, 160, 240, 320, 400)])
    comparison = comparison_table(results_for({80: [27.0], 160: [33.5], 240: [28.0], 320: [32.0]}), meas)
    found = diagnose(comparison, ["segments"], SERIES)
    assert found.misfit["groups"][0]["fewest_seeds"] == 1 and "rest on a single seed" in found.summary


@pytest.mark.parametrize(("effect", "message"), [
    ("rolling_model", "'rolling_model' is an effect of the library, not among the candidates of "),
    ("cohesin", "'cohesin' is no effect of the library or the study (did you mean 'cohesion'?)"),
])
def test_add_effect_says_why_a_name_is_not_a_candidate(tmp_path, capsys, effect, message):
    # A library effect left out of the candidates had read "unknown effect", and a typo had no suggestion.
    scen = Path(__file__).resolve().parents[1] / "studies" / "scenarios"
    rc = main(["add-effect", str(scen / "heap-size.toml"), effect, "--measurements",
               str(scen / "recorded" / "cohesion-heap-size-measurements.csv"), "--runs-dir", str(tmp_path / "runs"),
               "--no-confirm"])
    assert rc == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "runs").exists()


def test_add_effect_on_a_recorded_design_without_live_runs_needs_no_engine(tmp_path, capsys, monkeypatch):
    # It had looked for LIGGGHTS first and stopped on a machine without it, where nothing was to run.
    scen = Path(__file__).resolve().parents[1] / "studies" / "scenarios"
    monkeypatch.setenv("DEMCAL_LIGGGHTS", str(tmp_path / "no-liggghts"))
    args = ["add-effect", str(scen / "heap-size.toml"), "cohesion", "--measurements",
            str(scen / "recorded" / "cohesion-heap-size-measurements.csv"), "--simulations",
            str(scen / "recorded" / "heap-size-simulations.csv"), "--runs-dir", str(tmp_path / "runs")]
    assert main([*args, "--no-confirm"]) == 0
    assert "not confirmed by live engine runs (--no-confirm)" in capsys.readouterr().out
    # The live confirmation does need it, and says so; so does an engine named on the command line, and
    # options that would direct runs that never happen are refused, not ignored.
    assert main(args) == 2 and "no-liggghts" in capsys.readouterr().err
    assert main([*args, "--no-confirm", "--engine", str(tmp_path / "named")]) == 2
    assert "named" in capsys.readouterr().err
    assert main([*args, "--no-confirm", "--partition", "short"]) == 2
    assert "--partition: nothing runs here" in capsys.readouterr().err


def test_options_of_a_diagnosis_design_are_refused_for_a_study_without_one(write_study, tmp_path, capsys):
    # A plain study's diagnose had taken --simulations and --no-run and ignored them.
    study = write_study()
    (tmp_path / "m.csv").write_text("experiment,replicate,response,value\nrepose,1,repose_angle_deg,39\n")
    rc = main(["diagnose", str(study), "--measurements", str(tmp_path / "m.csv"), "--runs-dir", str(tmp_path / "r"),
               "--no-run", "--simulations", str(tmp_path / "m.csv")])
    assert rc == 2
    assert "--simulations, --no-run apply to a study with a [diagnosis] section" in capsys.readouterr().err
    # The engine's and the cluster's options too: nothing runs.
    for extra, said in ((["--partition", "x"], "--partition applies"), (["--mpi", "4"], "--mpi applies"),
                        (["--engine", "/nonexist"], "--engine applies"), (["--workers", "0"], "--workers must be")):
        assert main(["diagnose", str(study), "--measurements", str(tmp_path / "m.csv"), "--runs-dir",
                     str(tmp_path / "r"), *extra]) == 2
        assert said in capsys.readouterr().err


def test_add_effect_of_a_design_that_cannot_run_says_why(tmp_path, capsys):
    # The spread of lengths on the length series: its longest segments cannot turn in the 45 mm tube. The
    # refusal had said its runs were missing from the recorded table and to run its design, which cannot.
    scen = Path(__file__).resolve().parents[1] / "studies" / "scenarios"
    rc = main(["add-effect", str(scen / "length-series.toml"), "length_spread", "--measurements",
               str(scen / "recorded" / "cohesion-length-measurements.csv"), "--simulations",
               str(scen / "recorded" / "length-series-simulations.csv"), "--runs-dir", str(tmp_path / "runs"),
               "--no-confirm"])
    err = capsys.readouterr().err
    assert rc == 2 and "is narrower than a segment" in err and "none of its own design runs" not in err


def test_add_effect_best_and_top_act_only_on_the_measurements_the_diagnosis_judged(tmp_path, capsys):
    # They had added the last diagnosis's winner to other measurements, and the page then showed one
    # set's verdict beside another's ladder.
    scen = Path(__file__).resolve().parents[1] / "studies" / "scenarios"
    rec = scen / "recorded"
    common = [str(scen / "heap-size.toml"), "--simulations", str(rec / "heap-size-simulations.csv"),
              "--runs-dir", str(tmp_path / "runs")]
    judged = ["--measurements", str(rec / "cohesion-strong-measurements.csv")]
    other = ["--measurements", str(rec / "negative-control-measurements.csv")]
    assert main(["diagnose", *common, *judged, "--no-run"]) == 0
    capsys.readouterr()
    for which in ("best", "top"):
        assert main(["add-effect", *common, *other, which, "--no-confirm"]) == 2
        assert (f"add-effect {which}: the last diagnosis ({tmp_path / 'runs' / 'heap-size' / 'diagnosis'}"
                f"/verdict.json) judged other measurements than {rec / 'negative-control-measurements.csv'}") in \
            capsys.readouterr().err
    # An effect named on other measurements is added; the page then says its verdict is not of them.
    page = tmp_path / "runs" / "heap-size" / "diagnosis" / "report.html"
    assert "The verdict and the tables of this page are of other measurements" not in page.read_text()
    assert main(["add-effect", *common, *other, "cohesion", "--no-confirm"]) == 0
    assert ("The verdict and the tables of this page are of other measurements\nthan "
            "negative-control-measurements.csv") in page.read_text()
    # Measurements whose units the diagnosis found suspect: neither picks an effect for them.
    table = pd.read_csv(rec / "cohesion-strong-measurements.csv")
    angle = table["response"] == "repose_angle_deg"
    table.loc[angle, "value"] = np.radians(table.loc[angle, "value"])
    table.to_csv(tmp_path / "radians.csv", index=False)
    slip = ["--measurements", str(tmp_path / "radians.csv")]
    assert main(["diagnose", *common, *slip, "--no-run"]) == 0
    capsys.readouterr()
    assert main(["add-effect", *common, *slip, "top", "--no-confirm"]) == 2
    assert "the last diagnosis found the measurements' units suspect (every measured repose_angle_deg" in \
        capsys.readouterr().err


def test_a_recorded_table_of_another_rig_or_unchecked_is_said_on_the_summary_and_the_page(tmp_path, capsys,
                                                                                         monkeypatch):
    # A 60 mm tube diagnosed on the 45 mm tube's recorded runs had read "fits" with one console line at
    # most, and with nothing at all where no engine could render the run ids.
    scen = Path(__file__).resolve().parents[1] / "studies" / "scenarios"
    rec = scen / "recorded"
    wide = tmp_path / "heap-size.toml"
    wide.write_text((scen / "heap-size.toml").read_text().replace("cylinder_inner_diameter = 0.045",
                                                                  "cylinder_inner_diameter = 0.060"))
    args = ["--measurements", str(rec / "cohesion-heap-size-measurements.csv"), "--simulations",
            str(rec / "heap-size-simulations.csv"), "--no-run"]
    base = tmp_path / "runs" / "heap-size" / "diagnosis"
    assert main(["diagnose", str(wide), *args, "--runs-dir", str(tmp_path / "runs")]) == 0
    summary = (base / "summary.md").read_text()
    assert "**Simulations:** warning: the recorded simulations table" in summary
    assert "it was made for another rig, other fixed values or another LIGGGHTS build" in summary
    assert "Warning: the recorded simulations table" in (base / "report.html").read_text()
    monkeypatch.setenv("DEMCAL_LIGGGHTS", str(tmp_path / "no-liggghts"))
    assert main(["diagnose", str(wide), *args, "--runs-dir", str(tmp_path / "runs")]) == 0
    assert "was not checked against this study (no LIGGGHTS here to render its run ids)" in \
        (base / "summary.md").read_text()
    # The page rendered again without --measurements still names the file the verdict judged (it had
    # read "measurements -").
    capsys.readouterr()
    assert main(["report", str(wide), "--runs-dir", str(tmp_path / "runs")]) == 0
    assert "measurements cohesion-heap-size-measurements.csv;" in (base / "report.html").read_text()


def test_a_warning_of_the_measurements_is_said_once_on_the_console_and_again_in_the_summary(tmp_path, capsys):
    # The page read the measurements again for their fingerprint, and said every warning a second time.
    scen = Path(__file__).resolve().parents[1] / "studies" / "scenarios"
    lines = (scen / "recorded" / "cohesion-heap-size-measurements.csv").read_text().splitlines()
    first = next(i for i, line in enumerate(lines) if ",heap_height_m," in line)
    cells = lines[first].split(",")
    lines[first] = ",".join([*cells[:-1], repr(10 * float(cells[-1]))])  # one height typed 10x too large
    path = tmp_path / "lab.csv"
    path.write_text("\n".join(lines) + "\n")
    assert main(["diagnose", str(scen / "heap-size.toml"), "--measurements", str(path), "--simulations",
                 str(scen / "recorded" / "heap-size-simulations.csv"), "--no-run", "--runs-dir",
                 str(tmp_path / "runs")]) == 0
    assert capsys.readouterr().err.count(f"lab.csv line {first + 1} value:") == 1
    summary = (tmp_path / "runs" / "heap-size" / "diagnosis" / "summary.md").read_text()
    assert f"lab.csv line {first + 1} value:" in summary


def test_add_effect_top_beside_a_fit_within_noise_says_so(tmp_path, capsys):
    # It had added the first-ranked candidate to a negative control without a word.
    scen = Path(__file__).resolve().parents[1] / "studies" / "scenarios"
    rec = scen / "recorded"
    common = [str(scen / "heap-size.toml"), "--simulations", str(rec / "heap-size-simulations.csv"),
              "--runs-dir", str(tmp_path / "runs"), "--measurements", str(rec / "negative-control-measurements.csv")]
    assert main(["diagnose", *common, "--no-run"]) == 0
    assert "**Verdict: fits.**" in capsys.readouterr().out
    assert main(["add-effect", *common, "top", "--no-confirm"]) == 0
    assert "note: the last diagnosis found no misfit (fits within noise):" in capsys.readouterr().out
