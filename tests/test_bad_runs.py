"""Malformed run folders, results tables and run-command arguments: one clear line, exit 2, no traceback,
nothing written."""

from __future__ import annotations

import io
import json
from pathlib import Path

import pytest

from demcal.cli import main
from demcal.engine.binary import Engine
from demcal.execution import runner
from demcal.experiments import load_study

# Prepares folders only (dry runs); its binary is on no machine, so `execute` uses the node's engine.
FAKE = Engine(binary="/nonexistent/liggghts-0.0", version="LIGGGHTS (Version LIGGGHTS-PUBLIC 0.0 fake)")


def snapshot(folder: Path) -> dict[str, int]:
    return {str(p.relative_to(folder)): p.stat().st_mtime_ns for p in folder.rglob("*")} if folder.exists() else {}


def one_error(capsys, argv: list[str], *names: str) -> str:
    code = main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2, err
    assert len(err) == 1 and err[0].startswith("demcal: error: "), err
    assert "Traceback" not in err[0]
    for name in names:
        assert name in err[0], err[0]
    return err[0]


@pytest.fixture
def prepared(write_study, tmp_path) -> Path:
    """One prepared (pending) run folder, made for another engine build."""
    study = load_study(write_study())
    runner.run_study(study, FAKE, tmp_path / "runs", dry_run=True, stream=io.StringIO())
    return next((tmp_path / "runs" / study.name).glob("*/in.deck")).parent


EXECUTE_CASES = {
    "params-missing": ("params.json", None, "params.json: not found"),
    "params-not-json": ("params.json", "{oops", "params.json: run record is not valid JSON"),
    "params-binary": ("params.json", b"\x00\xff\xfe", "params.json: run record is not UTF-8 text"),
    "params-a-list": ("params.json", "[1, 2]", "must hold a JSON object"),
    "params-missing-keys": ("params.json", '{"study": "x"}', "not a run description"),
    "params-unknown-experiment": ("params.json", "UNKNOWN", "unknown experiment 'sintering'"),
    "engine-missing": ("engine.txt", None, "engine.txt: not found"),
    "engine-mpi-zero": ("engine.txt", '{"version": "v", "mpi": 0}', "mpi >= 1"),
    "engine-version-a-number": ("engine.txt", '{"version": 3, "mpi": 1}', "version string"),
    "engine-other-build": ("engine.txt", "", "prepared for"),
}


@pytest.mark.parametrize("case", list(EXECUTE_CASES), ids=list(EXECUTE_CASES))
def test_execute_refuses_a_malformed_run_folder(engine, prepared, capsys, case):
    name, content, message = EXECUTE_CASES[case]
    path = prepared / name
    if content is None:
        path.unlink()
    elif content == "UNKNOWN":
        path.write_text(json.dumps({**json.loads(path.read_text()), "experiment": "sintering"}))
    elif content:
        path.write_bytes(content if isinstance(content, bytes) else content.encode())
    before = snapshot(prepared)
    one_error(capsys, ["execute", str(prepared)], message)
    assert snapshot(prepared) == before


def test_execute_refuses_what_is_not_a_folder(engine, tmp_path, capsys):
    one_error(capsys, ["execute", str(tmp_path / "nowhere")], "not a run folder")
    (tmp_path / "file").write_text("x")
    one_error(capsys, ["execute", str(tmp_path / "file")], "not a run folder")


def test_execute_refuses_a_folder_another_executor_holds(engine, prepared, capsys):
    engine_txt = prepared / "engine.txt"
    engine_txt.write_text(json.dumps({"version": engine.version, "mpi": 1}))
    from demcal.execution.rundir import RunDir

    with RunDir(prepared).claim({"host": "node7", "pid": 4242, "job_id": "77_3"}):
        one_error(capsys, ["execute", str(prepared)], "held by pid 4242 on host node7 (job 77_3)")
    assert RunDir(prepared).status() == {"status": "pending"}


RESULTS_CASES = {
    "no-status-column": ("run_id,point_index,replicate,seed\nabc,0,1,1\n", "no column 'status'"),
    "truncated": ("run_id,status,point_index,replicate,seed\nabc,done,0,", "truncated"),
    "header-only": ("run_id,status,point_index,replicate,seed\n", "lists no runs"),
    "binary": (b"\x89PNG\r\n\x1a\n\x00\x00", "results.csv"),
    "empty": ("", "truncated"),
    "bad-status": ("run_id,status,point_index,replicate,seed\nabc,finished,0,1,1\n", "status 'finished'"),
}


