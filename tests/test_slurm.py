"""The Slurm client: resources and batch script (pure), squeue/sacct parsing (recorded output), and
real job arrays on a single-node test cluster (marked `slurm`; `make test-slurm`)."""

from __future__ import annotations

import argparse
import io
import json
import os
import shutil
import stat
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace

import pytest
from tests.conftest import small_study_text

from demcal.cli import main, options
from demcal.errors import DemcalError
from demcal.execution import slurm
from demcal.execution.rundir import RunDir
from demcal.execution.slurm import ClusterResources, TaskState
from demcal.experiments import load_study

ROOT = Path(__file__).resolve().parents[1]
DATA = Path(__file__).resolve().parent / "data"
SCRIPT = ROOT / "scripts" / "slurm-cluster.sh"
WHERE = "x.toml [cluster]"


# --- resources ---------------------------------------------------------------------------------

def test_defaults_leave_everything_to_the_cluster():
    r = ClusterResources.from_section({}, WHERE)
    assert r == ClusterResources()
    assert r.sbatch_options() == ["--nodes=1", "--ntasks=1", "--cpus-per-task=1"]


def test_a_full_section():
    r = ClusterResources.from_section({
        "partition": "short,long", "account": "agri-dem", "time_limit": "01:30:00", "cpus_per_run": 4,
        "mpi_ranks": 2, "memory": "4G", "throttle": 10, "extra_sbatch": ["--qos=short", "--exclusive"],
        "preamble": "module load openmpi\nsource ~/venv/bin/activate\n", "launcher": "srun"}, WHERE)
    assert r.time_limit_s == 5400 and r.cpus_per_rank == 2 and r.throttle == 10
    assert r.preamble == "module load openmpi\nsource ~/venv/bin/activate"
    assert r.sbatch_options() == ["--nodes=1", "--ntasks=2", "--cpus-per-task=2", "--partition=short,long",
                                  "--account=agri-dem", "--time=01:30:00", "--mem=4G", "--qos=short",
                                  "--exclusive"]


@pytest.mark.parametrize(("value", "seconds"), [
    (90, 5400), ("90", 5400), ("01:00:00", 3600), ("0:05:30", 330), ("2-00:00:00", 172800), ("", 0),
    ("36:00:00", 129600)])
def test_time_limits(value, seconds):
    assert ClusterResources.from_section({"time_limit": value}, WHERE).time_limit_s == seconds


def test_time_limit_format():
    assert slurm.format_time_limit(3600) == "01:00:00"
    assert slurm.format_time_limit(129600) == "1-12:00:00"


@pytest.mark.parametrize(("raw", "message"), [
    ({"partition": "debug\necho owned"}, "partition: must be a single line"),
    ({"partition": "debug; rm -rf /"}, "partition: a partition name"),
    ({"partition": 3}, "partition: must be a string"),
    ({"account": "a b"}, "account: an account name"),
    ({"time_limit": "1:30"}, "minutes:seconds"),
    ({"time_limit": "00:61:00"}, "below 60"),
    ({"time_limit": 0}, "at least 1 minute"),
    ({"time_limit": "00:00:00"}, "longer than zero"),
    ({"time_limit": True}, "time_limit: give minutes"),
    ({"time_limit": "one hour"}, "HH:MM:SS"),
    ({"memory": "4GB"}, "memory: a size such as"),
    ({"memory": "-1"}, "memory: a size such as"),
    ({"cpus_per_run": 3, "mpi_ranks": 2}, "cpus_per_run: must be a multiple of mpi_ranks = 2"),
    ({"mpi_ranks": 0}, "mpi_ranks: must be >= 1"),
    ({"throttle": -1}, "throttle: must be >= 0"),
    ({"throttle": 1.5}, "throttle: must be a whole number"),
    ({"extra_sbatch": "--qos=short"}, "extra_sbatch: must be a list of strings"),
    ({"extra_sbatch": ["-q short"]}, "extra_sbatch item 1: a long sbatch option"),
    ({"extra_sbatch": ["--qos=short\nrm -rf ~"]}, "extra_sbatch item 1: must be a single line"),
    ({"extra_sbatch": ["--array=0-99"]}, "'--array=0-99' is not allowed: demcal submits the runs as one array"),
    ({"extra_sbatch": ["--time=10"]}, "not allowed: use the key time_limit"),
    ({"preamble": "module load x\n#SBATCH --mem=1G"}, "put sbatch options in extra_sbatch"),
    ({"preamble": "echo \x1b[2J"}, "control characters are not allowed"),
    ({"launcher": "mpiexec"}, "launcher: must be one of mpirun, srun"),
    ({"partitions": "debug"}, "unknown key 'partitions'"),
])
def test_bad_values_name_file_section_and_key(raw, message):
    with pytest.raises(DemcalError, match=r"x\.toml \[cluster\]") as err:
        ClusterResources.from_section(raw, WHERE)
    assert message in str(err.value)


def test_command_line_overrides():
    parser = argparse.ArgumentParser()
    options.cluster_arguments(parser)
    args = parser.parse_args(["--time-limit", "30", "--partition", "long", "--sbatch=--exclusive",
                              "--throttle", "4"])
    base = ClusterResources.from_section({"partition": "short", "memory": "2G", "extra_sbatch": ["--qos=a"]},
                                         WHERE)
    r = base.with_overrides(options.cluster_overrides(args))
    assert (r.partition, r.time_limit_s, r.memory, r.throttle) == ("long", 1800, "2G", 4)
    assert r.extra_sbatch == ("--qos=a", "--exclusive")
    with pytest.raises(DemcalError, match="command line --time-limit: give minutes"):
        base.with_overrides({"time_limit": "soon"})
    with pytest.raises(DemcalError, match="command line --throttle: must be a whole number"):
        base.with_overrides({"throttle": "x"})
    with pytest.raises(DemcalError, match="unknown cluster setting 'queue'"):
        base.with_overrides({"queue": "x"})


