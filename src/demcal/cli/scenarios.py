"""`demcal scenarios record|check FILE`: hidden-effect scenarios (docs/scenarios.md)."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd

from demcal.cli.options import (
    backend_arguments,
    engine_arguments,
    make_backend,
    mpi_ranks,
    refuse_run_options,
    runs_dir,
    signals_as_interrupt,
    subcommand,
    workers_argument,
)
from demcal.core.schema import did_you_mean
from demcal.engine.binary import find_engine
from demcal.errors import DemcalError
from demcal.files import atomic_write, read_csv_table, read_json_object

if TYPE_CHECKING:  # the study module loads with the command that needs it
    from demcal.core.study import Study


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subcommand(subparsers, "scenarios", "record hidden-effect measurement sets, or check the diagnosis on them",
                 "Reads a scenarios file and its studies.\n"
                 "record: runs the simulation designs of every scenario study and each scenario's pool of\n"
                 "engine runs with its hidden effect on, and writes the small CSV tables beside the scenarios\n"
                 "file (recorded/); resumable, nothing finished is run again. With --pools-only the designs\n"
                 "come from the recorded simulations table instead, and only the pools run (a scenario added\n"
                 "to a recorded study); with --designs-only the designs run again and the recorded pools stay\n"
                 "(a design given more seeds or levels); with --tables-only no engine runs: the measurement\n"
                 "and signal-to-noise tables are written again from the recorded pools and designs (a study\n"
                 "given other [diagnosis] responses).\n"
                 "check: diagnoses many noise realisations of every scenario on those tables (no engine) and\n"
                 "prints the rates against the pass criteria; writes runs/scenarios-check/FILE-STEM/.",
                 "demcal scenarios check studies/scenarios/scenarios.toml --realisations 20")
    p.add_argument("action", choices=("record", "check"), help="record the scenarios, or check the diagnosis on them")
    p.add_argument("file", type=Path, help="scenarios file (TOML)")
    workers_argument(p, "processes at a time: engine runs (record), realisations diagnosed side by side (check); "
                     "default: number of cores")
    p.add_argument("--realisations", type=int, default=20, help="noise realisations per scenario (check; default 20)")
    p.add_argument("--only", help="comma-separated scenario names (default: all)")
    p.add_argument("--pools-only", action="store_true",
                   help="record: run only the pools, reading the designs from recorded/STUDY-simulations.csv")
    p.add_argument("--designs-only", action="store_true",
                   help="record: run only the designs and rewrite recorded/STUDY-simulations.csv; the pools stay")
    p.add_argument("--tables-only", action="store_true",
                   help="record: run nothing; write the measurement and signal-to-noise tables again from the "
                        "recorded pools and designs")
    engine_arguments(p)
    backend_arguments(p)
    p.set_defaults(func=cmd_scenarios)


def recorded_dir(file: Path) -> Path:
    return file.parent / "recorded"


def cmd_scenarios(args: argparse.Namespace) -> int:
    from demcal.diagnosis import scenarios as sc

    scen = sc.load_scenarios(args.file)
    defined = {s.name for s in scen}
    if args.only is not None:
        wanted = {n.strip() for n in args.only.split(",")} - {""}
        if not wanted:
            raise DemcalError("--only: name at least one scenario (leave the option out for all)")
        unknown = wanted - defined
        if unknown:
            name = sorted(unknown)[0]
            raise DemcalError(f"--only: unknown scenario {name!r}{did_you_mean(name, defined)} in {args.file} "
                              f"(its scenarios: {', '.join(s.name for s in scen)})")
        scen = [s for s in scen if s.name in wanted]
    modes = [f"--{m.replace('_', '-')}" for m in ("pools_only", "designs_only", "tables_only") if getattr(args, m)]
    if args.action == "check" and modes:
        raise DemcalError(f"{modes[0]} applies to `scenarios record`; `check` reads what is recorded")
    if len(modes) > 1:
        raise DemcalError(f"{' and '.join(modes)} exclude each other: give one, or none to record designs and pools")
    if args.realisations < 1:
        raise DemcalError("--realisations must be >= 1")
    if args.workers < 1:
        raise DemcalError(f"--workers must be a whole number >= 1 (got {args.workers})")
    if args.tables_only:
        refuse_run_options(args, "`scenarios record --tables-only` runs no engine")
    if args.action == "check":
        refuse_run_options(args, "`scenarios check` runs no engine")
        args.interrupted = ("demcal: interrupted; the check runs no engine and writes its tables at the end, so "
                            "nothing of it is kept: run it again (--only NAMES checks some scenarios)")
    return _record(args, scen) if args.action == "record" else _check(args, scen, defined)


def _record(args: argparse.Namespace, scen: list) -> int:
    from demcal.diagnosis import scenarios as sc
    from demcal.diagnosis.loop import read_recorded, settings_for, simulate_all
    from demcal.diagnosis.search import surrogate
    from demcal.execution import runner
    from demcal.experiments import load_study

    out = recorded_dir(args.file)
    out.mkdir(exist_ok=True)
    studies = {}
    for s in scen:
        studies.setdefault(s.study, load_study(s.study))
    with signals_as_interrupt():
        for path, study in studies.items():
            root = runs_dir(args, study)
            base = runner.study_dir(study, root)
            engine = None if args.tables_only else find_engine(args.engine, mpi_ranks(args, study))
            settings = settings_for(study, pd.DataFrame({"response": _responses(study)}))
            for s in scen:
                if s.study == path:
                    sc.scenario_settings(s, settings)
            if args.pools_only or args.tables_only:
                sims = read_recorded(out / f"{study.name}-simulations.csv", study, settings.responses)
            else:
                sims = simulate_all(settings, study, [], base, engine, make_backend(args, study, root))
                atomic_write(out / f"{study.name}-simulations.csv", sims.to_csv(index=False))
            print(f"{path}: {sims['run_id'].nunique()} design runs", file=sys.stderr)
            if args.designs_only:
                continue
            own = [s for s in scen if not s.pool and s.study == path]
            # Every recorded pool of this study read and checked before any of its tables is written again.
            recorded = {s.name: _pool_with(out / f"{s.name}-pool.csv", settings.responses)
                        for s in own} if args.tables_only else {}
            for s in own:
                if args.tables_only:
                    pool = recorded[s.name]
                else:
                    pool, failed = sc.record(study, s, base / "scenarios", engine, make_backend(args, study, root))
                    if failed:
                        print(f"{s.name}: {len(failed)} pool run(s) failed again after a retry and are left out, as "
                              f"a lab repeats such a test: {'; '.join(failed)}", file=sys.stderr)
                    atomic_write(out / f"{s.name}-pool.csv", pool.to_csv(index=False))
                    atomic_write(sc.pool_build_path(out, s.name),
                                 json.dumps({"engine_version": engine.version, "mpi": engine.mpi}, indent=1) + "\n")
                # One realisation as a lab would report it (the demo diagnoses a cohesion one).
                table = sc.measurements_table(pool, study.experiment, study.varied_conditions, settings.responses,
                                              np.random.default_rng(0), s.replicates)
                snr = sc.signal_to_noise(pool, surrogate(sims, settings, study, [], None), s.truth, settings.responses,
                                         s.replicates)
                atomic_write(out / f"{s.name}-measurements.csv", table.to_csv(index=False))
                atomic_write(out / f"{s.name}-snr.csv", snr.to_csv(index=False))
                print(f"{s.name}: {len(pool)} runs; largest signal-to-noise "
                      f"{snr['snr'].max():.2g} ({snr.loc[snr['snr'].idxmax(), 'response']})", file=sys.stderr)
    return 0


def _check(args: argparse.Namespace, scen: list, defined: set[str]) -> int:
    """Check `scen` (of the file's scenarios, `defined`) and write their rows beside the others'."""
    from demcal.diagnosis import scenarios as sc
    from demcal.diagnosis.loop import read_recorded, settings_for
    from demcal.experiments import load_study

    rec = recorded_dir(args.file)
    # Every scenario checked against its study and pool before any is drawn: a bad one late in the file
    # would otherwise cost the realisations of all before it.
    inputs = []
    for s in scen:
        study = load_study(s.study)
        pool = _pool(rec / f"{s.pool_name}-pool.csv")
        settings = settings_for(study, pd.DataFrame({"response": _responses(study)}))
        sc.scenario_settings(s, settings)
        sc.check_against(s, study, pool)
        # Is the pool the scenario's as the file now defines it? Its run ids, planned with the build it was
        # recorded with, tell; a pool recorded before pools named their build is taken on trust, and said so.
        build = sc.pool_build_path(rec, s.pool_name)
        if build.exists():
            sc.check_pool_runs(s, study, pool, read_json_object(build, "pool build record"))
        else:
            print(f"demcal: note: {build} not found: the pool of {s.pool_name} is not checked against the scenario's "
                  "hidden and truth values", file=sys.stderr)
        inputs.append((s, study, settings, pool))
    all_rows, all_rates = [], []
    predicted: dict[str, list[dict]] = {}
    for s, study, settings, pool in inputs:
        sims = read_recorded(rec / f"{study.name}-simulations.csv")
        # SIGTERM as Ctrl-C: the workers are shut down, not left behind.
        with signals_as_interrupt():
            rows = sc.check(s, study, settings, sims, pool, args.realisations, s.replicates, workers=args.workers)
        all_rows.append(rows)
        rates = sc.rates(rows, s)
        all_rates += rates
        for r in rates:
            mark = {True: "pass", False: "FAIL", None: ""}[r["passes"]]
            print(f"{s.name:22s} {r['criterion']:40s} {r['count']:3d}/{r['of']:<3d} {mark}")
        said = {p["count_of"]: p for p in sc.predictions(rows)}
        if s.expect == "effect":
            predicted[s.name] = list(said.values())
        if said:
            m, o = said["misfit"], said["oracle"]
            print(f"{s.name:22s} {'predicted by the power analysis:':40s} misfit at least {m['predicted']:.1f} "
                  f"(a count of {m['count']} or fewer: {100 * m['chance_of_at_most']:.1f} %), its own test "
                  f"{o['predicted']:.1f} ({o['count']} or fewer: {100 * o['chance_of_at_most']:.1f} %)")
        print(f"{s.name:22s} simulation noise: {100 * rows['sim_share'].mean():.0f}% of the residuals' variance")
    family = [(name, p) for name, ps in sc.family_chances(predicted).items() for p in ps]
    if family:
        name, low = min(family, key=lambda item: item[1]["chance_of_at_most"])
        what = "misfit" if low["count_of"] == "misfit" else "its own test"
        print(f"power analysis over the {len(family)} counts of the hidden library effects checked here: the "
              f"lowest chance {100 * low['chance_of_at_most']:.1f} % ({name}, {what}), "
              f"{100 * low['chance_holm']:.1f} % Holm-adjusted over them")
    folder = runs_dir(args, inputs[0][1]) / "scenarios-check" / Path(args.file).stem
    folder.mkdir(parents=True, exist_ok=True)
    checked = {s.name for s in scen}
    for name, table in (("realisations.csv", pd.concat(all_rows, ignore_index=True)),
                        ("rates.csv", pd.DataFrame(all_rates))):
        # A check of some scenarios (--only) replaces their rows and keeps the others' that the file
        # still defines.
        if (folder / name).exists():
            earlier = pd.read_csv(folder / name)
            keep = earlier["scenario"].isin(defined - checked)
            table = pd.concat([earlier[keep], table], ignore_index=True)
        atomic_write(folder / name, table.to_csv(index=False))
    print(f"written to {folder}")
    return 1 if any(r["passes"] is False for r in all_rates) else 0


def _pool(path: Path) -> pd.DataFrame:
    read_csv_table(path, "recorded pool")  # a clear error when it is missing or not a table
    return pd.read_csv(path, dtype={"run_id": str})


def _pool_with(path: Path, responses: Sequence[str]) -> pd.DataFrame:
    """A recorded pool that holds every one of `responses`: DemcalError naming the first it lacks."""
    pool = _pool(path)
    lacking = [r for r in responses if r not in pool.columns]
    if lacking:
        raise DemcalError(f"{path} has no column {lacking[0]}: the pool was recorded without that response; "
                          "record it again (without --tables-only)")
    return pool


def _responses(study: Study) -> list[str]:
    """The responses a scenario study diagnoses: its [diagnosis] responses (else the first two)."""
    return list(study.extra.get("diagnosis", {}).get("responses") or list(study.spec.responses)[:2])
