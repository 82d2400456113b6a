"""Command-line entry point: `demcal <command> ...`.

Each stage module owns its sub-commands and registers them here through a `register(subparsers)`
function, so this file only dispatches and turns DemcalError into a one-line message with exit code 2.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from demcal import __version__
from demcal.errors import DemcalError

# Modules that contribute sub-commands, in the order they appear in `demcal --help`, with the
# commands each registers: a command imports only its own module, which keeps start-up short.
COMMAND_MODULES = {
    "demcal.runner_cli": ("run", "status", "compare", "report", "meshes", "execute"),
    "demcal.measure_cli": ("measure",),
    "demcal.bending.calibrate": ("bending-stage",),
    "demcal.doe.cli": ("doe",),
}


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The argument parser; with `command`, only the module that owns it is imported."""
    parser = argparse.ArgumentParser(prog="demcal", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"demcal {__version__}")
    subparsers = parser.add_subparsers(dest="command", required=True)
    owners = [m for m, cmds in COMMAND_MODULES.items() if command in cmds] or list(COMMAND_MODULES)
    for name in owners:
        importlib.import_module(name).register(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = build_parser(argv[0] if argv else None)
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except DemcalError as err:
        # One line, even when the message quotes a file name with a line break in it.
        message = str(err).replace("\r", "\\r").replace("\n", "\\n")
        print(f"demcal: error: {message}", file=sys.stderr)
        return err.exit_code
    except KeyboardInterrupt:
        print("demcal: interrupted; finished runs are kept and the batch resumes on the next call",
              file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
