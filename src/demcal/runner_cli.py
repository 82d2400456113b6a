"""Sub-commands that run studies: run, status, compare, report, meshes, execute."""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
import sys
from collections.abc import Iterator
from pathlib import Path

from demcal import runner
from demcal.compare import comparison_table, load_measurements
from demcal.driver import execute
from demcal.engine import find_engine
from demcal.errors import DemcalError
from demcal.experiments import EXPERIMENTS
from demcal.report import write_report
from demcal.rundir import Held, RunDir, atomic_write
from demcal.scheduler import LocalBackend
from demcal.study import Study, load_study


def _engine_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--engine", help="LIGGGHTS binary (default: $DEMCAL_LIGGGHTS or liggghts on PATH)")
    p.add_argument("--mpi", type=int, default=1, help="MPI ranks per run (default 1; multisphere decks "
                   "get slower with MPI on LIGGGHTS 3.8)")
    _runs_dir_arg(p)


def _runs_dir_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--runs-dir", type=Path, default=None,
                   help="folder of the studies' run folders (default: runs/ of the study's project, the "
                        "nearest folder above the study file with runs/, pyproject.toml or .git)")


def runs_dir(args: argparse.Namespace, study: Study) -> Path:
    """The runs folder of a command: --runs-dir, else the study's project's runs/ (same from any cwd)."""
    root = args.runs_dir if args.runs_dir is not None else runner.default_runs_dir(study.path)
    if root.exists() and not root.is_dir():
        raise DemcalError(f"--runs-dir {root}: exists and is not a folder")
    return root


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("run", help="run every pending run of a study")
    p.add_argument("study", type=Path)
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1,
                   help="engine processes at a time (default: number of cores)")
    p.add_argument("--dry-run", action="store_true", help="render the decks only")
    p.add_argument("--retry-failed", action="store_true", help="run failed runs again")
    _engine_args(p)
    p.set_defaults(func=cmd_run)

    p = subparsers.add_parser("status", help="list done, failed and pending runs of a study")
    p.add_argument("study", type=Path)
    _engine_args(p)
    p.set_defaults(func=cmd_status)

    p = subparsers.add_parser("compare", help="compare a study's results with its measurements")
    p.add_argument("study", type=Path)
    p.add_argument("--measurements", type=Path, help="measurements CSV (default: the study's)")
    _runs_dir_arg(p)
    p.set_defaults(func=cmd_compare)

    p = subparsers.add_parser("report", help="heap/force plots and a Markdown summary of a study")
    p.add_argument("study", type=Path)
    _runs_dir_arg(p)
    p.set_defaults(func=cmd_report)

    p = subparsers.add_parser("meshes", help="write the STL meshes of studies' rigs into meshes/")
    p.add_argument("studies", type=Path, nargs="+")
    p.add_argument("--out", type=Path, default=Path("meshes"))
    p.set_defaults(func=cmd_meshes)

    p = subparsers.add_parser("execute", help="run one prepared run folder (what a cluster job calls)")
    p.add_argument("run_dir", type=Path)
    p.add_argument("--engine")
    p.set_defaults(func=cmd_execute)


@contextlib.contextmanager
def _signals_as_interrupt() -> Iterator[None]:
    """SIGTERM and SIGHUP stop a batch like Ctrl-C: its engines are stopped and their runs stay
    pending (the engines run in sessions of their own, so only demcal sees the signal)."""
    def handler(signum, frame):
        raise KeyboardInterrupt

    before = {sig: signal.signal(sig, handler) for sig in (signal.SIGTERM, signal.SIGHUP)}
    try:
        yield
    finally:
        for sig, old in before.items():
            signal.signal(sig, old)


