"""Sub-commands that run studies: run, status, compare, report, meshes, template, execute."""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import pandas as pd

from demcal.cli.options import (
    STUDY_HELP,
    backend_arguments,
    engine_arguments,
    json_argument,
    make_backend,
    mpi_ranks,
    runs_dir,
    runs_dir_argument,
    signals_as_interrupt,
    subcommand,
    workers_argument,
)
from demcal.core.study import Study
from demcal.diagnosis.compare import comparison_table, load_study_measurements
from demcal.engine.binary import find_engine
from demcal.engine.deck import template_source
from demcal.errors import DemcalError
from demcal.execution import runner, slurm
from demcal.execution.driver import Stopper, execute
from demcal.execution.rundir import Held, RunDir
from demcal.experiments import EXPERIMENTS, load_study
from demcal.files import atomic_write, check_out_dir, check_out_file
from demcal.report.study_page import write_report


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subcommand(subparsers, "run", "run every pending run of a study",
                 "Reads the study file, renders one LIGGGHTS deck per run (design points x conditions x\n"
                 "seeds) and runs the engine for each run not already done. Writes one folder per run\n"
                 "(runs/<study>/<run-id>/) and runs/<study>/results.csv. Finished runs are recognised by\n"
                 "their hash and not run again; an interrupted batch resumes on the next call.",
                 "demcal run studies/demo.toml --workers 2")
    p.add_argument("study", type=Path, help=STUDY_HELP)
    workers_argument(p)
    p.add_argument("--dry-run", action="store_true",
                   help="prepare the run folders (decks, meshes) of runs never started, and run nothing")
    p.add_argument("--retry-failed", action="store_true", help="run failed runs again")
    engine_arguments(p)
    backend_arguments(p)
    p.set_defaults(func=cmd_run)

    p = subcommand(subparsers, "status", "list done, failed, running and pending runs of a study",
                 "Reads the study file and its run folders; prints one line per run with its status and\n"
                 "reason, rebuilds runs/<study>/results.csv from the folders, and records why Slurm ended\n"
                 "the tasks that have left its queue (a --no-wait batch). Runs nothing, but asks the engine\n"
                 "its version, which is part of every run folder's name (docs/runner.md); where LIGGGHTS is\n"
                 "not installed (a cluster's login node) it takes the build the run folders record.",
                 "demcal status studies/demo.toml --json")
    p.add_argument("study", type=Path, help=STUDY_HELP)
    engine_arguments(p)
    json_argument(p)
    p.set_defaults(func=cmd_status)

    p = subcommand(subparsers, "compare", "compare a study's results with its measurements",
                 "Reads runs/<study>/results.csv and the measurements CSV; prints, per measured\n"
                 "condition and response, the simulated and measured means with standard errors, the\n"
                 "difference and its z-score, and writes them to runs/<study>/comparison.csv.",
                 "demcal compare studies/demo.toml")
    p.add_argument("study", type=Path, help=STUDY_HELP)
    p.add_argument("--measurements", type=Path, help="measurements CSV (default: the study's [study] "
                   "measurements)")
    runs_dir_argument(p)
    json_argument(p)
    p.set_defaults(func=cmd_compare)

    p = subcommand(subparsers, "report", "an HTML page and a Markdown summary of a study",
                 "Reads runs/<study>/results.csv, the run folders and the measurements (the comparison is\n"
                 "recomputed, never read from comparison.csv); writes runs/<study>/report/report.html\n"
                 "(self-contained: open it in a browser), report.md and the figures' PNGs beside them.\n"
                 "A diagnosed study (runs/<study>/diagnosis/verdict.json) also gets its diagnosis page,\n"
                 "runs/<study>/diagnosis/report.html; without results.csv, that page alone.",
                 "demcal report studies/demo.toml")
    p.add_argument("study", type=Path, help=STUDY_HELP)
    p.add_argument("--measurements", type=Path, help="measurements CSV (default: the study's [study] "
                   "measurements); the comparison is recomputed from it and results.csv")
    runs_dir_argument(p)
    p.set_defaults(func=cmd_report)

    p = subcommand(subparsers, "meshes", "write the STL meshes of studies' rigs into meshes/",
                 "Reads the study files and writes every STL mesh their runs use (the same text the\n"
                 "runs hash) into the --out folder, for looking at in a viewer.",
                 "demcal meshes studies/demo.toml --out meshes")
    p.add_argument("studies", type=Path, nargs="+", help="study files")
    p.add_argument("--out", type=Path, default=Path("meshes"), help="folder for the STL files (meshes/)")
    p.set_defaults(func=cmd_meshes)

    p = subcommand(subparsers, "template", "write an experiment's deck template, to add switches of your own",
                 "Reads the deck template the experiment's runs are rendered from and writes it to --out,\na new file. "
                 "Add an {% if switches.NAME ... %} block to the copy, name it in the study's\n"
                 "[study] template and declare [switches.NAME]: an effect of your own (docs/effects.md).",
                 "demcal template repose --out studies/repose-drag.lmp.j2")
    p.add_argument("experiment", choices=sorted(EXPERIMENTS), help="the experiment whose template to copy")
    p.add_argument("--out", type=Path, required=True, help="the new template file (never overwritten)")
    p.set_defaults(func=cmd_template)

    p = subcommand(subparsers, "execute", "run one prepared run folder (what a cluster job calls)",
                 "Reads RUN_DIR (params.json, engine.txt, the deck) prepared by `demcal run` or a\n"
                 "backend, claims it, runs LIGGGHTS there and writes status.json. Refuses a folder held\n"
                 "by another executor or prepared for another engine build.",
                 "demcal execute runs/demo/0123456789abcdef")
    p.add_argument("run_dir", type=Path, help="a prepared run folder, runs/<study>/<run-id>")
    p.add_argument("--engine", help="LIGGGHTS binary (default: the one the folder was prepared with, where this "
                                    "machine has that build; else $DEMCAL_LIGGGHTS or liggghts on PATH)")
    p.add_argument("--wait-claim", type=float, default=0.0, metavar="SECONDS",
                   help="wait up to SECONDS for a folder another executor holds (a cluster task waits for "
                        "its submitter); default 0: refuse at once")
    p.set_defaults(func=cmd_execute)


