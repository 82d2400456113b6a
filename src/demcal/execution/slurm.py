"""The Slurm client: a study's pending runs as one job array, one run folder per array task.

The functions at the edge call Slurm's commands (`submit` -> sbatch, `poll` -> squeue and sacct,
`cancel` -> scancel); `poll_rounds` is the one polling loop, which `wait_array` (one array) and
`SlurmBackend` (its batch's arrays, settling each finished task's run folder) both consume. The rest is pure.

- `ClusterResources` (demcal.core.cluster, with the `[cluster]` schema `CLUSTER_FIELDS`) holds the
  validated values of a study's `[cluster]` section, overridden from the command line
  (`demcal.cli.options`).
- `array_script` writes the batch script: task i reads line i + 1 of a list of run folders and runs
  `demcal execute FOLDER`, with `DEMCAL_JOB_ID=<array job>_<task>` in its environment.
- `poll` returns one `TaskState` per array task from ONE `squeue --json` call, whatever the size of
  the array; `failure_reason` puts a task that Slurm ended (time limit, node failure, preemption,
  out of memory, cancellation) into one plain sentence for the run's status.

Every string of the `[cluster]` section ends up in a shell script, so each is checked against a
strict pattern (no newlines in single-line values; the preamble may not hold `#SBATCH` lines).
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import resource
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

from demcal.core.cluster import (
    CONTROL_CHARS,
    NAME_PATTERN,
    ClusterResources,
    format_time_limit,
    parse_time_limit,
)
from demcal.engine.binary import Engine
from demcal.errors import DemcalError
from demcal.execution import driver
from demcal.execution.backends import OnDone, OnTick, PlannedRun
from demcal.execution.driver import log_tail
from demcal.execution.rundir import Held, RunDir
from demcal.files import atomic_write

# The mark of an array its demcal cancelled (Ctrl-C), in the log folder: <prefix><array job id>.
WITHDRAWN = "withdrawn-"

# --- the batch script --------------------------------------------------------------------------

def _check_path(path: Path, what: str) -> str:
    text = str(path)
    if not Path(text).is_absolute():
        raise DemcalError(f"{what} must be an absolute path (got {text!r})")
    if CONTROL_CHARS.search(text):
        raise DemcalError(f"{what} must not contain control characters (got {text!r})")
    return text


def default_demcal_command() -> list[str]:
    """How a task calls demcal: this Python with the demcal package (the compute nodes must see the
    same installation, as on a shared file system)."""
    return [sys.executable, "-m", "demcal.cli"]


def task_log(log_dir: Path, job_id: str, task: int) -> Path:
    """Where the batch script sends task `task`'s stdout and stderr."""
    return Path(log_dir) / f"{job_id}_{task}.out"


def array_script(resources: ClusterResources, list_file: Path, n_tasks: int,
                 demcal_command: Sequence[str], *, job_name: str = "demcal",
                 log_dir: Path | None = None) -> str:
    """The sbatch script of an array of `n_tasks` runs. Task i (0-based, as `submit` numbers them)
    runs `demcal execute` on the folder on line i + 1 of `list_file` (absolute paths, one a line).
    Its stdout and stderr go to `log_dir/<job>_<task>.out` (default: the list file's folder)."""
    if n_tasks < 1:
        raise DemcalError(f"an array needs at least one run (got {n_tasks})")
    if not re.fullmatch(NAME_PATTERN, job_name):
        raise DemcalError(f"job name: letters, digits, '_', '-', '.' (got {job_name!r})")
    list_text = _check_path(Path(list_file), "the list of run folders")
    logs = _check_path(Path(log_dir) if log_dir is not None else Path(list_file).parent, "the log folder")
    if re.search(r"[\s%\"'\\]", logs):
        # sbatch reads '#SBATCH --output=PATH' itself: no quoting, and '%' starts a file-name pattern.
        raise DemcalError(f"the log folder must not contain spaces, quotes, backslashes or '%' (got {logs!r})")
    if not demcal_command:
        raise DemcalError("the demcal command is empty")
    for part in demcal_command:
        if not part or CONTROL_CHARS.search(part):
            raise DemcalError(f"the demcal command: empty or control characters in {part!r}")
    directives = [f"--job-name={job_name}", f"--output={logs}/%A_%a.out", "--open-mode=append",
                  f"--chdir={logs}", *resources.sbatch_options()]
    lines = ["#!/bin/bash",
             *(f"#SBATCH {d}" for d in directives),
             f"# demcal: {n_tasks} run(s); array task i runs the run folder on line i + 1 of the list.",
             "set -eo pipefail"]
    if resources.preamble:
        lines += ["# --- preamble ([cluster] preamble) ---", resources.preamble, "# --- end of preamble ---"]
    lines += [
        'export DEMCAL_JOB_ID="${SLURM_ARRAY_JOB_ID}_${SLURM_ARRAY_TASK_ID}"',
        f'export DEMCAL_WITHDRAWN="{logs}/{WITHDRAWN}${{SLURM_ARRAY_JOB_ID}}"',
        f"export DEMCAL_MPI_LAUNCHER={resources.launcher}",
        f"list={shlex.quote(list_text)}",
        'run_dir=$(sed -n "$((SLURM_ARRAY_TASK_ID + 1))p" "$list")',
        'if [ -z "$run_dir" ] || [ ! -d "$run_dir" ]; then',
        '  echo "demcal: task $DEMCAL_JOB_ID: no run folder on line $((SLURM_ARRAY_TASK_ID + 1)) of $list" >&2',
        "  exit 2",
        "fi",
        'echo "demcal: task $DEMCAL_JOB_ID on $(hostname) at $(date -Is): $run_dir"',
        # The submitter holds the folder until every task's job id is recorded: wait for it.
        f'exec {shlex.join(demcal_command)} execute --wait-claim {CLAIM_WAIT_S} "$run_dir"',
    ]
    return "\n".join(lines) + "\n"


