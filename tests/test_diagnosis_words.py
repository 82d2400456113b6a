"""What the diagnosis summary tells a user beyond the verdict: the command to run next (with the data
it was given), a unit slip in the measurements, and a ladder rung that follows the measurements."""

from __future__ import annotations

import html
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from demcal.diagnosis import ladder as lad
from demcal.diagnosis.candidates import Verdict
from demcal.diagnosis.loop import _unit_suspects, next_step
from demcal.diagnosis.search import observations
from demcal.errors import DemcalError
from demcal.experiments import load_study

STUDY = load_study(Path(__file__).resolve().parents[1] / "studies" / "scenarios" / "heap-size.toml")


def test_the_next_command_carries_the_data_it_was_diagnosed_on():
    options = ["--measurements m.csv", "--simulations recorded.csv", "--runs-dir /data/runs"]
    (line, _) = next_step(Verdict("effect", "cohesion", None, [], "", {"fits": False}), STUDY, options)
    assert f"`demcal add-effect {STUDY.path} --measurements m.csv --simulations recorded.csv --runs-dir /data/runs " \
           "cohesion`" in line
    # A tie that misfits may still want the best candidate tried, said as such; one that fits (one level of
    # every condition, within noise) singles out nothing to add.
    (tie, _) = next_step(Verdict("tie", "plate_friction", "cohesion", [], "", {"fits": False}), STUDY)
    assert "do not single out one effect" in tie
    assert f"`demcal add-effect {STUDY.path} plate_friction` or `demcal add-effect {STUDY.path} cohesion`" in tie
    assert "would tell them apart" not in tie
    (tie, _) = next_step(Verdict("tie", "plate_friction", "cohesion", ["segments"], "", {"fits": False}), STUDY)
    assert tie.endswith("(`--no-confirm` leaves them out); measuring a series in segments would tell them apart.")
    # After a diagnosis that ran nothing, the command runs nothing either, and says what it leaves out.
    (quiet, _) = next_step(Verdict("effect", "cohesion", None, [], "", {"fits": False}), STUDY, ["--no-confirm"])
    assert f"`demcal add-effect {STUDY.path} --no-confirm cohesion` records the new model version and recalibrates " \
           "(reusing every run on disk); without `--no-confirm` it would also confirm it with live engine " \
           "runs." in quiet
    (alone, _) = next_step(Verdict("tie", "plate_friction", None, [], "", {"fits": False}), STUDY)
    assert "do not single it out" in alone
    assert next_step(Verdict("tie", "plate_friction", "cohesion", [], "", {"fits": True}), STUDY) == []
    assert next_step(Verdict("fits", None, None, [], "", {"fits": True}), STUDY) == []


def _reach(response: str, measured: list[float], low: float, high: float) -> pd.DataFrame:
    return pd.DataFrame({"segments": [40.0, 80.0, 160.0][: len(measured)], "response": response,
                         "meas_mean": measured, "sim_min": low, "sim_max": high})


def test_measurements_an_order_of_magnitude_or_a_sign_off_are_taken_for_a_unit_slip():
    radians = _unit_suspects(_reach("repose_angle_deg", [0.37, 0.39], 16.9, 29.7), STUDY)
    assert "repose_angle_deg is about 0.013 times the largest simulated value" in radians and "(deg)" in radians
    millimetres = _unit_suspects(_reach("heap_height_m", [19.4, 25.5, 26.7], 0.0165, 0.0295), STUDY)
    assert "heap_height_m is about 8.6e+02 times" in millimetres and "(m)" in millimetres
    assert "has the other sign" in _unit_suspects(_reach("heap_height_m", [-0.02, -0.026], 0.0165, 0.0295), STUDY)
    # Far off a range that holds both signs is a scale, not a sign.
    both = _unit_suspects(_reach("heap_height_m", [-100.0, -120.0], -1.0, 2.0), STUDY)
    assert "is about 55 times" in both and "other sign" not in both
    # A model that misses by a factor of 2, or a unit slip in one row only, is a model question.
    assert _unit_suspects(_reach("repose_angle_deg", [39.0, 41.0], 16.9, 29.7), STUDY) == ""
    assert _unit_suspects(_reach("repose_angle_deg", [0.4, 24.0], 16.9, 29.7), STUDY) == ""


