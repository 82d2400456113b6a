"""The execution layer without the engine: claims, statuses, limits judged at read time, run ids,
planning at scale."""

from __future__ import annotations

import io
import json
import multiprocessing
import os
import sys

import pytest

from demcal.engine.binary import Engine
from demcal.errors import DemcalError
from demcal.execution import driver, runner
from demcal.execution.rundir import Held, RunDir
from demcal.experiments import EXPERIMENTS, load_study

ENGINE = Engine(binary="/bin/true", version="LIGGGHTS (Version LIGGGHTS-PUBLIC 3.8.0)")


def _hold(path: str, ready, release) -> None:
    with RunDir(path).claim({"host": "elsewhere", "pid": os.getpid(), "since": 0.0}):
        ready.set()
        release.wait(30)


def test_a_claimed_folder_is_held_for_every_other_executor(tmp_path):
    run = RunDir(tmp_path / "r1")
    ctx = multiprocessing.get_context("fork")
    ready, release = ctx.Event(), ctx.Event()
    holder = ctx.Process(target=_hold, args=(str(run.path), ready, release))
    holder.start()
    try:
        assert ready.wait(30)
        assert run.holder()["host"] == "elsewhere"
        with pytest.raises(Held, match=r"held by pid \d+ on host elsewhere"), run.claim({"pid": 1}):
            pass
    finally:
        release.set()
        holder.join(30)
    assert run.holder() is None
    with run.claim({"pid": 2}):  # released when its holder ended
        assert run.holder() == {"pid": 2}
    # A killed holder never leaves a stale claim: the kernel drops the lock with the process.
    ready, release = ctx.Event(), ctx.Event()
    holder = ctx.Process(target=_hold, args=(str(run.path), ready, release))
    holder.start()
    assert ready.wait(30)
    holder.kill()
    holder.join(30)
    assert run.holder() is None


def test_a_status_file_the_system_cannot_read_stops_rather_than_reruns_the_run(tmp_path, monkeypatch):
    """An I/O error or a missing permission had read as pending: the run was run again and its result
    deleted. (The tests run as root, which reads any file, so the error is raised for it.)"""
    import errno
    from pathlib import Path

    run = RunDir(tmp_path / "r")
    run.path.mkdir()
    run.write_status({"status": "done", "responses": {}})
    read = Path.read_bytes

    def failing(path):
        if path.name == "status.json":
            raise OSError(errno.EIO, "Input/output error")
        return read(path)

    monkeypatch.setattr(Path, "read_bytes", failing)
    with pytest.raises(DemcalError, match=r"status\.json: cannot be read \(Input/output error\)"):
        run.status()


@pytest.mark.parametrize("text", ['["done"]', '{"status": "exploded"}', "{not json", "", '"done"', "\x00\xff"])
def test_a_status_file_that_is_not_a_status_counts_as_pending(tmp_path, text):
    run = RunDir(tmp_path / "r")
    run.path.mkdir()
    (run.path / "status.json").write_text(text)
    assert run.status() == {"status": "pending", "reason": "unreadable status.json"}
    assert driver.wanted(run.status())


def test_which_runs_a_batch_wants():
    assert driver.wanted({"status": "pending"}) and driver.wanted({"status": "running"})
    assert not driver.wanted({"status": "done"})
    assert not driver.wanted({"status": "failed", "reason": "ERROR"})
    assert driver.wanted({"status": "failed"}, retry_failed=True)
    # Killed from outside (the OOM killer): once more, then it is a failure like any other.
    assert driver.wanted({"status": "failed", "transient": True, "attempt": 1})
    assert not driver.wanted({"status": "failed", "transient": True, "attempt": 2})


def test_limits_are_judged_against_the_study_in_force(write_study):
    case = load_study(write_study()).cases()[0]
    repose = EXPERIMENTS["repose"]
    done = {"status": "done", "reason": "", "wall_time_s": 30.0,
            "responses": {"repose_angle_deg": 25.0, "lost_fraction": 0.01}}
    assert driver.classify(done, case.numerics, repose) == done
    tighter = driver.classify(done, {**case.numerics, "max_lost_fraction": 0.005}, repose)
    assert tighter["status"] == "failed" and "1.0% of the particles left" in tighter["reason"]
    slower = driver.classify(done, {**case.numerics, "timeout": 10.0}, repose)
    assert slower["status"] == "failed" and "took 30 s" in slower["reason"]
    # A run that failed only on a limit comes back when the limit is loosened; other failures do not.
    assert driver.classify(tighter, case.numerics, repose)["status"] == "done"
    broken = {"status": "failed", "reason": "ERROR: x", "responses": {}, "limit": False}
    assert driver.classify(broken, case.numerics, repose) == broken