def test_slurm_options_without_the_slurm_backend_are_refused_and_mpi_ranks_sets_the_runs_mpi(write_study, tmp_path,
                                                                                              capsys):
    # Forgetting --backend slurm had run the whole study on this machine, the options unread.
    study = write_study()
    code = main(["run", str(study), "--runs-dir", str(tmp_path / "runs"), "--no-wait", "--partition", "short"])
    err = capsys.readouterr().err
    assert code == 2 and "--no-wait, --partition are Slurm options: add --backend slurm" in err
    assert not (tmp_path / "runs").exists()
    # --poll-interval too had been taken without a word; a negative one stopped a Slurm batch in sleep().
    code = main(["run", str(study), "--runs-dir", str(tmp_path / "runs"), "--poll-interval", "5"])
    assert code == 2 and "--poll-interval is a Slurm option" in capsys.readouterr().err
    # A 0 is given too (it had passed, as 0 == False).
    code = main(["run", str(study), "--runs-dir", str(tmp_path / "runs"), "--poll-interval", "0"])
    assert code == 2 and "--poll-interval is a Slurm option" in capsys.readouterr().err
    code = main(["run", str(study), "--runs-dir", str(tmp_path / "runs"), "--backend", "slurm", "--poll-interval",
                 "-1"])
    assert code == 2 and "--poll-interval must be above 0 s (got -1)" in capsys.readouterr().err
    assert not (tmp_path / "runs").exists()
    parser = argparse.ArgumentParser()
    options.engine_arguments(parser)
    options.cluster_arguments(parser)
    loaded = load_study(study)
    assert options.mpi_ranks(parser.parse_args(["--mpi-ranks", "2"]), loaded) == 2  # was: refused as 1 != 2
    assert options.mpi_ranks(parser.parse_args(["--mpi", "3", "--mpi-ranks", "2"]), loaded) == 3
    assert options.mpi_ranks(parser.parse_args([]), loaded) == loaded.cluster.mpi_ranks


# --- the batch script --------------------------------------------------------------------------

def _script(tmp_path: Path, runs: list[Path], resources: ClusterResources | None = None,
            command: list[str] | None = None) -> tuple[Path, Path]:
    return slurm.write_array(tmp_path / "slurm", resources or ClusterResources(), runs,
                             command or [sys.executable, "-m", "demcal.cli"], job_name="demcal-t", stamp="a")


def test_script_text(tmp_path):
    r = ClusterResources.from_section({"time_limit": 60, "memory": "1000", "extra_sbatch": ["--qos=x"],
                                       "preamble": "module load liggghts"}, WHERE)
    script, listing = _script(tmp_path, [tmp_path / "r1", tmp_path / "r2"], r)
    text = script.read_text()
    logs = tmp_path / "slurm"
    assert text.startswith("#!/bin/bash\n#SBATCH --job-name=demcal-t\n")
    for line in (f"#SBATCH --output={logs}/%A_%a.out", f"#SBATCH --chdir={logs}", "#SBATCH --time=01:00:00",
                 "#SBATCH --mem=1000", "#SBATCH --qos=x", "#SBATCH --ntasks=1", "module load liggghts",
                 'export DEMCAL_JOB_ID="${SLURM_ARRAY_JOB_ID}_${SLURM_ARRAY_TASK_ID}"',
                 f'exec {sys.executable} -m demcal.cli execute --wait-claim 300 "$run_dir"'):
        assert line in text.splitlines(), line
    # Every directive comes before the first command (sbatch stops reading them there).
    lines = text.splitlines()
    first_command = next(i for i, line in enumerate(lines) if line and not line.startswith("#"))
    assert all(i < first_command for i, line in enumerate(lines) if line.startswith("#SBATCH"))
    assert listing.read_text() == f"{tmp_path / 'r1'}\n{tmp_path / 'r2'}\n"
    assert slurm.read_task_list(listing) == [tmp_path / "r1", tmp_path / "r2"]
    assert slurm.task_log(logs, "12", 1) == logs / "12_1.out"
    # A second array never overwrites the list of the first (which may still be queued).
    again, _ = slurm.write_array(logs, ClusterResources(), [tmp_path / "r3"], ["demcal"])
    third, listing3 = slurm.write_array(logs, ClusterResources(), [tmp_path / "r4"], ["demcal"])
    assert len({script, again, third}) == 3 and listing.read_text().startswith(str(tmp_path / "r1"))
    assert listing3.read_text() == f"{tmp_path / 'r4'}\n"
    with pytest.raises(DemcalError, match="another array's list"):
        _script(tmp_path, [tmp_path / "r5"])


def test_script_runs_the_folder_of_its_task(tmp_path):
    """Run the generated script with bash as Slurm would for task 1: it must pick line 2 and export
    the job id; a task without a line fails with a clear message."""
    runs = [tmp_path / "run a", tmp_path / "run b"]
    for r in runs:
        r.mkdir()
    probe = [sys.executable, "-c", "import os, sys; print('PROBE', os.environ['DEMCAL_JOB_ID'], sys.argv[1:])"]
    script, _ = _script(tmp_path, runs, command=probe)
    env = {**os.environ, "SLURM_ARRAY_JOB_ID": "41", "SLURM_ARRAY_TASK_ID": "1"}
    out = subprocess.run(["bash", str(script)], env=env, capture_output=True, text=True, check=True).stdout
    assert f"PROBE 41_1 ['execute', '--wait-claim', '300', '{runs[1]}']" in out
    env["SLURM_ARRAY_TASK_ID"] = "2"
    proc = subprocess.run(["bash", str(script)], env=env, capture_output=True, text=True)
    assert proc.returncode == 2 and "no run folder on line 3" in proc.stderr


def test_script_refuses_unsafe_paths(tmp_path):
    with pytest.raises(DemcalError, match="absolute path"):
        slurm.array_script(ClusterResources(), Path("rel/list"), 1, ["demcal"])
    with pytest.raises(DemcalError, match="must not contain spaces"):
        slurm.array_script(ClusterResources(), tmp_path / "my logs" / "list", 1, ["demcal"])
    with pytest.raises(DemcalError, match="control characters"):
        slurm.write_task_list(tmp_path / "l", [tmp_path / "a\nb"])
    with pytest.raises(DemcalError, match="at least one run"):
        slurm.array_script(ClusterResources(), tmp_path / "list", 0, ["demcal"])


# --- squeue / sacct output ---------------------------------------------------------------------

def test_squeue_json_of_slurm_22_05():
    """Recorded `squeue --json -t all -j 3` of an array 0-5%2 (Slurm 22.05 lists every job anyway)."""
    states = slurm.parse_squeue_json((DATA / "squeue-22.05-array.json").read_text(), "3")
    assert sorted(states) == [0, 1, 2, 3, 4, 5]
    assert states[0].ok and states[0].finished and states[0].host == "localhost"
    assert (states[1].state, states[1].exit_code, states[1].signal) == ("FAILED", 3, None)
    assert (states[2].state, states[2].signal, states[2].reason) == ("FAILED", 9, "JobLaunchFailure")
    assert states[3].state == "RUNNING" and states[3].alive and states[3].end_time is None
    assert [states[t].state for t in (4, 5)] == ["PENDING", "PENDING"]
    assert states[4].reason == "Resources" and states[4].start_time is None
    assert states[5].job_id == "3_5"
    # The plain job 2 (no array) is task 0 of job 2, with its 1-minute limit.
    plain = slurm.parse_squeue_json((DATA / "squeue-22.05-array.json").read_text(), "2")
    assert list(plain) == [0] and plain[0].time_limit_s == 60
    assert slurm.parse_squeue_json((DATA / "squeue-22.05-array.json").read_text(), "99") == {}