@pytest.mark.parametrize("command", ["compare", "report"])
@pytest.mark.parametrize("case", list(RESULTS_CASES), ids=list(RESULTS_CASES))
def test_a_broken_results_table_is_named(write_study, tmp_path, capsys, command, case):
    measured = tmp_path / "measured.csv"
    measured.write_text("experiment,replicate,response,value\nrepose,1,repose_angle_deg,39.08\n")
    study = write_study()
    base = tmp_path / "runs" / "small"
    base.mkdir(parents=True)
    text, message = RESULTS_CASES[case]
    (base / "results.csv").write_bytes(text if isinstance(text, bytes) else text.encode())
    extra = ["--measurements", str(measured)] if command == "compare" else []
    before = snapshot(base)
    one_error(capsys, [command, str(study), "--runs-dir", str(tmp_path / "runs"), *extra], message)
    assert snapshot(base) == before


def test_a_status_file_holding_a_list_is_a_pending_run(engine, write_study, tmp_path, capsys):
    study = write_study()
    runs = tmp_path / "runs"
    assert main(["run", str(study), "--runs-dir", str(runs), "--dry-run"]) == 0
    status = next((runs / "small").glob("*/in.deck")).parent / "status.json"
    status.write_text('["done", 1]')
    capsys.readouterr()
    assert main(["status", str(study), "--runs-dir", str(runs)]) == 0
    out = capsys.readouterr().out
    assert "pending" in out and "unreadable status.json" in out
    # A run without a wall time shows a blank, not pandas' None or NaN.
    assert "None" not in out and "NaN" not in out


@pytest.mark.parametrize("command", ["run", "status", "compare", "report"])
def test_runs_dir_that_is_a_file(engine, write_study, tmp_path, capsys, command):
    study = write_study()
    target = tmp_path / "runs"
    target.write_text("not a folder")
    one_error(capsys, [command, str(study), "--runs-dir", str(target)], str(target), "not a folder")
    assert target.read_text() == "not a folder"


@pytest.mark.parametrize(("option", "value", "message"), [
    ("--workers", "0", "--workers must be a whole number >= 1"),
    ("--workers", "-3", "--workers must be a whole number >= 1"),
    ("--mpi", "0", "--mpi must be >= 1"),
])
def test_bad_run_options(engine, write_study, tmp_path, capsys, option, value, message):
    study = write_study()
    one_error(capsys, ["run", str(study), "--runs-dir", str(tmp_path / "runs"), option, value], message)
    assert not (tmp_path / "runs").exists()


@pytest.mark.parametrize("argv", [
    ["run", "studies/demo.toml", "--workers", "abc"],
    ["run"],
    ["status", "studies/demo.toml", "--mpi", "two"],
    ["no-such-command"],
    [],
    ["measure", "repose"],
    ["measure", "repose", "x.dump", "--sectors", "many"],
    ["doe", "design", "ccd"],
    ["run", "studies/demo.toml", "--backend", "pbs"],
    ["execute", "runs/x", "--wait-claim", "soon"],
], ids=lambda a: " ".join(a))
def test_bad_arguments_are_one_line_too(capsys, argv):
    with pytest.raises(SystemExit) as stop:
        main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert stop.value.code == 2 and len(err) == 1, err
    assert err[0].startswith("demcal: error: ") and "--help" in err[0] and "error: demcal:" not in err[0]
    # The command the error is of, once: a bare `demcal` had read "demcal: error: demcal: ...".
    command = f"demcal {argv[0]}" if argv and argv[0] != "no-such-command" else "demcal"
    assert err[0].startswith(f"demcal: error: {command}" if argv[1:] else "demcal: error: "), err[0]