def test_results_table_applies_the_limits_of_the_study(write_study, tmp_path):
    study = load_study(write_study(numerics="max_lost_fraction = 0.001"))
    job = runner.plan(study, ENGINE, tmp_path)[0]
    job.prepare(ENGINE)
    job.run.write_status({"status": "done", "reason": "", "wall_time_s": 5.0, "limit": False,
                          "responses": {"repose_angle_deg": 25.0, "lost_fraction": 0.01}})
    row = runner.results_table(study, [job]).iloc[0]
    assert row["status"] == "failed" and "left the domain" in row["reason"]
    assert row["repose_angle_deg"] is None or row["repose_angle_deg"] != row["repose_angle_deg"]


def test_renaming_a_study_keeps_its_run_ids(write_study, tmp_path):
    a = runner.plan(load_study(write_study(name="first", seeds="[1, 2]")), ENGINE, tmp_path)
    b = runner.plan(load_study(write_study(name="second", seeds="[1, 2]", filename="other.toml")), ENGINE,
                    tmp_path)
    assert [j.run.id for j in a] == [j.run.id for j in b]
    assert "first" not in a[0].inputs["in.deck"]


def test_an_absurd_study_is_refused_before_anything_is_built(write_study):
    text = write_study(seeds="[1]").read_text().replace("seeds = [1]", "replicates = 1000").replace(
        "lift_speed = 0.1", "lift_speed = [" + ", ".join(f"{0.01 * (i + 1):.2f}" for i in range(150)) + "]")
    with pytest.raises(DemcalError, match=r"make 150000 runs, more than the 100000"):
        load_study(write_study(text))


def test_dry_run_prepares_folders_under_a_claim(write_study, tmp_path):
    study = load_study(write_study(seeds="[1, 2]"))
    runner.run_study(study, ENGINE, tmp_path / "runs", dry_run=True, stream=io.StringIO())
    folders = sorted((tmp_path / "runs" / study.name).glob("*/in.deck"))
    assert len(folders) == 2
    assert all(RunDir(f.parent).holder() is None for f in folders)
    table = runner.read_results(tmp_path / "runs" / study.name)
    assert table["status"].tolist() == ["pending", "pending"]


def test_a_dry_run_leaves_every_record_of_an_earlier_attempt(write_study, tmp_path):
    """Preparing clears a folder's outputs: a dry run had deleted a failure's reason and log tail, a
    queued Slurm task's id (so the next run submitted it twice) and the `running` status a killed
    demcal leaves (so its engine went unstopped). It now renders only the runs that never started."""
    study = load_study(write_study(seeds="[1, 2, 3]"))
    jobs = runner.plan(study, ENGINE, tmp_path / "runs")
    records = [{"status": "failed", "reason": "LIGGGHTS exited with code 1", "log_tail": "ERROR: x", "attempt": 1},
               {"status": "queued", "job_id": "42_1", "submitted": 1.0, "backend": "slurm"}]
    for job, record in zip(jobs, records, strict=False):
        job.prepare(ENGINE)
        job.run.write_status(record)
    out = io.StringIO()
    runner.run_study(study, ENGINE, tmp_path / "runs", dry_run=True, retry_failed=True, stream=out)
    assert [j.run.status() for j in jobs[:2]] == records
    assert (jobs[2].run.path / "in.deck").exists()
    assert "1 deck rendered" in out.getvalue() and out.getvalue().count("left as it is") == 2


