"""Runs one run directory: claim it, launch the engine, classify the outcome, read the responses.

This is the unit of work every backend executes (locally in a worker thread, or on a cluster node
as `demcal execute RUN_DIR`). It records the outcome in status.json; it never raises for a failed
run. Two outcomes are not failures and leave the run pending: the folder is held by another executor
(`Held`), or this batch stopped the engine itself (`Interrupted`, after Ctrl-C, SIGTERM or a cancel).

An engine killed from outside demcal (the kernel's out-of-memory killer, `kill -9` of the engine)
fails with its cause and `transient: true`; such a run is tried once more by the next batch without
`--retry-failed` (see `wanted`).
"""

from __future__ import annotations

import contextlib
import math
import os
import signal
import socket
import subprocess
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from demcal.engine.binary import Engine
from demcal.execution.rundir import Held, RunDir
from demcal.experiments import EXPERIMENTS
from demcal.experiments.base import RunFailed

TAIL_LINES = 20
# Attempts of a run whose engine was killed from outside before it counts as a plain failure.
TRANSIENT_ATTEMPTS = 2
# Seconds an engine may take to quit after SIGTERM before it is killed.
STOP_GRACE = 10.0
# LIGGGHTS prints this when it caught SIGINT/SIGTERM, then exits 0 or 1 on its own.
CAUGHT_SIGNAL = "SIGINT/SIGTERM caught"

__all__ = ["Hangup", "Held", "Interrupted", "Stopper", "execute", "wanted"]


class Interrupted(KeyboardInterrupt):
    """This batch stopped the engine (Ctrl-C, SIGTERM, cancel): the run stays pending. A kind of
    KeyboardInterrupt, so a command that meets it ends as interrupted (exit code 130)."""


class Hangup(KeyboardInterrupt):
    """The terminal of the command went away (SIGHUP, a lost login session). Local engines stop as after
    Ctrl-C; a cluster's tasks go on, and the next `demcal run` or `demcal status` collects them."""


class Stopper:
    """The engines of one batch, and the switch that stops them.

    `stop()` first marks the batch as stopping and then signals every engine's process group, so a
    worker that sees its engine end also sees why: a run stopped this way is pending whatever the
    engine's exit code (LIGGGHTS catches SIGTERM and exits 0 or 1)."""

    def __init__(self) -> None:
        self._event = threading.Event()
        self._procs: set[subprocess.Popen] = set()
        self._lock = threading.Lock()

    @property
    def stopped(self) -> bool:
        return self._event.is_set()

    def stop(self) -> None:
        with self._lock:
            self._event.set()
            procs = list(self._procs)
        for proc in procs:
            _signal_group(proc.pid, signal.SIGTERM)

    def wait(self, seconds: float) -> bool:
        """Sleep up to `seconds`; True as soon as the batch is stopping."""
        return self._event.wait(seconds)

    def _add(self, proc: subprocess.Popen) -> None:
        with self._lock:
            self._procs.add(proc)
            stopping = self._event.is_set()
        if stopping:
            _signal_group(proc.pid, signal.SIGTERM)

    def _discard(self, proc: subprocess.Popen) -> None:
        with self._lock:
            self._procs.discard(proc)


def _signal_group(pid: int, sig: int) -> None:
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(pid, sig)


def attempts_made(status: Mapping[str, Any]) -> int:
    """How many times a run has been tried by the time it has this status: a failure's count, which a
    run queued again on a cluster carries (`slurm.SlurmBackend`); any other status starts afresh."""
    return int(status.get("attempt", 0)) if status.get("status") in ("failed", "queued") else 0


def wanted(status: Mapping[str, Any], retry_failed: bool = False) -> bool:
    """Whether a run with this status should be (re)run: pending or stale runs always, failed runs
    with `retry_failed`, and once more after a failure from outside (an engine killed by the OS)."""
    state = status.get("status", "pending")
    if state == "done":
        return False
    if state == "failed":
        return retry_failed or (bool(status.get("transient"))
                                and int(status.get("attempt", 1)) < TRANSIENT_ATTEMPTS)
    return True


