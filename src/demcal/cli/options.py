"""Command-line options and helpers that several sub-commands share: the engine, the runs folder,
the backend (local or Slurm, with the Slurm resources that override a study's [cluster] section),
the worker count, --json, and signals that stop a batch like Ctrl-C."""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from demcal.core.cluster import CLUSTER_FIELDS
from demcal.core.study import Study
from demcal.errors import DemcalError
from demcal.execution import runner, slurm
from demcal.execution.backends import Backend, LocalBackend
from demcal.execution.driver import Hangup, Stopper

STUDY_HELP = "study file (TOML; see docs/study-file.md), e.g. studies/demo.toml"


def workers_argument(p: argparse.ArgumentParser, help: str = "engine processes at a time, >= 1 (default: "
                     "number of cores)") -> None:
    """--workers, the local backend's engine processes at a time."""
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1, help=help)


def engine_arguments(p: argparse.ArgumentParser) -> None:
    """--engine, --mpi and --runs-dir."""
    p.add_argument("--engine", help="LIGGGHTS binary (default: $DEMCAL_LIGGGHTS or liggghts on PATH)")
    p.add_argument("--mpi", type=int, default=None, help="MPI ranks per run (default: the study's [cluster] "
                   "mpi_ranks, else 1; multisphere decks get slower with MPI on LIGGGHTS 3.8)")
    runs_dir_argument(p)


def backend_arguments(p: argparse.ArgumentParser) -> None:
    """--backend, --no-wait, --poll-interval and the Slurm resources."""
    p.add_argument("--backend", choices=("local", "slurm"), default="local",
                   help="where runs execute: this machine (default), or Slurm job arrays (docs/slurm.md)")
    p.add_argument("--no-wait", action="store_true",
                   help="slurm: submit and return; a later `demcal run` or `demcal status` collects")
    p.add_argument("--poll-interval", type=float, default=None, metavar="SECONDS",
                   help="slurm: seconds between looks at the queue (one squeue call each; default 10)")
    cluster_arguments(p)


def mpi_ranks(args: argparse.Namespace, study: Study) -> int:
    """MPI ranks per run: --mpi, else --mpi-ranks, else the study's [cluster] mpi_ranks (1 by default),
    whatever the backend, so a study's run ids are the same on this machine and on the cluster."""
    if args.mpi is not None:
        return int(args.mpi)
    given = getattr(args, "mpi_ranks", None)
    return int(given) if given is not None else study.cluster.mpi_ranks


# Seconds between looks at the Slurm queue (one squeue call each).
POLL_INTERVAL = 10.0


def refuse_run_options(args: argparse.Namespace, why: str) -> None:
    """DemcalError where options that direct runs (--backend slurm, the Slurm options) are given to a
    command that runs none (`why`, in words): refused, not ignored."""
    unused = [*(["--backend slurm"] if args.backend != "local" else []), *slurm_options(args)]
    if unused:
        one = len(unused) == 1
        raise DemcalError(f"{', '.join(unused)}: {why}, so {'it' if one else 'they'} would go unused; leave "
                          f"{'it' if one else 'them'} out")


def slurm_options(args: argparse.Namespace) -> list[str]:
    """The Slurm options given on the command line (--no-wait, --poll-interval, the resources), as
    typed; given at all, whatever the value (a 0, == False, is given too)."""
    given = [k for k in ("no_wait", "poll_interval", *CLUSTER_FIELDS)
             if (v := getattr(args, k, None)) is not None and v is not False and v != []]
    return ["--sbatch" if k == "extra_sbatch" else f"--{k.replace('_', '-')}" for k in given]


def make_backend(args: argparse.Namespace, study: Study, root: Path) -> Backend:
    """The backend a command asked for, with the study's [cluster] settings under the command line's."""
    if args.backend == "local":
        slurm_only = slurm_options(args)
        if slurm_only:
            # Without --backend slurm the whole study would run here, on a login node as likely as not.
            what = "is a Slurm option" if len(slurm_only) == 1 else "are Slurm options"
            raise DemcalError(f"{', '.join(slurm_only)} {what}: add --backend slurm (or leave them out to run on "
                              "this machine)")
        return LocalBackend(args.workers)
    interval = POLL_INTERVAL if args.poll_interval is None else args.poll_interval
    if not interval > 0:
        raise DemcalError(f"--poll-interval must be above 0 s (got {interval:g})")
    resources = study.cluster.with_overrides(cluster_overrides(args))
    return slurm.SlurmBackend(resources, runner.study_dir(study, root) / "slurm", wait=not args.no_wait,
                              interval=interval)


