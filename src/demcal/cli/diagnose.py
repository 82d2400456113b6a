"""`demcal diagnose STUDY` and `demcal add-effect STUDY EFFECT`: where the model fails, which effect
is missing, and the model ladder (docs/diagnosis.md, docs/effects.md)."""

from __future__ import annotations

import argparse
import contextlib
import json
import shlex
from pathlib import Path

from demcal.cli.options import (
    STUDY_HELP,
    backend_arguments,
    engine_arguments,
    json_argument,
    make_backend,
    mpi_ranks,
    refuse_run_options,
    runs_dir,
    signals_as_interrupt,
    slurm_options,
    subcommand,
    workers_argument,
)
from demcal.cli.run import compared
from demcal.core.study import Study
from demcal.diagnosis.compare import measurement_conditions, replicate_table
from demcal.diagnosis.diagnose import diagnose, write_diagnosis
from demcal.engine.binary import Engine, find_engine
from demcal.errors import DemcalError
from demcal.execution import runner
from demcal.execution.backends import Backend
from demcal.experiments import load_study
from demcal.files import json_ready, read_json_object
from demcal.report.diagnosis_page import write_page


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("study", type=Path, help=STUDY_HELP)
    p.add_argument("--measurements", type=Path, help="measurements CSV (default: the study's [study] measurements)")
    workers_argument(p, "engine processes at a time (local)")
    p.add_argument("--simulations", type=Path, default=None,
                   help="a recorded simulations table (e.g. a scenario's) instead of running the designs")
    engine_arguments(p)
    backend_arguments(p)


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subcommand(subparsers, "diagnose", "test where a study's model fails and which physical effect is missing",
                 "Reads the study, its measurements and (with a [diagnosis] section) its simulation designs:\n"
                 "runs them, or finds them on disk, for the current\n"
                 "model version and of each candidate effect over the study's condition series, calibrates\n"
                 "each jointly over every measured condition on its surrogate, ranks the candidates by AICc\n"
                 "and held-out error and gives a verdict (fits / effect / unexplained / tie). Writes\n"
                 "runs/<study>/diagnosis/ (residuals.csv, candidates.csv, verdict.json, bias.csv, asks.csv,\n"
                 "surrogates.csv, reachability.csv, power.csv, misfit.json, summary.md, residuals.png,\n"
                 "power.png, report.html), the designs' runs in runs/<study>/simulations/ and their table\n"
                 "runs/<study>/simulations.csv, and the current rung of runs/<study>/ladder.csv.\n"
                 "Without one: compares the study's own runs (runs/<study>/results.csv) with the\n"
                 "measurements and runs the misfit tests. See docs/diagnosis.md.",
                 "demcal diagnose studies/scenarios/heap-size.toml --measurements \\\n"
                 "    studies/scenarios/recorded/cohesion-heap-size-measurements.csv \\\n"
                 "    --simulations studies/scenarios/recorded/heap-size-simulations.csv\n"
                 "(without --simulations the designs run: 701 engine runs for this study, about an hour\n"
                 "on 2 cores; the count is printed before the first starts)")
    _common(p)
    p.add_argument("--no-run", action="store_true", help="use only the simulations on disk (simulations.csv)")
    json_argument(p)
    p.set_defaults(func=cmd_diagnose)
    q = subcommand(subparsers, "add-effect", "add a candidate effect to a study's model and recalibrate",
                 "Reads the study, its measurements and its design runs. Records the new model version\n"
                 "(runs/<study>/diagnosis/model.json), recalibrates it on\n"
                 "its design runs (reusing every run on disk), confirms it with live engine runs at the\n"
                 "calibrated parameters and writes the rung into runs/<study>/ladder.csv and ladder.png.\n"
                 "Every later diagnose continues from that version; delete model.json to go back to the\n"
                 "base model (and ladder.csv to start a new ladder); the runs on disk stay and are reused.",
                 "demcal add-effect studies/scenarios/heap-size.toml cohesion --simulations \\\n"
                 "    studies/scenarios/recorded/heap-size-simulations.csv --measurements ...")
    _common(q)
    q.add_argument("effect", help="effect name (the library's or the study's [effects.NAME]); 'best': the "
                                  "effect the last diagnosis named; 'top': its first-ranked candidate")
    q.add_argument("--no-confirm", action="store_true",
                   help="skip the live confirmation runs (design runs missing from disk still run, unless "
                        "--simulations gives a recorded table)")
    q.set_defaults(func=cmd_add_effect)