@pytest.mark.engine
def test_execute_runs_the_binary_the_folder_was_prepared_with(engine, write_study, tmp_path, capsys, monkeypatch):
    """A Slurm task calls `demcal execute FOLDER` without --engine: it must run the binary `demcal run
    --engine` prepared the folder with (it had run the node's `liggghts` instead), recorded beside the
    version in engine.txt."""
    wrapper = tmp_path / "wrapped-liggghts"
    # The same build (its version query answers), but every run fails: which binary ran is visible.
    wrapper.write_text(f'#!/bin/sh\n[ "$2" = /dev/null ] && exec {engine.binary} "$@"\n'
                       'echo "ERROR: the wrapped build ran" > log.liggghts\nexit 1\n')
    wrapper.chmod(0o755)
    wrapped = Engine(binary=str(wrapper), version=engine.version)
    study = load_study(write_study())
    runner.run_study(study, wrapped, tmp_path / "runs", dry_run=True, stream=io.StringIO())
    folder = next((tmp_path / "runs" / study.name).glob("*/in.deck")).parent
    assert json.loads((folder / "engine.txt").read_text())["binary"] == str(wrapper)
    assert main(["execute", str(folder)]) == 1
    assert "the wrapped build ran" in json.loads((folder / "status.json").read_text())["reason"]
    # A recorded binary this node does not have is passed over for the node's own ($DEMCAL_LIGGGHTS).
    other = tmp_path / "node-liggghts"
    other.write_text(wrapper.read_text().replace("the wrapped build ran", "the node's build ran"))
    other.chmod(0o755)
    record = json.loads((folder / "engine.txt").read_text())
    (folder / "engine.txt").write_text(json.dumps({**record, "binary": str(tmp_path / "not-on-this-node")}))
    (folder / "status.json").unlink()
    monkeypatch.setenv("DEMCAL_LIGGGHTS", str(other))
    assert main(["execute", str(folder)]) == 1
    assert "the node's build ran" in json.loads((folder / "status.json").read_text())["reason"]
    # --engine is used where given, whatever engine.txt records.
    (folder / "engine.txt").write_text(json.dumps(record))
    (folder / "status.json").unlink()
    assert main(["execute", str(folder), "--engine", str(other)]) == 1
    assert "the node's build ran" in json.loads((folder / "status.json").read_text())["reason"]
    capsys.readouterr()


