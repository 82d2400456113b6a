from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from demcal.diagnosis.compare import comparison_table, load_measurements
from demcal.errors import DemcalError

RESULTS = pd.DataFrame({
    "run_id": list("abcdefg"),
    "status": ["done", "done", "done", "failed", "done", "done", "done"],
    "lift_speed": [0.05, 0.05, 0.05, 0.05, 0.1, 0.1, 0.1],
    "repose_angle_deg": [30.0, 32.0, 34.0, 99.0, 25.0, 26.0, 27.0],
})


def test_comparison_per_condition_uses_done_runs_only(tmp_path, capsys):
    path = tmp_path / "m.csv"
    path.write_text("experiment,lift_speed,replicate,response,value\n"
                    "repose,0.05,1,repose_angle_deg,38\nrepose,0.05,2,repose_angle_deg,40\n"
                    "repose,0.1,1,repose_angle_deg,30\nbending,0.1,1,repose_angle_deg,1\n")
    meas = load_measurements(path, "repose", ["lift_speed"], ["repose_angle_deg"])
    # The bending row is left out, and said so.
    assert "1 row(s) of experiment 'bending' are left out" in capsys.readouterr().err
    table = comparison_table(RESULTS, meas)
    slow = table[table["lift_speed"] == 0.05].iloc[0]
    assert slow["sim_n"] == 3 and slow["sim_mean"] == 32.0  # the failed run's 99 is not used
    assert slow["sim_se"] == pytest.approx(2.0 / math.sqrt(3))
    assert slow["meas_mean"] == 39.0 and slow["meas_se"] == pytest.approx(1.0)
    assert slow["difference"] == -7.0
    assert slow["z_score"] == pytest.approx(-7.0 / math.sqrt(4 / 3 + 1))
    fast = table[table["lift_speed"] == 0.1].iloc[0]
    assert fast["meas_n"] == 1 and math.isnan(fast["meas_se"])
    assert fast["z_score"] == pytest.approx(-4.0 / (1 / math.sqrt(3)))


@pytest.mark.parametrize(("text", "message"), [
    ("experiment,replicate,value\nrepose,1,3\n", "missing column 'response'"),
    ("experiment,speed,replicate,response,value\nrepose,1,1,repose_angle_deg,3\n",
     "'speed' is not a condition .*: remove it, or rename it to one of them"),
    ("experiment,replicate,response,value\nrepose,1,angle,3\n", "unknown response 'angle'"),
    ("experiment,replicate,response,value\nrepose,1,repose_angle_deg,abc\n", "line 2 value: not a finite number"),
    ("experiment,replicate,response,value\nbending,1,repose_angle_deg,3\n", "no rows for experiment"),
    # A header alone had read "no rows for experiment 'repose' (the file's experiments: )".
    ("experiment,replicate,response,value\n", "a header and no rows of measurements"),
    ("experiment,replicate,response,value\nRepose,1,repose_angle_deg,3\n", "the file's experiments: 'Repose'"),
])
def test_bad_measurement_files(tmp_path, text, message):
    path = tmp_path / "m.csv"
    path.write_text(text)
    with pytest.raises(DemcalError, match=message):
        load_measurements(path, "repose", ["lift_speed"], ["repose_angle_deg"])


DESIGN = pd.DataFrame({
    "run_id": list("abcd"), "status": ["done"] * 4, "point_index": [0, 0, 1, 1], "replicate": [1, 2, 1, 2],
    "seed": [1, 2, 1, 2], "lift_speed": [0.05] * 4, "contacts.stalk-stalk.rolling_friction": [0.05, 0.05, 0.1, 0.1],
    "repose_angle_deg": [30.0, 31.0, 40.0, 41.0],
})


def _meas(tmp_path, text):
    path = tmp_path / "m.csv"
    path.write_text(text)
    return load_measurements(path, "repose", ["lift_speed"], ["repose_angle_deg"])