def runs_dir_argument(p: argparse.ArgumentParser) -> None:
    """--runs-dir (see `runs_dir`)."""
    p.add_argument("--runs-dir", type=Path, default=None,
                   help="folder of the studies' run folders (default: runs/ of the study's project, the "
                        "nearest folder above the study file with runs/, pyproject.toml or .git)")


def runs_dir(args: argparse.Namespace, study: Study) -> Path:
    """The runs folder of a command: --runs-dir, else the study's project's runs/ (same from any cwd)."""
    root = args.runs_dir if args.runs_dir is not None else runner.default_runs_dir(study.path)
    if root.exists() and not root.is_dir():
        raise DemcalError(f"--runs-dir {root}: exists and is not a folder")
    return root


def subcommand(subparsers: argparse._SubParsersAction, name: str, summary: str, details: str,
               example: str) -> argparse.ArgumentParser:
    """A sub-command whose help says what it reads, what it writes and where, with an example."""
    return subparsers.add_parser(name, help=summary, description=f"{summary}.\n\n{details}",
                                 epilog=f"example:\n  {example}",
                                 formatter_class=argparse.RawDescriptionHelpFormatter)


def json_argument(p: argparse.ArgumentParser) -> None:
    """--json: machine-readable output only."""
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout and nothing else")


def cluster_arguments(parser: argparse.ArgumentParser) -> None:
    """Command-line options overriding a study's [cluster] keys (see `cluster_overrides`)."""
    g = parser.add_argument_group("Slurm resources (override the study's [cluster] section)")
    g.add_argument("--partition", help="Slurm partition (sbatch --partition)")
    g.add_argument("--account", help="account charged (sbatch --account)")
    g.add_argument("--time-limit", help="per run: minutes or HH:MM:SS")
    g.add_argument("--cpus-per-run", type=int, help="CPUs reserved per run (default: one per MPI rank)")
    g.add_argument("--mpi-ranks", type=int, help="MPI ranks per run (sbatch --ntasks); the runs' --mpi")
    g.add_argument("--memory", help="per run: MB, or 500M, 4G, ...")
    g.add_argument("--throttle", type=int, help="at most N runs of the array at once")
    g.add_argument("--sbatch", action="append", dest="extra_sbatch", metavar="OPTION",
                   help="a further sbatch option, e.g. --sbatch=--qos=short (repeatable)")
    g.add_argument("--preamble", help="shell lines each task runs before demcal")
    g.add_argument("--launcher", choices=("mpirun", "srun"), help="how a run with several MPI ranks starts them")


def cluster_overrides(args: argparse.Namespace) -> dict[str, Any]:
    """The [cluster] keys given on the command line (for `ClusterResources.with_overrides`)."""
    return {k: getattr(args, k, None) for k in CLUSTER_FIELDS}


@contextlib.contextmanager
def signals_as_interrupt(stopper: Stopper | None = None) -> Iterator[None]:
    """SIGTERM and SIGHUP stop a batch like Ctrl-C: its engines are stopped and their runs stay
    pending (the engines run in sessions of their own, so only demcal sees the signal). With a
    stopper, it is marked stopping first, so an engine that ends at that moment is not judged.
    SIGHUP (a lost login session) is `Hangup`: a cluster's tasks are left running, not cancelled."""
    def handler(signum: int, frame: Any) -> None:
        if stopper is not None:
            stopper.stop()
        raise Hangup if signum == signal.SIGHUP else KeyboardInterrupt

    # A signal the caller ignores stays ignored: `nohup demcal run ...` must outlive its login session.
    before = {sig: signal.signal(sig, handler) for sig in (signal.SIGTERM, signal.SIGHUP)
              if signal.getsignal(sig) != signal.SIG_IGN}
    try:
        yield
    finally:
        for sig, old in before.items():
            signal.signal(sig, old)