def log_tail(path: Path, lines: int = TAIL_LINES) -> str:
    """The last `lines` lines of a log, or "" when it cannot be read (missing, a folder, no access):
    a failure's record never waits on its log."""
    try:
        with open(path, "rb") as fh:
            fh.seek(0, os.SEEK_END)
            fh.seek(max(0, fh.tell() - 8192))
            return "\n".join(fh.read().decode(errors="replace").splitlines()[-lines:])
    except OSError:
        return ""


def engine_error(log_text: str) -> str | None:
    """The first ERROR line LIGGGHTS wrote, if any (it sometimes exits 0 after one)."""
    for line in log_text.splitlines():
        if line.startswith("ERROR"):
            return line.strip()
    return None


def owner_record(job_id: str | None = None) -> dict[str, Any]:
    """Who claims a run folder: host, process, time and (on a cluster) the job."""
    return {"host": socket.gethostname(), "pid": os.getpid(), "since": time.time(),
            "job_id": job_id or os.environ.get("DEMCAL_JOB_ID")}


def stop_stale(run: RunDir, status: Mapping[str, Any], command: Sequence[str] = ()) -> None:
    """Stop an engine left running by an executor that died (`kill -9` of demcal): the caller holds
    the folder's claim, so its owner is gone, but its engine may still be writing there. The engine is
    the one status.json names; or, when the executor died between starting it and recording it, any
    process working in the folder whose command line ends as `command` (the engine's) does."""
    pid = status.get("pid")
    if status.get("status") == "running" and pid and status.get("host") == socket.gethostname():
        try:
            if Path(f"/proc/{pid}/cwd").resolve() != run.path.resolve():
                return
        except (FileNotFoundError, ProcessLookupError, PermissionError):
            return
        pids = [int(pid)]
    elif command and (run.path / "stdout.txt").exists():
        # An executor opens stdout.txt just before it starts the engine: only then can one be orphaned.
        pids = _engines_in(run.path, list(command)[-4:])
    else:
        pids = []
    for pid in pids:
        _signal_group(pid, signal.SIGKILL)
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.kill(pid, signal.SIGKILL)
    end = time.time() + 5.0
    while any(Path(f"/proc/{p}").exists() for p in pids) and time.time() < end:
        time.sleep(0.05)


def _engines_in(folder: Path, tail: list[str]) -> list[int]:
    """The processes of this user whose working directory is `folder` and whose command line ends with
    `tail` (the engine's arguments: a wrapper script or an MPI launcher in front changes only its start)."""
    proc = Path("/proc")
    if not tail or not proc.is_dir():
        return []
    folder = folder.resolve()
    want = [a.encode() for a in tail]
    found = []
    for entry in proc.iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            if (entry / "cwd").resolve() != folder:
                continue
            argv = (entry / "cmdline").read_bytes().rstrip(b"\0").split(b"\0")
        except OSError:
            continue
        if argv[-len(want):] == want:
            found.append(int(entry.name))
    return found


def execute(run: RunDir, engine: Engine, *, prepare: Callable[[], None] | None = None,
            retry_failed: bool = False, stopper: Stopper | None = None,
            job_id: str | None = None, status: Callable[[], dict[str, Any]] | None = None) -> dict[str, Any]:
    """Claim `run`, prepare it (when `prepare` is given), run the engine and write status.json.

    Returns the final status. When the status found after claiming says the run is not wanted (a
    concurrent batch finished it meanwhile) that status is returned without running; `status` reads
    it (default: the folder's own; a planned run's judges it by the limits in force now, `classify`).
    Raises `Held` if another executor holds the folder and `Interrupted` if `stopper` stopped the batch."""
    stopper = stopper or Stopper()
    if stopper.stopped:
        raise Interrupted("the batch is stopping")
    with run.claim(owner_record(job_id)):
        before = (status or run.status)()
        if not wanted(before, retry_failed):
            return before
        stop_stale(run, before, engine.command())
        attempt = attempts_made(before) + 1
        if prepare is not None:
            prepare()
        return _run_engine(run, engine, stopper, attempt, job_id or os.environ.get("DEMCAL_JOB_ID"))