def test_squeue_json_of_newer_apis():
    """Slurm 23.02+ reports states as lists and numbers as {set, infinite, number} objects."""
    text = json.dumps({"jobs": [
        {"job_id": 8, "array_job_id": {"set": True, "number": 7}, "array_task_id": {"set": True, "number": 1},
         "job_state": ["TIMEOUT"], "state_reason": "TimeLimit",
         "exit_code": {"status": ["SIGNALED"], "return_code": {"set": True, "number": 0},
                       "signal": {"id": {"set": True, "number": 15}, "name": "TERM"}},
         "time_limit": {"set": True, "infinite": False, "number": 30}, "batch_host": "n1",
         "start_time": {"set": True, "number": 100}, "end_time": {"set": True, "number": 1900}},
        {"job_id": 7, "array_job_id": {"set": True, "number": 7}, "array_task_id": {"set": False, "number": 0},
         "array_task_string": "2-3", "job_state": ["PENDING"], "state_reason": "Priority",
         "exit_code": {"status": ["PENDING"], "return_code": {"set": False, "number": 0}},
         "time_limit": {"set": True, "infinite": True, "number": 0}}]})
    states = slurm.parse_squeue_json(text, "7")
    assert sorted(states) == [1, 2, 3]
    assert (states[1].state, states[1].signal, states[1].time_limit_s) == ("TIMEOUT", 15, 1800)
    assert slurm.failure_reason(states[1]) == "Slurm: the task hit its time limit (00:30:00)"
    assert states[2].state == "PENDING" and states[2].time_limit_s is None
    # A task being cleaned up carries the COMPLETING flag after its base state: it is still alive.
    cleaning = json.dumps({"jobs": [{"job_id": 9, "array_job_id": 7, "array_task_id": 4,
                                     "job_state": ["COMPLETED", "COMPLETING"]}]})
    assert slurm.parse_squeue_json(cleaning, "7")[4].alive


def test_sacct_lines():
    text = ("5_0|COMPLETED|0:0|01:00:00|n1\n5_1|TIMEOUT|0:15|01:00:00|n2\n5_2|CANCELLED by 1000|0:15|01:00:00|n1\n"
            "5_3|OUT_OF_MEMORY|0:125|01:00:00|n1\n5_[4-6%2]|PENDING|0:0|UNLIMITED|None assigned\n6_0|FAILED|1:0||n\n")
    states = slurm.parse_sacct(text, "5")
    assert sorted(states) == [0, 1, 2, 3, 4, 5, 6]
    assert states[1].state == "TIMEOUT" and states[1].time_limit_s == 3600 and states[1].host == "n2"
    assert states[2].state == "CANCELLED" and states[3].state == "OUT_OF_MEMORY"
    assert states[5].state == "PENDING" and states[5].host == "" and states[5].time_limit_s is None


@pytest.mark.parametrize(("text", "tasks"), [
    ("4-5%2", [4, 5]), ("0", [0]), ("[1-3]", [1, 2, 3]), ("0,3,7-11:2", [0, 3, 7, 9, 11])])
def test_array_ranges(text, tasks):
    assert slurm.expand_array_range(text) == tasks


def test_wait_status():
    assert slurm.decode_wait_status(768) == (3, None)
    assert slurm.decode_wait_status(9) == (None, 9)
    assert slurm.decode_wait_status(0) == (0, None)


@pytest.mark.parametrize(("state", "reason"), [
    (TaskState(0, "TIMEOUT", signal=15, time_limit_s=3600), "Slurm: the task hit its time limit (01:00:00)"),
    (TaskState(0, "NODE_FAIL", host="n7"), "Slurm: the node failed while the task ran (n7)"),
    (TaskState(0, "PREEMPTED"), "Slurm: the task was preempted (stopped to make room for a higher-priority job)"),
    (TaskState(0, "OUT_OF_MEMORY"), "Slurm: the task ran out of memory (it exceeded its memory limit)"),
    (TaskState(0, "CANCELLED", signal=15), "Slurm: the task was cancelled (scancel or an administrator)"),
    (TaskState(0, "FAILED", exit_code=3, reason="NonZeroExitCode"), "Slurm: the task exited with code 3"),
    (TaskState(0, "FAILED", signal=9, reason="JobLaunchFailure"),
     "Slurm: the task was killed by signal 9 (SIGKILL); Slurm's reason: JobLaunchFailure"),
    (TaskState(0, "BOOT_FAIL"), "Slurm: the node failed to boot for the task"),
    (TaskState(0, "REVOKED"), "Slurm: the task ended in state REVOKED"),
    (TaskState(0, "COMPLETED", exit_code=0), ""),
    (TaskState(0, "RUNNING"), ""),
    (TaskState(0, "PENDING", reason="Resources"), ""),
])
def test_failure_reasons(state, reason):
    assert slurm.failure_reason(state) == reason


def test_summary():
    states = {0: TaskState(0, "RUNNING"), 1: TaskState(1, "PENDING"), 2: TaskState(2, "PENDING")}
    assert slurm.summary(states, 4) == "2 PENDING, 1 RUNNING, 1 not in the queue"


# --- the edge, with Slurm's commands replaced ---------------------------------------------------

class FakeSlurm:
    """Stands in for slurm._run: records every command and answers from a script of replies."""

    def __init__(self, replies):
        self.replies, self.calls = replies, []

    def __call__(self, cmd, timeout=slurm.COMMAND_TIMEOUT_S):
        self.calls.append(list(cmd))
        code, out, err = self.replies(cmd) if callable(self.replies) else self.replies.pop(0)
        return subprocess.CompletedProcess(cmd, code, out, err)


def test_submit_and_its_errors(monkeypatch, tmp_path):
    fake = FakeSlurm([(0, "123;cluster1\n", ""), (1, "", "sbatch: error: invalid partition specified: nope\n"),
                      (0, "Submitted batch job 5\n", "")])
    monkeypatch.setattr(slurm, "_run", fake)
    script = tmp_path / "a.sbatch"
    assert slurm.submit(script, 3, throttle=2) == "123"
    assert fake.calls[0] == ["sbatch", "--parsable", "--array=0-2%2", str(script.resolve())]
    with pytest.raises(DemcalError, match="invalid partition specified: nope"):
        slurm.submit(script, 1)
    # sbatch's lines (its retries, then its errors) make one line of the message, not a literal "\n".
    monkeypatch.setattr(slurm, "_run", FakeSlurm([(1, "", "sbatch: error: retrying in 1sec\n"
                                                          "sbatch: error: ClusterName needs to be specified\n")]))
    with pytest.raises(DemcalError, match="retrying in 1sec; sbatch: error: ClusterName needs") as err:
        slurm.submit(script, 1)
    assert "\n" not in str(err.value)
    monkeypatch.setattr(slurm, "_run", FakeSlurm([(0, "Submitted batch job 5\n", "")]))
    with pytest.raises(DemcalError, match="printed no job id"):
        slurm.submit(script, 1)