# Characters of a failure reason in the status table.
REASON_WIDTH = 80


def records(table: pd.DataFrame) -> list[dict[str, Any]]:
    """Rows of a table as JSON-ready dicts (NaN and missing values become null)."""
    return json.loads(table.to_json(orient="records"))


def cmd_run(args: argparse.Namespace) -> int:
    study = load_study(args.study)
    root = runs_dir(args, study)
    backend = make_backend(args, study, root)
    engine = find_engine(args.engine, mpi_ranks(args, study))
    for name, why in study.inert_varied.items():
        print(f"{study.path}: note: the series in {name} will give one result at every level: {why}", file=sys.stderr)
    if study.measurements is not None:
        # A bad measurements file is found before the runs are spent, not at `compare`.
        load_study_measurements(study)
    if study.extra.get("diagnosis"):
        # And a bad [diagnosis] section, which only `demcal diagnose` reads, before the study's own runs.
        from demcal.diagnosis.settings import read_settings

        read_settings(study, list(study.spec.responses))
    with signals_as_interrupt():
        table = runner.run_study(study, engine, root, backend, dry_run=args.dry_run,
                                 retry_failed=args.retry_failed)
    counts = table["status"].value_counts().to_dict()
    # Queued and running: a --no-wait submission, or runs another batch holds.
    said = [f"{counts.get(k, 0)} {k}" for k in ("done", "failed", "queued", "running", "pending")
            if counts.get(k, 0) or k in ("done", "failed", "pending")]
    print(f"{study.name}: {', '.join(said)}; results in {runner.study_dir(study, root) / 'results.csv'}")
    return 0 if counts.get("failed", 0) == 0 else 1


