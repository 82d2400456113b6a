"""`demcal measure ...`: measure responses on a finished run's output.

    demcal measure repose DUMP [--json] [--plot PNG] [--sectors N] [--fit-range LOW:HIGH]
                               [--bin-width M] [--floor-z Z]

The analysis settings of a dump inside a repose run's folder are the run's own (from the folder's
params.json, as the run measured its responses); options override them one by one.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

from demcal.errors import DemcalError
from demcal.experiments.repose.heap import DEFAULT_FIT_RANGE, DEFAULT_SECTORS, default_settings, measure_dump

__all__ = ["parse_fit_range", "register", "run_repose"]


def parse_fit_range(text: str) -> tuple[float, float]:
    """Parse 'LOW:HIGH' fractions of the heap height, e.g. '0.2:0.8'."""
    parts = text.split(":")
    try:
        lo, hi = (float(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected LOW:HIGH fractions such as 0.2:0.8, got {text!r}") from None
    if not (0.0 <= lo < hi <= 1.0):
        raise argparse.ArgumentTypeError(f"fit range needs 0 <= LOW < HIGH <= 1, got {text!r}")
    return lo, hi


REPOSE_DESCRIPTION = """\
Reads the last snapshot of a LIGGGHTS 'dump custom' file (columns x y z radius needed, lengths in m),
e.g. the final.dump of a repose run, and prints the angle of repose of its heap; writes nothing but the
--plot PNG. The method (azimuthal sectors, a line fitted to each sector's flank) is described in
docs/repose-measurement.md.

Settings: for a dump in a repose run's folder (a params.json beside it) the run's own settings are
used, the ones its responses in results.csv were measured with; elsewhere the defaults. Each option
given overrides one setting. The settings used and where each came from are printed with the result.

Output: a summary on stdout (angle, spread over sectors, heap height, base radius, particles, the
settings), or with --json one JSON object on one line. Nothing is written unless --plot PNG is given;
the PNG's directory must exist."""

REPOSE_EPILOG = """\
example:
  demcal measure repose runs/demo/RUN_ID/final.dump --plot heap.png
  demcal measure repose runs/demo/RUN_ID/final.dump --json --sectors 8"""

# Option -> measure_repose keyword, for the settings a user may override.
_OPTIONS = {"sectors": "n_sectors", "fit_range": "fit_range", "bin_width": "bin_width", "floor_z": "floor_z"}


def finite(text: str) -> float:
    """A finite number for an option (argparse names the option when it is not one)."""
    value = float(text)
    if not math.isfinite(value):
        raise ValueError(text)
    return value


def register(subparsers: Any) -> None:
    """Add the `measure` command and its sub-commands to the demcal parser."""
    measure = subparsers.add_parser("measure", help="measure responses on LIGGGHTS output",
                                    description="Measure responses on LIGGGHTS output. Each sub-command's "
                                                "--help says what it reads and writes, with an example.",
                                    epilog="example:\n  demcal measure repose runs/demo/RUN_ID/final.dump "
                                           "--plot heap.png",
                                    formatter_class=argparse.RawDescriptionHelpFormatter)
    what = measure.add_subparsers(dest="measure_command", required=True, metavar="{repose}")
    rep = what.add_parser(
        "repose", help="angle of repose of the heap in a dump file (a run's final.dump)",
        description=REPOSE_DESCRIPTION, epilog=REPOSE_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter)
    rep.add_argument("dump", metavar="DUMP", help="dump custom file; its last snapshot is measured")
    rep.add_argument("--json", action="store_true", help="print one JSON object instead of a summary")
    rep.add_argument("--plot", metavar="PNG",
                     help="also write the heap profile with the fitted flank to PNG (directory must exist)")
    rep.add_argument("--sectors", type=int, metavar="N",
                     help=f"azimuthal sectors fitted separately (default {DEFAULT_SECTORS})")
    rep.add_argument("--fit-range", type=parse_fit_range, metavar="LOW:HIGH",
                     help="fractions of the heap height between which the flank is fitted "
                          f"(default {DEFAULT_FIT_RANGE[0]:g}:{DEFAULT_FIT_RANGE[1]:g})")
    rep.add_argument("--bin-width", type=finite, metavar="M",
                     help="radial bin width in m (default one median sphere diameter)")
    rep.add_argument("--floor-z", type=finite, metavar="Z", help="height of the floor in m (default 0)")
    rep.set_defaults(func=run_repose)


def repose_settings(dump: Path) -> tuple[dict[str, Any], str, Path | None]:
    """The settings for measuring `dump`: a repose run's own when its folder holds the run's
    params.json, else the defaults. Returns (settings, their origin in words, params.json or None)."""
    params = dump.parent / "params.json"
    if not params.is_file():
        return default_settings(), "default", None
    try:
        experiment = json.loads(params.read_text()).get("experiment")
    except (OSError, json.JSONDecodeError, AttributeError) as err:
        raise DemcalError(f"{params}: cannot read the run's settings ({err})") from None
    if experiment != "repose":
        return default_settings(), "default", None
    from demcal.experiments.repose.experiment import run_heap_settings  # the settings the run's responses used

    try:
        settings, segments = run_heap_settings(dump.parent)
    except KeyError as err:
        raise DemcalError(f"{params}: cannot read the run's settings (it has no {err.args[0]!r})") from None
    except (TypeError, ValueError) as err:
        raise DemcalError(f"{params}: cannot read the run's settings ({err})") from None
    return settings, f"run ({segments} segments, {params})", params


def run_repose(args: argparse.Namespace) -> int:
    """Measure, print (JSON or summary), optionally plot. Returns the exit code (0)."""
    dump = Path(args.dump)
    if args.plot and not Path(args.plot).parent.is_dir():
        raise DemcalError(f"--plot {args.plot}: directory {Path(args.plot).parent} does not exist")
    settings, origin, params = repose_settings(dump)
    origins = dict.fromkeys(settings, "run" if params else "default")
    for option, key in _OPTIONS.items():
        value = getattr(args, option)
        if value is not None:
            settings[key] = value
            origins[key] = "--" + option.replace("_", "-")
    result = measure_dump(dump, **settings)
    if args.plot:
        from demcal.experiments.repose.plots import plot_heap_profile  # matplotlib only when a plot is asked for

        plot_heap_profile(result, args.plot)
    shown = {"n_sectors": "n_sectors", "fit_range": "fit_range", "bin_width": "bin_width_m",
             "floor_z": "floor_z_m"}
    if args.json:
        out = result.to_dict()
        out["settings_from"] = {shown[k]: origins[k] for k in shown}
        out["run_params"] = str(params) if params else None
        if args.plot:
            out["plot"] = str(args.plot)
        print(json.dumps(out, allow_nan=False))
        return 0

    def said(key: str) -> str:
        o = origins[key]
        if key == "bin_width" and settings["bin_width"] is None:
            return f"{o}: one median sphere diameter"
        return o

    sd = result.angle_sd_deg
    lo, hi = result.fit_range
    lines = [
        f"angle of repose  {result.angle_deg:.2f} deg  (sd over {result.n_sectors_used} of "
        f"{result.n_sectors} sectors {sd:.2f} deg, mean R2 {result.r2_mean:.3f})",
        f"heap height      {result.height_m * 1e3:.1f} mm",
        f"base radius      {result.base_radius_m * 1e3:.1f} mm",
        f"particles        {result.n_particles}"
        + (f"  ({result.n_below_floor} below the floor, left out)" if result.n_below_floor else ""),
        f"timestep         {result.timestep}",
        f"settings from    {origin}" if params else "settings from    defaults (no repose run's params.json "
                                                    "beside the dump)",
        f"  sectors        {result.n_sectors}  ({said('n_sectors')})",
        f"  fit range      {lo:g}:{hi:g} of the heap height  ({said('fit_range')})",
        f"  bin width      {result.bin_width_m * 1e3:.2f} mm  ({said('bin_width')})",
        f"  floor z        {result.floor_z_m:g} m  ({said('floor_z')})",
    ]
    if args.plot:
        lines.append(f"plot             {args.plot}")
    print("\n".join(lines))
    return 0