def test_one_squeue_call_per_poll_and_sacct_only_for_gone_jobs(monkeypatch):
    recorded = (DATA / "squeue-22.05-array.json").read_text()
    finished = json.dumps({"jobs": [{"job_id": 4, "array_job_id": 3, "array_task_id": t, "job_state": "COMPLETED",
                                     "exit_code": 0, "state_reason": "None"} for t in range(6)]})
    answers = iter([recorded, recorded, finished])
    fake = FakeSlurm(lambda cmd: (0, next(answers), "") if cmd[0] == "squeue" else (1, "", "?"))
    monkeypatch.setattr(slurm, "_run", fake)
    sleeps = []
    polled = []
    states = slurm.wait_array("3", 6, interval=7, on_poll=polled.append, sleep=sleeps.append)
    assert all(s.ok for s in states.values()) and len(polled) == 3 and sleeps == [7, 7]
    assert [c[0] for c in fake.calls] == ["squeue"] * 3
    assert fake.calls[0] == ["squeue", "--json", "-t", "all", "-j", "3"]

    # Gone from the queue: one sacct call; without accounting the tasks are just missing.
    fake = FakeSlurm(lambda cmd: (0, '{"jobs": []}', "") if cmd[0] == "squeue"
                     else (1, "", "Slurm accounting storage is disabled\n"))
    monkeypatch.setattr(slurm, "_run", fake)
    monkeypatch.setattr(slurm, "_NO_ACCOUNTING", set())
    assert slurm.poll("77", 2) == {}
    assert slurm.poll("77", 2) == {}
    assert [c[0] for c in fake.calls] == ["squeue", "sacct", "squeue"]  # sacct asked once
    monkeypatch.setattr(slurm, "_NO_ACCOUNTING", set())
    fake = FakeSlurm(lambda cmd: (0, '{"jobs": []}', "") if cmd[0] == "squeue"
                     else (0, "77_0|TIMEOUT|0:15|00:10:00|n1\n77_1|COMPLETED|0:0|00:10:00|n1\n", ""))
    monkeypatch.setattr(slurm, "_run", fake)
    states = slurm.poll("77", 2)
    assert states[0].state == "TIMEOUT" and states[0].source == "sacct" and states[1].ok


# What squeue 22.05 prints, with exit code 0, when SLURM_CONF names a port nobody listens on.
UNREACHABLE_JSON = json.dumps({"errors": [{"description": "Failed while looking for jobs", "error_number": -1,
                                           "error": "Unspecified error", "source": "slurm_load_jobs"}],
                               "jobs": []})


def test_a_queue_slurm_cannot_read_is_unknown_not_empty(monkeypatch):
    # Read as an empty queue, a running task had been settled as failed ("left the queue without a result").
    fake = FakeSlurm(lambda cmd: (0, UNREACHABLE_JSON, "") if cmd[0] == "squeue" else (0, "", ""))
    monkeypatch.setattr(slurm, "_run", fake)
    with pytest.raises(slurm.Unreachable, match=r"Failed while looking for jobs \(slurm_load_jobs\).*reachable"):
        slurm.poll("17", 1)
    assert [c[0] for c in fake.calls] == ["squeue"]  # and no sacct: nothing is concluded
    with pytest.raises(slurm.Unreachable):
        slurm.queue_states({"r": {"status": "running", "job_id": "17_0"}})
    # Never answered (a wrong SLURM_CONF): said at once, not waited out.
    with pytest.raises(slurm.Unreachable):
        next(slurm.poll_rounds(lambda: [("17", 1)], 5, patience=600, sleep=lambda s: None))


def test_a_watching_client_rides_out_a_controller_that_stops_answering_for_a_while(monkeypatch):
    running = json.dumps({"jobs": [{"job_id": 18, "array_job_id": 17, "array_task_id": 0, "job_state": "RUNNING",
                                    "exit_code": 0, "state_reason": "None"}]})
    done = running.replace("RUNNING", "COMPLETED")
    answers = iter([running, UNREACHABLE_JSON, UNREACHABLE_JSON, done])
    monkeypatch.setattr(slurm, "_run", FakeSlurm(lambda cmd: (0, next(answers), "")))
    notes, seen = [], []
    for states in slurm.poll_rounds(lambda: [("17", 1)], 5, patience=600, sleep=lambda s: None,
                                    note=notes.append):
        seen.append(states["17"][0].state)
        if states["17"][0].finished:
            break
    assert seen == ["RUNNING", "COMPLETED"] and len(notes) == 2 and "trying again in 5 s" in notes[0]
    # Past its patience it gives up, and says why.
    answers = iter([running, UNREACHABLE_JSON])
    monkeypatch.setattr(slurm, "_run", FakeSlurm(lambda cmd: (0, next(answers), "")))
    gen = slurm.poll_rounds(lambda: [("17", 1)], 5, patience=0, sleep=lambda s: None)
    next(gen)
    with pytest.raises(slurm.Unreachable, match="Failed while looking for jobs"):
        next(gen)


def test_slurm_errors_carry_stderr(monkeypatch):
    monkeypatch.setattr(slurm, "_run", FakeSlurm([(1, "", "squeue: error: Unable to contact slurm controller\n"),
                                                  (1, "", "scancel: error: Kill job error on job id 9: "
                                                          "Access/permission denied\n"),
                                                  (1, "", "scancel: error: Invalid job id specified\n")]))
    with pytest.raises(DemcalError, match="Unable to contact slurm controller"):
        slurm.poll("9")
    with pytest.raises(DemcalError, match="Access/permission denied"):
        slurm.cancel("9")
    slurm.cancel("9")  # an array that has left the queue needs no cancelling
    with pytest.raises(DemcalError, match="not a Slurm job id"):
        slurm.poll("9; rm")


def test_missing_commands_are_named(monkeypatch):
    monkeypatch.setenv("PATH", "/nonexistent")
    with pytest.raises(DemcalError, match="squeue not found"):
        slurm.poll("1")


# --- a real cluster ----------------------------------------------------------------------------

def _probe_array(tmp_path: Path, bodies: list[str], resources: ClusterResources | None = None) -> Path:
    """A batch script whose task i runs bodies[i] (shell), with the resources' directives."""
    folder = tmp_path / "slurm"
    folder.mkdir(exist_ok=True)
    cases = "\n".join(f"  {i}) {body} ;;" for i, body in enumerate(bodies))
    directives = "\n".join(f"#SBATCH {o}" for o in [f"--output={folder}/%A_%a.out",
                                                     *(resources or ClusterResources()).sbatch_options()])
    script = folder / "probe.sbatch"
    script.write_text(f"#!/bin/bash\n{directives}\ncase $SLURM_ARRAY_TASK_ID in\n{cases}\nesac\n")
    return script


def _wait_until(job: str, n: int, predicate, timeout: float = 60.0) -> dict[int, TaskState]:
    end = time.monotonic() + timeout
    while True:
        states = slurm.poll(job, n)
        if predicate(states):
            return states
        assert time.monotonic() < end, slurm.summary(states, n)
        time.sleep(0.2)