def write_task_list(path: Path, run_dirs: Iterable[Path]) -> list[Path]:
    """Write the run folders (made absolute), one a line: line i + 1 is array task i."""
    dirs = [Path(d).resolve() for d in run_dirs]
    for d in dirs:
        _check_path(d, "a run folder")
    atomic_write(Path(path), "".join(f"{d}\n" for d in dirs))
    return dirs


def read_task_list(path: Path) -> list[Path]:
    """The run folders of an array, by task number."""
    return [Path(line) for line in Path(path).read_text().splitlines() if line]


def write_array(folder: Path, resources: ClusterResources, run_dirs: Sequence[Path],
                demcal_command: Sequence[str] | None = None, job_name: str = "demcal",
                stamp: str | None = None) -> tuple[Path, Path]:
    """Write `<folder>/<stamp>.runs` (the task list; keep it until the array has finished) and
    `<folder>/<stamp>.sbatch` (the script); the task logs go to `folder` too. The default stamp is the
    time, made unique in the folder. Returns (script, list)."""
    folder = Path(folder).resolve()
    folder.mkdir(parents=True, exist_ok=True)
    base = stamp or time.strftime("array-%Y%m%d-%H%M%S")
    # A queued array reads its list until its last task starts: never overwrite another array's.
    name, n = base, 1
    while True:
        try:
            (folder / f"{name}.runs").open("x").close()
            break
        except FileExistsError:
            if stamp:
                raise DemcalError(f"{folder / (name + '.runs')} exists: another array's list of runs") from None
            n += 1
            name = f"{base}-{n}"
    list_file = folder / f"{name}.runs"
    write_task_list(list_file, run_dirs)
    script = folder / f"{name}.sbatch"
    atomic_write(script, array_script(resources, list_file, len(run_dirs),
                                      demcal_command or default_demcal_command(), job_name=job_name,
                                      log_dir=folder))
    return script, list_file


# --- task states -------------------------------------------------------------------------------

# Final states: the task will not run (again).
FINISHED_STATES = frozenset({"COMPLETED", "FAILED", "TIMEOUT", "CANCELLED", "NODE_FAIL", "PREEMPTED",
                             "OUT_OF_MEMORY", "BOOT_FAIL", "DEADLINE", "SPECIAL_EXIT", "REVOKED"})


@dataclass(frozen=True)
class TaskState:
    """One array task as Slurm reports it."""

    task: int
    state: str                      # Slurm's job state, e.g. PENDING, RUNNING, TIMEOUT
    exit_code: int | None = None    # the batch script's exit status, when it exited
    signal: int | None = None       # the signal that ended it, when one did
    reason: str = ""                # Slurm's state reason, e.g. Resources, JobArrayTaskLimit, TimeLimit
    time_limit_s: int | None = None  # None: no limit
    host: str = ""
    start_time: float | None = None
    end_time: float | None = None
    job_id: str = ""                # '<array job>_<task>'
    source: str = field(default="squeue", compare=False)

    @property
    def finished(self) -> bool:
        """The task will not run again: it completed, failed or was ended by Slurm."""
        return self.state in FINISHED_STATES

    @property
    def alive(self) -> bool:
        """The task is queued, running or being cleaned up: it may still write its run folder."""
        return not self.finished

    @property
    def ok(self) -> bool:
        return self.state == "COMPLETED" and not self.exit_code and not self.signal


def decode_wait_status(raw: int) -> tuple[int | None, int | None]:
    """(exit code, signal) from a raw wait status as squeue --json reports it (exit code << 8)."""
    sig = raw & 0x7F
    if sig:
        return None, sig
    return (raw >> 8) & 0xFF, None


def _number(value: Any) -> int | None:
    """An integer from Slurm's JSON: a plain number, or {"set", "infinite", "number"} (newer APIs)."""
    if isinstance(value, dict):
        if value.get("infinite") or not value.get("set", True):
            return None
        value = value.get("number")
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    return int(value)


def _reason(value: Any) -> str:
    text = str(value or "").strip()
    return "" if text == "None" else text


def _state_name(value: Any) -> str:
    if isinstance(value, list):  # newer APIs: a list of the base state and flags
        # A task being cleaned up reads [COMPLETED, COMPLETING]; the text form (22.05) says COMPLETING,
        # a state in which the task still holds its node and may yet write its run folder.
        value = "COMPLETING" if "COMPLETING" in value else (value[0] if value else "UNKNOWN")
    return str(value or "UNKNOWN").split()[0].upper()


def _exit(value: Any) -> tuple[int | None, int | None]:
    if isinstance(value, dict):  # newer APIs: {"status": [...], "return_code": .., "signal": {"id": ..}}
        code = _number(value.get("return_code"))
        sig = value.get("signal", {})
        sig_id = _number(sig.get("id") if isinstance(sig, dict) else sig)
        return (None, sig_id) if sig_id else (code, None)
    raw = _number(value)
    return (None, None) if raw is None else decode_wait_status(raw)


