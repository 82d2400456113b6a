"""Self-describing run directories keyed by a hash of everything that determines the result.

Layout of `runs/<study>/<run-id>/`:
  in.deck, meshes/*.stl, ...  every input file, exactly as run
  params.json                 the resolved case (materials, contacts, conditions, seed, ...)
  engine.txt                  LIGGGHTS version line and MPI ranks
  command.txt                 the command line
  README.md                   what this run is, in words
  status.json                 status (running, done, failed), reason, timing, responses, log tail
  .lock                       held (flock) by the one executor of the run while it prepares and runs it
  log.liggghts, stdout.txt    engine output; final.dump etc. as the deck writes them

The run id is the SHA-256 of the input files, the engine version and the MPI rank count, so the same
inputs are never run twice and a changed input always gets a fresh directory.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import os
import time
from collections.abc import Iterator, Mapping
from functools import lru_cache
from pathlib import Path
from typing import Any

from demcal.core.study import Case, read_case, read_record
from demcal.engine.binary import Engine
from demcal.errors import DemcalError
from demcal.files import UMASK, atomic_write

ID_LENGTH = 16
# A claim meets a lock held for a moment by `holder()` (a look by `demcal status` or a waiting batch):
# it tries again a few times before it reads the folder as another executor's (measured: 269 of 5951
# claims of a free folder failed beside a process looking once a second, with one try).
CLAIM_TRIES = 5
CLAIM_RETRY_S = 0.01


def run_id(inputs: Mapping[str, str], engine_version: str, mpi: int = 1) -> str:
    """Hex digest identifying a run: input files (by name and content), engine version, MPI ranks."""
    h = hashlib.sha256()
    for name in sorted(inputs):
        h.update(f"{name}\0{_digest(inputs[name])}\n".encode())
    h.update(f"{engine_version}\nmpi={mpi}".encode())
    return h.hexdigest()[:ID_LENGTH]


@lru_cache(maxsize=256)
def _digest(text: str) -> str:
    # The runs of a study share their meshes and data files: hash each distinct text once.
    return hashlib.sha256(text.encode()).hexdigest()


def write_json(path: Path, data: Any) -> None:
    atomic_write(path, json.dumps(data, indent=2, sort_keys=True, allow_nan=True) + "\n")


class Held(Exception):
    """Another executor (a batch, or a cluster task) holds the run folder; `owner` says who."""

    def __init__(self, run: RunDir, owner: Mapping[str, Any]):
        self.run, self.owner = run, dict(owner)
        super().__init__(f"run {run.id} is held by {describe_owner(owner)}")


def describe_owner(owner: Mapping[str, Any]) -> str:
    """'pid 123 on host h (job 45_2) since 10:02:11', from what the holder recorded."""
    since = owner.get("since")
    when = f" since {time.strftime('%H:%M:%S', time.localtime(since))}" if isinstance(since, int | float) else ""
    job = f" (job {owner['job_id']})" if owner.get("job_id") else ""
    return f"pid {owner.get('pid', '?')} on host {owner.get('host', '?')}{job}{when}"


# queued: submitted to a cluster backend, whose job id the status names.
STATES = ("pending", "queued", "running", "done", "failed")


class RunDir:
    """One run directory on disk."""

    def __init__(self, path: Path):
        self.path = Path(path)

    @property
    def id(self) -> str:
        return self.path.name

    def status(self) -> dict[str, Any]:
        """Contents of status.json; {'status': 'pending'} for a prepared or unknown run, and for a
        status file that is not a status (then with a reason): such a run is simply run again. A file
        the system cannot read (no permission, an I/O error) is a DemcalError: a finished run behind it
        must not be run again, and its result deleted."""
        try:
            data = json.loads((self.path / "status.json").read_bytes())
        except (FileNotFoundError, NotADirectoryError):
            return {"status": "pending"}
        except ValueError:
            return {"status": "pending", "reason": "unreadable status.json"}
        except OSError as err:
            raise DemcalError(f"{self.path / 'status.json'}: cannot be read ({err.strerror or err}); "
                              "fix its permissions or the file system and run again") from None
        if not isinstance(data, dict) or data.get("status") not in STATES:
            return {"status": "pending", "reason": "unreadable status.json"}
        return data

    @contextlib.contextmanager
    def claim(self, owner: Mapping[str, Any]) -> Iterator[None]:
        """Hold the run folder for one executor: an exclusive `flock` on `.lock`, released when the
        block ends or the process dies (so a killed batch never leaves a stale claim). Raises Held,
        naming the holder, when another executor has it."""
        try:
            self.path.mkdir(parents=True, exist_ok=True)
            fd = os.open(self.path / ".lock", os.O_RDWR | os.O_CREAT, 0o666 & ~UMASK)
        except OSError as err:
            raise DemcalError(f"cannot use run folder {self.path}: {err.strerror}") from None
        try:
            for attempt in range(CLAIM_TRIES):
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                    break
                except BlockingIOError:
                    if attempt == CLAIM_TRIES - 1:
                        raise Held(self, _read_owner(fd)) from None
                    time.sleep(CLAIM_RETRY_S)
            os.ftruncate(fd, 0)
            os.pwrite(fd, json.dumps(dict(owner)).encode(), 0)
            yield
        finally:
            os.close(fd)

    def holder(self) -> dict[str, Any] | None:
        """Who holds the folder now, or None when nobody does."""
        try:
            fd = os.open(self.path / ".lock", os.O_RDONLY)
        except OSError:
            return None
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
            except BlockingIOError:
                return _read_owner(fd)
            return None
        finally:
            os.close(fd)

    def write_status(self, data: Mapping[str, Any]) -> None:
        write_json(self.path / "status.json", dict(data))

    def case(self) -> Case:
        """The resolved case recorded in params.json; DemcalError naming the file if unusable."""
        return read_case(self.path / "params.json")

    def engine(self) -> dict[str, Any]:
        """The engine record (version, mpi, and the binary the folder was prepared with) of engine.txt;
        DemcalError naming the file if unusable."""
        data = self._record("engine.txt")
        if not isinstance(data.get("version"), str) or not isinstance(data.get("mpi"), int) or data["mpi"] < 1:
            raise DemcalError(f"{self.path / 'engine.txt'}: needs a version string and mpi >= 1")
        return data

    def _record(self, name: str) -> dict[str, Any]:
        return read_record(self.path / name)

    def prepare(self, inputs: Mapping[str, str], case: Case, engine: Engine) -> None:
        """Write the inputs and the run's description. Any output of an earlier, unfinished attempt
        is removed so that a resumed run never reads stale files. Call it holding the claim."""
        self.path.mkdir(parents=True, exist_ok=True)
        for name in ("log.liggghts", "stdout.txt", "status.json"):
            (self.path / name).unlink(missing_ok=True)
        # LIGGGHTS writes restart_forced_<pid>.data when a signal stops it: never part of a result.
        for stale in [*self.path.glob("*.dump"), *self.path.glob("restart_forced_*")]:
            stale.unlink()
        for name, text in inputs.items():
            atomic_write(self.path / name, text)
        write_json(self.path / "params.json", case.record())
        write_json(self.path / "engine.txt", {"version": engine.version, "mpi": engine.mpi, "binary": engine.binary})
        atomic_write(self.path / "command.txt", " ".join(engine.command()) + "\n")
        atomic_write(self.path / "README.md", _readme(self.id, case, engine))


def _read_owner(fd: int) -> dict[str, Any]:
    try:
        data = json.loads(os.pread(fd, 4096, 0) or b"{}")
    except ValueError:
        data = {}
    return data if isinstance(data, dict) else {}


def _readme(rid: str, case: Case, engine: Engine) -> str:
    conds = "\n".join(f"- {k} = {v}" for k, v in case.conditions.items())
    point = "\n".join(f"- {k} = {v}" for k, v in case.point.items()) or "- (the study's own values)"
    return (f"# Run {rid}\n\nStudy `{case.study}`, experiment `{case.experiment}`, design point "
            f"{case.point_index}, replicate {case.replicate} (seed {case.seed}).\n\n"
            f"Factor values:\n{point}\n\nConditions (SI units):\n{conds}\n\n"
            f"Engine: {engine.version}, {engine.mpi} MPI rank(s). Re-run by hand with the command in "
            "command.txt from this folder. params.json holds every value; status.json the outcome.\n")