def test_a_run_finished_by_another_batch_meanwhile_is_reported_not_prepared_again(write_study, tmp_path,
                                                                                   monkeypatch):
    """Between a batch's first look at the statuses and its claim of a folder another batch may finish
    the run (or a --retry-failed batch start it again). The Slurm submission had prepared such a
    folder anyway, deleting the result, and the count of the skipped runs raised KeyError 'running'."""
    from demcal.execution import slurm
    from demcal.execution.slurm import ClusterResources

    study = load_study(write_study(seeds="[1, 2]"))
    jobs = runner.plan(study, ENGINE, tmp_path / "runs")
    finished = {"status": "done", "reason": "", "responses": {"repose_angle_deg": 30.0}, "wall_time_s": 1.0}
    real = runner.write_results

    def meanwhile(*args, **kwargs):
        if not jobs[0].run.status().get("job_id"):
            jobs[0].run.path.mkdir(parents=True, exist_ok=True)
            (jobs[0].run.path / "final.dump").write_text("the other batch's heap\n")
            jobs[0].run.write_status(finished)
        return real(*args, **kwargs)

    monkeypatch.setattr(runner, "write_results", meanwhile)
    monkeypatch.setattr(slurm, "submit", lambda script, tasks, throttle: "42")
    backend = slurm.SlurmBackend(ClusterResources(), tmp_path / "slurm", wait=False)
    runner.run_jobs(study, jobs, ENGINE, tmp_path / "runs", backend, stream=io.StringIO())
    assert jobs[0].run.status() == finished and (jobs[0].run.path / "final.dump").exists()
    assert jobs[1].run.status()["job_id"] == "42_0"
    # A failed run restarted by another batch while this one looks: counted by what this one read.
    for job in jobs:
        job.run.write_status({"status": "failed", "reason": "LIGGGHTS exited with code 1", "attempt": 1})

    def restarted(*args, **kwargs):
        jobs[0].run.write_status({"status": "running", "pid": 1, "host": "h", "attempt": 2})
        return real(*args, **kwargs)

    monkeypatch.setattr(runner, "write_results", restarted)
    table = runner.run_jobs(study, jobs, ENGINE, tmp_path / "runs", stream=io.StringIO())
    assert len(table) == 2


def test_a_retry_of_a_run_failed_only_by_a_tightened_limit_runs_it(write_study, tmp_path):
    """The batch wanted the run by its status judged against the limits now (failed), but the worker
    re-read the folder's raw one (done) and ran nothing, reporting it done."""
    study = load_study(write_study(seeds="[1]"))
    job, = runner.plan(study, ENGINE, tmp_path / "runs")
    job.prepare(ENGINE)
    job.run.write_status({"status": "done", "reason": "", "wall_time_s": 1.0, "attempt": 1,
                          "responses": {"repose_angle_deg": 30.0, "lost_fraction": 0.5}})
    assert job.status()["status"] == "failed"
    seen = driver.execute(job.run, ENGINE, retry_failed=True, status=job.status)
    assert seen["attempt"] == 2  # the engine ran (here /bin/true, which leaves no dump: a failure)


def test_a_look_at_the_holder_does_not_make_a_claim_fail(tmp_path):
    """`holder()` takes the lock for a moment; a claim in that moment read the free folder as held
    (269 of 5951 claims beside a process calling holder() in a loop) and a Slurm submission left the
    run out. A claim now tries a few times."""
    run = RunDir(tmp_path / "r")
    run.path.mkdir()
    with run.claim({"pid": 1}):
        pass
    ctx = multiprocessing.get_context("fork")
    stop = ctx.Event()
    looker = ctx.Process(target=_look, args=(str(run.path), stop))
    looker.start()
    held = 0
    try:
        for _ in range(2000):
            try:
                with run.claim({"pid": 2}):
                    pass
            except Held:
                held += 1
    finally:
        stop.set()
        looker.join(30)
    assert held == 0


def _look(path: str, stop) -> None:
    while not stop.is_set():
        RunDir(path).holder()


def test_default_runs_folder_belongs_to_the_study_project(tmp_path):
    project = tmp_path / "project"
    (project / "studies" / "sub").mkdir(parents=True)
    (project / "pyproject.toml").write_text("")
    assert runner.default_runs_dir(project / "studies" / "sub" / "s.toml") == project / "runs"
    lone = tmp_path / "lone"
    lone.mkdir()
    assert runner.default_runs_dir(lone / "s.toml").parent in (lone, tmp_path, *tmp_path.parents)


def test_results_file_problems_are_named(tmp_path):
    base = tmp_path / "study"
    base.mkdir()
    with pytest.raises(DemcalError, match="not found"):
        runner.read_results(base)
    for text, message in [
        ("run_id,status,point_index,replicate,seed\nabc,done,0,1,", "truncated"),
        ("run_id,status,point_index,replicate,seed\n", "lists no runs"),
        ("run_id,point_index,replicate,seed\nabc,0,1,1\n", "no column 'status'"),
        ("run_id,status,point_index,replicate,seed\nabc,weird,0,1,1\n", "line 2: status 'weird'"),
    ]:
        (base / "results.csv").write_text(text)
        with pytest.raises(DemcalError, match=message):
            runner.read_results(base)
    # A finished run's response that is no number: report had stopped on it and compare left the run out.
    head = "run_id,status,point_index,replicate,seed,repose_angle_deg\n"
    (base / "results.csv").write_text(head + "a,done,0,1,1,20.5\nb,done,0,2,2,abc\nc,failed,0,3,3,\n")
    with pytest.raises(DemcalError, match=r"line 3: repose_angle_deg 'abc' is not a number; run `demcal status"):
        runner.read_results(base, ["repose_angle_deg"])
    # An empty value (an angle the heap could not hold) is no damage.
    (base / "results.csv").write_text(head + "a,done,0,1,1,20.5\nb,done,0,2,2,\n")
    assert runner.read_results(base, ["repose_angle_deg"])["repose_angle_deg"].isna().sum() == 1