def expand_array_range(text: str) -> list[int]:
    """Task numbers of Slurm's array string, e.g. '1-5%2' -> [1, 2, 3, 4, 5], '0,3,7-9:2' -> [0, 3, 7, 9]."""
    text = text.strip().strip("[]").split("%", 1)[0]
    out: list[int] = []
    for part in filter(None, text.split(",")):
        m = re.fullmatch(r"(\d+)(?:-(\d+)(?::(\d+))?)?", part)
        if not m:
            raise DemcalError(f"Slurm reported an array range demcal cannot read: {text!r}")
        first = int(m[1])
        last = int(m[2]) if m[2] else first
        out.extend(range(first, last + 1, int(m[3] or 1)))
    return out


class Unreachable(DemcalError):
    """Slurm did not answer: the queue's state is unknown, which is not a state of any task."""


def parse_squeue_json(text: str, job_id: str) -> dict[int, TaskState]:
    """Task states of array `job_id` from the output of `squeue --json` (Slurm 22.05 returns every
    job of the cluster whatever the filter options, so this picks the array's records itself).
    A plain job (no array) appears as task 0."""
    try:
        data = json.loads(text)
    except json.JSONDecodeError as err:
        raise DemcalError(f"squeue --json printed something that is not JSON: {err}") from None
    # Slurm 22.05 exits 0 with an empty job list when it cannot reach the controller: that says nothing
    # about the tasks, and reading it as "they left the queue" would fail runs that are still running.
    errors = [e for e in data.get("errors") or [] if isinstance(e, dict)]
    if errors:
        words = "; ".join(f"{e.get('description') or e.get('error') or 'error'} ({e.get('source', 'squeue')})"
                          for e in errors)
        raise Unreachable(f"squeue cannot read the queue: {words}: is the Slurm controller reachable "
                          "(SLURM_CONF)?")
    jid = int(job_id)
    out: dict[int, TaskState] = {}
    for rec in data.get("jobs", []):
        array_id = _number(rec.get("array_job_id")) or 0
        if array_id != jid and not (array_id == 0 and _number(rec.get("job_id")) == jid):
            continue
        code, sig = _exit(rec.get("exit_code"))
        start, end = _number(rec.get("start_time")), _number(rec.get("end_time"))
        state = _state_name(rec.get("job_state"))
        limit = _number(rec.get("time_limit"))
        common = dict(state=state, exit_code=code, signal=sig,
                      reason=_reason(rec.get("state_reason")),
                      time_limit_s=None if limit is None else limit * 60,
                      host=str(rec.get("batch_host") or ""),
                      start_time=float(start) if start and state != "PENDING" else None,
                      end_time=float(end) if end and state in FINISHED_STATES else None)
        task = _number(rec.get("array_task_id"))
        if task is not None:
            tasks = [task]
        elif rec.get("array_task_string"):  # the not-yet-started tasks of an array, in one record
            tasks = expand_array_range(str(rec["array_task_string"]))
        elif array_id == 0:
            tasks = [0]
        else:
            continue
        for t in tasks:
            out[t] = TaskState(task=t, job_id=f"{jid}_{t}", **common)
    return out


def parse_sacct(text: str, job_id: str) -> dict[int, TaskState]:
    """Task states from `sacct -n -P -X -o JobID,State,ExitCode,Timelimit,NodeList` (accounting)."""
    out: dict[int, TaskState] = {}
    for line in text.splitlines():
        parts = line.split("|")
        if len(parts) < 5:
            continue
        ident, state_text, exit_text, limit_text, host = parts[:5]
        m = re.fullmatch(rf"{re.escape(str(job_id))}(?:_(\[?[\d,\-:%]+\]?))?", ident.strip())
        if not m:
            continue
        tasks = expand_array_range(m[1]) if m[1] else [0]
        code = sig = None
        em = re.fullmatch(r"(\d+):(\d+)", exit_text.strip())
        if em:
            code, sig = int(em[1]), int(em[2])
            code, sig = (None, sig) if sig else (code, None)
        try:
            limit = parse_time_limit(limit_text.strip(), "sacct Timelimit") if limit_text.strip() else None
        except DemcalError:
            limit = None  # UNLIMITED, Partition_Limit
        state = _state_name(state_text)
        for t in tasks:
            out[t] = TaskState(task=t, state=state, exit_code=code, signal=sig, time_limit_s=limit,
                               host=host.strip() if host.strip() != "None assigned" else "",
                               job_id=f"{job_id}_{t}", source="sacct")
    return out


def failure_reason(state: TaskState) -> str:
    """Why Slurm ended the task, in one sentence for a run's status ('' for a task that is alive or
    completed). A task that exited non-zero by itself is only a failure of the task; the run's own
    status.json, if demcal wrote one, says more."""
    limit = f" ({format_time_limit(state.time_limit_s)})" if state.time_limit_s is not None else ""
    host = f" ({state.host})" if state.host else ""
    sig = _signal_name(state.signal) if state.signal else ""
    detail = f"; Slurm's reason: {state.reason}" if state.reason and state.reason not in (
        "NonZeroExitCode", "TimeLimit", "None") else ""
    match state.state:
        case "COMPLETED" if state.ok:
            return ""
        case _ if state.alive:
            return ""
        case "TIMEOUT":
            return f"Slurm: the task hit its time limit{limit}"
        case "NODE_FAIL":
            return f"Slurm: the node failed while the task ran{host}"
        case "BOOT_FAIL":
            return f"Slurm: the node{host} failed to boot for the task"
        case "PREEMPTED":
            return "Slurm: the task was preempted (stopped to make room for a higher-priority job)"
        case "OUT_OF_MEMORY":
            return "Slurm: the task ran out of memory (it exceeded its memory limit)"
        case "DEADLINE":
            return "Slurm: the task reached its deadline before it could finish"
        case "CANCELLED":
            return f"Slurm: the task was cancelled (scancel or an administrator){detail}"
        case "FAILED" | "COMPLETED" if state.signal:
            return f"Slurm: the task was killed by signal {state.signal} ({sig}){detail}"
        case "FAILED" | "COMPLETED":
            return f"Slurm: the task exited with code {state.exit_code}{detail}"
        case _:
            return f"Slurm: the task ended in state {state.state}{detail}"