def _run_engine(run: RunDir, engine: Engine, stopper: Stopper, attempt: int,
                job_id: str | None) -> dict[str, Any]:
    case = run.case()
    experiment = EXPERIMENTS[case.experiment]
    timeout = case.numerics["timeout"]
    started = time.time()
    base = {"started": started, "host": socket.gethostname(), "owner_pid": os.getpid(),
            "attempt": attempt, "job_id": job_id}
    with open(run.path / "stdout.txt", "wb") as out:
        # Its own session: a Ctrl-C at the terminal reaches demcal only, which then stops the engine
        # itself and so knows the run was interrupted rather than failed.
        proc = subprocess.Popen(engine.command(), cwd=run.path, stdout=out, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, start_new_session=True)
        stopper._add(proc)
        try:
            run.write_status({**base, "status": "running", "pid": proc.pid})
            code = _wait(proc, timeout, stopper)
        except BaseException:
            _signal_group(proc.pid, signal.SIGKILL)
            proc.wait()
            _stopped(run, base)
            raise
        finally:
            stopper._discard(proc)
    stdout_text = (run.path / "stdout.txt").read_text(errors="replace")
    if code is None:
        return _finish(run, base, "failed", f"timeout: no result after {timeout:g} s",
                       tail=log_tail(run.path / "stdout.txt"))
    caught = CAUGHT_SIGNAL in stdout_text
    if stopper.stopped and (code != 0 or caught):
        _stopped(run, base)
        raise Interrupted(f"engine stopped by this batch (exit code {code})")
    killed = _killed_from_outside(code, caught, engine.mpi)
    if killed:
        return _finish(run, base, "failed", killed, tail=log_tail(run.path / "stdout.txt"), transient=True)
    log_path = run.path / "log.liggghts"
    log_text = log_path.read_text(errors="replace") if log_path.exists() else ""
    error = engine_error(log_text) or engine_error(stdout_text)
    if code != 0 or error:
        reason = error or f"LIGGGHTS exited with code {code}"
        return _finish(run, base, "failed", reason, tail=log_tail(run.path / "stdout.txt"))
    try:
        responses = experiment.read_responses(run.path, case)
    except RunFailed as err:
        return _finish(run, base, "failed", err.reason, tail=log_tail(log_path))
    optional = getattr(experiment, "optional_responses", ())
    # A measurement the experiment may leave out (an angle on a heap too flat to carry one) is None.
    responses = {k: (None if k in optional and not math.isfinite(float(v)) else v) for k, v in responses.items()}
    bad = [k for k, v in responses.items() if v is not None and not math.isfinite(float(v))]
    if bad:
        return _finish(run, base, "failed", f"non-finite response {bad[0]} = {responses[bad[0]]}",
                       tail=log_tail(log_path))
    limit = experiment.limit_failure(responses, time.time() - started, case.numerics)
    if limit:
        # The figures are kept: a looser limit later turns the run into data (see classify).
        return _finish(run, base, "failed", limit, responses=responses, limit=True)
    return _finish(run, base, "done", "", responses=responses)