def test_a_long_failure_reason_is_cut_visibly_in_the_status_table(engine, write_study, tmp_path, capsys):
    # Cut at 80 characters without a mark, a reason had read as a complete sentence.
    study = write_study()
    runs = tmp_path / "runs"
    assert main(["run", str(study), "--runs-dir", str(runs), "--dry-run"]) == 0
    folder = next((runs / "small").glob("*/in.deck")).parent
    reason = "the surface is only 0.009772 m above the floor, 2.3 particle diameters (flat layer; at least 3 needed)"
    (folder / "status.json").write_text(json.dumps({"status": "failed", "reason": reason, "responses": {}}))
    capsys.readouterr()
    assert main(["status", str(study), "--runs-dir", str(runs)]) == 0
    out = capsys.readouterr().out
    assert reason[:79] + "…" in out and reason not in out and "reasons cut at 80 characters" in out
    assert main(["status", str(study), "--runs-dir", str(runs), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["runs"][0]["reason"] == reason


def test_a_runs_folder_that_cannot_be_written_gives_a_status_and_one_error_line(engine, write_study, tmp_path,
                                                                                  capsys, monkeypatch):
    """A read-only runs folder (another user's, a read-only mount) had ended status, run, compare and
    report in an OSError traceback."""
    import errno

    from demcal.execution import runner as runner_mod

    study = write_study()
    runs = tmp_path / "runs"
    assert main(["run", str(study), "--runs-dir", str(runs), "--dry-run"]) == 0

    def read_only(path, *args, **kwargs):
        raise OSError(errno.EROFS, "Read-only file system", str(path))

    monkeypatch.setattr(runner_mod, "atomic_write", read_only)
    capsys.readouterr()
    assert main(["status", str(study), "--runs-dir", str(runs)]) == 0
    out, err = capsys.readouterr()
    assert "pending" in out and "results.csv not rebuilt (Read-only file system" in err
    one_error(capsys, ["run", str(study), "--runs-dir", str(runs), "--dry-run"], "cannot use ",
              "Read-only file system")


def test_a_running_run_whose_demcal_is_gone_says_so(engine, write_study, tmp_path, capsys):
    # After a kill -9 of its demcal, status had listed the run as running like any other.
    from demcal.execution.rundir import RunDir

    study = write_study()
    runs = tmp_path / "runs"
    assert main(["run", str(study), "--runs-dir", str(runs), "--dry-run"]) == 0
    folder = next((runs / "small").glob("*/in.deck")).parent
    (folder / "status.json").write_text(json.dumps({"status": "running", "owner_pid": 4242, "host": "node7"}))
    capsys.readouterr()
    assert main(["status", str(study), "--runs-dir", str(runs), "--json"]) == 0
    (row,) = json.loads(capsys.readouterr().out)["runs"]
    assert row["status"] == "running" and row["reason"].startswith("its demcal (pid 4242 on node7) is gone")
    with RunDir(folder).claim({"pid": 1, "host": "here"}):  # held: a live batch runs it
        assert main(["status", str(study), "--runs-dir", str(runs), "--json"]) == 0
        assert json.loads(capsys.readouterr().out)["runs"][0]["reason"] == ""


def test_status_counts_the_runs_of_stages_and_diagnosis_designs_beside_the_studys(engine, write_study, tmp_path,
                                                                                   capsys):
    # It had said "6 runs: 6 pending" after a diagnosis had run 54 design runs in the same folder.
    study = write_study()
    runs = tmp_path / "runs"
    assert main(["run", str(study), "--runs-dir", str(runs), "--dry-run"]) == 0
    for i, state in enumerate(["done", "done", "failed"]):
        run = runs / "small" / "simulations" / "base" / f"{i:016x}"
        run.mkdir(parents=True)
        (run / "status.json").write_text(json.dumps({"status": state}))
    capsys.readouterr()
    assert main(["status", str(study), "--runs-dir", str(runs)]) == 0
    assert "3 run folders outside this study's current plan (2 done, 1 failed): of stages" in capsys.readouterr().out


def test_an_empty_list_of_scenarios_is_refused_not_read_as_all(capsys):
    # `--only ""` had checked every scenario of the file.
    for only in ("", ","):
        assert main(["scenarios", "check", "studies/scenarios/general.toml", "--only", only, "--realisations",
                     "1"]) == 2
        assert "--only: name at least one scenario" in capsys.readouterr().err


def test_a_misspelt_scenario_gets_the_name_it_likely_meant(capsys):
    assert main(["scenarios", "check", "studies/scenarios/scenarios.toml", "--only", "negative-contrl"]) == 2
    err = capsys.readouterr().err
    assert "unknown scenario 'negative-contrl' (did you mean 'negative-control'?)" in err
    assert "(its scenarios: cohesion-heap-size, plate-friction-tube, negative-control," in err


def test_status_writes_no_results_table_for_a_folder_of_other_runs(engine, write_study, tmp_path, capsys):
    """A runs folder holding a diagnosis alone had been given a results.csv of pending plain runs by
    `status` (and `report` then wrote an empty study report beside the diagnosis page)."""
    study = write_study()
    runs = tmp_path / "runs"
    (runs / "small" / "diagnosis").mkdir(parents=True)
    assert main(["status", str(study), "--runs-dir", str(runs)]) == 0
    assert not (runs / "small" / "results.csv").exists()
    assert main(["run", str(study), "--runs-dir", str(runs), "--dry-run"]) == 0
    (runs / "small" / "results.csv").unlink()
    assert main(["status", str(study), "--runs-dir", str(runs)]) == 0
    assert (runs / "small" / "results.csv").exists()  # rebuilt from the run folders of its plan
    capsys.readouterr()


def test_the_hint_for_a_missing_results_table_names_the_runs_folder_given(write_study, tmp_path, capsys):
    # "run `demcal run STUDY` first" had dropped the --runs-dir the user gave.
    study = write_study()
    (tmp_path / "m.csv").write_text("experiment,replicate,response,value\nrepose,1,repose_angle_deg,39\n")
    runs = tmp_path / "elsewhere"
    args = ["compare", str(study), "--measurements", str(tmp_path / "m.csv"), "--runs-dir", str(runs)]
    # A folder that does not exist is named as such (a --runs-dir mistyped); one that does, with no
    # results in it, gets the command to run.
    assert main(args) == 2 and f"the runs folder {runs} does not exist" in capsys.readouterr().err
    runs.mkdir()
    # The command is whole, with the study file given (it had read "demcal run STUDY").
    assert main(args) == 2 and f"run `demcal run {study} --runs-dir {runs}` first" in capsys.readouterr().err


def test_a_negative_wait_for_a_claim_is_refused(capsys):
    # It had been taken as 0 without a word.
    assert main(["execute", "runs/x", "--wait-claim", "-1"]) == 2
    assert "--wait-claim must be 0 s or more (got -1)" in capsys.readouterr().err


def test_a_recording_option_given_to_a_scenarios_check_is_refused(capsys):
    assert main(["scenarios", "check", "studies/scenarios/general.toml", "--pools-only"]) == 2
    assert "--pools-only applies to `scenarios record`" in capsys.readouterr().err


def test_a_scenarios_check_refuses_fewer_than_one_worker(capsys):
    # --workers 0 had been taken as "one at a time" by `check`, silently.
    assert main(["scenarios", "check", "studies/scenarios/general.toml", "--workers", "0"]) == 2
    assert "--workers must be a whole number >= 1 (got 0)" in capsys.readouterr().err


def test_an_interrupted_scenarios_check_says_that_nothing_of_it_is_kept(monkeypatch, capsys):
    # It had said "finished runs are kept and the batch resumes", which a check that runs no engine
    # and writes at the end does not do.
    from demcal.diagnosis import scenarios as sc

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(sc, "check", interrupted)
    assert main(["scenarios", "check", "studies/scenarios/general.toml", "--realisations", "1"]) == 130
    err = capsys.readouterr().err
    assert "the check runs no engine and writes its tables at the end, so nothing of it is kept" in err
    assert "resumes" not in err