def cmd_status(args: argparse.Namespace) -> int:
    study = load_study(args.study)
    root = runs_dir(args, study)
    try:
        engine = find_engine(args.engine, mpi_ranks(args, study))
    except DemcalError as missing:
        # Planning needs only the build's version: the folders name it.
        engine = None if args.engine else runner.recorded_engine(study, root, mpi_ranks(args, study))
        if engine is None:
            raise
        print(f"demcal: note: {str(missing).split(':')[0]} here; the run ids are planned with the build the "
              f"run folders record ({engine.version})", file=sys.stderr)
    table = runner.study_status(study, engine, root)
    folder = runner.study_dir(study, root)
    # A failure's own record (a Slurm task's engine killed from outside is settled by the queue's reason).
    statuses = {r.run_id: (RunDir(folder / r.run_id).status() if r.status == "failed" and r.job_id else
                           {"status": r.status, "job_id": r.job_id}) for r in table.itertuples()}
    try:
        queue = slurm.queue_states(statuses)
    except slurm.Unreachable as err:
        queue = {}
        print(f"demcal: the queue column is left out: {err}", file=sys.stderr)
    # Tasks that left the queue while no demcal watched are collected here, as `--no-wait` promises.
    gone = slurm.settle_gone(statuses, queue, lambda rid: RunDir(folder / rid), folder / "slurm")
    if gone:
        table = runner.study_status(study, engine, root)
        queue = {rid: st for rid, st in queue.items() if rid not in gone}
    # A local run whose demcal was killed outright still says "running": nobody holds its folder.
    for i in table.index[(table["status"] == "running") & (table["job_id"] == "")]:
        run = RunDir(folder / table.at[i, "run_id"])
        if run.holder() is None:
            st = run.status()
            table.at[i, "reason"] = (f"its demcal (pid {st.get('owner_pid', '?')} on {st.get('host', '?')}) is gone; "
                                     "the next `demcal run` on that host stops its engine and runs it again")
    if queue:
        # Queued and running runs as the cluster sees them (one squeue call per array).
        table["queue"] = [queue[r].state if queue.get(r) else "" for r in table["run_id"]]
    counts = {k: int(v) for k, v in table["status"].value_counts().items()}
    if args.json:
        print(json.dumps({"study": study.name, "runs_dir": str(folder), "exists": folder.is_dir(),
                          "counts": counts, "runs": records(table)}))
        return 0
    if not folder.is_dir():
        print(f"{study.name}: no runs folder at {folder}: nothing has run yet ({len(table)} "
              f"run{'' if len(table) == 1 else 's'} planned)")
        return 0
    reasons = table["reason"].fillna("")
    cut = reasons.str.len() > REASON_WIDTH
    # A cut reason must not read as a whole sentence: it ends in an ellipsis, and the footer says where it is whole.
    shown = reasons.where(~cut, reasons.str.slice(0, REASON_WIDTH - 1) + "…")
    # A run that has not finished has no wall time: a blank, not "None" or "NaN".
    wall = pd.to_numeric(table["wall_time_s"], errors="coerce")
    print(table.assign(reason=shown, wall_time_s=wall.map(lambda v: "" if pd.isna(v) else f"{v:.1f}"))
          .to_string(index=False))
    if cut.any():
        print(f"\n(reasons cut at {REASON_WIDTH} characters; `demcal status --json` and results.csv give them whole)")
    print(f"\n{len(table)} run{'' if len(table) == 1 else 's'}: "
          + ", ".join(f"{v} {k}" for k, v in sorted(counts.items())))
    others = other_runs(folder, set(table["run_id"]))
    if others:
        # Stages and diagnosis designs keep run folders here too, with tables of their own.
        print(f"also under {folder}: {sum(others.values())} run folders outside this study's current plan ("
              + ", ".join(f"{v} {k}" for k, v in sorted(others.items()))
              + "): of stages or diagnosis designs (listed in their results.csv and simulations.csv), or of an "
                "earlier version of the study")
    return 0


def other_runs(folder: Path, listed: set[str]) -> dict[str, int]:
    """Counts by status of the run folders under `folder` (at any depth: a diagnosis's designs sit in
    simulations/<model>/) that are not among `listed`."""
    counts: dict[str, int] = {}
    for path in folder.rglob("status.json"):
        if path.parent.name in listed:
            continue
        state = RunDir(path.parent).status().get("status", "pending")
        counts[state] = counts.get(state, 0) + 1
    return counts


def cmd_template(args: argparse.Namespace) -> int:
    check_out_file(args.out)
    text = template_source(EXPERIMENTS[args.experiment].template)
    try:
        with open(args.out, "x", encoding="utf-8") as fh:  # "x": a template of the user's is never overwritten
            fh.write(text)
    except FileExistsError:
        raise DemcalError(f"--out {args.out} exists: give a new file name (a template of yours is never "
                          "overwritten)") from None
    print(args.out)
    return 0


