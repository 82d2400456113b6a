"""`demcal diagnose STUDY`: where the model fails, from the study's runs and its measurements."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from demcal.cli.run import STUDY_HELP, _command, _json_arg, _runs_dir_arg, runs_dir
from demcal.core.errors import DemcalError
from demcal.diagnosis.compare import comparison_table, load_measurements, measurement_conditions
from demcal.diagnosis.diagnose import clean, diagnose, write_diagnosis
from demcal.execution import runner
from demcal.experiments import EXPERIMENTS, load_study


def register(subparsers: argparse._SubParsersAction) -> None:
    p = _command(subparsers, "diagnose", "test where a study's model fails against its measurements",
                 "Reads runs/<study>/results.csv and the measurements; compares them per model version and\n"
                 "design point, runs the misfit tests (chi-square, residual trends against each measured\n"
                 "condition series, reachability over a design) and says what the measured conditions can\n"
                 "and cannot show. Writes runs/<study>/diagnosis/ (residuals.csv, misfit.json, summary.md,\n"
                 "residuals.png) and prints the summary. See docs/diagnosis.md.",
                 "demcal diagnose studies/demo.toml")
    p.add_argument("study", type=Path, help=STUDY_HELP)
    p.add_argument("--measurements", type=Path, help="measurements CSV (default: the study's [study] measurements)")
    _runs_dir_arg(p)
    _json_arg(p)
    p.set_defaults(func=cmd_diagnose)


def cmd_diagnose(args: argparse.Namespace) -> int:
    study = load_study(args.study)
    base = runner.study_dir(study, runs_dir(args, study))
    path = args.measurements or study.measurements
    if path is None:
        raise DemcalError(f"{study.path}: no measurements; set [study] measurements or --measurements")
    experiment = EXPERIMENTS[study.experiment]
    meas = load_measurements(path, study.experiment, list(experiment.conditions), list(experiment.responses))
    comparison = comparison_table(runner.read_results(base), meas, varied=study.varied_conditions)
    conditions = measurement_conditions(meas)
    found = diagnose(comparison, conditions, experiment.series)
    paths = write_diagnosis(found, conditions, base / "diagnosis")
    if args.json:
        print(json.dumps({"study": study.name, **clean(found.misfit),
                          "written": {k: str(v) for k, v in paths.items()}}, allow_nan=False))
        return 0
    print(found.summary, end="")
    print(f"\nwritten to {paths['summary'].parent}")
    return 0
