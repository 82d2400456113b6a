"""The [cluster] section of a study: resources of one run on a Slurm cluster, validated like every
other section (`demcal.execution.slurm` turns them into a batch script). Every string ends up in a
shell script, so each is checked against a strict pattern."""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from demcal.core.schema import Field, check_section
from demcal.errors import DemcalError

CONTROL_CHARS = re.compile(r"[\x00-\x1f\x7f]")
_PREAMBLE_CONTROL = re.compile(r"[\x00-\x08\x0b-\x1f\x7f]")  # tab and newline are allowed
NAME_PATTERN = r"[A-Za-z0-9][A-Za-z0-9_.-]*"
# sbatch options that demcal sets itself, or that a key of [cluster] sets.
_MANAGED_OPTIONS = {
    "array": "demcal submits the runs as one array", "output": "demcal puts the task logs in slurm/",
    "error": "demcal puts the task logs in slurm/", "input": "a task reads no standard input",
    "chdir": "demcal sets the working folder", "wrap": "demcal writes the batch script",
    "parsable": "demcal reads the job id itself", "job-name": "demcal names the job after the study",
    "open-mode": "demcal appends to the task logs", "nodes": "a run uses one node",
    "partition": "use the key partition", "account": "use the key account", "time": "use the key time_limit",
    "ntasks": "use the key mpi_ranks", "cpus-per-task": "use the key cpus_per_run",
    "mem": "use the key memory",
}
_TIME_RE = re.compile(r"(?:(?P<days>\d+)-)?(?P<h>\d+):(?P<m>\d{1,2}):(?P<s>\d{1,2})")


@dataclass(frozen=True)
class ClusterField(Field):
    """A `Field` for values that reach the batch script: strings checked against `pattern` (a full
    match; `why` says what is allowed), lists of such strings (`kind=list`), multi-line shell text
    (`multiline`), and time limits (`kind=str`, `time=True`)."""

    pattern: str = ""
    why: str = ""
    multiline: bool = False
    time: bool = False

    def check(self, value: Any, where: str) -> Any:
        if self.time:
            return parse_time_limit(value, where)
        if self.kind is list:
            if not isinstance(value, list):
                raise DemcalError(f"{where}: must be a list of strings (got {value!r})")
            return tuple(self._check_str(v, f"{where} item {i + 1}") for i, v in enumerate(value))
        if self.kind is str and not self.choices:
            return self._check_str(value, where)
        return super().check(value, where)

    def _check_str(self, value: Any, where: str) -> str:
        if not isinstance(value, str):
            raise DemcalError(f"{where}: must be a string (got {value!r})")
        if self.multiline:
            if _PREAMBLE_CONTROL.search(value):
                raise DemcalError(f"{where}: control characters are not allowed in shell text (got {value!r})")
            for line in value.splitlines():
                if line.lstrip().upper().startswith("#SBATCH"):
                    raise DemcalError(f"{where}: put sbatch options in extra_sbatch, not in the preamble "
                                      f"(got {line.strip()!r})")
            return value.strip("\n")
        if CONTROL_CHARS.search(value):
            raise DemcalError(f"{where}: must be a single line without control characters: it is written "
                              f"into the batch script (got {value!r})")
        if value and self.pattern and not re.fullmatch(self.pattern, value):
            raise DemcalError(f"{where}: {self.why} (got {value!r})")
        return value


