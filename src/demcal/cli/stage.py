"""`demcal stage STAGE`: a calibration stage of the generic stage engine from the command line."""

from __future__ import annotations

import argparse
from pathlib import Path

from demcal.calibration.stage import describe, load_stage, run_stage, stage_header
from demcal.cli.options import (
    backend_arguments,
    engine_arguments,
    make_backend,
    mpi_ranks,
    runs_dir,
    runs_dir_argument,
    workers_argument,
)
from demcal.engine.binary import find_engine
from demcal.errors import DemcalError
from demcal.execution import runner
from demcal.experiments import load_study


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `demcal stage STAGE` to the parser."""
    p = subparsers.add_parser(
        "stage", help="run a calibration stage (screen or bracket, steepest, response surface, optimum, "
                       "validation)",
        description="run a calibration stage of the stage engine.\n\n"
                    "Reads the stage file (its study, response, target, factors and steps; docs/calibration.md)\n"
                    "and runs its steps on the engine (cached by hash, resumable; progress on stderr); writes\n"
                    "every step's table, calibration.csv, summary.json and results.csv (the stage's runs) to\n"
                    "runs/<study>/<stage>/; the run folders are the study's, runs/<study>/<run-id>/.",
        epilog="examples:\n  demcal stage studies/calibrate-demo/repose-stalk.toml --workers 2\n"
               "  demcal stage studies/bending/stage.toml      the bond stiffness (bracket, CCD, optimum)",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("stage", type=Path, help="stage file (e.g. studies/calibrate-demo/repose-stalk.toml)")
    workers_argument(p)
    p.add_argument("--dry-run", action="store_true",
                   help="check the stage file (every corner of its [factors] box resolved) and render the decks "
                        "of its centre point, one per seed; nothing runs")
    engine_arguments(p)
    backend_arguments(p)
    p.set_defaults(func=_command)

    r = subparsers.add_parser(
        "calibration-report", help="one HTML page over the stages of a calibration",
        description="write one self-contained HTML page (and a Markdown twin) over calibration stages.\n\n"
                    "Reads what each stage wrote into runs/<study>/<stage>/ (summary.json, its tables,\n"
                    "calibration.csv): the final parameters, and per stage its decisions, the path plot, the\n"
                    "screening effects, the response-surface contours through the optimum, every table and the\n"
                    "engine runs and CPU hours it cost. A stage not run yet is named with its command.",
        epilog="example:\n  demcal calibration-report studies/bending/stage.toml \\\n"
               "      studies/calibrate-demo/repose-stalk.toml studies/calibrate-demo/repose-mixture.toml",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    r.add_argument("stages", type=Path, nargs="+", help="stage files, in the order they build on each other")
    r.add_argument("--out", type=Path, default=None,
                   help="folder of the page (default: runs/calibration/ beside the stages' runs)")
    runs_dir_argument(r)
    r.set_defaults(func=_report)


def _report(args: argparse.Namespace) -> int:
    from demcal.report.calibration_page import write_calibration_report

    for f in args.stages:
        if not f.is_file():
            raise DemcalError(f"stage file {f} not found")
    root = runs_dir(args, stage_header(args.stages[0])[0])
    paths = write_calibration_report(args.stages, root, args.out or root / "calibration")
    print(f"wrote {paths['html']} and {paths['markdown']}")
    return 0


def _command(args: argparse.Namespace) -> int:
    """Run the stage for parsed arguments; DemcalError propagates to the caller."""
    cfg = load_stage(args.stage)
    study = load_study(cfg.study_path)
    root = runs_dir(args, study)
    summary = run_stage(cfg, find_engine(args.engine, mpi_ranks(args, study)), root, make_backend(args, study, root),
                        dry_run=args.dry_run)
    if summary.get("dry_run"):
        print(f"stage {cfg.name}: the stage file and its study are valid; steps {', '.join(cfg.steps)}")
        for what in summary.get("inherited_missing", []):
            # Checked all the same: the decks rendered with the study's own values in its place.
            print(f"  not there yet: {what}; the centre's decks rendered with the study's values instead")
        plan = summary["plan"]
        for step, low, high in plan:
            print(f"  {step}: {low if low == high else f'{low} to {high}'} engine runs")
        low, high = sum(p[1] for p in plan), sum(p[2] for p in plan)
        print(f"  in all {low if low == high else f'{low} to {high}'} engine runs (those done on disk are not run "
              "again; each failed run costs one retry more; the range: what the earlier steps find decides)")
        return 0
    print("\n".join(describe(summary)))
    print(f"  tables in {runner.study_dir(study, root) / cfg.name}")
    return 0
