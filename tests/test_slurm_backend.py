"""`demcal run --backend slurm` on a real single-node cluster with real engine runs: the same results as
the local backend, resume after demcal is killed without a second submission, a time-limit kill and
--retry-failed, --no-wait with status and a later collect, Ctrl-C cancelling the array."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest
from tests.conftest import foreground_signals, small_study_text

from demcal.cli import main
from demcal.execution import slurm

pytestmark = [pytest.mark.slurm, pytest.mark.engine]


def heap_study(write_study, name: str, seeds: str, filename: str = "study.toml") -> Path:
    text = small_study_text(name=name, seeds=seeds, segments=80, diameter=0.045, height=0.12)
    text = text.replace("rolling_friction = 0.079", "rolling_friction = 0.3").replace("lift_speed = 0.1",
                                                                                     "lift_speed = 0.05")
    return write_study(text, filename=filename)


def slurm_run(study: Path, runs: Path, *extra: str) -> list[str]:
    return ["run", str(study), "--runs-dir", str(runs), "--backend", "slurm", "--poll-interval", "1", *extra]


def background(argv: list[str]) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "demcal.cli", *argv], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, start_new_session=True, preexec_fn=foreground_signals)


def statuses(folder: Path) -> dict[str, dict]:
    out = {}
    for p in folder.glob("*/status.json"):
        try:
            out[p.parent.name] = json.loads(p.read_text())
        except ValueError:
            continue
    return out


def wait_for(predicate, limit: float = 120.0) -> None:
    end = time.time() + limit
    while time.time() < end:
        if predicate():
            return
        time.sleep(0.2)
    raise AssertionError("condition not reached in time")


def arrays(folder: Path) -> list[Path]:
    return sorted((folder / "slurm").glob("*.runs"))


def test_slurm_results_equal_the_local_backend_for_the_same_folders(cluster, engine, write_study, tmp_path):
    study = heap_study(write_study, "same", "[1, 2]")
    assert main(slurm_run(study, tmp_path / "cluster")) == 0
    assert main(["run", str(study), "--runs-dir", str(tmp_path / "local"), "--workers", "2"]) == 0
    on_cluster = pd.read_csv(tmp_path / "cluster" / "same" / "results.csv").set_index("run_id")
    here = pd.read_csv(tmp_path / "local" / "same" / "results.csv").set_index("run_id")
    assert sorted(on_cluster.index) == sorted(here.index)  # the same run folders (ids)
    assert (on_cluster["status"] == "done").all() and on_cluster["job_id"].str.fullmatch(r"\d+_[01]").all()
    for col in ("repose_angle_deg", "heap_height_m", "n_particles", "simulated_time_s"):
        assert on_cluster.loc[here.index, col].tolist() == here[col].tolist(), col


def test_killed_demcal_resumes_without_submitting_twice(cluster, engine, write_study, tmp_path):
    study = heap_study(write_study, "resume", "[1, 2, 3]")
    runs = tmp_path / "runs"
    proc = background(slurm_run(study, runs))
    wait_for(lambda: any(s.get("status") == "running" for s in statuses(runs / "resume").values()))
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    assert len(arrays(runs / "resume")) == 1
    # A rerun finds the array's tasks from the folders and the queue, and only collects them.
    assert main(slurm_run(study, runs)) == 0
    assert len(arrays(runs / "resume")) == 1
    table = pd.read_csv(runs / "resume" / "results.csv")
    assert table["status"].tolist() == ["done"] * 3 and table["run_id"].is_unique
    assert sorted(table["job_id"].str.split("_").str[1].astype(int)) == [0, 1, 2]


def test_time_limit_kill_is_a_failure_with_slurms_reason_and_retry_resubmits_only_it(
        cluster, engine, write_study, tmp_path, monkeypatch):
    study = heap_study(write_study, "limit", "[1, 2]")
    runs = tmp_path / "runs"
    assert main(["run", str(study), "--runs-dir", str(runs), "--dry-run"]) == 0
    victim_dir = sorted((runs / "limit").glob("*/in.deck"))[0].parent
    # LIGGGHTS behind a wrapper that waits first in the folder marked 'slow', so that run is still
    # going when Slurm enforces its lowered limit (slurmctld checks limits every 30 s).
    (victim_dir / "slow").write_text("")
    wrapper = tmp_path / "liggghts-slow"
    wrapper.write_text(f'#!/bin/bash\n[ -e slow ] && sleep 300\nexec {engine.binary} "$@"\n')
    wrapper.chmod(0o755)
    monkeypatch.setenv("DEMCAL_LIGGGHTS", str(wrapper))
    proc = background(slurm_run(study, runs, "--time-limit", "10"))
    wait_for(lambda: statuses(runs / "limit").get(victim_dir.name, {}).get("status") == "running")
    victim = statuses(runs / "limit")[victim_dir.name]["job_id"]
    subprocess.run(["scontrol", "update", f"JobId={victim}", "TimeLimit=0"], check=True, capture_output=True)
    assert proc.wait(timeout=150) == 1, proc.stderr.read().decode()
    table = pd.read_csv(runs / "limit" / "results.csv").set_index("job_id")
    assert table.loc[victim, "status"] == "failed"
    assert table.loc[victim, "reason"].startswith("Slurm: the task hit its time limit")
    assert (table.drop(victim)["status"] == "done").all()
    assert main(slurm_run(study, runs)) == 1  # a plain rerun leaves the failure alone
    assert len(arrays(runs / "limit")) == 1
    (victim_dir / "slow").unlink()
    assert main(slurm_run(study, runs, "--retry-failed")) == 0
    newest = arrays(runs / "limit")[-1]
    assert len(arrays(runs / "limit")) == 2 and slurm.read_task_list(newest) == [victim_dir.resolve()]


def test_no_wait_then_status_then_collect(cluster, engine, write_study, tmp_path, capsys):
    study = heap_study(write_study, "later", "[1, 2]")
    runs = tmp_path / "runs"
    assert main(slurm_run(study, runs, "--no-wait")) == 0
    said = capsys.readouterr().out
    # It had said "0 done, 0 failed, 0 pending" of two runs it had just submitted.
    assert "0 pending" in said and ("2 queued" in said or " running" in said), said
    assert main(["status", str(study), "--runs-dir", str(runs), "--json"]) == 0
    seen = json.loads(capsys.readouterr().out)
    assert {r["status"] for r in seen["runs"]} <= {"queued", "running", "done"}
    assert all(r["job_id"] for r in seen["runs"])
    assert main(slurm_run(study, runs)) == 0
    assert len(arrays(runs / "later")) == 1
    assert pd.read_csv(runs / "later" / "results.csv")["status"].tolist() == ["done", "done"]


def test_ctrl_c_cancels_the_array_and_leaves_its_runs_pending(cluster, engine, write_study, tmp_path):
    study = heap_study(write_study, "stop", "[1, 2]")
    runs = tmp_path / "runs"
    proc = background(slurm_run(study, runs))
    wait_for(lambda: any(s.get("status") == "running" for s in statuses(runs / "stop").values()))
    job = next(iter(statuses(runs / "stop").values()))["job_id"].split("_")[0]
    os.killpg(proc.pid, signal.SIGINT)
    assert proc.wait(timeout=60) == 130
    wait_for(lambda: all(st.finished for st in slurm.poll(job, 2).values()), limit=60)
    # A task that stopped its engine records itself pending. One that Slurm killed outright before it could
    # (its KillWait passed, on a loaded machine) still says "running": whoever looks next settles it by the
    # array's withdrawn mark, here `demcal status`. (Waiting 30 s for the folders alone had failed once so.)
    assert main(["status", str(study), "--runs-dir", str(runs)]) == 0
    assert all(s.get("status") not in ("queued", "running", "failed") for s in statuses(runs / "stop").values())
    assert main(slurm_run(study, runs)) == 0
    assert pd.read_csv(runs / "stop" / "results.csv")["status"].tolist() == ["done", "done"]


def test_a_task_slurm_ends_while_no_demcal_watches_is_recorded_by_the_next_status(
        cluster, engine, write_study, tmp_path, capsys, monkeypatch):
    """After --no-wait, a scancel of a running task (as a time limit, Slurm's signal) had deleted the
    run's status: it went back to pending without a trace and the next run submitted it again."""
    study = heap_study(write_study, "unwatched", "[1]")
    runs = tmp_path / "runs"
    wrapper = tmp_path / "liggghts-slow"
    wrapper.write_text(f'#!/bin/bash\n[ "$2" = /dev/null ] || sleep 300\nexec {engine.binary} "$@"\n')
    wrapper.chmod(0o755)
    monkeypatch.setenv("DEMCAL_LIGGGHTS", str(wrapper))
    assert main(slurm_run(study, runs, "--no-wait")) == 0
    wait_for(lambda: any(s.get("status") == "running" and s.get("pid") for s in statuses(runs / "unwatched").values()))
    (rid, st), = statuses(runs / "unwatched").items()
    subprocess.run(["scancel", st["job_id"]], check=True, capture_output=True)
    array = st["job_id"].split("_")[0]
    wait_for(lambda: all(t.finished for t in slurm.poll(array, 1).values()), limit=60)
    assert statuses(runs / "unwatched")[rid]["job_id"] == st["job_id"]  # the task kept its id
    capsys.readouterr()
    assert main(["status", str(study), "--runs-dir", str(runs), "--json"]) == 0
    (row,) = json.loads(capsys.readouterr().out)["runs"]
    assert row["status"] == "failed" and row["reason"].startswith("Slurm: the task was cancelled"), row
    assert main(slurm_run(study, runs, "--no-wait")) == 1  # a failure, not submitted again
    assert len(arrays(runs / "unwatched")) == 1