def _signal_name(number: int | None) -> str:
    try:
        return signal.Signals(number).name if number else ""
    except ValueError:
        return f"signal {number}"


def summary(states: Mapping[int, TaskState], n_tasks: int | None = None) -> str:
    """Counts by state for a progress line, e.g. '2 RUNNING, 5 PENDING, 1 COMPLETED'."""
    counts: dict[str, int] = {}
    for st in states.values():
        counts[st.state] = counts.get(st.state, 0) + 1
    missing = (n_tasks - len(states)) if n_tasks is not None else 0
    parts = [f"{v} {k}" for k, v in sorted(counts.items(), key=lambda kv: -kv[1])]
    if missing > 0:
        parts.append(f"{missing} not in the queue")
    return ", ".join(parts) or "nothing in the queue"


# --- the edge: Slurm's commands ----------------------------------------------------------------

COMMAND_TIMEOUT_S = 60.0
_NO_ACCOUNTING: set[str] = set()  # SLURM_CONF values of clusters whose sacct said accounting is off


def _run(cmd: Sequence[str], timeout: float = COMMAND_TIMEOUT_S) -> subprocess.CompletedProcess[str]:
    conf = os.environ.get("SLURM_CONF")
    if conf and not os.path.isfile(conf):
        # sbatch would retry reading it for a minute before saying so.
        raise DemcalError(f"SLURM_CONF={conf}: no such file; point it at the cluster's slurm.conf, or unset it")
    try:
        return subprocess.run(list(cmd), capture_output=True, text=True, timeout=timeout,
                              stdin=subprocess.DEVNULL)
    except FileNotFoundError:
        raise DemcalError(f"{cmd[0]} not found: the Slurm backend needs Slurm's commands on the PATH "
                          "(load the cluster's slurm module, or run where sbatch works)") from None
    except subprocess.TimeoutExpired:
        raise DemcalError(f"{shlex.join(cmd)} did not answer within {timeout:g} s "
                          "(is the Slurm controller reachable?)") from None


def _checked(cmd: Sequence[str]) -> str:
    proc = _run(cmd)
    if proc.returncode != 0:
        # Slurm's commands print one message a line (sbatch retries, then its errors): one line here.
        lines = [line.strip() for line in (proc.stderr.strip() or proc.stdout.strip()).splitlines() if line.strip()]
        message = "; ".join(lines) or "no message"
        raise DemcalError(f"{shlex.join(cmd)} failed (exit code {proc.returncode}): {message}")
    return proc.stdout


def submit(script_path: Path, n_tasks: int, throttle: int = 0) -> str:
    """Submit the script as an array of tasks 0..n_tasks-1 (at most `throttle` at once when > 0);
    return the array's job id."""
    if n_tasks < 1:
        raise DemcalError(f"an array needs at least one run (got {n_tasks})")
    if throttle < 0:
        raise DemcalError(f"throttle must be >= 0 (got {throttle})")
    array = f"0-{n_tasks - 1}" + (f"%{throttle}" if throttle else "")
    script_path = Path(script_path).resolve()
    out = _checked(["sbatch", "--parsable", f"--array={array}", str(script_path)]).strip()
    job_id = out.split(";", 1)[0].strip()  # '<id>' or '<id>;<cluster>'
    if not job_id.isdigit():
        raise DemcalError(f"sbatch printed no job id (got {out!r})")
    return job_id


def poll(job_id: str, n_tasks: int | None = None) -> dict[int, TaskState]:
    """The state of every task of array `job_id` Slurm still knows, from ONE `squeue --json` call.
    When the array (or, with `n_tasks`, some of its tasks) has left the queue, ask `sacct` once;
    without accounting those tasks are simply missing from the result."""
    if not str(job_id).isdigit():
        raise DemcalError(f"not a Slurm job id: {job_id!r}")
    try:
        states = parse_squeue_json(_checked(["squeue", "--json", "-t", "all", "-j", str(job_id)]), job_id)
    except Unreachable:
        raise
    except DemcalError as err:
        if "invalid job id" not in str(err).lower():  # failed or timed out: unknown, not "gone"
            raise Unreachable(str(err)) from None
        states = {}  # purged from the queue (a Slurm that honours -j): accounting may still know it
    complete = bool(states) and (n_tasks is None or all(t in states for t in range(n_tasks)))
    if complete:
        return states
    conf = os.environ.get("SLURM_CONF", "")
    if conf in _NO_ACCOUNTING:
        return states
    proc = _run(["sacct", "-n", "-P", "-X", "-j", str(job_id), "-o", "JobID,State,ExitCode,Timelimit,NodeList"])
    if proc.returncode != 0:
        if "accounting storage is disabled" in proc.stderr.lower() or "not running a supported" in proc.stderr:
            _NO_ACCOUNTING.add(conf)  # asked once per cluster configuration
            return states
        raise Unreachable(f"sacct -j {job_id} failed (exit code {proc.returncode}): {proc.stderr.strip()}")
    return {**parse_sacct(proc.stdout, str(job_id)), **states}