@pytest.mark.slurm
def test_real_array_states_exit_codes_and_first_task_latency(cluster, tmp_path):
    script = _probe_array(tmp_path, ["true", "exit 3", "kill -9 $$", "sleep 1"])
    submitted = time.monotonic()
    job = slurm.submit(script, 4)
    first = _wait_until(job, 4, lambda s: any(st.state != "PENDING" for st in s.values()))
    latency = time.monotonic() - submitted
    assert sorted(first) == [0, 1, 2, 3]
    states = slurm.wait_array(job, 4, interval=0.5, timeout=90)
    print(f"\nfirst task of an array left PENDING {latency:.2f} s after sbatch; "
          f"all 4 finished {time.monotonic() - submitted:.2f} s after it")
    assert states[0].ok and states[3].ok
    assert (states[1].state, states[1].exit_code) == ("FAILED", 3)
    assert slurm.failure_reason(states[1]) == "Slurm: the task exited with code 3"
    assert (states[2].state, states[2].signal) == ("FAILED", 9)
    assert slurm.failure_reason(states[2]).startswith("Slurm: the task was killed by signal 9 (SIGKILL)")
    assert all(s.job_id == f"{job}_{t}" and s.host == "localhost" for t, s in states.items())


@pytest.mark.slurm
def test_real_throttle_and_cancel(cluster, tmp_path):
    script = _probe_array(tmp_path, ["sleep 300"] * 3)
    job = slurm.submit(script, 3, throttle=1)
    states = _wait_until(job, 3, lambda s: sum(st.state == "RUNNING" for st in s.values()) == 1)
    pending = [t for t, st in states.items() if st.state == "PENDING"]
    assert len(pending) == 2 and all(states[t].reason == "JobArrayTaskLimit" for t in pending)
    slurm.cancel(job)
    states = _wait_until(job, 3, lambda s: len(s) == 3 and all(st.finished for st in s.values()), timeout=30)
    assert {st.state for st in states.values()} == {"CANCELLED"}
    assert all(slurm.failure_reason(st).startswith("Slurm: the task was cancelled") for st in states.values())
    slurm.cancel(job)  # again: nothing left to cancel, no error


@pytest.mark.slurm
def test_real_time_limit_kill(cluster, tmp_path):
    """Slurm's own time-limit enforcement, without waiting a minute: the running task's limit is
    lowered below its elapsed time (Slurm counts limits in whole minutes). slurmctld checks limits
    every 30 s, so the TIMEOUT comes 0-30 s later (60-90 s after the start for a 1-minute limit)."""
    r = ClusterResources.from_section({"time_limit": 5}, WHERE)
    job = slurm.submit(_probe_array(tmp_path, ["sleep 300"], r), 1)
    states = _wait_until(job, 1, lambda s: s[0].state == "RUNNING")
    assert states[0].time_limit_s == 300
    lowered = time.monotonic()
    subprocess.run(["scontrol", "update", f"JobId={job}_0", "TimeLimit=0"], check=True, capture_output=True)
    states = _wait_until(job, 1, lambda s: s[0].finished, timeout=45)
    print(f"\nTIMEOUT {time.monotonic() - lowered:.2f} s after the limit was lowered")
    st = states[0]
    assert (st.state, st.reason, st.signal) == ("TIMEOUT", "TimeLimit", 15)
    assert slurm.failure_reason(st) == "Slurm: the task hit its time limit (00:00:00)"
    log = (tmp_path / "slurm" / f"{job}_0.out").read_text()
    assert "DUE TO TIME LIMIT" in log


@pytest.mark.slurm
def test_real_submit_error_names_the_problem(cluster, tmp_path):
    r = ClusterResources.from_section({"partition": "nosuchpartition"}, WHERE)
    with pytest.raises(DemcalError, match=r"(?i)invalid partition"):
        slurm.submit(_probe_array(tmp_path, ["true"], r), 1)