def parse_time_limit(value: Any, where: str) -> int:
    """A time limit in seconds (0 = the partition's default) from minutes (a whole number, or a
    string of digits, as Slurm reads it) or 'HH:MM:SS' / 'D-HH:MM:SS'."""
    if isinstance(value, bool):
        raise DemcalError(f"{where}: give minutes or 'HH:MM:SS' (got {value!r})")
    if isinstance(value, int):
        minutes = value
    elif isinstance(value, str) and re.fullmatch(r"\d+", value.strip()):
        minutes = int(value.strip())
    elif isinstance(value, str):
        if value.strip() == "":
            return 0
        m = _TIME_RE.fullmatch(value.strip())
        if not m:
            hint = (" (Slurm would read 'A:B' as minutes:seconds; write HH:MM:SS)"
                    if re.fullmatch(r"\d+:\d+", value.strip()) else "")
            raise DemcalError(f"{where}: give minutes or 'HH:MM:SS' or 'D-HH:MM:SS'{hint} (got {value!r})")
        h, mi, s = int(m["h"]), int(m["m"]), int(m["s"])
        if mi > 59 or s > 59:
            raise DemcalError(f"{where}: minutes and seconds must be below 60 (got {value!r})")
        seconds = ((int(m["days"] or 0) * 24 + h) * 60 + mi) * 60 + s
        if seconds <= 0:
            raise DemcalError(f"{where}: must be longer than zero (got {value!r}); leave it out for the "
                              "partition's default")
        return seconds
    else:
        raise DemcalError(f"{where}: give minutes or 'HH:MM:SS' (got {value!r})")
    if minutes <= 0:
        raise DemcalError(f"{where}: must be at least 1 minute (got {value!r}); leave it out for the "
                          "partition's default")
    return minutes * 60


def format_time_limit(seconds: int) -> str:
    """'HH:MM:SS', or 'D-HH:MM:SS' from one day on (the form sbatch --time and squeue use)."""
    days, rest = divmod(int(seconds), 86400)
    h, rest = divmod(rest, 3600)
    m, s = divmod(rest, 60)
    return f"{days}-{h:02d}:{m:02d}:{s:02d}" if days else f"{h:02d}:{m:02d}:{s:02d}"


CLUSTER_FIELDS: dict[str, Field] = {
    "partition": ClusterField(str, "", pattern=rf"{NAME_PATTERN}(,{NAME_PATTERN})*",
                              why="a partition name, or several separated by commas (letters, digits, _ . -)",
                              doc="Slurm partition (sbatch --partition); empty: the cluster's default"),
    "account": ClusterField(str, "", pattern=NAME_PATTERN, why="an account name (letters, digits, _ . -)",
                            doc="account charged for the runs (sbatch --account); empty: your default"),
    "time_limit": ClusterField(str, "", time=True, unit="minutes or HH:MM:SS",
                               doc="wall-clock limit per run (sbatch --time); Slurm kills a run that "
                                   "exceeds it; empty: the partition's default"),
    "cpus_per_run": ClusterField(int, 0, low=0, high=4096, unit="CPUs",
                                 doc="CPUs reserved per run; a multiple of mpi_ranks; 0: one per MPI rank"),
    "mpi_ranks": ClusterField(int, 1, low=1, high=4096, unit="ranks",
                              doc="MPI ranks per run (sbatch --ntasks); must match the runs' --mpi"),
    "memory": ClusterField(str, "", pattern=r"\d+[KMGT]?", unit="MB, or with suffix K/M/G/T",
                           why="a size such as 4000 (MB), 500M or 4G (suffix K, M, G or T)",
                           doc="memory per run (sbatch --mem); a run above it ends OUT_OF_MEMORY where "
                               "the cluster enforces it; empty: the partition's default"),
    "throttle": ClusterField(int, 0, low=0, high=100000, unit="runs",
                             doc="at most this many runs of the array at once (sbatch --array=...%N); 0: no limit"),
    "extra_sbatch": ClusterField(list, (), pattern=r"--[A-Za-z][A-Za-z0-9-]*(=\S.*)?",
                                 why="a long sbatch option such as '--qos=short' or '--exclusive' "
                                     "(it becomes one '#SBATCH' line)",
                                 doc="further sbatch options, one '#SBATCH' line each"),
    "preamble": ClusterField(str, "", multiline=True, unit="shell",
                             doc="shell lines each task runs before demcal (module load, source a venv); "
                                 "a failing line fails the task"),
    "launcher": ClusterField(str, "mpirun", choices=("mpirun", "srun"),
                             doc="how a run with mpi_ranks > 1 starts its MPI ranks (exported as "
                                 "DEMCAL_MPI_LAUNCHER)"),
}