def cancel(job_id: str) -> None:
    """Cancel every task of the array (queued or running). An array that has already finished or
    left the queue is not an error."""
    if not str(job_id).isdigit():
        raise DemcalError(f"not a Slurm job id: {job_id!r}")
    proc = _run(["scancel", str(job_id)])
    text = (proc.stderr + proc.stdout).lower()
    if proc.returncode != 0 and "invalid job id" not in text and "already completing or completed" not in text:
        raise DemcalError(f"scancel {job_id} failed (exit code {proc.returncode}): {proc.stderr.strip()}")


def poll_rounds(arrays: Callable[[], Iterable[tuple[str, int | None]]], interval: float,
                timeout: float | None = None, sleep: Callable[[float], None] = time.sleep,
                patience: float = 0.0, note: Callable[[str], None] | None = None, answered: bool = False
                ) -> Iterator[dict[str, dict[int, TaskState]]]:
    """The one polling loop: each round polls every array `arrays()` names (job id, tasks; one squeue
    call each) and yields their states, then sleeps `interval` seconds until the caller asks for the
    next round. The caller stops when it has what it waits for. DemcalError after `timeout` seconds.
    Once Slurm has answered, a round in which it does not (`Unreachable`: a controller restarting)
    yields nothing and is tried again, with a `note`, for up to `patience` seconds in a row; then, or
    when it never answered (a wrong SLURM_CONF; `answered`: it has, to a submission just made),
    Unreachable is raised."""
    started = time.monotonic()
    silent_since: float | None = None
    while True:
        sizes = dict(arrays())
        try:
            states = {job_id: poll(job_id, n_tasks) for job_id, n_tasks in sizes.items()}
        except Unreachable as err:
            now = time.monotonic()
            silent_since = now if silent_since is None else silent_since
            if not answered or now - silent_since >= patience:
                raise
            if note is not None:
                note(f"{err}; trying again in {interval:g} s (for up to {patience:g} s)")
            sleep(interval)
            continue
        answered, silent_since = True, None
        yield states
        if timeout is not None and time.monotonic() - started > timeout:
            raise DemcalError(f"Slurm array {', '.join(states)} not finished after {timeout:g} s: "
                              + "; ".join(summary(st, sizes[j]) for j, st in states.items()))
        sleep(interval)


def wait_array(job_id: str, n_tasks: int, interval: float = 10.0, timeout: float | None = None,
               on_poll: Callable[[dict[int, TaskState]], None] | None = None,
               sleep: Callable[[float], None] = time.sleep) -> dict[int, TaskState]:
    """Poll one array every `interval` seconds until every task has finished or left the queue; call
    `on_poll` with each poll's states. DemcalError after `timeout` seconds."""
    for states in poll_rounds(lambda: [(job_id, n_tasks)], interval, timeout, sleep):
        tasks = states[job_id]
        if on_poll:
            on_poll(tasks)
        # A task missing from the answer has left the queue (and there is no accounting to ask).
        if all(st.finished for st in tasks.values()):
            break
    return tasks


# --- the backend: a study's runs as arrays ------------------------------------------------------

# Slurm's default MaxArraySize is 1001: larger batches go as several arrays.
MAX_ARRAY = 1000
# Final states after which a run is worth one more try (the node or the queue failed, not the run).
TRANSIENT_STATES = frozenset({"NODE_FAIL", "BOOT_FAIL", "PREEMPTED", "REVOKED"})
# Tasks Slurm ended at a limit of their resources (or an administrator's scancel): not tried again
# without --retry-failed, whatever the engine's end looked like from inside the task.
LIMIT_STATES = frozenset({"OUT_OF_MEMORY", "TIMEOUT", "DEADLINE", "CANCELLED"})
# Pending reasons of a queue at work: the task runs once others finish (a user's or a group's limit on
# running jobs or CPUs, a dependency, a reservation, nodes down for a while). Any other (a hold, a limit
# the task itself exceeds, per job; a partition down) waits on a person, for ever if no one acts: the
# watcher names it once instead of waiting in silence.
ROUTINE_PENDING = frozenset({"", "None", "Priority", "Resources", "JobArrayTaskLimit", "BeginTime", "Dependency",
                             "Reservation", "ReqNodeNotAvail", "NodeDown"})


def routine_pending(reason: str) -> bool:
    """Whether a pending task's Slurm reason (`ROUTINE_PENDING`) clears as other jobs finish."""
    return reason in ROUTINE_PENDING or "PerUser" in reason or "Grp" in reason or reason.startswith("Priority")
# Seconds a watching client rides out a Slurm that stopped answering (a controller restart).
UNREACHABLE_PATIENCE_S = 600.0
# Seconds a task waits for the folder's claim, which the submitter holds until the job ids are recorded.
CLAIM_WAIT_S = 300