def cmd_diagnose(args: argparse.Namespace) -> int:
    study = load_study(args.study)
    if not study.extra.get("diagnosis"):
        return _compare_only(args)
    from demcal.diagnosis.loop import run_diagnosis

    root = runs_dir(args, study)
    base = runner.study_dir(study, root)
    engine, backend = _engine_and_backend(args, study, root, offline=args.no_run or args.simulations is not None)
    with signals_as_interrupt():
        _, paths = run_diagnosis(study, base, engine, backend, args.measurements, run=not args.no_run,
                                     recorded=args.simulations, options=_carried(args))
    paths["report"] = write_page(study, base, args.measurements)
    if args.json:
        # As verdict.json has it: on measurements whose units look wrong it suggests no series, and says so.
        v = read_json_object(paths["verdict.json"], "verdict")
        keys = ("status", "effect", "runner_up", "suggested_series", "reason", "check_units")
        print(json.dumps(json_ready({"study": study.name, **{k: v.get(k) for k in keys},
                                     "written": {k: str(p) for k, p in paths.items()}}), allow_nan=False))
        return 0
    print((base / "diagnosis" / "summary.md").read_text(), end="")
    print(f"\nwritten to {base / 'diagnosis'} (the page: {paths['report']})")
    return 0


def _carried(args: argparse.Namespace) -> list[str]:
    """The options of this diagnosis that a following `add-effect` needs to see the same data: its
    measurements, recorded simulations and runs folder (quoted for a shell); after a diagnosis that ran
    nothing (--no-run), --no-confirm too, so that the command as printed runs nothing either."""
    pairs = [("--measurements", args.measurements), ("--simulations", args.simulations),
             ("--runs-dir", getattr(args, "runs_dir", None))]
    return ([f"{flag} {shlex.quote(str(value))}" for flag, value in pairs if value is not None]
            + (["--no-confirm"] if getattr(args, "no_run", False) else []))


def _compare_only(args: argparse.Namespace) -> int:
    # Without a [diagnosis] section nothing is run or simulated: options for that are refused, not ignored.
    given = [opt for opt, value in (("--simulations", args.simulations), ("--no-run", args.no_run or None),
                                    ("--backend slurm", args.backend == "slurm" or None), ("--engine", args.engine),
                                    ("--mpi", args.mpi)) if value is not None] + slurm_options(args)
    if args.workers < 1:
        raise DemcalError(f"--workers must be a whole number >= 1 (got {args.workers})")
    if given:
        raise DemcalError(f"{args.study}: {', '.join(given)} {'applies' if len(given) == 1 else 'apply'} to a study "
                          "with a [diagnosis] section (docs/diagnosis.md); without one, diagnose compares the "
                          "study's own runs with the measurements")
    study, base, meas, results, comparison = compared(args)
    conditions = measurement_conditions(meas)
    found = diagnose(comparison, conditions, study.spec.series_for(study.conditions),
                     deterministic=study.spec.deterministic, runs=results, lab=replicate_table(meas))
    paths = write_diagnosis(found, conditions, base / "diagnosis")
    if args.json:
        print(json.dumps({"study": study.name, **json_ready(found.misfit),
                          "written": {k: str(v) for k, v in paths.items()}}, allow_nan=False))
        return 0
    print(found.summary, end="")
    print("\nA [diagnosis] section (docs/diagnosis.md) lets demcal calibrate across conditions and rank "
          "candidate effects.")
    print(f"written to {paths['summary'].parent}")
    return 0


def _engine_and_backend(args: argparse.Namespace, study: Study, root: Path,
                        offline: bool) -> tuple[Engine | None, Backend | None]:
    """The engine and backend of a diagnosis. `offline`, nothing runs (a recorded table, or no runs asked
    for): options that would direct runs are refused rather than ignored, and the engine, where there is
    one, only renders a few run ids to check that a recorded table is this study's; one named by
    --engine must be there."""
    if not offline:
        return find_engine(args.engine, mpi_ranks(args, study)), make_backend(args, study, root)
    refuse_run_options(args, "nothing runs here (a recorded table, or no runs asked for)")
    if args.workers < 1:
        raise DemcalError(f"--workers must be a whole number >= 1 (got {args.workers})")
    if args.engine is not None:
        return find_engine(args.engine, mpi_ranks(args, study)), None
    with contextlib.suppress(DemcalError):
        return find_engine(args.engine, mpi_ranks(args, study)), None
    return None, None


def cmd_add_effect(args: argparse.Namespace) -> int:
    from demcal.diagnosis.loop import add_effect

    study = load_study(args.study)
    root = runs_dir(args, study)
    base = runner.study_dir(study, root)
    engine, backend = _engine_and_backend(args, study, root, offline=args.no_confirm and args.simulations is not None)
    with signals_as_interrupt():
        _, text = add_effect(study, base, args.effect, engine, backend, args.measurements, live=not args.no_confirm,
                             recorded=args.simulations)
    print(text)
    if args.no_confirm:
        print("not confirmed by live engine runs (--no-confirm): the rung rests on the surrogate alone")
    print(f"ladder: {base / 'ladder.csv'}, {base / 'ladder.png'}")
    if (base / "diagnosis" / "verdict.json").exists():
        print(f"page: {write_page(study, base, args.measurements)}")
    return 0
