"""Interrupted and concurrent batches on the real engine.

The engine is LIGGGHTS behind a two-line wrapper that appends `start DIR` and `end DIR CODE` to a log,
so the tests can count how often each run folder was executed and finished.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Collection
from pathlib import Path

import pandas as pd
import pytest
from tests.conftest import foreground_signals, small_study_text

from demcal.cli import main

pytestmark = pytest.mark.engine


@pytest.fixture
def counted_engine(engine, tmp_path, monkeypatch) -> Path:
    """A LIGGGHTS wrapper that logs every execution; set as DEMCAL_LIGGGHTS for this test."""
    log = tmp_path / "executions.log"
    wrapper = tmp_path / "liggghts-counted"
    wrapper.write_text(f'#!/bin/bash\necho "start $PWD" >> {log}\n{shutil.which(engine.binary)} "$@"\n'
                       f'code=$?\necho "end $PWD $code" >> {log}\nexit $code\n')
    wrapper.chmod(0o755)
    monkeypatch.setenv("DEMCAL_LIGGGHTS", str(wrapper))
    return log


def executions(log: Path, study_runs: Path) -> dict[str, dict[str, int]]:
    """Per run id: how many times its engine started and how many times it finished with code 0."""
    out: dict[str, dict[str, int]] = {}
    for line in log.read_text().splitlines() if log.exists() else []:
        kind, folder, *code = line.split()
        if Path(folder).parent != study_runs:
            continue  # the version query, run in a temporary folder
        entry = out.setdefault(Path(folder).name, {"start": 0, "ok": 0})
        entry["start" if kind == "start" else "ok"] += kind == "start" or code == ["0"]
    return out


def small_heap(name: str, seeds: str) -> str:
    # 80 segments with a stiff rolling friction: some 10 s per run, and a heap with a measurable flank.
    return small_study_text(name=name, seeds=seeds, segments=80, diameter=0.045, height=0.12).replace(
        "rolling_friction = 0.079", "rolling_friction = 0.3").replace("lift_speed = 0.1", "lift_speed = 0.05")


def four_run_study(write_study, name: str) -> Path:
    return write_study(small_heap(name, "[1, 2, 3, 4]"))


def batch(study: Path, runs: Path, workers: int = 2) -> subprocess.Popen:
    # A session of its own, like a shell job: SIGINT to its process group is a Ctrl-C at the terminal.
    return subprocess.Popen([sys.executable, "-m", "demcal.cli", "run", str(study), "--runs-dir", str(runs),
                             "--workers", str(workers)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            start_new_session=True, preexec_fn=foreground_signals)


def statuses(folder: Path) -> list[str]:
    out = []
    for p in folder.glob("*/status.json"):
        try:
            out.append(json.loads(p.read_text())["status"])
        except (ValueError, KeyError, FileNotFoundError):
            continue
    return out


def wait_for(predicate, limit: float = 180.0) -> None:
    end = time.time() + limit
    while time.time() < end:
        if predicate():
            return
        time.sleep(0.1)
    raise AssertionError("condition not reached in time")


def check_complete(runs: Path, name: str, log: Path, orphaned: Collection[str] = ()) -> pd.DataFrame:
    """Every run done once. `orphaned`: runs whose engine outlived a killed batch; one of them may
    have finished on its own before the next batch stopped it, with nobody left to record it, and is
    then run once more (docs/runner.md)."""
    table = pd.read_csv(runs / name / "results.csv")
    assert len(table) == 4 and table["run_id"].is_unique
    assert table["status"].tolist() == ["done"] * 4, table["reason"].tolist()
    counts = executions(log, runs / name)
    assert sorted(counts) == sorted(table["run_id"])
    for rid, c in counts.items():  # no run finished twice in batches that could record it
        assert c["ok"] == 1 or (rid in orphaned and c == {"start": 2, "ok": 2}), counts
    return table


@pytest.mark.parametrize("how", ["sigint-to-group", "sigterm", "sigkill"])
def test_interrupted_batch_resumes_with_one_plain_rerun(counted_engine, write_study, tmp_path, how):
    study = four_run_study(write_study, "resume")
    runs = tmp_path / "runs"
    proc = batch(study, runs)
    wait_for(lambda: "done" in statuses(runs / "resume") and "running" in statuses(runs / "resume"))
    finished = {p.parent.name: p.read_text() for p in (runs / "resume").glob("*/status.json")
                if json.loads(p.read_text())["status"] == "done"}
    if how == "sigint-to-group":
        os.killpg(proc.pid, signal.SIGINT)
    else:
        proc.send_signal(signal.SIGTERM if how == "sigterm" else signal.SIGKILL)
    code = proc.wait(timeout=60)
    assert code == (-9 if how == "sigkill" else 130), proc.stderr.read().decode()
    left = statuses(runs / "resume")
    if how != "sigkill":
        # The runs this batch stopped are pending, not failed: demcal stopped their engines itself.
        assert "failed" not in left and "running" not in left, left
        assert "interrupted" in proc.stderr.read().decode()

    # After SIGKILL the engines of the killed batch run on until the next batch stops them.
    orphaned = {p.parent.name for p in (runs / "resume").glob("*/status.json")
                if how == "sigkill" and json.loads(p.read_text())["status"] == "running"}
    assert main(["run", str(study), "--runs-dir", str(runs), "--workers", "2"]) == 0
    check_complete(runs, "resume", counted_engine, orphaned)
    for rid, text in finished.items():
        assert (runs / "resume" / rid / "status.json").read_text() == text  # not run again
    # No engine of the stopped batch is left writing into the folders.
    assert not [p for p in os.listdir("/proc") if p.isdigit() and _cwd_in(p, runs)]


def test_two_batches_at_once_run_each_run_once(counted_engine, write_study, tmp_path):
    study = four_run_study(write_study, "twice")
    runs = tmp_path / "runs"
    first, second = batch(study, runs, workers=1), batch(study, runs, workers=1)
    assert first.wait(timeout=300) == 0, first.stderr.read().decode()
    assert second.wait(timeout=300) == 0, second.stderr.read().decode()
    check_complete(runs, "twice", counted_engine)
    assert all(c["start"] == 1 for c in executions(counted_engine, runs / "twice").values())


def test_engine_killed_from_outside_is_retried_once(counted_engine, write_study, tmp_path):
    study = write_study(small_heap("oom", "[1]"))
    runs = tmp_path / "runs"
    proc = batch(study, runs, workers=1)
    wait_for(lambda: statuses(runs / "oom") == ["running"])
    status_file = next((runs / "oom").glob("*/status.json"))
    os.killpg(json.loads(status_file.read_text())["pid"], signal.SIGKILL)  # as the OOM killer would
    assert proc.wait(timeout=60) == 1
    st = json.loads(status_file.read_text())
    assert st["status"] == "failed" and st["transient"] and "SIGKILL" in st["reason"]
    # One plain rerun tries it again, without --retry-failed.
    assert main(["run", str(study), "--runs-dir", str(runs)]) == 0
    assert json.loads(status_file.read_text())["attempt"] == 2
    # A second failure from outside would be final: the next plain run leaves it alone.
    st = json.loads(status_file.read_text())
    status_file.write_text(json.dumps({**st, "status": "failed", "transient": True}))
    assert main(["run", str(study), "--runs-dir", str(runs)]) == 1


def _cwd_in(pid: str, folder: Path) -> bool:
    try:
        return Path(f"/proc/{pid}/cwd").resolve().is_relative_to(folder.resolve())
    except (FileNotFoundError, PermissionError, ProcessLookupError):
        return False