class SlurmBackend:
    """Runs a batch as Slurm job arrays: prepare the folders, submit, poll, collect.

    Shares everything with the local backend except submission and polling: the folders are prepared
    and claimed the same way, each task runs `demcal execute` (which claims the folder on the node),
    and results are read from the folders. A folder's status records its task (`queued`, `job_id`);
    a rerun polls those tasks instead of submitting them again, and writes a failed status with
    Slurm's reason for a task Slurm ended before demcal could (time limit, out of memory, node failure).
    """

    name = "slurm"

    def __init__(self, resources: ClusterResources, folder: Path, wait: bool = True, interval: float = 10.0,
                 demcal_command: Sequence[str] | None = None):
        if not interval > 0:
            raise DemcalError(f"--poll-interval must be > 0 s (got {interval!r})")
        self.resources, self.folder, self.wait, self.interval = resources, Path(folder), wait, interval
        self.demcal_command = list(demcal_command or default_demcal_command())
        self.arrays: dict[str, int] = {}  # job id -> tasks
        self.submitted = 0

    def cancel(self, arrays: Iterable[str] | None = None) -> list[str]:
        """Withdraw arrays (default: all this client watches; Ctrl-C) and return those cancelled. Each is
        marked first, so that a task which records its stop after the mark (`driver._stopped`) is read
        as withdrawn, pending again, not as failed; an array scancel could not cancel keeps running,
        loses its mark and is left to the next collector."""
        done = []
        for job_id in list(self.arrays if arrays is None else arrays):
            withdraw(self.folder, job_id)
            try:
                cancel(job_id)
            except DemcalError:
                withdrawn_mark(self.folder, job_id).unlink(missing_ok=True)
                continue
            done.append(job_id)
        return done

    def run(self, jobs: Sequence[PlannedRun], engine: Engine, on_done: OnDone, retry_failed: bool = False,
            stream: TextIO | None = None, on_tick: OnTick | None = None) -> None:
        """Submit the runs not already queued as arrays and (with `wait`) collect them as they finish.
        `retry_failed` needs nothing here: the runner hands over only the runs it wants run, a failed
        one among them when it is to run again, and a submitted run is queued afresh."""
        if engine.mpi != self.resources.mpi_ranks:
            raise DemcalError(f"[cluster] mpi_ranks = {self.resources.mpi_ranks} but the runs use --mpi "
                              f"{engine.mpi}: give the same number (the run id includes it)")
        tasks: dict[str, Any] = {}  # '<array>_<task>' -> planned run
        fresh = []
        # A run whose task saw its engine killed and that no collector settled (after --no-wait, a lost
        # session): the queue says whether Slurm killed it at a limit, which the same resources meet again.
        killed: dict[str, dict[str, Any]] = {}
        for job in jobs:
            status = job.run.status()
            jid = str(status.get("job_id"))
            if status.get("status") in ("queued", "running") and re.fullmatch(r"\d+_\d+", jid):
                if withdrawn(self.folder, jid, since=_since(status)):
                    (job.run.path / "status.json").unlink(missing_ok=True)
                    fresh.append(job)
                else:
                    tasks[jid] = job
            else:
                fresh.append(job)
                if _killed_in_task(status):
                    killed[job.run.id] = status
        # With --retry-failed such a run is run again all the same (after more resources, say), its record
        # settled.
        try:
            states = queue_states(killed)
        except Unreachable as err:
            # Not knowing why, the run is tried once more, as before this check: nothing else waits on it.
            states = {}
            if stream is not None:
                stream.write(f"note: {err}; the runs whose task saw its engine killed are submitted again\n")
        for job in [j for j in fresh if j.run.id in killed]:
            state = states.get(job.run.id)
            if state is not None and state.state in LIMIT_STATES:
                settled = settle(job.run, state, str(killed[job.run.id]["job_id"]), self.folder)
                if not retry_failed:
                    fresh.remove(job)
                    on_done(job.run, settled)
        # Tasks of earlier arrays (a killed or --no-wait demcal): never submitted twice.
        adopted = sorted({k.split("_")[0] for k in tasks})
        for array in adopted:
            self.arrays[array] = 1 + max(int(k.split("_")[1]) for k in tasks if k.startswith(f"{array}_"))
        try:
            for start in range(0, len(fresh), MAX_ARRAY):
                tasks.update(self._submit(fresh[start:start + MAX_ARRAY], engine, stream, retry_failed, on_done))
            if not self.wait:
                return
            self._collect(tasks, on_done, stream, on_tick)
        except Unreachable as err:
            # The tasks may well be running: their folders keep their task ids for the next call.
            raise Unreachable(f"{err} The runs still queued or running keep their Slurm task ids; "
                              "`demcal run` or `demcal status` collects them once Slurm answers") from None
        except driver.Hangup:
            # A lost login session: the tasks go on, their folders keep their ids for the next collector.
            raise
        except BaseException as err:
            # Ctrl-C: cancel every array watched, leave their unfinished runs pending. A failed submission
            # cancels what this call submitted, not the arrays an earlier demcal left running.
            mine = None if isinstance(err, KeyboardInterrupt) else [a for a in self.arrays if a not in adopted]
            cancelled = set(self.cancel(mine))
            for key, job in tasks.items():
                status = job.run.status()
                # Only this task's record: the folder may be another batch's since (a local run of it).
                if (key.split("_")[0] in cancelled and status.get("status") in ("queued", "running")
                        and str(status.get("job_id")) == key):
                    (job.run.path / "status.json").unlink(missing_ok=True)
            raise

    def _submit(self, jobs: Sequence[Any], engine: Any, stream: Any, retry_failed: bool = False,
                on_done: OnDone | None = None) -> dict[str, Any]:
        """Prepare and submit one array; returns its tasks. The folders stay claimed until every task's
        job id is recorded, so nothing else runs them in between (a task waits for the claim). A run
        that another batch finished before its claim here is reported to `on_done`, not submitted."""
        if not jobs:
            return {}
        _raise_fd_limit(len(jobs) + 64)
        with contextlib.ExitStack() as claims:
            mine = []
            for job in jobs:
                try:
                    claims.enter_context(job.run.claim(driver.owner_record()))
                except Held as held:
                    if stream is not None:
                        stream.write(f"{held}: left to it\n")
                    continue
                status = job.status()
                if not driver.wanted(status, retry_failed):
                    # Finished meanwhile (as `driver.execute` checks): preparing would delete its result.
                    if on_done is not None:
                        on_done(job.run, status)
                    continue
                # The attempts so far go with the run into the queue: preparing clears its status, and a
                # run whose node failed twice is then a plain failure, not resubmitted for ever.
                made = driver.attempts_made(status)
                job.prepare(engine)
                mine.append((job, made))
            if not mine:
                return {}
            script, listed = write_array(self.folder, self.resources, [j.run.path for j, _ in mine],
                                         self.demcal_command)
            try:
                job_id = submit(script, len(mine), self.resources.throttle)
            except BaseException:
                # Nothing was submitted: no script or list may suggest otherwise.
                script.unlink(missing_ok=True)
                listed.unlink(missing_ok=True)
                raise
            # Until every folder names its task, a signal (Ctrl-C, a lost session) waits: an array that no
            # folder records would be submitted again by the next run (and not be cancelled by Ctrl-C).
            with _signals_deferred():
                self.arrays[job_id] = len(mine)
                now = time.time()
                for task, (job, made) in enumerate(mine):
                    job.run.write_status({"status": "queued", "job_id": f"{job_id}_{task}", "backend": self.name,
                                          "submitted": now, "host": socket.gethostname(), "attempt": made})
        self.submitted += len(mine)
        if stream is not None:
            stream.write(f"submitted {len(mine)} run(s) as Slurm array {job_id} (script {script})\n")
        return {f"{job_id}_{t}": j for t, (j, _) in enumerate(mine)}

    def _collect(self, tasks: dict[str, Any], on_done: Callable[[Any, dict[str, Any]], None], stream: Any,
                 on_tick: Callable[[Sequence[Any]], None] | None) -> None:
        """Poll every array once per interval until each task has finished; report each run once."""
        left = dict(tasks)

        def arrays() -> list[tuple[str, int | None]]:
            return [(a, self.arrays.get(a)) for a in sorted({k.split("_")[0] for k in left})]

        def note(text: str) -> None:
            if stream is not None:
                stream.write(f"{text}\n")

        told: set[tuple[str, str]] = set()
        for states in poll_rounds(arrays, self.interval, patience=UNREACHABLE_PATIENCE_S, note=note,
                                  answered=self.submitted > 0):
            running = []
            stuck: dict[tuple[str, str], int] = {}
            for key in list(left):
                array, task = key.split("_")
                st = states[array].get(int(task))
                if st is not None and st.alive:
                    if st.state == "RUNNING":
                        running.append(left[key].run)
                    elif st.state == "PENDING" and not routine_pending(st.reason):
                        stuck[array, st.reason] = stuck.get((array, st.reason), 0) + 1
                    continue
                job = left.pop(key)
                on_done(job.run, settle(job.run, st, key, self.folder))
            for (array, reason), n in stuck.items():
                if (array, reason) not in told:
                    told.add((array, reason))
                    note(pending_note(array, reason, n))
            if not left:
                return
            if on_tick is not None:
                on_tick(running)


