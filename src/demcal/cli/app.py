"""Command-line entry point: `demcal <command> ...`.

Each stage module owns its sub-commands and registers them here through a `register(subparsers)`
function, so this file only dispatches and turns DemcalError into a one-line message with exit code 2.
"""

from __future__ import annotations

import argparse
import errno
import importlib
import os
import sys

from demcal import __version__
from demcal.errors import DemcalError

DESCRIPTION = """\
demcal calibrates DEM (discrete element method) parameters of wheat stalks and seeds by running the
DEM engine LIGGGHTS on simulated lab tests (cylinder-lifting angle of repose of stalk segments and of
stalk + seed mixtures, three-point bending of a bonded stalk) and comparing the simulated responses
with measured ones.

A study file (TOML) names the experiment, the materials, the contact parameters and the conditions.
The typical sequence is: `demcal run STUDY` (one engine run per condition and seed, resumable;
results.csv), `demcal status STUDY` (what is done, failed, pending), `demcal compare STUDY`
(simulated against measured; comparison.csv), `demcal report STUDY` (an HTML page with plots, and its Markdown).
`demcal measure repose DUMP` measures a single heap; `demcal doe ...` builds designs and fits
response surfaces to the results; `demcal stage STAGE` runs a calibration stage (the bond stiffness's
bracket, or screening to validation); `demcal calibration-report STAGE...` writes one page over the
stages."""

EPILOG = """\
examples:
  demcal run studies/demo.toml --workers 2    run the default study into runs/demo/
  demcal status studies/demo.toml             done / failed / pending runs, with reasons
  demcal compare studies/demo.toml            write runs/demo/comparison.csv
  demcal report studies/demo.toml             write runs/demo/report/report.html (and .md)
  demcal measure repose runs/demo/RUN_ID/final.dump --plot heap.png
  demcal stage studies/calibrate-demo/repose-stalk.toml --workers 2
  demcal diagnose studies/scenarios/heap-size.toml \\
      --measurements studies/scenarios/recorded/cohesion-heap-size-measurements.csv \\
      --simulations studies/scenarios/recorded/heap-size-simulations.csv
                                              on the recorded designs (without --simulations
                                              it runs them: 701 runs, about an hour on 2 cores)
  demcal add-effect studies/scenarios/heap-size.toml top --measurements \\
      studies/scenarios/recorded/cohesion-heap-size-measurements.csv \\
      --simulations studies/scenarios/recorded/heap-size-simulations.csv    add its first-ranked effect
  demcal doe design bbd --factors x1=0.4:0.6,x2=0.6:0.8,x3=0.075:0.125 --out design.csv
  demcal doe analyze data.csv --factors x1=0.4:0.6,x2=0.6:0.8,x3=0.075:0.125 \\
      --response angle --target 39.08 --out fit/

`demcal COMMAND --help` describes each command. Documentation: README.md and docs/."""

# Modules that contribute sub-commands, in the order they appear in `demcal --help`, with the
# commands each registers: a command imports only its own module, which keeps start-up short.
COMMAND_MODULES = {
    "demcal.cli.run": ("run", "status", "compare", "report", "meshes", "template", "execute"),
    "demcal.cli.diagnose": ("diagnose", "add-effect"),
    "demcal.cli.scenarios": ("scenarios",),
    "demcal.cli.measure": ("measure",),
    "demcal.cli.stage": ("stage", "calibration-report"),
    "demcal.cli.doe": ("doe",),
}


class Parser(argparse.ArgumentParser):
    """An argument parser whose errors are one line, like every other demcal error, with the command
    whose --help tells more (argparse prints the whole usage block first)."""

    def error(self, message: str) -> None:  # type: ignore[override]
        command = "" if self.prog == "demcal" else f"{self.prog}: "
        self.exit(2, f"demcal: error: {command}{message} (see {self.prog} --help)\n")


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The argument parser; with `command`, only the module that owns it is imported."""
    parser = Parser(prog="demcal", description=DESCRIPTION, epilog=EPILOG,
                    formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--version", action="version", version=f"demcal {__version__}")
    subparsers = parser.add_subparsers(dest="command", required=True, parser_class=Parser)
    owners = [m for m, cmds in COMMAND_MODULES.items() if command in cmds] or list(COMMAND_MODULES)
    for name in owners:
        importlib.import_module(name).register(subparsers)
    return parser


def _innermost(parser: argparse.ArgumentParser, args: argparse.Namespace) -> argparse.ArgumentParser:
    """The parser of the (sub-)sub-command the arguments chose."""
    while True:
        subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
        chosen = getattr(args, subs[0].dest, None) if subs else None
        if chosen is None:
            return parser
        parser = subs[0].choices[chosen]


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = build_parser(argv[0] if argv else None)
    args, extra = parser.parse_known_args(argv)
    if extra:
        # Said by the command that was given, whose --help lists its options (not demcal's).
        _innermost(parser, args).error(f"unrecognized arguments: {' '.join(extra)}")
    try:
        return int(args.func(args) or 0)
    except DemcalError as err:
        # One line, even when the message quotes a file name with a line break in it.
        message = str(err).replace("\r", "\\r").replace("\n", "\\n")
        print(f"demcal: error: {message}", file=sys.stderr)
        return err.exit_code
    except KeyboardInterrupt:
        if os.environ.get("DEMCAL_JOB_ID"):
            print("demcal: task stopped by a signal (Slurm's time limit, a scancel or a preemption); the run "
                  "folder keeps the task's id, and whoever collects it next records why Slurm ended it",
                  file=sys.stderr)
        else:
            # A command that runs no engine says what an interrupt leaves (`args.interrupted`).
            print(getattr(args, "interrupted", None)
                  or "demcal: interrupted; finished runs are kept and the batch resumes on the next call",
                  file=sys.stderr)
        return 130
    except BrokenPipeError:
        # The reader of the output went away (`demcal status S | head`): not an error. Point stdout
        # at /dev/null so the interpreter's final flush does not complain again.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141
    except OSError as err:
        # A file demcal must write or read cannot be (a read-only runs folder, a full disk): one line.
        where = err.filename or "a file"
        why = err.strerror or str(err)
        # The two a user meets when a folder is asked for where a file stands (--out FILE).
        if err.errno == errno.EEXIST and os.path.isfile(where):
            why = "a file stands where a folder is wanted"
        elif err.errno == errno.ENOTDIR:
            why = "a part of the path is a file, not a folder"
        print(f"demcal: error: cannot use {where}: {why}", file=sys.stderr)
        return 2