def test_a_unit_slip_comes_before_the_verdict_and_asks_for_no_series(tmp_path: Path, capsys):
    # Angles in radians: the summary had ranked candidates, said "unexplained" and asked for a new
    # series, with the unit slip a line among the notes.
    import json

    from demcal.diagnosis.loop import run_diagnosis
    from demcal.report.diagnosis_page import write_page

    path = _lab_table("negative-control", range(121, 131), [40, 80, 160], ["repose_angle_deg", "heap_height_m"],
                      tmp_path / "m.csv")
    lab = pd.read_csv(path)
    angle = lab["response"] == "repose_angle_deg"
    lab.loc[angle, ["mean", "sd"]] = lab.loc[angle, ["mean", "sd"]] * (3.141592653589793 / 180)
    lab.to_csv(path, index=False)
    run_diagnosis(STUDY, tmp_path / "heap-size", None, None, measurements=path, run=False,
                  recorded=REC / "heap-size-simulations.csv")
    folder = tmp_path / "heap-size" / "diagnosis"
    summary = (folder / "summary.md").read_text()
    verdict = json.loads((folder / "verdict.json").read_text())
    assert verdict["check_units"] and verdict["suggested_series"] == []
    assert summary.index("**Check the units first:** every measured repose_angle_deg") < summary.index("**Verdict:")
    assert "Measure a series" not in summary and "Next: `demcal add-effect" not in summary
    page = html.unescape(write_page(STUDY, tmp_path / "heap-size", path).read_text())
    assert page.index("Check the units first:") < page.index('<p class="verdict') and "Series to measure" not in page
    # --json says it as verdict.json does: it had printed the series to measure, and no word of the units.
    from demcal.cli.app import main

    assert main(["diagnose", str(STUDY.path), "--measurements", str(path), "--simulations",
                 str(REC / "heap-size-simulations.csv"), "--no-run", "--runs-dir", str(tmp_path / "cli"),
                 "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["check_units"] == verdict["check_units"] and out["suggested_series"] == []


def test_what_reading_the_measurements_warned_of_is_said_again_in_the_summary(tmp_path: Path):
    # A height's sd in mm beside its mean in m: the warning had gone to the console alone, and the
    # summary said "fits" with no word of it.
    import json

    from demcal.diagnosis.loop import run_diagnosis

    path = _lab_table("negative-control", range(121, 131), [40, 80, 160], ["heap_height_m", "heap_spread_m"],
                      tmp_path / "m.csv")
    lab = pd.read_csv(path)
    lab.loc[0, "sd"] *= 1000
    lab.to_csv(path, index=False)
    run_diagnosis(STUDY, tmp_path / "heap-size", None, None, measurements=path, run=False,
                  recorded=REC / "heap-size-simulations.csv")
    folder = tmp_path / "heap-size" / "diagnosis"
    said = "the measurements warned: m.csv line 2 sd: "
    assert said in (folder / "summary.md").read_text()
    assert said in json.loads((folder / "verdict.json").read_text())["noise_note"]


def test_a_fit_on_too_few_values_to_score_any_candidate_says_so(tmp_path: Path):
    # Angles alone at three heap sizes (the 40-segment one left out for its few angles): every candidate
    # had "no AICc", yet the summary ranked them and said what the first one asks of the samples.
    from demcal.diagnosis.loop import run_diagnosis

    meas = tmp_path / "m.csv"
    meas.write_text("experiment,segments,response,mean,sd,n\nrepose,40,repose_angle_deg,16.566,3.191,2\n"
                    "repose,80,repose_angle_deg,24.191,4.049,6\nrepose,160,repose_angle_deg,24.443,5.518,10\n")
    found, _ = run_diagnosis(STUDY, tmp_path / "heap-size", None, None, measurements=meas, run=False,
                             recorded=REC / "heap-size-simulations.csv")
    summary = (tmp_path / "heap-size" / "diagnosis" / "summary.md").read_text()
    assert found.verdict.status == "fits" and not np.isfinite(found.candidates["aicc"].to_numpy(dtype=float)).any()
    assert "No candidate can be scored: each adds parameters that leave too few measured values" in summary
    assert "asks for" not in summary


def test_a_rung_diagnosed_again_on_other_measurements_is_replaced(tmp_path: Path):
    row = {"rung": 0, "model": "base", "effects": "", "parameters": '{"a": 0.3}', "chi2": 13.69, "dof": 7,
           "confirmed_chi2": 5.0, "confirmed_dof": 7, "measurements": "1f2e3d4c5b6a"}
    lad.write_rung(tmp_path, row)
    ladder = lad.read_ladder(tmp_path)
    # The same measurements again keep the row (and the live runs that confirmed it), though other runs on
    # disk moved the pooled seed noise and with it the chi2 a little ...
    assert lad.same_measurements(ladder, {**row, "chi2": 13.71, "confirmed_chi2": float("nan")})
    # ... other measurements calibrate it anew.
    assert not lad.same_measurements(ladder, {**row, "measurements": "000000000000", "chi2": 0.0597})
    assert not lad.same_measurements(ladder, {**row, "model": "cohesion"})
    assert not lad.same_measurements(lad.read_ladder(tmp_path / "none"), row)
    # A ladder written before rungs had fingerprints keeps its rows, as it always did.
    legacy = ladder.drop(columns="measurements")
    assert lad.same_measurements(legacy, {**row, "measurements": "000000000000"})


def test_the_fingerprint_is_of_the_measurements_alone():
    summary = pd.DataFrame({"segments": [40.0, 80.0], "response": "heap_height_m", "meas_mean": [0.02, 0.03],
                            "meas_sd": 0.001, "meas_se": 0.0003, "meas_n": 10, "lines": [[2], [3]]})
    same = summary.assign(lines=[[7], [9]]).iloc[::-1]
    assert lad.fingerprint(summary) == lad.fingerprint(same)
    assert lad.fingerprint(summary) != lad.fingerprint(summary.assign(meas_mean=[0.02, 0.031]))


def test_a_condition_series_measured_in_millimetres_is_named_as_such():
    study = load_study(Path(__file__).resolve().parents[1] / "studies" / "scenarios" / "length-series.toml")
    summary = pd.DataFrame({"segment_length": [15.0, 20.0, 30.0], "response": "repose_angle_deg",
                            "meas_mean": 25.0, "meas_se": 1.0, "meas_sd": 3.0, "meas_n": 9})
    summary.attrs["source"] = "lab.csv"
    with pytest.raises(DemcalError, match=r"^lab\.csv: segment_length = 15 and the rest are each 1000 x a level the "
                                          r"study simulates \(0\.015, 0\.02, 0\.03 m\): give segment_length in m$"):
        observations(summary, study, ["repose_angle_deg"])
    # In metres they are the study's levels. A level the series lacks is named before any design runs (it
    # had been, after the whole design had run).
    assert len(observations(summary.assign(segment_length=[0.015, 0.02, 0.03]), study, ["repose_angle_deg"])) == 3
    with pytest.raises(DemcalError, match=r"^lab\.csv: segment_length = 0\.04 is not a level of the study's series "
                                          r"\(it simulates segment_length = 0\.015, 0\.02, 0\.03\): add the level"):
        observations(summary.assign(segment_length=[0.015, 0.02, 0.04]), study, ["repose_angle_deg"])
    # A spreadsheet's 0.01500001 had been shown as "0.015 is not a level (it simulates 0.015, ...)".
    with pytest.raises(DemcalError, match=r"segment_length = 0\.01500001 is not a level of the study's series \(it "
                                          r"simulates segment_length = 0\.015, 0\.02, 0\.03\): round 0\.01500001 to "
                                          r"the level 0\.015 in the file"):
        observations(summary.assign(segment_length=[0.01500001, 0.02, 0.03]), study, ["repose_angle_deg"])


def test_an_added_effect_at_its_absent_value_that_fits_worse_is_noted():
    """An effect that calibrated to its off value had been recorded with a worse chi2 than the model
    without it (5.28 against 4.34) and no word on why."""
    from demcal.diagnosis.effect_library import Effect
    from demcal.diagnosis.loop import absent_words

    path = "contacts.seed-seed.rolling_friction"
    effect = Effect("seed_rolling", "mixture", "seed-seed rolling", parameters={path: (0.05, 0.5)}, off={path: "study"})
    note = absent_words(effect, {path: 0.05}, {path: 0.0502}, 5.28, 4.34)
    assert note.startswith("seed_rolling calibrates to where it is absent (contacts.seed-seed.rolling_friction = "
                           "0.0502) and fits worse than the model without it (chi2 5.28 against 4.34)")
    # A value of its own and a worse fit all the same (cohesion at 923 J/m3, 1.5 % of its range, had
    # raised chi2 from 2.79 to 2.95 without a word): said too, without the absent-value clause.
    assert absent_words(effect, {path: 0.05}, {path: 0.3}, 5.28, 4.34).startswith(
        "seed_rolling fits worse than the model without it (chi2 5.28 against 4.34)")
    assert absent_words(effect, {path: 0.05}, {path: 0.05}, 4.0, 4.34) == ""  # fits no worse


REC = Path(__file__).resolve().parents[1] / "studies" / "scenarios" / "recorded"


def _lab_table(pool: str, seeds: range | None, levels: list[float], responses: list[str], path: Path,
               raised: dict[float, float] | None = None, series: str = "segments") -> Path:
    """Measurements in the papers' form (mean, sd, n per condition) of some heaps (`seeds`; None: all) of
    a recorded pool at `levels` of its condition `series`; `raised`: metres added to the heap height
    per level."""
    heaps = pd.read_csv(REC / f"{pool}-pool.csv")
    heaps = heaps[(heaps["seed"].isin(seeds) if seeds is not None else True) & heaps[series].isin(levels)]
    heaps = heaps.assign(heap_height_m=heaps["heap_height_m"] + heaps[series].map(raised or {}).fillna(0.0))
    rows = [{"experiment": "repose", series: s, "response": r, "mean": part[r].mean(), "sd": part[r].std(),
             "n": int(part[r].notna().sum())}
            for s, part in heaps.groupby(series) for r in responses if part[r].notna().sum() >= 2]
    pd.DataFrame(rows).to_csv(path, index=False)
    return path


def test_a_fit_within_noise_says_why_a_candidate_that_clears_the_thresholds_is_not_named(tmp_path: Path):
    # Ten heaps per size of the negative control's pool: the base model fits; where a candidate clears
    # both thresholds beside it (the spread of lengths did on these heaps, before the Welch weights were
    # pooled), the table's "yes" beside "Verdict: fits" had read as a contradiction.
    import dataclasses

    from demcal.diagnosis.loop import run_diagnosis, summary_notes

    meas = _lab_table("negative-control", range(121, 131), [40, 80, 160],
                      ["repose_angle_deg", "heap_height_m", "heap_spread_m"], tmp_path / "m.csv")
    found, _ = run_diagnosis(STUDY, tmp_path / "heap-size", None, None, measurements=meas, run=False,
                             recorded=REC / "heap-size-simulations.csv")
    assert found.verdict.status == "fits"
    cleared = dataclasses.replace(found, candidates=found.candidates.assign(clears=[True] + [False] * (
        len(found.candidates) - 1)))
    assert summary_notes(cleared, STUDY)["not_named"].startswith(
        "The current model already fits within noise (neither misfit test rejects it), so no candidate is named, "
        "whatever it scores")
    assert summary_notes(found, STUDY)["not_named"] == ""
    # And the summary says it, beside the table's "yes".
    from demcal.diagnosis.loop import summary_text

    notes = {**summary_notes(cleared, STUDY), "next": ""}
    text = summary_text(cleared, STUDY, pd.DataFrame({"unreachable": pd.Series([], dtype=bool)}), 0, [], notes)
    assert "**Verdict: fits.**" in text and "| yes |" in text
    assert "The current model already fits within noise (neither misfit test rejects it)" in text
    # No trend is significant, and misfit.json still holds those tested (it had held only the significant).
    import json

    record = json.loads((tmp_path / "heap-size" / "diagnosis" / "misfit.json").read_text())
    # (The angle, left out at 40 segments, has two levels: no trend to test.)
    assert record["trends"] == [] and {t["response"] for t in record["trends_tested"]} == {
        "heap_height_m", "heap_spread_m"}
    assert all(t["p_holm"] >= 0.05 and "se" in t for t in record["trends_tested"])


def test_no_held_out_error_at_two_levels_is_put_down_to_too_few_values_not_to_one_level(tmp_path: Path):
    # The angle alone at two heap sizes: leaving one out leaves one value for two parameters.
    from demcal.diagnosis.loop import run_diagnosis

    meas = _lab_table("negative-control", range(121, 131), [80, 160], ["repose_angle_deg"], tmp_path / "m.csv")
    found, _ = run_diagnosis(STUDY, tmp_path / "heap-size", None, None, measurements=meas, run=False,
                             recorded=REC / "heap-size-simulations.csv")
    assert found.current.held_out.empty
    summary = (tmp_path / "heap-size" / "diagnosis" / "summary.md").read_text()
    assert "no held-out error (each level left out leaves too few measured values to calibrate the parameters " \
           "on)" in summary
    assert "none to leave out" not in summary
    from demcal.report.diagnosis_page import write_page

    page = write_page(STUDY, tmp_path / "heap-size", meas).read_text()
    assert "The fit has no held-out error (each level left out leaves too few measured values" in page


def test_a_fit_beside_a_measurement_no_parameter_set_reaches_says_so(tmp_path: Path):
    # Reachability judges each measurement alone and may flag one that the misfit tests, judging all
    # together, let pass; the summary had said "fits" and left the flagged row to the table below it.
    # Recorded data that fits, with its reachability table as written and with one row flagged.
    from demcal.diagnosis.loop import run_diagnosis, summary_notes, summary_text

    meas = _lab_table("negative-control", range(121, 131), [40, 80, 160],
                      ["repose_angle_deg", "heap_height_m", "heap_spread_m"], tmp_path / "m.csv")
    found, _ = run_diagnosis(STUDY, tmp_path / "heap-size", None, None, measurements=meas, run=False,
                             recorded=REC / "heap-size-simulations.csv")
    assert found.verdict.status == "fits"
    reach = pd.read_csv(tmp_path / "heap-size" / "diagnosis" / "reachability.csv")
    assert not reach["unreachable"].any()
    note = "reachability judges each alone and flags some: look at those measurements before trusting the fit."
    assert summary_notes(found, STUDY, reach)["unreachable_beside_fit"] == ""
    flagged = reach.assign(unreachable=reach.index == 0)
    notes = summary_notes(found, STUDY, flagged)
    assert note in notes["unreachable_beside_fit"]
    text = summary_text(found, STUDY, flagged, 0, [], notes)
    assert f"Reachability: 1 of {len(reach)} measurement(s) lie outside" in text and note in text
    # Beside a misfit the reachability line speaks for itself.
    assert summary_notes(replace(found, verdict=replace(found.verdict, status="unexplained")), STUDY,
                         flagged)["unreachable_beside_fit"] == ""


def test_heights_raised_with_heap_size_beyond_every_candidate_end_unexplained_not_tied(tmp_path: Path):
    # A user's heights 0, 4 and 8 mm above the negative control's: plate friction cleared the thresholds
    # but lagged the spread of lengths by 15 in AICc, and both left chi2 of 35 and 14 on 6 dof. The
    # verdict had been a tie whose next command added plate friction, pinned at the end of its range.
    from demcal.diagnosis.loop import run_diagnosis

    meas = _lab_table("negative-control", range(121, 131), [40, 80, 160],
                      ["repose_angle_deg", "heap_height_m", "heap_spread_m"], tmp_path / "m.csv",
                      raised={80: 0.004, 160: 0.008})
    found, _ = run_diagnosis(STUDY, tmp_path / "heap-size", None, None, measurements=meas, run=False,
                             recorded=REC / "heap-size-simulations.csv")
    assert found.verdict.status == "unexplained"
    assert "the best candidates leave a misfit once added: plate_friction (chi2 " in found.verdict.reason
    summary = (tmp_path / "heap-size" / "diagnosis" / "summary.md").read_text()
    assert "Next: `demcal add-effect" not in summary
    # An unexplained misfit asks for a series to see more of it, not to tell candidates apart.
    assert found.verdict.suggested_series and "to tell the candidates apart" not in summary
    assert "to see more of the misfit: there the best candidates predict most differently" in summary
    assert "- physics.plate_friction_ratio = 0.4 (68 %: " in summary
    assert "absent at 1); physics.plate_friction_ratio calibrates to the lower end of its range (0.4 in [0.4, " \
           "1.6]): the measurements pull it further, so the range is too narrow or this effect stands in for " \
           "another." in summary
    assert "Parameter values are in SI units: physics.cohesion_energy_density in J/m3, conditions.sphere_radius " \
           "in m; the others are dimensionless." in summary
    from demcal.report.diagnosis_page import write_page

    page = html.unescape(write_page(STUDY, tmp_path / "heap-size", meas).read_text())
    assert "Parameter values are in SI units: physics.cohesion_energy_density in J/m3" in page
    assert "<li>physics.plate_friction_ratio = 0.4 (68 %: " in page


def test_a_tie_with_a_candidate_at_the_samples_stated_values_names_the_base_model(tmp_path: Path):
    # Heaps of 40 segments alone: segment thickness calibrates to the stated radius, so measuring the
    # samples cannot tell it from anything; the summary had asked for a calliper on "+0.0%".
    from demcal.diagnosis.loop import run_diagnosis

    meas = _lab_table("cohesion-heap-size", range(111, 121), [40], ["heap_height_m", "heap_spread_m"],
                      tmp_path / "m.csv")
    found, _ = run_diagnosis(STUDY, tmp_path / "heap-size", None, None, measurements=meas, run=False,
                             recorded=REC / "heap-size-simulations.csv")
    assert found.verdict.status == "tie"
    asks = found.asks.set_index("effect")
    assert asks.loc["segment_thickness", "unchanged"] and not asks.loc["length_spread", "unchanged"]
    assert "segment_thickness needs" not in found.verdict.reason
    assert found.verdict.reason.endswith("if they are as stated, that leaves the base model (segment_thickness at "
                                         "the study's values)")
    summary = (tmp_path / "heap-size" / "diagnosis" / "summary.md").read_text()
    assert "where heap-size.toml states 0.00215, measured 0.00215 ± 3.1e-05: segment_thickness asks nothing of " \
           "the samples that a measurement could settle here." in summary
    # The series it suggests parts the two by under one noise unit: more replicates are needed too.
    assert found.verdict.details["separation"]["separation"] < 1
    assert "noise units apart, so that series needs more replicates per condition than these." in summary


def test_a_candidate_at_the_far_end_of_its_range_from_its_absent_value_is_flagged(tmp_path: Path):
    # Cohesion behind the segment lengths, 20 heaps per length: it calibrates to the top of its range,
    # 6e4 J/m3, and the note had been left out because its absent value, 0, is the range's other end.
    from demcal.diagnosis.loop import run_diagnosis

    study = load_study(Path(__file__).resolve().parents[1] / "studies" / "scenarios" / "length-series.toml")
    meas = _lab_table("cohesion-length", None, [0.015, 0.02, 0.03], ["repose_angle_deg", "heap_height_m",
                                                                      "heap_spread_m"], tmp_path / "m.csv",
                      series="segment_length")
    found, _ = run_diagnosis(study, tmp_path / "length-series", None, None, measurements=meas, run=False,
                             recorded=REC / "length-series-simulations.csv")
    summary = (tmp_path / "length-series" / "diagnosis" / "summary.md").read_text()
    assert found.focus == "cohesion"
    assert "physics.cohesion_energy_density calibrates to the upper end of its range (6e+04 in [0, 6e+04])" in summary
    # Added, the console says so too (it had printed "cohesion_energy_density = 6e+04" alone), and where
    # the range is set.
    from demcal.diagnosis.loop import add_effect

    _, text = add_effect(study, tmp_path / "length-series", "cohesion", None, None, meas, live=False,
                         recorded=REC / "length-series-simulations.csv")
    assert "note: physics.cohesion_energy_density calibrates to the upper end of its range" in text
    assert "[effects.cohesion] parameters of length-series.toml" in text


def test_the_page_follows_the_loop_a_user_runs(tmp_path: Path):
    # The page had shown the old verdict under a fresh date after add-effect, claimed a live confirmation
    # that --no-confirm left out, lacked the next command that summary.md gave, and ladder.png had been
    # redrawn by add-effect alone.
    from demcal.diagnosis.loop import add_effect, run_diagnosis
    from demcal.report.diagnosis_page import write_page

    # Every heap of the cohesion pool: cohesion is named, and the next command adds it.
    base, meas = tmp_path / "heap-size", _lab_table("cohesion-heap-size", None, [40, 80, 160],
                                                    ["repose_angle_deg", "heap_height_m", "heap_spread_m"],
                                                    tmp_path / "all.csv")
    run_diagnosis(STUDY, base, None, None, measurements=meas, run=False, recorded=REC / "heap-size-simulations.csv")
    summary = (base / "diagnosis" / "summary.md").read_text()
    page = html.unescape(write_page(STUDY, base, meas).read_text())
    assert "Next: `demcal add-effect" in summary and "Next: <code>demcal add-effect" in page
    assert "This page diagnoses model version" not in page and (base / "ladder.png").exists()
    # One rung, the base: it had read "The last is not confirmed ... it rests on the surrogate alone".
    assert "There is only the base model so far" in page and "The last is not confirmed" not in page
    # The intervals' measured coverage, which summary.md gave and the page had left out.
    assert "Read them as a lower bound on the uncertainty" in summary and "Read them as a lower bound" in page
    add_effect(STUDY, base, "cohesion", None, None, meas, live=False, recorded=REC / "heap-size-simulations.csv")
    page = html.unescape(write_page(STUDY, base, meas).read_text())
    assert "This page diagnoses model version base</b>; the study's\nmodel is now cohesion, an effect added" in page
    assert "The last is not confirmed by live engine runs" in page
    drawn = (base / "ladder.png").stat().st_mtime_ns
    # Diagnosed again on other measurements, the rung is calibrated anew and its figure with it.
    other = _lab_table("cohesion-heap-size", range(111, 121), [40, 80, 160],
                       ["repose_angle_deg", "heap_height_m", "heap_spread_m"], tmp_path / "m.csv")
    run_diagnosis(STUDY, base, None, None, measurements=other, run=False, recorded=REC / "heap-size-simulations.csv")
    assert (base / "ladder.png").stat().st_mtime_ns > drawn
    page = html.unescape(write_page(STUDY, base, other).read_text())
    assert "This page diagnoses model version" not in page
    assert "The rungs were calibrated on different measurements" in page
    # The model version's effect was chosen on the first measurements: said in the summary and on the page.
    summary = (base / "diagnosis" / "summary.md").read_text()
    assert "**Model version:** cohesion was added on other measurements" in summary
    assert "<b>Model version:</b> cohesion was added on other measurements" in page
    # Asked for all.csv, the page is of m.csv, which the last diagnose judged: it had named all.csv.
    page = html.unescape(write_page(STUDY, base, meas).read_text())
    assert "measurements m.csv;" in page and "other measurements\nthan all.csv</b>: of m.csv" in page
    # A table missing from the folder is named, not read as "nothing to show".
    for name in ("candidates.csv", "reachability.csv", "surrogates.csv"):
        (base / "diagnosis" / name).unlink()
    page = html.unescape(write_page(STUDY, base, other).read_text())
    assert "Missing from the diagnosis folder:</b> candidates.csv, reachability.csv, surrogates.csv" in page
    assert "reachability.csv is missing (above)" in page and "surrogates.csv is missing (above)" in page
    assert "No candidate is left to judge" not in page


def test_a_diagnosis_folder_written_before_a_note_existed_still_renders(tmp_path: Path):
    # verdict.json of an earlier demcal without `notes.next`: the page had stopped on the missing key.
    import json

    from demcal.diagnosis.loop import run_diagnosis
    from demcal.report.diagnosis_page import write_page

    meas = REC / "negative-control-measurements.csv"
    run_diagnosis(STUDY, tmp_path / "heap-size", None, None, measurements=meas, run=False,
                  recorded=REC / "heap-size-simulations.csv")
    path = tmp_path / "heap-size" / "diagnosis" / "verdict.json"
    verdict = json.loads(path.read_text())
    verdict["notes"] = {k: v for k, v in verdict["notes"].items() if k not in ("next", "none_scored")}
    path.write_text(json.dumps(verdict))
    assert "<h1>Diagnosis of heap-size" in write_page(STUDY, tmp_path / "heap-size", meas).read_text()


def test_measurements_left_with_no_degree_of_freedom_once_some_are_left_out_are_refused(tmp_path: Path):
    # The angle alone at 40 and 80 segments: the 40-segment angle, which too few simulated heaps hold, is
    # left out, and one value is left for one parameter. Counted before, the set had passed, and the power
    # analysis stopped on a rounding (a noise of -1e-16).
    from demcal.diagnosis.loop import run_diagnosis
    from demcal.errors import DemcalError

    meas = _lab_table("cohesion-heap-size", None, [40, 80], ["repose_angle_deg"], tmp_path / "m.csv")
    with pytest.raises(DemcalError, match=r"model base: 1 measured value\(s\) left to compare and 1 calibrated "
                                          r"parameter\(s\) leave no degree of freedom to test the fit \(1 "
                                          r"measurement\(s\) left out"):
        run_diagnosis(STUDY, tmp_path / "heap-size", None, None, measurements=meas, run=False,
                      recorded=REC / "heap-size-simulations.csv")


def test_an_effect_of_no_size_has_no_negative_noncentrality():
    from demcal.diagnosis import power

    # A noise rounded below 0 (Q of no degree of freedom) had made lambda + noise 0, or negative.
    size = power.Size(shift_chi2=0.0, noise=-1e-16, spread=1e-16)
    out = power.powers(size, 0.05, 4, 1, one_sided=True, nested=True)
    assert 0.0 <= out["power"] <= 0.05


def test_a_fit_closer_than_its_noise_allows_is_said():
    """A perfect copy of the simulations had read "fits within noise" at chi2 1.6e-27 on 7 dof. The note
    is for the lower 0.1 % tail of chi2's law: of the 600 realisations of the recorded scenarios
    (`make scenarios-check`) none lies there, and 6 below 1 % (6 expected)."""
    from demcal.diagnosis.loop import _too_good_words

    assert _too_good_words(7.0, 7) == "" and _too_good_words(0.9, 7) == ""  # 0.4 %: chance
    words = _too_good_words(1.6e-27, 7)
    assert words.startswith("The fit is closer than the noise allows: chi2 1.6e-27 on 7 dof") and "simulated" in words
    assert _too_good_words(math.nan, 7) == "" and _too_good_words(0.0, 0) == ""
