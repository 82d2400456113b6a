"""The command line: `demcal <command> ...` (see `demcal --help`)."""

from demcal.cli.app import build_parser, main

__all__ = ["build_parser", "main"]