def _stopped(run: RunDir, base: Mapping[str, Any]) -> None:
    """The status of a run this executor stopped (Ctrl-C, SIGTERM): none, so that the run is pending
    again, except in a Slurm task (`job_id`). There the signal is Slurm's (a time limit, a scancel, a
    preemption) and only the queue knows which: the folder keeps its task id, still `running`, so that
    whoever collects it next (a watching `demcal run`, a later one, `demcal status`) asks the queue
    and records why Slurm ended it, as it would with no demcal left to write anything. Unless the
    demcal that submitted the array withdrew it (Ctrl-C): its mark (`DEMCAL_WITHDRAWN`, written
    before its scancel) makes the run pending again."""
    if base.get("job_id") and not _withdrawn(base):
        # Unless a collector has already settled the task while this one was stopping.
        if run.status().get("status") not in ("done", "failed"):
            run.write_status({**base, "status": "running", "pid": None, "signalled": time.time()})
    else:
        (run.path / "status.json").unlink(missing_ok=True)


def _withdrawn(base: Mapping[str, Any]) -> bool:
    """Whether the submitting demcal withdrew this task's array since the task started (its mark,
    `DEMCAL_WITHDRAWN`; an older mark is of an earlier array with the same id)."""
    mark = os.environ.get("DEMCAL_WITHDRAWN")
    try:
        return bool(mark) and os.stat(str(mark)).st_mtime >= float(base.get("started", 0.0))
    except OSError:
        return False


def _wait(proc: subprocess.Popen, timeout: float, stopper: Stopper) -> int | None:
    """The engine's exit code, or None after `timeout` seconds (the engine is then killed). Once the
    batch is stopping, an engine that ignores SIGTERM is killed after STOP_GRACE seconds."""
    deadline = time.time() + timeout
    while True:
        try:
            return proc.wait(timeout=min(0.5, max(0.0, deadline - time.time())))
        except subprocess.TimeoutExpired:
            pass
        if stopper.stopped:
            try:
                return proc.wait(timeout=STOP_GRACE)
            except subprocess.TimeoutExpired:
                _signal_group(proc.pid, signal.SIGKILL)
                return proc.wait()
        if time.time() >= deadline:
            _signal_group(proc.pid, signal.SIGKILL)
            proc.wait()
            return None


def _killed_from_outside(code: int, caught: bool, mpi: int) -> str | None:
    """The cause when the engine was ended by a signal demcal did not send, else None."""
    sig = -code if code < 0 else (code - 128 if mpi > 1 and code > 128 else 0)
    if sig == signal.SIGKILL:
        return ("LIGGGHTS was killed by SIGKILL from outside demcal (the out-of-memory killer, or a "
                "kill -9); it will be tried once more")
    if sig > 0:
        return f"LIGGGHTS was ended by signal {signal.Signals(sig).name}; it will be tried once more"
    if caught:
        return ("LIGGGHTS caught SIGINT/SIGTERM sent from outside demcal and quit; it will be tried "
                "once more")
    return None


def classify(status: dict[str, Any], numerics: Mapping[str, float], experiment: Any) -> dict[str, Any]:
    """A finished run's status judged against the limits in force now (`numerics`: timeout,
    max_lost_fraction), from the raw figures the run recorded. Limits are not part of the run's hash,
    so tightening one must fail runs that finished under the old value, and loosening one must
    revive runs that failed only on it."""
    state = status.get("status")
    if state not in ("done", "failed") or (state == "failed" and not status.get("limit")):
        return status
    reason = experiment.limit_failure(status.get("responses") or {}, status.get("wall_time_s"), numerics)
    if reason:
        return {**status, "status": "failed", "reason": reason, "limit": True}
    if state == "failed":
        return {**status, "status": "done", "reason": "", "limit": False}
    return status


def _finish(run: RunDir, base: dict[str, Any], status: str, reason: str, tail: str = "",
            responses: dict[str, float] | None = None, transient: bool = False,
            limit: bool = False) -> dict[str, Any]:
    finished = time.time()
    data = {**base, "status": status, "reason": reason, "finished": finished,
            "wall_time_s": round(finished - base["started"], 3), "responses": responses or {},
            "log_tail": tail, "transient": transient, "limit": limit}
    run.write_status(data)
    return data
