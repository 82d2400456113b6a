"""`demcal bending-stage STAGE`: the bond-stiffness calibration stage from the command line."""

from __future__ import annotations

import argparse
from pathlib import Path

from demcal.calibration.bending_stage import load_stage, run_stage
from demcal.calibration.stage import stage_dir
from demcal.cli.options import backend_arguments, engine_arguments, make_backend, mpi_ranks, runs_dir, workers_argument
from demcal.engine.binary import find_engine
from demcal.experiments import load_study


def _add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("stage", type=Path, help="stage file (e.g. studies/bending/stage.toml)")
    workers_argument(parser)
    parser.add_argument("--dry-run", action="store_true", help="render the study's deck only")
    engine_arguments(parser)
    backend_arguments(parser)


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `demcal bending-stage STAGE` to the parser."""
    p = subparsers.add_parser(
        "bending-stage", help="calibrate the stalk bond stiffness (three-point bending)",
        description="calibrate the stalk bond stiffness (three-point bending).\n\n"
                    "Reads the stage file and the bending study it names; runs the ascent, its extensions\n"
                    "and refinements, a CCD and a verification run on the engine (cached by hash, resumable);\n"
                    "writes runs/<study>/<stage file stem>/ (ascent.csv, ccd.csv, ccd_coefficients.csv,\n"
                    "ccd_anova.csv, solution.csv, calibration.csv, summary.json) and runs/<study>/results.csv.",
        epilog="example:\n  demcal bending-stage studies/bending/stage.toml --workers 2",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    _add_arguments(p)
    p.set_defaults(func=_command)


def _command(args: argparse.Namespace) -> int:
    """Run the stage for parsed arguments; DemcalError propagates to the caller."""
    cfg = load_stage(args.stage)
    study = load_study(cfg.study_path)
    root = runs_dir(args, study)
    summary = run_stage(cfg, find_engine(args.engine, mpi_ranks(args, study)), root, make_backend(args, study, root),
                        dry_run=args.dry_run)
    if summary.get("dry_run"):
        return 0
    print(f"bending stage of {summary['study']}: target {summary['response']} = {summary['target']:g} N")
    print(f"  bracket kn = kt in [{summary['bracket'][0]:.4g}, {summary['bracket'][1]:.4g}] N/m3 after "
          f"{summary['extensions']} extension(s) and {summary['refinements']} refinement(s)")
    print(f"  calibrated kn = {summary['kn']:.4g} N/m3, kt = {summary['kt']:.4g} N/m3 "
          f"(model predicts {summary['predicted']:.4g} N; {summary['message']})")
    if "verified" in summary:
        print(f"  verification run: {summary['verified']:.4g} N "
              f"({100 * summary['verified_relative_error']:+.2f}% from the target)")
    print(f"  {summary['engine_runs']} engine runs; tables in {stage_dir(cfg.path, root)}")
    return 0