def test_a_measurements_file_may_begin_with_blank_lines(tmp_path):
    # pandas finds no columns above a leading blank line: the file had been refused as "not a CSV table".
    path = tmp_path / "m.csv"
    path.write_text("\n\nexperiment,lift_speed,replicate,response,value\nrepose,0.01,1,repose_angle_deg,x\n")
    with pytest.raises(DemcalError, match=r"line 4 value: not a finite number"):
        load_measurements(path, "repose", ["lift_speed"], ["repose_angle_deg"])


def test_design_points_are_compared_one_by_one_never_pooled(tmp_path):
    meas = _meas(tmp_path, "experiment,lift_speed,replicate,response,value\nrepose,0.05,1,repose_angle_deg,39\n")
    table = comparison_table(DESIGN, meas)
    assert list(table["point_index"]) == [0, 1]  # not one row of mean 35.5 over n = 4
    assert list(table["sim_mean"]) == [30.5, 40.5] and list(table["sim_n"]) == [2, 2]
    assert list(table["contacts.stalk-stalk.rolling_friction"]) == [0.05, 0.1]
    assert table["sim_sd"].iloc[0] == pytest.approx(math.sqrt(0.5))
    assert list(table["difference"]) == [-8.5, 1.5]


def test_model_versions_are_compared_apart(tmp_path):
    results = pd.concat([DESIGN.assign(model_version=""),
                         DESIGN.assign(model_version="cohesion", repose_angle_deg=DESIGN["repose_angle_deg"] + 5)])
    meas = _meas(tmp_path, "experiment,lift_speed,replicate,response,value\nrepose,0.05,1,repose_angle_deg,39\n")
    table = comparison_table(results, meas)
    assert list(zip(table["model_version"], table["point_index"], table["sim_mean"], strict=True)) == [
        ("", 0, 30.5), ("", 1, 40.5), ("cohesion", 0, 35.5), ("cohesion", 1, 45.5)]
    assert set(table["sim_n"]) == {2}


def test_a_condition_missing_at_some_design_points_is_named_with_them(tmp_path):
    results = DESIGN.assign(status=["done", "done", "failed", "failed"])
    meas = _meas(tmp_path, "experiment,lift_speed,replicate,response,value\nrepose,0.05,1,repose_angle_deg,39\n"
                           "repose,0.2,1,repose_angle_deg,35\n")
    warnings = []
    table = comparison_table(results, meas, warn=warnings.append)
    assert len(table) == 4
    assert [w.split(": ", 1)[1] for w in warnings] == [
        "no simulated repose_angle_deg at lift_speed=0.05 of design point 1 (none of its 2 run(s) there is done); "
        "its comparison row has no simulated values",
        "no simulated repose_angle_deg at lift_speed=0.2 of design point 0, design point 1 (no run there has this "
        "condition); its comparison row has no simulated values"]


def test_summary_form_as_papers_report_it(tmp_path):
    meas = _meas(tmp_path, "experiment,lift_speed,response,mean,sd,n\nrepose,0.05,repose_angle_deg,39.08,1.2,10\n"
                           "repose,0.1,repose_angle_deg,30,,4\n")
    assert meas.attrs["form"] == "summary"
    table = comparison_table(RESULTS, meas)
    slow, fast = table.iloc[0], table.iloc[1]
    assert slow["meas_mean"] == 39.08 and slow["meas_n"] == 10 and slow["meas_sd"] == 1.2
    assert slow["meas_se"] == pytest.approx(1.2 / math.sqrt(10))
    assert slow["z_score"] == pytest.approx((32 - 39.08) / math.sqrt(4 / 3 + 1.44 / 10))
    assert fast["meas_n"] == 4 and math.isnan(fast["meas_sd"]) and math.isnan(fast["meas_se"])  # sd unknown
    assert fast["z_score"] == pytest.approx(-4.0 / (1 / math.sqrt(3)))  # simulation noise alone


SUMMARY_HEAD = "experiment,lift_speed,response,mean,sd,n\n"