def test_status_json_is_written_whole(tmp_path):
    run = RunDir(tmp_path / "r")
    run.path.mkdir()
    run.write_status({"status": "done", "responses": {"a": 1.0}})
    assert json.loads((run.path / "status.json").read_text())["responses"] == {"a": 1.0}
    assert [p.name for p in run.path.iterdir()] == ["status.json"]


def test_an_engine_started_but_not_yet_recorded_is_stopped_by_the_next_claim(tmp_path):
    # demcal killed between starting an engine and writing its pid into status.json leaves an engine
    # that no record names; the next executor to claim the folder finds it by its working directory and
    # the engine's arguments, and stops it before running the deck again (two engines in one folder
    # would finish the run twice). A process there that is not the engine is left alone.
    import subprocess
    import time
    from types import SimpleNamespace

    command = ["liggghts", "-in", "in.deck", "-log", "log.liggghts"]
    (tmp_path / "stdout.txt").write_text("")  # opened by the executor just before it started the engine
    # A fake engine that starts no child: a shell would fork its sleep, and the fork wears the shell's
    # command line until it execs, so for a moment two processes match.
    orphan = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)", *command[1:]], cwd=tmp_path,
                              start_new_session=True)
    bystander = subprocess.Popen(["sleep", "60"], cwd=tmp_path)
    try:
        deadline = time.time() + 10
        while not driver._engines_in(tmp_path, command[-4:]) and time.time() < deadline:
            time.sleep(0.05)
        assert driver._engines_in(tmp_path, command[-4:]) == [orphan.pid]
        driver.stop_stale(SimpleNamespace(path=tmp_path), {}, command)
        assert orphan.wait(timeout=10) == -9
        assert bystander.poll() is None
    finally:
        for p in (orphan, bystander):
            p.kill()
            p.wait()


def test_the_eta_counts_down_between_finished_runs(monkeypatch):
    # Recomputed from the pace at every tick, it had grown by the seconds waited (42, 48, 54 ... s).
    import io

    from demcal.execution import runner as runner_mod

    clock = [1000.0]
    monkeypatch.setattr(runner_mod.time, "time", lambda: clock[0])
    out = io.StringIO()
    bar = runner_mod.Progress(total=4, done=0, failed=0, stream=out)
    clock[0] += 20.0
    bar.update("done")  # 20 s a run, 3 left: 60 s
    etas = []
    for _ in range(3):
        clock[0] += 6.0
        bar.update(label="running")
        etas.append(out.getvalue().splitlines()[-1].split("ETA ")[1].split(" s")[0])
    assert etas == ["54", "48", "42"]
    clock[0] += 100.0
    bar.update(label="running")
    assert "ETA 0 s" in out.getvalue().splitlines()[-1]  # overdue: not negative


def test_a_log_that_cannot_be_read_gives_an_empty_tail_not_an_error(tmp_path):
    # A failure's record (here: a Slurm task's, settled by the collector) never waits on its log.
    from demcal.execution.driver import log_tail

    assert log_tail(tmp_path) == "" and log_tail(tmp_path / "missing.txt") == ""
    (tmp_path / "log.txt").write_text("".join(f"line {i}\n" for i in range(50)))
    assert log_tail(tmp_path / "log.txt", lines=2) == "line 48\nline 49"


def test_a_runs_folder_that_does_not_exist_is_named_as_such(tmp_path):
    # A mistyped --runs-dir had been told to run the whole study.
    with pytest.raises(DemcalError, match=r"the runs folder .*never does not exist \(a --runs-dir mistyped\?\)"):
        runner.read_results(tmp_path / "never" / "study")
    (tmp_path / "there" / "study").mkdir(parents=True)
    with pytest.raises(DemcalError, match=r"not found: run `demcal run STUDY --runs-dir .*there` first"):
        runner.read_results(tmp_path / "there" / "study")