@dataclass(frozen=True)
class ClusterResources:
    """Validated resources of one run (one array task) and of the array as a whole."""

    partition: str = ""
    account: str = ""
    time_limit_s: int = 0
    cpus_per_run: int = 0
    mpi_ranks: int = 1
    memory: str = ""
    throttle: int = 0
    extra_sbatch: tuple[str, ...] = ()
    preamble: str = ""
    launcher: str = "mpirun"

    @classmethod
    def from_section(cls, raw: Any, where: str) -> ClusterResources:
        """From the TOML table of a study's [cluster] section; `where` names it in errors (e.g.
        'studies/x.toml [cluster]')."""
        values = check_section({} if raw is None else raw, CLUSTER_FIELDS, where)
        return cls._build(values, where)

    def with_overrides(self, values: Mapping[str, Any], where: str = "command line") -> ClusterResources:
        """A copy with the given [cluster] keys replaced (None: keep; extra_sbatch lines are added to
        the study's); values are checked like the section's (whole numbers may come as strings)."""
        given = {k: v for k, v in values.items() if v is not None}
        unknown = [k for k in given if k not in CLUSTER_FIELDS]
        if unknown:
            raise DemcalError(f"{where}: unknown cluster setting {unknown[0]!r} (known: {', '.join(CLUSTER_FIELDS)})")
        current = {k: getattr(self, "time_limit_s" if k == "time_limit" else k) for k in CLUSTER_FIELDS}
        for key, value in given.items():
            spec = CLUSTER_FIELDS[key]
            label = f"{where} --{key.replace('_', '-')}"
            if key == "extra_sbatch":  # added after the study's lines
                value = [*self.extra_sbatch, *([value] if isinstance(value, str) else value)]
            if spec.kind is int and isinstance(value, str):
                if not re.fullmatch(r"\d+", value.strip()):
                    raise DemcalError(f"{label}: must be a whole number (got {value!r})")
                value = int(value)
            current[key] = spec.check(value, label)
        return self._build(current, where)

    @classmethod
    def _build(cls, values: Mapping[str, Any], where: str) -> ClusterResources:
        ranks, cpus = values["mpi_ranks"], values["cpus_per_run"]
        if cpus and cpus % ranks:
            raise DemcalError(f"{where} cpus_per_run: must be a multiple of mpi_ranks = {ranks} (got {cpus})")
        for option in values["extra_sbatch"]:
            name = option[2:].split("=", 1)[0]
            if name in _MANAGED_OPTIONS:
                raise DemcalError(f"{where} extra_sbatch: {option!r} is not allowed: {_MANAGED_OPTIONS[name]}")
        return cls(partition=values["partition"], account=values["account"],
                   time_limit_s=values["time_limit"] if isinstance(values["time_limit"], int) else 0,
                   cpus_per_run=cpus, mpi_ranks=ranks, memory=values["memory"], throttle=values["throttle"],
                   extra_sbatch=tuple(values["extra_sbatch"]), preamble=values["preamble"],
                   launcher=values["launcher"])

    @property
    def cpus_per_rank(self) -> int:
        return max(1, self.cpus_per_run // self.mpi_ranks) if self.cpus_per_run else 1

    def sbatch_options(self) -> list[str]:
        """The sbatch options these resources stand for, one '#SBATCH' line each."""
        opts = ["--nodes=1", f"--ntasks={self.mpi_ranks}", f"--cpus-per-task={self.cpus_per_rank}"]
        if self.partition:
            opts.append(f"--partition={self.partition}")
        if self.account:
            opts.append(f"--account={self.account}")
        if self.time_limit_s:
            opts.append(f"--time={format_time_limit(self.time_limit_s)}")
        if self.memory:
            opts.append(f"--mem={self.memory}")
        return [*opts, *self.extra_sbatch]