@pytest.mark.parametrize(("text", "message"), [
    (SUMMARY_HEAD + "repose,0.1,repose_angle_deg,39,1,0\n", "line 2 n: not a whole number >= 1"),
    (SUMMARY_HEAD + "repose,0.1,repose_angle_deg,39,1,2.5\n", "line 2 n: not a whole number >= 1"),
    (SUMMARY_HEAD + "repose,0.1,repose_angle_deg,39,-1,3\n", "line 2 sd: not a finite number >= 0"),
    (SUMMARY_HEAD + "repose,0.1,repose_angle_deg,39,nan,3\n", "line 2 sd: not a finite number >= 0"),
    (SUMMARY_HEAD + "repose,0.1,repose_angle_deg,inf,1,3\n", "line 2 mean: not a finite number"),
    (SUMMARY_HEAD + "repose,0.1,repose_angle_deg,,1,3\n", "line 2 mean: not a finite number"),
    (SUMMARY_HEAD + "\nrepose,0.1,repose_angle_deg,39,1,3\nrepose,0.1,repose_angle_deg,38,1,3\n",
     r"lines 3 and 4: the same measurement twice \(repose_angle_deg at lift_speed=0.1\)"),
    ("experiment,response,mean,n\nrepose,repose_angle_deg,39,3\n", "missing column 'sd'"),
    # Papers give a standard error, or the sd under another name: said what to give.
    ("experiment,response,mean,se,n\nrepose,repose_angle_deg,39,1,3\n",
     r"is 'se' a standard error\? give the standard deviation, sd = se x sqrt\(n\)"),
    ("experiment,response,mean,std,n\nrepose,repose_angle_deg,39,1,3\n", "is 'std' the standard deviation"),
    ("experiment,replicate,response,value,mean,sd,n\nrepose,1,repose_angle_deg,3,3,1,1\n", "not columns of both"),
])
def test_bad_summary_files(tmp_path, text, message):
    with pytest.raises(DemcalError, match=message):
        _meas(tmp_path, text)


def test_a_replicate_given_twice_names_both_lines(tmp_path):
    with pytest.raises(DemcalError, match="lines 2 and 3: the same measurement twice"):
        _meas(tmp_path, "experiment,lift_speed,replicate,response,value\nrepose,0.1,1,repose_angle_deg,3\n"
                        "repose,0.1,1,repose_angle_deg,3\n")
    # Two values under one number are two tests numbered twice (a numbering that restarted).
    with pytest.raises(DemcalError, match=r"lines 2 and 3: replicate 1 of repose_angle_deg at lift_speed=0.1 is "
                                          r"numbered more than once, with different values; number the replicates"):
        _meas(tmp_path, "experiment,lift_speed,replicate,response,value\nrepose,0.1,1,repose_angle_deg,3\n"
                        "repose,0.1,1,repose_angle_deg,4\n")