def cmd_execute(args: argparse.Namespace) -> int:
    if not args.wait_claim >= 0:
        raise DemcalError(f"--wait-claim must be 0 s or more (got {args.wait_claim:g})")
    run = RunDir(args.run_dir)
    if not run.path.is_dir():
        raise DemcalError(f"{run.path}: not a run folder")
    recorded = run.engine()
    case = run.case()
    if case.experiment not in EXPERIMENTS:
        raise DemcalError(f"{run.path / 'params.json'}: unknown experiment {case.experiment!r}")
    # --engine; else the binary the folder was prepared with (`demcal run --engine` on the submitting
    # host) where this node has it and it is that build; else this node's own ($DEMCAL_LIGGGHTS, PATH).
    prepared = recorded.get("binary")
    engine = None
    if args.engine is None and isinstance(prepared, str) and os.access(prepared, os.X_OK):
        with contextlib.suppress(DemcalError):
            engine = find_engine(prepared, recorded["mpi"])
        if engine is not None and engine.version != recorded["version"]:
            engine = None
    engine = engine or find_engine(args.engine, recorded["mpi"])
    if engine.version != recorded["version"]:
        # The run id promises this build: another build's results would be filed under it.
        raise DemcalError(f"{run.path}: prepared for {recorded['version']!r}, but {engine.binary} is "
                          f"{engine.version!r}; load that build or re-plan the study on this one")
    deadline = time.time() + args.wait_claim
    stopper = Stopper()
    with signals_as_interrupt(stopper):
        while True:
            try:
                status = execute(run, engine, stopper=stopper)
                break
            except Held as held:
                if time.time() >= deadline:
                    raise DemcalError(str(held)) from None
                time.sleep(0.5)
    print(f"{run.id}: {status['status']}{' - ' + status['reason'] if status['reason'] else ''}",
          file=sys.stderr)
    return 0 if status["status"] == "done" else 1


def compared(args: argparse.Namespace) -> tuple[Study, Path, pd.DataFrame, pd.DataFrame, pd.DataFrame]:
    """A command's study, its runs folder, its measurements (--measurements, else the study's), the
    study's results and their comparison, for compare and diagnose."""
    study = load_study(args.study)
    base = runner.study_dir(study, runs_dir(args, study))
    meas = load_study_measurements(study, args.measurements)
    results = runner.current_results(study, base, list(study.spec.responses),
                                     warn=lambda m: print(f"demcal: note: {m}", file=sys.stderr))
    return study, base, meas, results, comparison_table(results, meas, varied=study.varied_conditions)


def cmd_compare(args: argparse.Namespace) -> int:
    study, base, _, _, table = compared(args)
    atomic_write(base / "comparison.csv", table.to_csv(index=False))
    if args.json:
        print(json.dumps({"study": study.name, "written": str(base / "comparison.csv"),
                          "comparison": records(table)}))
        return 0
    print(table.to_string(index=False, float_format=lambda v: f"{v:.4g}"))
    print(f"\nwritten to {base / 'comparison.csv'}")
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    study = load_study(args.study)
    base = runner.study_dir(study, runs_dir(args, study))
    diagnosed = (base / "diagnosis" / "verdict.json").exists()
    if diagnosed:
        from demcal.report.diagnosis_page import write_page

        print(f"diagnosis page written to {write_page(study, base, args.measurements)}")
        if not (base / "results.csv").exists():
            return 0  # a diagnosis study runs only its designs: no runs of its own to report
    paths = write_report(study, base, args.measurements)
    print(f"report written to {paths['html']} (and {paths['markdown'].name} beside it)")
    return 0


def study_meshes(study_paths: list[Path]) -> dict[str, str]:
    """Every STL input of every run of the given studies, by file name."""
    out: dict[str, str] = {}
    for path in study_paths:
        study = load_study(path)
        experiment = study.spec
        for case in study.cases():
            for name, text in experiment.inputs(case).items():
                if name.startswith("meshes/"):
                    out[name.removeprefix("meshes/")] = text
    return out


def cmd_meshes(args: argparse.Namespace) -> int:
    check_out_dir(args.out)
    for name, text in sorted(study_meshes(args.studies).items()):
        atomic_write(args.out / name, text)
        print(args.out / name)
    return 0