@pytest.mark.slurm
@pytest.mark.engine
def test_real_engine_run_through_the_array_matches_a_local_run(cluster, engine, tmp_path, write_study):
    """One prepared run folder executed by the array script on the cluster, and an identical copy
    executed by `demcal execute` here: same status, same responses, byte-identical final dump."""
    # 80 segments with a stiff rolling friction: a heap whose flank the measurement can fit.
    text = small_study_text(name="slurm-heap", segments=80, diameter=0.045, height=0.12)
    study = write_study(text.replace("rolling_friction = 0.079", "rolling_friction = 0.3").replace(
        "lift_speed = 0.1", "lift_speed = 0.05"))
    runs = tmp_path / "runs"
    assert main(["run", str(study), "--dry-run", "--runs-dir", str(runs)]) == 0
    (run,) = [p for p in (runs / "slurm-heap").iterdir() if (p / "params.json").is_file()]
    local = tmp_path / "local" / run.name
    shutil.copytree(run, local)
    script, _ = slurm.write_array(runs / "slurm-heap" / "slurm", ClusterResources(), [run], job_name="demcal-heap")
    job = slurm.submit(script, 1)
    local_proc = subprocess.Popen([sys.executable, "-m", "demcal.cli", "execute", str(local)],
                                  stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    states = slurm.wait_array(job, 1, interval=0.5, timeout=240)
    assert local_proc.wait(timeout=240) == 0, local_proc.stdout.read()
    assert states[0].ok, slurm.failure_reason(states[0])
    on_cluster = json.loads((run / "status.json").read_text())
    here = json.loads((local / "status.json").read_text())
    assert on_cluster["status"] == "done", on_cluster.get("reason")
    assert here["status"] == "done" and on_cluster["responses"] == here["responses"]
    assert (run / "final.dump").read_bytes() == (local / "final.dump").read_bytes()
    log = slurm.task_log(script.parent, job, 0).read_text()
    assert f"task {job}_0 on " in log and f"{run.name}: done" in log


def test_cluster_script_usage_and_missing_cluster(tmp_path):
    assert SCRIPT.stat().st_mode & stat.S_IXUSR
    proc = subprocess.run(["bash", str(SCRIPT), "restart", str(tmp_path)], capture_output=True, text=True)
    assert proc.returncode == 2 and "usage" in proc.stderr
    proc = subprocess.run(["bash", str(SCRIPT), "status", str(tmp_path / "none")], capture_output=True, text=True)
    assert proc.returncode == 3 and "no cluster" in proc.stderr
    proc = subprocess.run(["bash", str(SCRIPT), "stop", str(tmp_path / "none")], capture_output=True, text=True)
    assert proc.returncode == 0


@pytest.mark.skipif(os.geteuid() != 0 or not shutil.which("runuser"), reason="needs root to become another user")
def test_cluster_script_refuses_a_user_who_is_not_root(tmp_path):
    folder = Path(tempfile.mkdtemp(prefix="demcal-slurm-nobody-"))
    try:
        folder.chmod(0o777)
        proc = subprocess.run(["runuser", "-u", "nobody", "--", "bash", str(SCRIPT), "start", str(folder)],
                              capture_output=True, text=True)
    finally:
        shutil.rmtree(folder)
    assert proc.returncode == 4, proc.stderr  # what the cluster fixture turns into a skip
    assert "must run as root" in proc.stderr


def _runs_in(pid: int, folder: Path) -> bool:
    try:
        return Path(f"/proc/{pid}/cwd").resolve(strict=True) == folder.resolve()
    except OSError:
        return False


@pytest.mark.slurm
@pytest.mark.engine
def test_real_kill_by_slurm_stops_the_engine_and_keeps_the_task_for_the_collector(cluster, engine, tmp_path,
                                                                                  write_study):
    """When Slurm ends a task (here by scancel; a time limit sends the same SIGTERM, but only on
    Slurm's 30 s check), `demcal execute` catches the signal, stops its LIGGGHTS (exit code 130) and
    keeps the task's id in the folder, since only Slurm's state tells why; whoever collects it then
    records the failure with Slurm's reason (tests/test_slurm_backend.py)."""
    study = write_study(small_study_text(name="slurm-kill", segments=40, diameter=0.04, height=0.1))
    runs = tmp_path / "runs"
    assert main(["run", str(study), "--dry-run", "--runs-dir", str(runs)]) == 0
    (run,) = [p for p in (runs / "slurm-kill").iterdir() if (p / "params.json").is_file()]
    script, _ = slurm.write_array(runs / "slurm-kill" / "slurm", ClusterResources(), [run], job_name="demcal-kill")
    job = slurm.submit(script, 1)
    end = time.monotonic() + 60
    while slurm_status(run) != "running":
        assert time.monotonic() < end, "the engine never started"
        time.sleep(0.1)
    engine_pid = json.loads((run / "status.json").read_text())["pid"]
    assert _runs_in(engine_pid, run)
    slurm.cancel(job)
    states = _wait_until(job, 1, lambda s: s[0].finished, timeout=60)
    assert states[0].state == "CANCELLED" and (states[0].exit_code == 130 or states[0].signal == 15)
    end = time.monotonic() + 30
    while _runs_in(engine_pid, run):
        assert time.monotonic() < end, "LIGGGHTS survived the kill"
        time.sleep(0.2)
    kept = json.loads((run / "status.json").read_text())
    assert kept["status"] == "running" and kept["job_id"] == f"{job}_0" and kept["pid"] is None and kept["signalled"]
    settled = slurm.settle(RunDir(run), states[0], f"{job}_0", runs / "slurm-kill" / "slurm")
    assert settled["status"] == "failed" and settled["reason"].startswith("Slurm: the task was cancelled")
    assert slurm_status(run) == "failed"


def slurm_status(run: Path) -> str:
    try:
        return json.loads((run / "status.json").read_text()).get("status", "")
    except (FileNotFoundError, json.JSONDecodeError):
        return ""


def test_a_slurm_conf_that_does_not_exist_is_named_at_once(monkeypatch, tmp_path):
    # sbatch had retried reading it for 61 s before its error.
    monkeypatch.setenv("SLURM_CONF", str(tmp_path / "nonexistent.conf"))
    with pytest.raises(DemcalError, match=r"SLURM_CONF=.*nonexistent\.conf: no such file"):
        slurm.submit(tmp_path / "a.sbatch", 1)


def test_the_collectors_edges_after_review(monkeypatch, tmp_path):
    """A purged task beside live ones is asked of sacct; a purged array ("Invalid job id") is an empty
    answer, not a silent Slurm; a failing sacct is an unknown state; settle leaves a folder resubmitted
    since; an old withdrawn mark of a reused job id counts for nothing; a cancel that fails drops its mark."""
    live = json.dumps({"jobs": [{"job_id": 18, "array_job_id": 17, "array_task_id": 0, "job_state": "RUNNING",
                                 "exit_code": 0, "state_reason": "None"}]})
    monkeypatch.setattr(slurm, "_NO_ACCOUNTING", set())
    # The replies are faked, so Slurm need not be installed (a fresh machine has no squeue on its PATH).
    monkeypatch.setattr(slurm.shutil, "which", lambda name: f"/usr/bin/{name}")
    fake = FakeSlurm(lambda cmd: (0, live, "") if cmd[0] == "squeue"
                     else (0, "17_1|TIMEOUT|0:15|00:10:00|n1\n", ""))
    monkeypatch.setattr(slurm, "_run", fake)
    states = slurm.queue_states({"a": {"status": "running", "job_id": "17_0"},
                                 "b": {"status": "running", "job_id": "17_1"}})
    assert states["a"].state == "RUNNING" and states["b"].state == "TIMEOUT"  # had been None: "no record"
    monkeypatch.setattr(slurm, "_run", FakeSlurm(lambda cmd: (
        (1, "", "slurm_load_jobs error: Invalid job id specified\n") if cmd[0] == "squeue"
        else (0, "17_0|COMPLETED|0:0|00:10:00|n1\n", ""))))
    assert slurm.poll("17", 1)[0].ok
    monkeypatch.setattr(slurm, "_run", FakeSlurm(lambda cmd: (0, '{"jobs": []}', "") if cmd[0] == "squeue"
                                                 else (1, "", "sacct: error: slurmdbd: connection refused\n")))
    with pytest.raises(slurm.Unreachable, match="connection refused"):
        slurm.poll("17", 1)

    from demcal.execution.rundir import RunDir

    run = RunDir(tmp_path / "run")
    run.path.mkdir()
    run.write_status({"status": "queued", "job_id": "40_0", "submitted": time.time()})
    assert slurm.settle(run, TaskState(0, "TIMEOUT"), "17_0", tmp_path)["job_id"] == "40_0"
    assert run.status()["status"] == "queued"
    # A task Slurm ended mid-run: its failure carries what the engine printed, not the task log's tail.
    (run.path / "stdout.txt").write_text("LIGGGHTS (Version LIGGGHTS-PUBLIC 3.8.0)\nStep Atoms\n  5000 1200\n")
    slurm.task_log(tmp_path, "40", 0).write_text("slurmstepd: error: *** JOB 40 CANCELLED DUE TO TIME LIMIT ***\n")
    settled = slurm.settle(run, TaskState(0, "TIMEOUT"), "40_0", tmp_path)
    assert settled["status"] == "failed" and settled["log_tail"].endswith("5000 1200")
    # Before the engine printed anything: the task log's tail.
    (run.path / "stdout.txt").unlink()
    run.write_status({"status": "queued", "job_id": "40_0", "submitted": time.time()})
    assert "TIME LIMIT" in slurm.settle(run, TaskState(0, "TIMEOUT"), "40_0", tmp_path)["log_tail"]
    logs = tmp_path / "slurm"
    slurm.withdraw(logs, "17")
    assert slurm.withdrawn(logs, "17_0") and not slurm.withdrawn(logs, "17_0", since=time.time() + 60)

    backend = slurm.SlurmBackend(ClusterResources(), logs)
    backend.arrays = {"17": 1, "18": 1}
    monkeypatch.setattr(slurm, "_run", FakeSlurm(lambda cmd: (1, "", "scancel: error: Kill job error on job id "
                                                              f"{cmd[1]}: Access/permission denied\n")
                                                 if cmd[1] == "17" else (0, "", "")))
    assert backend.cancel() == ["18"]
    assert not (logs / "withdrawn-17").exists() and (logs / "withdrawn-18").exists()


@pytest.mark.parametrize("started", [False, True])
def test_a_run_whose_node_failed_twice_is_a_failure_not_resubmitted_for_ever(monkeypatch, write_study, tmp_path,
                                                                             started):
    """Submitting prepares the folder, which clears its status: the queued record carries the attempts
    so far, so a second transient end (NODE_FAIL) makes a plain failure, whether the node failed
    before the task started or while its engine ran (the running status counts its own attempt). The
    count had restarted at 1 with every submission, and such a run was resubmitted by every `demcal run`."""
    from demcal.engine.binary import Engine
    from demcal.execution import driver, runner

    # plan() and prepare() need only the engine's name and version; nothing is run here.
    engine = Engine(binary="liggghts", version="LIGGGHTS (Version LIGGGHTS-PUBLIC 3.8.0)")
    job = runner.plan(load_study(write_study()), engine, tmp_path / "runs")[0]
    job.prepare(engine)
    monkeypatch.setattr(slurm, "submit", lambda script, tasks, throttle: "55")
    backend = slurm.SlurmBackend(ClusterResources(), tmp_path / "slurm")
    for attempt in (1, 2):
        key, = backend._submit([job], engine, None)
        assert job.run.status() == {**job.run.status(), "status": "queued", "attempt": attempt - 1}
        assert driver.attempts_made(job.run.status()) + 1 == attempt  # what the task records when it runs
        if started:  # as `driver._run_engine` records it
            job.run.write_status({**job.run.status(), "status": "running", "attempt": attempt})
        settled = slurm.settle(job.run, TaskState(0, "NODE_FAIL"), key, tmp_path / "slurm")
        assert settled["transient"] and settled["attempt"] == attempt
        assert driver.wanted(settled) == (attempt < driver.TRANSIENT_ATTEMPTS)


def test_an_engine_slurm_killed_at_its_memory_limit_is_a_failure_of_the_limit_not_transient(tmp_path):
    """The task saw its engine killed by SIGKILL and recorded a transient failure (tried once more by
    the next plain run); Slurm's OUT_OF_MEMORY says why: the collector replaces the record with it, so
    only --retry-failed reruns it, as for a task Slurm killed outright. A node failure stays transient."""
    from demcal.execution import driver

    run = RunDir(tmp_path / "run")
    run.path.mkdir()
    killed = {"status": "failed", "reason": "LIGGGHTS was killed by SIGKILL from outside demcal", "transient": True,
              "attempt": 1, "job_id": "40_0", "started": time.time(), "log_tail": "Step Atoms\n  5000 1200"}
    run.write_status(killed)
    settled = slurm.settle(run, TaskState(0, "OUT_OF_MEMORY"), "40_0", tmp_path)
    assert "out of memory" in settled["reason"] and not settled["transient"] and settled["attempt"] == 1
    assert settled["log_tail"].endswith("5000 1200") and not driver.wanted(run.status())
    run.write_status(killed)
    assert slurm.settle(run, TaskState(0, "NODE_FAIL"), "40_0", tmp_path) == killed
    # Another task's record is never settled by this one.
    run.write_status({**killed, "job_id": "41_0"})
    assert slurm.settle(run, TaskState(0, "OUT_OF_MEMORY"), "40_0", tmp_path)["job_id"] == "41_0"


def test_an_old_withdrawn_mark_does_not_count_against_a_running_task(tmp_path):
    """A running task's status (which the task wrote) has no `submitted`: the mark of an earlier array
    with the same id (ids restart when a cluster's state is wiped) had counted, and a task that hit its
    time limit was made pending instead of failed."""
    logs = tmp_path / "slurm"
    slurm.withdraw(logs, "7")
    os.utime(slurm.withdrawn_mark(logs, "7"), (time.time() - 3600,) * 2)
    run = RunDir(tmp_path / "run")
    run.path.mkdir()
    run.write_status({"status": "running", "job_id": "7_0", "started": time.time(), "attempt": 1, "pid": None})
    settled = slurm.settle(run, TaskState(0, "TIMEOUT"), "7_0", logs)
    assert settled["status"] == "failed" and "time limit" in settled["reason"]


def test_a_lost_login_session_leaves_the_arrays_running(monkeypatch, write_study, tmp_path):
    """SIGHUP (a lost login session) was a KeyboardInterrupt, and the watching demcal cancelled every
    array it watched, those adopted from an earlier --no-wait too (docs/slurm.md: the tasks go on)."""
    from demcal.engine.binary import Engine
    from demcal.execution import driver, runner

    engine = Engine(binary="liggghts", version="LIGGGHTS (Version LIGGGHTS-PUBLIC 3.8.0)")
    jobs = runner.plan(load_study(write_study(seeds="[1, 2]")), engine, tmp_path / "runs")
    monkeypatch.setattr(slurm, "submit", lambda script, tasks, throttle: "42")
    cancelled = []
    monkeypatch.setattr(slurm, "cancel", cancelled.append)

    def hangup(*args, **kwargs):
        raise driver.Hangup

    backend = slurm.SlurmBackend(ClusterResources(), tmp_path / "slurm")
    monkeypatch.setattr(backend, "_collect", hangup)
    with pytest.raises(driver.Hangup):
        backend.run(jobs, engine, lambda run, status: None)
    assert cancelled == [] and [j.run.status()["job_id"] for j in jobs] == ["42_0", "42_1"]
    monkeypatch.setattr(backend, "_collect", lambda *a: (_ for _ in ()).throw(KeyboardInterrupt))
    with pytest.raises(KeyboardInterrupt):
        backend.run(jobs, engine, lambda run, status: None)
    assert cancelled == ["42"] and [j.run.status() for j in jobs] == [{"status": "pending"}] * 2
    import signal

    # The default disposition, whatever the test runner inherited (under nohup SIGHUP is ignored).
    before = signal.signal(signal.SIGHUP, signal.SIG_DFL)
    try:
        with pytest.raises(driver.Hangup), options.signals_as_interrupt():
            os.kill(os.getpid(), signal.SIGHUP)
            time.sleep(5)
    finally:
        signal.signal(signal.SIGHUP, before)


def test_a_memory_kill_no_collector_saw_is_settled_before_a_rerun_submits_it(monkeypatch, write_study, tmp_path):
    """After --no-wait or a lost session no collector settles a task that recorded its engine killed
    (transient): the next plain `demcal run` had resubmitted it with the same resources. It now asks the
    queue first, and Slurm's OUT_OF_MEMORY makes it a failure of the limit; a NODE_FAIL is run again."""
    from demcal.engine.binary import Engine
    from demcal.execution import runner

    engine = Engine(binary="liggghts", version="LIGGGHTS (Version LIGGGHTS-PUBLIC 3.8.0)")
    job, = runner.plan(load_study(write_study()), engine, tmp_path / "runs")
    job.prepare(engine)
    killed = {"status": "failed", "reason": "LIGGGHTS was killed by SIGKILL from outside demcal", "transient": True,
              "attempt": 1, "job_id": "40_0", "started": time.time()}
    submitted, reported = [], []
    monkeypatch.setattr(slurm, "submit", lambda script, tasks, throttle: submitted.append(tasks) or "41")
    for state, resubmitted in (("OUT_OF_MEMORY", False), ("NODE_FAIL", True)):
        job.run.write_status(killed)
        monkeypatch.setattr(slurm, "queue_states", lambda statuses, s=state: {rid: TaskState(0, s) for rid in statuses})
        slurm.SlurmBackend(ClusterResources(), tmp_path / "slurm", wait=False).run(
            [job], engine, lambda run, status: reported.append(status))
        assert bool(submitted) == resubmitted
    assert "out of memory" in reported[0]["reason"] and not reported[0]["transient"]
    # --retry-failed (after more memory was given) runs it again all the same, its record settled first.
    submitted.clear()
    job.run.write_status(killed)
    monkeypatch.setattr(slurm, "queue_states",
                        lambda statuses: {rid: TaskState(0, "OUT_OF_MEMORY") for rid in statuses})
    slurm.SlurmBackend(ClusterResources(), tmp_path / "slurm", wait=False).run(
        [job], engine, lambda run, status: None, retry_failed=True)
    assert submitted == [1]
    # A queue that cannot be asked holds nothing back: the run is tried once more, as before, with a note.
    submitted.clear()
    job.run.write_status(killed)

    def unreachable(statuses):
        raise slurm.Unreachable("sacct: error: slurmdbd: connection refused")

    monkeypatch.setattr(slurm, "queue_states", unreachable)
    out = io.StringIO()
    slurm.SlurmBackend(ClusterResources(), tmp_path / "slurm", wait=False).run(
        [job], engine, lambda run, status: None, stream=out)
    assert submitted == [1] and "connection refused" in out.getvalue()


def test_an_ignored_hangup_stays_ignored():
    """Under `nohup` SIGHUP is ignored, and a batch must outlive the session: the handler had been
    installed all the same, and a logout stopped the batch."""
    import signal

    before = signal.signal(signal.SIGHUP, signal.SIG_IGN)
    try:
        with options.signals_as_interrupt():
            assert signal.getsignal(signal.SIGHUP) == signal.SIG_IGN
            os.kill(os.getpid(), signal.SIGHUP)
            time.sleep(0.2)
    finally:
        signal.signal(signal.SIGHUP, before)


def test_a_signal_while_a_submission_is_recorded_waits_until_every_folder_names_its_task(monkeypatch, write_study,
                                                                                         tmp_path):
    """Ctrl-C (or a lost session) after sbatch returned but before each folder recorded its task had left
    an array no folder names, submitted again by the next run and not withdrawn by this one."""
    import signal

    from demcal.engine.binary import Engine
    from demcal.execution import runner

    engine = Engine(binary="liggghts", version="LIGGGHTS (Version LIGGGHTS-PUBLIC 3.8.0)")
    jobs = runner.plan(load_study(write_study(seeds="[1, 2]")), engine, tmp_path / "runs")
    monkeypatch.setattr(slurm, "submit", lambda script, tasks, throttle: "42")
    real = RunDir.write_status

    def interrupted(self, data):
        if data.get("status") == "queued":
            os.kill(os.getpid(), signal.SIGINT)
        real(self, data)

    monkeypatch.setattr(RunDir, "write_status", interrupted)
    backend = slurm.SlurmBackend(ClusterResources(), tmp_path / "slurm")
    # Python's own Ctrl-C handler, whatever the test runner inherited (a background job ignores SIGINT).
    before = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with pytest.raises(KeyboardInterrupt):
            backend._submit(jobs, engine, None)
    finally:
        signal.signal(signal.SIGINT, before)
    assert backend.arrays == {"42": 2} and [j.run.status()["job_id"] for j in jobs] == ["42_0", "42_1"]


def test_a_task_held_in_the_queue_is_named_once_with_what_lets_it_run(monkeypatch, tmp_path):
    """A task Slurm keeps pending for a hold (or a limit it exceeds) waits on a person: the watcher had
    waited in silence, for ever. It now names the reason once; routine reasons stay quiet."""
    run = RunDir(tmp_path / "run")
    run.path.mkdir()
    run.write_status({"status": "done", "job_id": "17_0", "responses": {}})
    rounds = iter([{0: TaskState(0, "PENDING", reason="Priority"), 1: TaskState(1, "PENDING", reason="JobHeldUser")},
                   {0: TaskState(0, "PENDING", reason="JobHeldUser"), 1: TaskState(1, "PENDING", reason="JobHeldUser")},
                   {0: TaskState(0, "COMPLETED", exit_code=0), 1: TaskState(1, "COMPLETED", exit_code=0)}])
    monkeypatch.setattr(slurm, "poll", lambda job_id, n_tasks=None: next(rounds))
    backend = slurm.SlurmBackend(ClusterResources(), tmp_path / "slurm", interval=1e-3)
    backend.arrays = {"17": 2}
    job = SimpleNamespace(run=run)
    out = io.StringIO()
    done = []
    backend._collect({"17_0": job, "17_1": job}, lambda r, status: done.append(status["status"]), out, None)
    assert done == ["done", "done"]
    lines = out.getvalue().splitlines()
    assert lines == ["Slurm array 17: 1 task(s) pending for reason JobHeldUser, which waits on someone: "
                     "`scontrol release 17` lets them run; demcal keeps waiting"]
    assert "scancel 17" in slurm.pending_note("17", "PartitionTimeLimit", 3)
    assert "an administrator must release" in slurm.pending_note("17", "JobHeldAdmin", 1)
    # Limits on what others run clear as they finish; one the task exceeds itself does not.
    for reason in ("QOSMaxJobsPerUserLimit", "AssocGrpCpuLimit", "QOSGrpCpuLimit", "Dependency", "Reservation"):
        assert slurm.routine_pending(reason), reason
    for reason in ("JobHeldUser", "PartitionTimeLimit", "QOSMaxWallDurationPerJobLimit", "BadConstraints"):
        assert not slurm.routine_pending(reason), reason
