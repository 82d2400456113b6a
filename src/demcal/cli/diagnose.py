"""`demcal diagnose STUDY`: where the model fails, from the study's runs and its measurements."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from demcal.cli.run import STUDY_HELP, _command, _json_arg, _runs_dir_arg, compared
from demcal.diagnosis.compare import measurement_conditions
from demcal.diagnosis.diagnose import clean, diagnose, write_diagnosis
from demcal.experiments import EXPERIMENTS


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
    study, base, meas, comparison = compared(args)
    conditions = measurement_conditions(meas)
    found = diagnose(comparison, conditions, EXPERIMENTS[study.experiment].series)
    paths = write_diagnosis(found, conditions, base / "diagnosis")
    if args.json:
        print(json.dumps({"study": study.name, **clean(found.misfit),
                          "written": {k: str(v) for k, v in paths.items()}}, allow_nan=False))
        return 0
    print(found.summary, end="")
    print(f"\nwritten to {paths['summary'].parent}")
    return 0