def test_compare_json_gives_one_row_per_design_point_with_both_noises(write_study, tmp_path, capsys):
    import json

    from demcal.cli import main

    study = write_study()
    base = tmp_path / "runs" / "small"
    base.mkdir(parents=True)
    (base / "results.csv").write_text("run_id,status,point_index,replicate,seed,contacts.stalk-stalk.rolling_friction,"
                                      "repose_angle_deg\na,done,0,1,1,0.05,30\nb,done,0,2,2,0.05,31\n"
                                      "c,done,1,1,1,0.1,40\nd,done,1,2,2,0.1,41\n")
    measured = tmp_path / "m.csv"
    measured.write_text("experiment,response,mean,sd,n\nrepose,repose_angle_deg,39.08,,10\n")
    capsys.readouterr()
    assert main(["compare", str(study), "--runs-dir", str(tmp_path / "runs"), "--measurements", str(measured),
                 "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)["comparison"]
    assert [(r["point_index"], r["contacts.stalk-stalk.rolling_friction"], r["sim_mean"], r["sim_n"]) for r in rows] \
        == [(0, 0.05, 30.5, 2), (1, 0.1, 40.5, 2)]
    assert rows[0]["sim_sd"] == pytest.approx(math.sqrt(0.5)) and rows[0]["meas_sd"] is None
    assert rows[0]["meas_n"] == 10 and rows[0]["meas_se"] is None
    assert rows[0]["z_score"] == pytest.approx((30.5 - 39.08) / 0.5)


def test_a_series_the_measurements_do_not_give_is_warned_about(tmp_path):
    meas = _meas(tmp_path, "experiment,replicate,response,value\nrepose,1,repose_angle_deg,39\n")
    warnings = []
    table = comparison_table(RESULTS, meas, warn=warnings.append, varied=["lift_speed"])
    assert len(table) == 1 and table["sim_n"].iloc[0] == 6
    assert warnings == [f"{tmp_path / 'm.csv'}: no column lift_speed, so each comparison row pools the simulated "
                        "runs at its 2 values; add a lift_speed column to compare them apart"]
    assert comparison_table(RESULTS, _meas(tmp_path, "experiment,lift_speed,replicate,response,value\n"
                                                     "repose,0.1,1,repose_angle_deg,39\n"),
                            warn=warnings.append, varied=["lift_speed"]).shape[0] == 1
    assert len(warnings) == 1


def test_a_varied_condition_missing_from_the_file_is_named(tmp_path):
    path = tmp_path / "m.csv"
    path.write_text("experiment,replicate,response,value\nrepose,1,repose_angle_deg,30\nrepose,2,repose_angle_deg,31\n")
    with pytest.raises(DemcalError, match="missing column 'lift_speed': the study varies it"):
        load_measurements(path, "repose", ["lift_speed"], ["repose_angle_deg"], series=["lift_speed"])


def test_replicates_that_all_read_the_same_have_sd_zero_not_rounding(tmp_path):
    # 0.026 ten times: the float mean is not exactly 0.026, and numpy's sd is a few 1e-18, which would
    # pass for a measured scatter 1e16 times too small; it is 0, which the diagnosis then fills in.
    from demcal.diagnosis.compare import measurement_summary

    rows = "".join(f"repose,0.1,{i},heap_height_m,0.026\n" for i in range(1, 11))
    path = tmp_path / "m.csv"
    path.write_text("experiment,lift_speed,replicate,response,value\n" + rows)
    summary = measurement_summary(load_measurements(path, "repose", ["lift_speed"], ["heap_height_m"]))
    assert summary["meas_sd"].iloc[0] == 0.0 and summary["meas_se"].iloc[0] == 0.0


def test_a_repeated_design_point_is_compared_as_one_point_with_all_its_replicates(tmp_path):
    """The centre points of a design (points 1, 2 and 3 at the same rolling friction, each with a seed
    of its own) are replicates of one parameter set: one row with n = 3, under the first index."""
    results = pd.DataFrame({
        "run_id": list("abcd"), "status": ["done"] * 4, "point_index": [0, 1, 2, 3], "replicate": [1] * 4,
        "seed": [1, 2, 3, 4], "lift_speed": [0.05] * 4,
        "contacts.stalk-stalk.rolling_friction": [0.05, 0.1, 0.1, 0.1], "repose_angle_deg": [30.0, 40.0, 41.0, 42.0]})
    meas = _meas(tmp_path, "experiment,lift_speed,replicate,response,value\nrepose,0.05,1,repose_angle_deg,39\n")
    table = comparison_table(results, meas)
    assert list(table["point_index"]) == [0, 1] and list(table["sim_n"]) == [1, 3]
    assert table["sim_mean"].iloc[1] == pytest.approx(41.0)
    assert table["sim_se"].iloc[1] == pytest.approx(1 / math.sqrt(3))


@pytest.mark.parametrize(("experiment", "text", "message"), [
    # A force given with the rig's sign (compression negative) would read as a misfit of twice its size.
    ("bending", "experiment,span,replicate,response,value\nbending,0.1,1,force_at_deflection_N,0.6\n"
                "bending,0.1,2,force_at_deflection_N,-0.6\n",
     r"line 3 value: force_at_deflection_N = -0.6 is outside its physical range \[0, inf\)"),
    ("repose", "experiment,segments,response,mean,sd,n\nrepose,160,repose_angle_deg,120,3,10\n",
     r"line 2 mean: repose_angle_deg = 120 is outside its physical range \[0, 90\]"),
    # A stiffness ends in _m too, yet is no length: 500 N/m passes, -5 does not.
    ("bending", "experiment,span,replicate,response,value\nbending,0.1,1,slope_N_per_m,500\n"
                "bending,0.1,2,slope_N_per_m,-5\n",
     r"line 3 value: slope_N_per_m = -5 is outside its physical range \[0, inf\)"),
    # A heap height in mm: 21 for 0.021 m.
    ("repose", "experiment,replicate,response,value\nrepose,1,heap_height_m,0.021\nrepose,2,heap_height_m,21\n",
     r"line 3 value: heap_height_m = 21 is outside its physical range \[0, 10\]"),
    ("mixture", "experiment,replicate,response,value\nmixture,1,seed_mass_fraction_in_heap,45\n",
     r"seed_mass_fraction_in_heap = 45 is outside its physical range \[0, 1\]"),
])
def test_a_measurement_outside_its_physical_range_is_refused_with_its_line(tmp_path, experiment, text, message):
    from demcal.experiments import EXPERIMENTS

    spec = EXPERIMENTS[experiment]
    path = tmp_path / "m.csv"
    path.write_text(text)
    with pytest.raises(DemcalError, match=message):
        load_measurements(path, experiment, list(spec.conditions), list(spec.responses),
                          check=spec.check_response)
    # Without the check the file reads: the refusal is the check's own.
    assert len(load_measurements(path, experiment, list(spec.conditions), list(spec.responses)))


def test_a_measured_condition_outside_its_limits_is_refused_with_its_line(tmp_path, write_study):
    # A seed fraction in percent had been left to a warning that no run has that condition.
    from tests.conftest import small_study_text

    from demcal.diagnosis.compare import load_study_measurements
    from demcal.experiments import load_study

    study = load_study(write_study(small_study_text()))
    path = tmp_path / "m.csv"
    path.write_text("experiment,lift_speed,replicate,response,value\nrepose,0.1,1,repose_angle_deg,30\n"
                    "repose,-5,1,repose_angle_deg,30\n")
    with pytest.raises(DemcalError, match=r"m\.csv line 3 lift_speed: must be"):
        load_study_measurements(study, path)
    path.write_text("experiment,lift_speed,replicate,response,value\nrepose,0.1,1,repose_angle_deg,30\n")
    assert len(load_study_measurements(study, path)) == 1


def test_a_stated_scatter_wider_than_the_mean_is_warned_of(tmp_path, write_study, capsys):
    # A 5 % sd typed as 0.05 N beside a force of 0.01 N had read as "fits, p = 1", testing nothing.
    from tests.conftest import small_study_text

    from demcal.diagnosis.compare import load_study_measurements
    from demcal.experiments import load_study

    study = load_study(write_study(small_study_text()))
    path = tmp_path / "m.csv"
    path.write_text("experiment,response,mean,sd,n\nrepose,repose_angle_deg,30,2,10\nrepose,heap_height_m,0.02,0.05,10\n")
    assert len(load_study_measurements(study, path)) == 2
    assert ("m.csv line 3 sd: 0.05 is 250 % of the mean 0.02 of heap_height_m: a relative sd given as an absolute "
            "one?") in capsys.readouterr().err
    path.write_text("experiment,response,mean,sd,n\nrepose,heap_height_m,0.02,0.002,10\n")
    load_study_measurements(study, path)
    assert "warning" not in capsys.readouterr().err


def test_a_replicate_far_from_the_others_or_a_failed_test_entered_as_0_is_warned_of(tmp_path, write_study, capsys):
    """One height typed 10x too large had moved its condition's mean by 75 % and read "fits" without a
    word; a heap that failed, entered as 0, too. Normal replicates are not warned of: 0 of 1000
    synthetic files (3 x 3 conditions x responses, 10 replicates each, at OUTLIER_ALPHA 1e-3 over the
    file) and 0 of the 57 ten-heap sets of the recorded pools (studies/scenarios/recorded/)."""
    from tests.conftest import small_study_text

    from demcal.diagnosis.compare import load_study_measurements, outlying_replicates
    from demcal.experiments import load_study

    study = load_study(write_study(small_study_text()))
    rng = np.random.default_rng(4)
    heights = 0.023 + 0.002 * rng.standard_normal(10)
    path = tmp_path / "m.csv"

    def write(values):
        path.write_text("experiment,replicate,response,value\n"
                        + "".join(f"repose,{k + 1},heap_height_m,{float(v)!r}\n" for k, v in enumerate(values)))

    write(heights)
    load_study_measurements(study, path)
    assert "warning" not in capsys.readouterr().err
    write([*heights[:4], 10 * heights[4], *heights[5:]])
    load_study_measurements(study, path)
    err = capsys.readouterr().err
    assert f"m.csv line 6 value: {10 * heights[4]:g} lies" in err and "a typing slip, a unit, or a failed test" in err
    write([0.023] * 4 + [0.23] + [0.023] * 5)  # the others all alike: no scatter to measure it against
    load_study_measurements(study, path)
    assert "m.csv line 6 value: 0.23 differs from the other 9 replicates" in capsys.readouterr().err
    write([*heights[:4], 0.0, *heights[5:]])
    load_study_measurements(study, path)
    err = capsys.readouterr().err
    assert "m.csv line 6 value: heap_height_m is 0: a test that failed (no heap to measure) is left out" in err
    files = 0
    for _ in range(200):
        table = pd.DataFrame([{"segments": s, "replicate": k + 1, "response": r, "value": v, "experiment": "repose"}
                              for s in (40, 80, 160) for r in "abc" for k, v in enumerate(rng.standard_normal(10))])
        files += len(outlying_replicates(table)) > 0
    assert files <= 2, files  # 0.2 expected at most


def test_angles_that_all_read_as_radians_are_warned_of(tmp_path, capsys):
    # 0.682 rad is the paper's 39.08 deg: inside the degrees' physical range, so only its size tells.
    path = tmp_path / "m.csv"
    path.write_text("experiment,lift_speed,replicate,response,value\n"
                    "repose,0.05,1,repose_angle_deg,0.68\nrepose,0.05,2,repose_angle_deg,0.70\n")
    load_measurements(path, "repose", ["lift_speed"], ["repose_angle_deg"])
    assert "every repose_angle_deg is at most 1.57: in radians?" in capsys.readouterr().err
    # One angle in degrees among them, a length of any size, or a small spread of angles is not warned of.
    path.write_text("experiment,lift_speed,replicate,response,value\n"
                    "repose,0.05,1,repose_angle_deg,0.68\nrepose,0.05,2,repose_angle_deg,39\n"
                    "repose,0.05,1,heap_height_m,0.02\nrepose,0.05,1,repose_angle_sd_deg,0.9\n")
    load_measurements(path, "repose", ["lift_speed"], ["repose_angle_deg", "heap_height_m", "repose_angle_sd_deg"])
    assert "warning" not in capsys.readouterr().err


def test_z_scores_leave_out_a_noise_of_unknown_size_the_same_way_everywhere():
    from demcal.diagnosis.compare import same_level, z_scores

    z = z_scores([3.0, 3.0, 3.0, 3.0, 3.0], [4.0, math.nan, 4.0, math.nan, 0.0], [3.0, 3.0, math.nan, math.nan, 0.0])
    assert z[:3] == pytest.approx([0.6, 1.0, 0.75]) and math.isnan(z[3]) and math.isnan(z[4])
    # Two lift speeds a thousandth apart are two levels; the same level after float arithmetic is one.
    assert list(same_level(np.array([0.05, 0.05005, 0.1 / 2]), 0.05)) == [True, False, True]


def test_compare_and_report_read_only_the_runs_of_the_study_as_it_now_stands(tmp_path, capsys):
    """A study edited under the same name keeps its runs folder, whose results.csv lists the earlier
    version's runs until the next run: `compare` and `report` had compared those as the study's."""
    import io

    from tests.conftest import small_study_text
    from tests.stage_doubles import StatusBackend

    from demcal.cli import main
    from demcal.engine.binary import Engine
    from demcal.execution import runner
    from demcal.experiments import load_study

    path = tmp_path / "study.toml"
    (tmp_path / "m.csv").write_text("experiment,replicate,response,value\nrepose,1,repose_angle_deg,39\n"
                                    "repose,2,repose_angle_deg,38\n")
    path.write_text(small_study_text(name="edit", seeds="[1, 2]").replace(
        'seeds = [1, 2]', 'seeds = [1, 2]\nmeasurements = "m.csv"'))
    law = lambda job: {"repose_angle_deg": 20.0 + job.case.seed, "lost_fraction": 0.0}  # noqa: E731
    root = tmp_path / "runs"
    runner.run_study(load_study(path), Engine(binary="liggghts", version="test"), root,
                     scheduler=StatusBackend(law), stream=io.StringIO())
    base = root / "edit"
    assert len(runner.current_results(load_study(path), base)) == 2
    # Seed 2 gone, seed 3 new (not run yet): seed 2's row is left out, and said so.
    path.write_text(path.read_text().replace("seeds = [1, 2]", "seeds = [1, 3]"))
    notes: list[str] = []
    table = runner.current_results(load_study(path), base, warn=notes.append)
    assert list(table["seed"]) == [1, 3] and list(table["status"]) == ["done", "pending"]
    assert "1 finished run(s)" in notes[0] and "now plans" in notes[0]
    from demcal.report.study_page import write_report

    pages = write_report(load_study(path), base)
    assert "are not runs study.toml now plans" in pages["html"].read_text()
    assert "are not runs study.toml now plans" in pages["markdown"].read_text()
    assert "1 of 2 runs done" in pages["markdown"].read_text()  # the plan's runs, the new seed pending
    # Another contact: none of the rows is the study's.
    path.write_text(path.read_text().replace("static_friction = 0.797", "static_friction = 0.3", 1))
    assert "static_friction = 0.3" in path.read_text()
    with pytest.raises(DemcalError, match=r"lists only runs that study\.toml no longer plans"):
        runner.current_results(load_study(path), base)
    assert main(["compare", str(path), "--runs-dir", str(root)]) == 2
    assert "no longer plans" in capsys.readouterr().err


def test_a_count_too_large_for_a_float_is_refused_without_a_numpy_warning(tmp_path):
    import warnings

    path = tmp_path / "m.csv"
    path.write_text("experiment,response,mean,sd,n\nrepose,repose_angle_deg,39,,1e400\n")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a RuntimeWarning of inf % 1 had reached the user's terminal
        with pytest.raises(DemcalError, match=r"line 2 n: not a whole number >= 1 \('1e400'\)"):
            load_measurements(path, "repose", [], ["repose_angle_deg"])


def test_a_blank_replicate_value_is_a_test_that_measured_nothing(tmp_path, capsys):
    # The pools leave an angle blank where a heap had none; a lab file written so had been refused.
    path = tmp_path / "m.csv"
    path.write_text("experiment,replicate,response,value\nrepose,1,repose_angle_deg,38\nrepose,2,repose_angle_deg,\n"
                    "repose,3,repose_angle_deg,40\n")
    table = load_measurements(path, "repose", [], ["repose_angle_deg"])
    assert list(table["value"]) == [38.0, 40.0]
    assert "1 replicate row(s) without a value are left out" in capsys.readouterr().err
    path.write_text("experiment,replicate,response,value\nrepose,1,repose_angle_deg,\n")
    with pytest.raises(DemcalError, match="every value of experiment 'repose' is blank"):
        load_measurements(path, "repose", [], ["repose_angle_deg"])
