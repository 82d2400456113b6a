"""Finding and describing the LIGGGHTS binary.

The binary is, in order: the `--engine` option, the DEMCAL_LIGGGHTS environment variable, or
`liggghts` on the PATH. Its version line is part of every run's hash, so a different build never
reuses another build's results.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import subprocess
import tempfile
from dataclasses import dataclass
from functools import cache
from pathlib import Path

from demcal.errors import DemcalError
from demcal.files import atomic_write

INSTALL_HINT = ("install LIGGGHTS-PUBLIC 3.8 (Debian/Ubuntu: apt-get install -y --no-install-recommends "
                "liggghts; `make demo` and `make test` do this when run as root), or point "
                "DEMCAL_LIGGGHTS / --engine at a liggghts binary, e.g. an HPC module's")


# How each MPI launcher is told the number of ranks.
LAUNCHERS = {"mpirun": ["--allow-run-as-root", "-np"], "srun": ["-n"]}


@dataclass(frozen=True)
class Engine:
    """A LIGGGHTS binary and how to launch it (optionally under mpirun)."""

    binary: str
    version: str
    mpi: int = 1

    def command(self, deck: str = "in.deck", log: str = "log.liggghts") -> list[str]:
        """The command line that runs `deck` in the current directory."""
        cmd = [self.binary, "-in", deck, "-log", log]
        if self.mpi > 1:
            # A cluster task starts its ranks with the cluster's launcher (srun), from [cluster] launcher.
            launcher = os.environ.get("DEMCAL_MPI_LAUNCHER", "mpirun")
            if launcher not in LAUNCHERS:
                raise DemcalError(f"DEMCAL_MPI_LAUNCHER must be one of {', '.join(LAUNCHERS)} (got {launcher!r})")
            path = shutil.which(launcher)
            if path is None:
                raise DemcalError(f"--mpi needs {launcher} on the PATH")
            cmd = [path, *LAUNCHERS[launcher], str(self.mpi), *cmd]
        return cmd


def _cache_file() -> Path:
    root = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(root) / "demcal" / "engine-versions.json"


@cache
def _version(binary: str) -> str:
    """The binary's version line, cached by path, size and modification time (asking LIGGGHTS costs
    a third of a second, which would show in every short command)."""
    st = os.stat(binary)
    key = f"{binary}:{st.st_size}:{st.st_mtime_ns}"
    cache_file = _cache_file()
    try:
        known = json.loads(cache_file.read_text())
    except (OSError, ValueError):
        known = {}
    if isinstance(known, dict) and isinstance(known.get(key), str):
        return known[key]
    version = _ask_version(binary)
    with contextlib.suppress(OSError):  # a read-only home only costs the look-up next time
        atomic_write(cache_file, json.dumps({**(known if isinstance(known, dict) else {}), key: version}))
    return version


def _ask_version(binary: str) -> str:
    try:
        out = subprocess.run([binary, "-in", os.devnull, "-log", "none"], capture_output=True, text=True,
                             timeout=60, cwd=tempfile.gettempdir(),
                             stdin=subprocess.DEVNULL)
    except OSError as err:
        raise DemcalError(f"cannot run LIGGGHTS at {binary}: {err}") from None
    except subprocess.TimeoutExpired:
        raise DemcalError(f"{binary} did not answer within 60 s") from None
    for line in out.stdout.splitlines():
        if line.startswith("LIGGGHTS"):
            return line.strip()
    raise DemcalError(f"{binary} does not look like LIGGGHTS (no version line): {INSTALL_HINT}")


def find_engine(explicit: str | None = None, mpi: int = 1) -> Engine:
    """Locate LIGGGHTS and read its version; DemcalError with install instructions if missing."""
    name = explicit or os.environ.get("DEMCAL_LIGGGHTS") or "liggghts"
    binary = shutil.which(name)
    if binary is None:
        raise DemcalError(f"LIGGGHTS not found ({name!r}): {INSTALL_HINT}")
    if mpi < 1:
        raise DemcalError(f"--mpi must be >= 1 (got {mpi})")
    return Engine(binary=os.path.abspath(binary), version=_version(os.path.abspath(binary)), mpi=mpi)