def cmd_run(args: argparse.Namespace) -> int:
    study = load_study(args.study)
    backend = LocalBackend(args.workers)
    engine = find_engine(args.engine, args.mpi)
    root = runs_dir(args, study)
    with _signals_as_interrupt():
        table = runner.run_study(study, engine, root, backend, dry_run=args.dry_run,
                                 retry_failed=args.retry_failed)
    counts = table["status"].value_counts().to_dict()
    others = counts.get("running", 0)
    print(f"{study.name}: {counts.get('done', 0)} done, {counts.get('failed', 0)} failed, "
          f"{counts.get('pending', 0) + others} pending; results in "
          f"{runner.study_dir(study, root) / 'results.csv'}")
    return 0 if counts.get("failed", 0) == 0 else 1


def cmd_status(args: argparse.Namespace) -> int:
    study = load_study(args.study)
    root = runs_dir(args, study)
    table = runner.study_status(study, find_engine(args.engine, args.mpi), root)
    if not runner.study_dir(study, root).is_dir():
        print(f"{study.name}: no runs folder at {runner.study_dir(study, root)}: nothing has run yet "
              f"({len(table)} runs planned)")
        return 0
    with_reason = table.assign(reason=table["reason"].fillna("").str.slice(0, 80))
    print(with_reason.to_string(index=False))
    counts = table["status"].value_counts().to_dict()
    print(f"\n{len(table)} runs: " + ", ".join(f"{v} {k}" for k, v in sorted(counts.items())))
    return 0


def cmd_execute(args: argparse.Namespace) -> int:
    run = RunDir(args.run_dir)
    if not run.path.is_dir():
        raise DemcalError(f"{run.path}: not a run folder")
    recorded = run.engine()
    case = run.case()
    if case.experiment not in EXPERIMENTS:
        raise DemcalError(f"{run.path / 'params.json'}: unknown experiment {case.experiment!r}")
    engine = find_engine(args.engine, recorded["mpi"])
    if engine.version != recorded["version"]:
        # The run id promises this build: another build's results would be filed under it.
        raise DemcalError(f"{run.path}: prepared for {recorded['version']!r}, but {engine.binary} is "
                          f"{engine.version!r}; load that build or re-plan the study on this one")
    try:
        with _signals_as_interrupt():
            status = execute(run, engine)
    except Held as held:
        raise DemcalError(str(held)) from None
    print(f"{run.id}: {status['status']}{' - ' + status['reason'] if status['reason'] else ''}",
          file=sys.stderr)
    return 0 if status["status"] == "done" else 1


def cmd_compare(args: argparse.Namespace) -> int:
    study = load_study(args.study)
    base = runner.study_dir(study, runs_dir(args, study))
    path = args.measurements or study.measurements
    if path is None:
        raise DemcalError(f"{study.path}: no measurements; set [study] measurements or --measurements")
    experiment = EXPERIMENTS[study.experiment]
    meas = load_measurements(path, study.experiment, list(experiment.conditions), list(experiment.responses))
    results = runner.read_results(base)
    table = comparison_table(results, meas)
    atomic_write(base / "comparison.csv", table.to_csv(index=False))
    print(table.to_string(index=False, float_format=lambda v: f"{v:.4g}"))
    print(f"\nwritten to {base / 'comparison.csv'}")
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    study = load_study(args.study)
    path = write_report(study, runner.study_dir(study, runs_dir(args, study)))
    print(f"report written to {path}")
    return 0


def study_meshes(study_paths: list[Path]) -> dict[str, str]:
    """Every STL input of every run of the given studies, by file name."""
    out: dict[str, str] = {}
    for path in study_paths:
        study = load_study(path)
        experiment = EXPERIMENTS[study.experiment]
        for case in study.cases():
            for name, text in experiment.inputs(case).items():
                if name.startswith("meshes/"):
                    out[name.removeprefix("meshes/")] = text
    return out


def cmd_meshes(args: argparse.Namespace) -> int:
    for name, text in sorted(study_meshes(args.studies).items()):
        atomic_write(args.out / name, text)
        print(args.out / name)
    return 0