def pending_note(job_id: str, reason: str, n_tasks: int) -> str:
    """The watcher's one line on `n_tasks` tasks of array `job_id` that Slurm keeps pending for a
    `reason` outside ROUTINE_PENDING, with what lets them run."""
    if reason == "JobHeldAdmin":
        act = f"an administrator must release them (`scontrol release {job_id}`), or cancel with `scancel {job_id}`"
    elif reason.startswith("JobHeld"):
        act = f"`scontrol release {job_id}` lets them run"
    else:
        act = ("`scontrol show job " + job_id + "` says more; if no one can lift it, cancel with `scancel "
               + job_id + "` (or Ctrl-C here) and change the [slurm] resources")
    return (f"Slurm array {job_id}: {n_tasks} task(s) pending for reason {reason}, which waits on someone: "
            f"{act}; demcal keeps waiting")


def settle(run: RunDir, state: TaskState | None, job_id: str, log_dir: Path) -> dict[str, Any]:
    """The final status of a run whose task has left the queue: what demcal wrote, or, when the task
    ended before demcal could record anything, a failure with Slurm's reason (written to the folder)
    and the tail of what the engine printed, else of the task's Slurm log."""
    status = run.status()
    # Done or failed, or resubmitted since (another task's): not this task's to settle. Except an engine
    # the task saw killed from outside (transient, to be tried again) where Slurm names why: its memory
    # or time limit, which a rerun with the same resources meets again.
    ours = str(status.get("job_id")) == job_id
    outside = (status.get("status") == "failed" and status.get("transient") and state is not None
               and state.state in LIMIT_STATES)
    if not ours or (status.get("status") in ("done", "failed") and not outside):
        return status
    if withdrawn(log_dir, job_id, since=_since(status)):
        (run.path / "status.json").unlink(missing_ok=True)
        return run.status()
    if state is None:
        reason = ("Slurm: the task left the queue without a result and Slurm keeps no record of it "
                  "(no accounting); see its log")
    else:
        reason = failure_reason(state) or f"Slurm: the task ended ({state.state}) but the run has no result"
    array, task = job_id.split("_")
    tail = (status.get("log_tail") or log_tail(run.path / "stdout.txt")
            or log_tail(task_log(log_dir, array, int(task))))
    data = {"status": "failed", "reason": reason, "job_id": job_id, "finished": time.time(), "responses": {},
            "log_tail": tail, "transient": state is not None and state.state in TRANSIENT_STATES,
            # A running task's status (and a failure it wrote) counts its own attempt already; a queued
            # one's counts those before it.
            "attempt": int(status.get("attempt", 0)) + (status.get("status") == "queued"), "limit": False,
            "backend": "slurm"}
    run.write_status(data)
    return data


def _since(status: Mapping[str, Any]) -> float:
    """When the folder's task began, for `withdrawn`: its submission, or (a running task's status,
    which the task wrote) its start."""
    return float(status.get("submitted", status.get("started", 0.0)) or 0.0)


def withdrawn_mark(log_dir: Path, job_id: str) -> Path:
    """The file that marks the array of task or array `job_id` as withdrawn (the batch script exports
    the same path as DEMCAL_WITHDRAWN)."""
    return Path(log_dir) / f"{WITHDRAWN}{str(job_id).split('_')[0]}"


def withdraw(log_dir: Path, job_id: str) -> None:
    """Mark array `job_id` as cancelled by the demcal that submitted it (its runs go back to pending)."""
    Path(log_dir).mkdir(parents=True, exist_ok=True)
    withdrawn_mark(log_dir, job_id).touch()


def withdrawn(log_dir: Path, job_id: str, since: float = 0.0) -> bool:
    """Whether the array of task or array `job_id` was withdrawn by its demcal (`withdraw`) at or after
    `since` (its submission, s since the epoch): a mark older than that is of an earlier array with the
    same id (job ids start again when a cluster's state is wiped)."""
    try:
        return withdrawn_mark(log_dir, job_id).stat().st_mtime >= since
    except FileNotFoundError:
        return False


def settle_gone(statuses: Mapping[str, Mapping[str, Any]], queue: Mapping[str, TaskState | None],
                run_dirs: Callable[[str], Any], log_dir: Path) -> list[str]:
    """Settle the runs whose task has left the queue (`queue_states`: finished, or unknown to Slurm)
    as a collecting `demcal run` would, and return their ids: what `demcal status` does, so that a
    task Slurm ended while no demcal watched is recorded with Slurm's reason."""
    gone = [rid for rid, st in queue.items() if st is None or not st.alive]
    for rid in gone:
        try:
            settle(run_dirs(rid), queue[rid], str(statuses[rid]["job_id"]), log_dir)
        except OSError as err:  # a folder one may read but not write: its status waits for its owner
            print(f"demcal: note: {rid} not collected ({err.strerror})", file=sys.stderr)
    return gone


def _killed_in_task(status: Mapping[str, Any]) -> bool:
    """A failure a Slurm task recorded as an engine killed from outside (transient), which the queue
    may explain as a limit of the task's resources (`settle`)."""
    return (status.get("status") == "failed" and bool(status.get("transient"))
            and re.fullmatch(r"\d+_\d+", str(status.get("job_id"))) is not None)


def queue_states(statuses: Mapping[str, Mapping[str, Any]]) -> dict[str, TaskState | None]:
    """The queue's view of runs whose status names a Slurm task (queued, running, or `_killed_in_task`:
    run id -> its task state, None when Slurm no longer knows it), with one squeue call per array.
    Unreachable when Slurm cannot be asked (not installed here, or not answering)."""
    keyed = {rid: str(st["job_id"]) for rid, st in statuses.items()
             if (st.get("status") in ("queued", "running") or _killed_in_task(st))
             and re.fullmatch(r"\d+_\d+", str(st.get("job_id")))}
    if not keyed:
        return {}
    if shutil.which("squeue") is None:
        raise Unreachable("squeue is not on the PATH, so the queue cannot be asked about the runs that name "
                          "Slurm tasks")
    out: dict[str, TaskState | None] = {}
    for array in sorted({v.split("_")[0] for v in keyed.values()}):
        # Every task named, so that one purged from the queue beside live ones is asked of sacct.
        states = poll(array, 1 + max(int(v.split("_")[1]) for v in keyed.values() if v.split("_")[0] == array))
        for rid, key in keyed.items():
            if key.split("_")[0] == array:
                out[rid] = states.get(int(key.split("_")[1]))
    return out


@contextlib.contextmanager
def _signals_deferred() -> Iterator[None]:
    """SIGINT, SIGTERM and SIGHUP held back until the block ends, then raised again for the handlers in
    force. By handler, not by signal mask: a mask of the main thread leaves the signal to the native
    threads of numerical libraries, whose C handler then interrupts the main thread all the same.
    Outside the main thread (no handlers there) nothing is held."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught: list[int] = []
    held = [s for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP) if signal.getsignal(s) != signal.SIG_IGN]
    before = {sig: signal.signal(sig, lambda signum, frame: caught.append(signum)) for sig in held}
    try:
        yield
    finally:
        for sig, handler in before.items():
            signal.signal(sig, handler)
        for sig in dict.fromkeys(caught):
            signal.raise_signal(sig)


def _raise_fd_limit(needed: int) -> None:
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft != resource.RLIM_INFINITY and soft < needed:
        resource.setrlimit(resource.RLIMIT_NOFILE, (min(max(needed, soft), hard), hard))


__all__ = [
    "ClusterResources",
    "SlurmBackend",
    "TaskState",
    "Unreachable",
    "array_script",
    "cancel",
    "decode_wait_status",
    "default_demcal_command",
    "expand_array_range",
    "failure_reason",
    "format_time_limit",
    "parse_sacct",
    "parse_squeue_json",
    "parse_time_limit",
    "poll",
    "poll_rounds",
    "queue_states",
    "read_task_list",
    "settle",
    "settle_gone",
    "submit",
    "summary",
    "task_log",
    "wait_array",
    "withdraw",
    "withdrawn",
    "withdrawn_mark",
    "write_array",
    "write_task_list",
]
