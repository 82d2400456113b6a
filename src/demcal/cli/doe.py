"""``demcal doe`` sub-commands: design, analyze, effects, steepest, paper.

Every command validates all input and builds every output in memory first; only then are the files
written, each through a temporary file and ``os.replace``, so an error leaves nothing behind.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import pandas as pd

from demcal.cli.options import subcommand
from demcal.core.design import APPLIES, CENTER_DEFAULT
from demcal.doe import designs, paper, plots
from demcal.doe.effects import effects
from demcal.doe.factors import Factor, parse_factors, parse_number
from demcal.doe.models import fit
from demcal.doe.optimize import optimize_to_target, steepest_path
from demcal.doe.table import read_table
from demcal.errors import DemcalError
from demcal.files import atomic_write, check_out_file, json_ready, write_outputs


def _csv(df: pd.DataFrame) -> bytes:
    # Adding 0.0 turns -0.0 (a coded centre reached from below) into 0.
    numeric = df.select_dtypes("number").columns
    return df.assign(**{c: df[c] + 0.0 for c in numeric}).to_csv(index=False, float_format="%.10g").encode()


def _json(obj: dict) -> bytes:
    return (json.dumps(obj, indent=2, allow_nan=False) + "\n").encode()


# Count options: centre points and levels are design rows (designs.MAX_RUNS bounds them), path steps
# rows of the path table.
MAX_STEPS = 10_000


def _int(text: str | None, what: str, default: int | None = None, low: int | None = None,
         high: int | None = None) -> int | None:
    """An integer option within [low, high]; DemcalError naming the option otherwise."""
    if text is None:
        return default
    try:
        value = int(text)
    except ValueError:
        raise DemcalError(f"{what} {text!r} is not an integer") from None
    if low is not None and value < low:
        raise DemcalError(f"{what} must be >= {low} (got {value})")
    if high is not None and value > high:
        raise DemcalError(f"{what} must be <= {high} (got {value})")
    return value


def _float(text: str | None, what: str) -> float | None:
    """An optional number option (None when not given)."""
    return None if text is None else parse_number(text, what)


# ---------------------------------------------------------------------------------------------

def _data(path: str, response: str) -> pd.DataFrame:
    """The data table; a demcal results.csv (it has a `status` column) keeps its finished runs that
    measured the response, and says on stderr how many rows it left out and why."""
    data = read_table(path)
    if "status" not in data.columns or response not in data.columns:
        return data
    done = data["status"].astype(str) == "done"
    measured = pd.to_numeric(data[response], errors="coerce").notna()
    keep = done & measured
    if not keep.any():
        raise DemcalError(f"{path}: no finished run measured {response} ({int((~done).sum())} not done, "
                          f"{int((done & ~measured).sum())} done without it): run the study first "
                          "(`demcal status STUDY` lists its runs and why any failed)")
    if not keep.all():
        print(f"{path}: {int((~done).sum())} run(s) not done and {int((done & ~measured).sum())} done without "
              f"{response} left out; {int(keep.sum())} rows analysed", file=sys.stderr)
    out = data[keep].reset_index(drop=True)
    out.attrs.update(data.attrs)
    if "lines" in data.attrs:  # each kept row keeps its own line of the file
        out.attrs["lines"] = [line for line, k in zip(data.attrs["lines"], keep, strict=True) if k]
    return out


def cmd_design(args: argparse.Namespace) -> int:
    """Build a design and write it as CSV."""
    factors = parse_factors(args.factors)
    seed = _int(args.seed, "--seed", low=0)
    center = _int(args.center, "--center", low=0, high=designs.MAX_RUNS)
    levels = _int(args.levels, "--levels", 5, low=2, high=designs.MAX_RUNS)
    out = Path(args.out)
    check_out_file(out)
    # The kinds that read each option, as for a study's [design] keys (a blocked CCD has no such key).
    for option, given, kinds in (("--generators", args.generators, APPLIES["generators"]),
                                 ("--alpha", args.alpha, APPLIES["alpha"]), ("--blocks", args.blocks, ("ccd",)),
                                 ("--levels", args.levels, APPLIES["levels"])):
        if given and args.kind not in kinds:
            raise DemcalError(f"{option} only applies to the {' or '.join(kinds)} design")
    if args.kind == "fractional" and not args.generators:
        raise DemcalError("a fractional design needs --generators, e.g. x5=x1*x2*x3")
    df = designs.make_design(args.kind, factors, generators=args.generators,
                             center=CENTER_DEFAULT.get(args.kind, 0) if center is None else center,
                             alpha=args.alpha or "rotatable", blocks=args.blocks, levels=levels, seed=seed)
    note = ""
    if args.kind == "fractional":
        al = df.attrs["alias"]
        note = (f"resolution {al.resolution}; defining relation I = {' = '.join(al.defining_relation)}\n"
                + "\n".join(f"  {t} = {' = '.join(a)}" for t, a in al.aliases.items() if a and ":" not in t
                            and "*" not in t))
    elif args.kind == "ccd":
        note = f"alpha = {df.attrs['alpha']:.6g}"
    atomic_write(out, _csv(df))
    print(f"wrote {out} ({len(df)} runs)")
    if note:
        print(note)
    return 0


def cmd_analyze(args: argparse.Namespace) -> int:
    """Fit a model and write ANOVA, coefficients, summary and plots."""
    factors = parse_factors(args.factors)
    reduce = _float(args.reduce, "--reduce")
    if reduce is not None and not 0 < reduce < 1:
        raise DemcalError(f"--reduce p-value must be between 0 and 1 (got {args.reduce})")
    target = _float(args.target, "--target")
    seed = _int(args.seed, "--seed", 0, low=0)
    out = Path(args.out)
    data = _data(args.data, args.response)
    _warn_far_outside(data, factors)
    result = fit(data, factors, args.response, model=args.model, blocks=args.blocks, reduce=reduce)
    anova = result.anova(args.anova)
    summary = result.summary()
    summary["anova"] = args.anova
    files: dict[str, bytes] = {"anova.csv": _csv(anova), "coefficients.csv": _csv(result.coefficients())}
    if target is not None:
        opt = optimize_to_target(result, target, seed=seed or 0)
        summary["optimum"] = opt.to_dict()
        files["target_solutions.csv"] = _csv(opt.solutions)
    resid = result.data.copy()
    resid["predicted"] = result.ols.fittedvalues
    resid["residual"] = result.ols.resid
    resid["leverage"] = result.ols.get_influence().hat_matrix_diag
    files["residuals.csv"] = _csv(resid)
    files["summary.json"] = _json(json_ready(summary))
    files["diagnostics.png"] = plots.diagnostics_plot(result)
    files.update(plots.contour_plots(result, target))
    write_outputs(out, files)
    if args.json:
        print(json.dumps(_analysis_json(summary, anova, result.coefficients(), out, files), allow_nan=False))
        return 0
    print(f"wrote {len(files)} files to {out}: R2={summary['r2']:.4f} adj R2={summary['adj_r2']:.4f}")
    print(f"ANOVA ({args.anova} sums of squares):")
    print(anova.to_string(index=False, na_rep="", float_format=lambda v: f"{v:.4g}"))
    print("\n".join(_optimum_lines(summary)))
    return 0


# Coded values this far out are no axial point of any design here (a rotatable CCD of 6 factors reaches
# 2.83): the ranges are not those the design was made with.
FAR_CODED = 3.0


def _warn_far_outside(data: pd.DataFrame, factors: list[Factor]) -> None:
    """A warning on stderr for a factor whose data lie far outside its --factors range (in coded units)."""
    for f in factors:
        if f.coded_only or f.name not in data:
            continue
        values = pd.to_numeric(data[f.name], errors="coerce").dropna()
        coded = f.to_coded(values)
        if len(coded) and float(np.max(np.abs(coded))) > FAR_CODED:
            lo, hi = float(values.min()), float(values.max())
            print(f"doe analyze: warning: {f.name} runs from {lo:g} to {hi:g}, coded {float(coded.min()):.3g} to "
                  f"{float(coded.max()):.3g} against --factors {f.spec()}: are these the ranges the design was "
                  "made with?", file=sys.stderr)


def _records(df: pd.DataFrame) -> list[dict]:
    return json_ready([{k: (v.item() if hasattr(v, "item") else v) for k, v in row.items()}
                   for row in df.to_dict(orient="records")])


def _analysis_json(summary: dict, anova: pd.DataFrame, coefficients: pd.DataFrame, out: Path,
                   files: dict[str, bytes]) -> dict:
    """What `doe analyze --json` prints: fit statistics, coefficients, ANOVA, optimum, files written."""
    stats = {k: v for k, v in summary.items() if k != "optimum"}
    return json_ready({"fit": stats, "coefficients": _records(coefficients), "anova": _records(anova),
                   "optimum": summary.get("optimum"), "out": str(out), "files": sorted(files)})


def _optimum_lines(summary: dict) -> list[str]:
    """The optimum (or, without a target, the stationary point) as text: factor values and prediction."""
    response = summary["response"]
    opt = summary.get("optimum")
    if opt is not None:
        where = ("closest to the design centre on the target contour" if opt["reachable"]
                 else "nearest to the target inside the factor box")
        lines = [opt["message"], f"optimum ({where}):"]
        lines += [f"  {name} = {value:.6g}  (coded {opt['coded'][name]:+.4f})"
                  for name, value in opt["factors"].items()]
        lines.append(f"  predicted {response} = {opt['predicted']:.6g}")
        return lines
    point = summary.get("stationary_point")
    if point is None:
        return ["no stationary point (no second-order model); give --target to search factor settings"]
    inside = "inside" if all(abs(c) <= 1 + 1e-9 for c in summary["stationary_point_coded"].values()) \
        else "outside"
    lines = [f"stationary point ({summary['stationary_nature']}, {inside} the factor box):"]
    lines += [f"  {name} = {value:.6g}  (coded {summary['stationary_point_coded'][name]:+.4f})"
              for name, value in point.items()]
    lines.append(f"  predicted {response} = {summary['stationary_response']:.6g}")
    return lines


def cmd_effects(args: argparse.Namespace) -> int:
    """Effects, contributions and Lenth statistics of a two-level design."""
    factors = parse_factors(args.factors)
    max_order = _int(args.max_order, "--max-order", low=1)
    out = Path(args.out)
    res = effects(_data(args.data, args.response), factors, args.response, max_order=max_order)
    files = {"effects.csv": _csv(res.table), "summary.json": _json(json_ready(res.summary())),
             "half_normal.png": plots.half_normal_plot(res)}
    write_outputs(out, files)
    if res.note:
        print(f"demcal doe effects: {res.note} (--max-order)", file=sys.stderr)
    print(f"wrote {len(files)} files to {out}: Lenth PSE={res.lenth_pse:.4g} ME={res.lenth_me:.4g}")
    return 0


def cmd_steepest(args: argparse.Namespace) -> int:
    """Path of steepest ascent/descent from a first-order fit."""
    factors = parse_factors(args.factors)
    out = Path(args.out)
    check_out_file(out)
    distances = None
    if args.distances is not None:
        distances = [_float(s.strip(), "--distances entry") for s in args.distances.split(",")]
        if len(distances) > MAX_STEPS + 1:
            raise DemcalError(f"--distances gives {len(distances)} points; at most {MAX_STEPS + 1}")
    step = _float(args.step, "--step")
    steps = _int(args.steps, "--steps", 5, low=1, high=MAX_STEPS)
    if args.base is None and step is not None:
        raise DemcalError("--step needs --base FACTOR")
    result = fit(_data(args.data, args.response), factors, args.response, model="linear")
    path = steepest_path(result, distances=distances, base=args.base, base_step=step,  # type: ignore[arg-type]
                         steps=steps or 5, ascent=not args.descent)
    atomic_write(out, _csv(path))
    print(f"wrote {out} ({len(path)} points; first-order model {result.equation('coded', 4)})")
    return 0


def cmd_paper(args: argparse.Namespace) -> int:
    """The reference paper's DOE tables recomputed beside the published values."""
    tables = paper.reproduce(Path(args.data))
    out = Path(args.out)
    write_outputs(out, paper.output_files(tables))
    counts = pd.concat(tables.values()).status.value_counts()
    print(f"wrote {len(tables) + 2} files to {out}: {int(counts.sum())} published values, "
          f"{counts.get('match', 0)} reproduced, {counts.get('discrepancy', 0)} discrepancies, "
          f"{counts.get('other solution', 0)} where the target has other solutions")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``demcal doe ...`` to the top-level parser."""
    doe = subparsers.add_parser("doe", help="design of experiments: designs, effects, response surfaces",
                                description="Design of experiments: designs, effects, response surfaces. Each "
                                            "sub-command's --help says what it reads and writes, with an example.",
                                epilog="example:\n  demcal doe design bbd --factors x1=0.4:0.6,x2=0.6:0.8,"
                                       "x3=0.075:0.125 --out design.csv",
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = doe.add_subparsers(dest="doe_command", required=True, metavar="{design,analyze,effects,steepest,paper}")
    fhelp = "factors as name=low:high,... (a name without a range is already coded)"

    p = subcommand(sub, "design", "write a design table as CSV",
              "Reads only its options; writes the design in standard order (factor columns in actual units,\n"
              "their coded twins, point type, run order) to the --out CSV file.",
              "demcal doe design bbd --factors x1=0.4:0.6,x2=0.6:0.8,x3=0.075:0.125 --out design.csv")
    p.add_argument("kind", choices=designs.KINDS, help="the design")
    p.add_argument("--factors", required=True, help=fhelp)
    p.add_argument("--generators", help="fractional generators, e.g. x5=x1*x2*x3,x6=x2*x3*x4")
    p.add_argument("--center", help="number of centre points (default: as a study's [design], 3 for ccd and "
                   "bbd, 0 for the others)")
    p.add_argument("--alpha", help="CCD axial distance: rotatable, face, spherical or a number (default rotatable)")
    p.add_argument("--blocks", action="store_true", help="CCD in two blocks (factorial, axial)")
    p.add_argument("--levels", help="number of levels of a levels series (default 5)")
    p.add_argument("--seed", help="seed of the random run order in `run_order` (default 0: the same table "
                   "every time; the rows stay in standard order)")
    p.add_argument("--out", required=True, help="output CSV file")
    p.set_defaults(func=cmd_design)

    p = subcommand(sub, "analyze", "fit a response-surface model, write ANOVA and coefficients",
              "Reads a CSV data table (factor columns in actual units, a response column); fits the model,\n"
              "prints R2, the ANOVA and the optimum, and writes anova.csv, coefficients.csv, residuals.csv,\n"
              "summary.json, diagnostics.png, contour_*.png (and target_solutions.csv with --target)\n"
              "into --out.",
              "demcal doe analyze runs/s/results.csv --factors x1=0.4:0.6,x2=0.6:0.8 --response "
              "repose_angle_deg --target 39.08 --out fit/")
    p.add_argument("data", help="CSV data table")
    p.add_argument("--factors", required=True, help=fhelp)
    p.add_argument("--response", required=True, help="column of the response")
    p.add_argument("--model", default="quadratic",
                   help="linear, interaction, quadratic or a term list (default quadratic)")
    p.add_argument("--reduce", help="backward elimination at this p-value, keeping hierarchy (default: none)")
    p.add_argument("--blocks", help="column with block labels")
    p.add_argument("--anova", choices=("type3", "sequential"), default="type3",
                   help="ANOVA sums of squares (default type3)")
    p.add_argument("--target", help="find factor settings that give this response")
    p.add_argument("--seed", help="seed of the target-contour search (default 0)")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--json", action="store_true",
                   help="print one JSON object (fit statistics, coefficients, ANOVA, optimum) instead of text")
    p.set_defaults(func=cmd_analyze)

    p = subcommand(sub, "effects", "effects of a two-level design, Lenth's PSE",
              "Reads a CSV data table of a two-level (fractional) factorial; writes effects.csv (effects,\n"
              "Lenth's PSE, ME and SME), summary.json and half_normal.png into --out.",
              "demcal doe effects screening.csv --factors x1=0.3:0.7,x2=0.5:0.9 --response angle --out effects/")
    p.add_argument("data", help="CSV data table")
    p.add_argument("--factors", required=True, help=fhelp)
    p.add_argument("--response", required=True, help="column of the response")
    p.add_argument("--max-order", help="highest interaction order to list (default all)")
    p.add_argument("--out", required=True, help="output directory")
    p.set_defaults(func=cmd_effects)

    p = subcommand(sub, "steepest", "path of steepest ascent/descent from a first-order fit",
              "Reads a CSV data table of a first-order design; fits it and writes the path (coded and actual\n"
              "factor values of each step) to the --out CSV file.",
              "demcal doe steepest screening.csv --factors x1=0.3:0.7,x2=0.5:0.9 --response angle "
              "--distances 0,0.5,1,1.5 --out path.csv")
    p.add_argument("data", help="CSV data table")
    p.add_argument("--factors", required=True, help=fhelp)
    p.add_argument("--response", required=True, help="column of the response")
    p.add_argument("--distances", help="coded distances from the centre, e.g. 0,0.5,1,1.5 (default: 0, 1, ... "
                                       "--steps)")
    p.add_argument("--base", help="base factor for fixed steps")
    p.add_argument("--step", help="step of the base factor in actual units (a size, > 0; --descent turns the path)")
    p.add_argument("--steps", help="number of steps after the centre (default 5)")
    p.add_argument("--descent", action="store_true", help="steepest descent instead of ascent")
    p.add_argument("--out", required=True, help="output CSV file")
    p.set_defaults(func=cmd_steepest)

    p = subcommand(sub, "paper", "the reference paper's DOE tables recomputed beside the published values",
              "Reads the paper's transcribed tables (--data); writes one CSV per published table (item,\n"
              "quantity, published, recomputed, difference, status, note), all.csv and summary.md into --out.\n"
              "A value matches when it agrees within half a unit of its last printed digit\n"
              "(docs/paper-reproduction.md).",
              "demcal doe paper --out runs/paper-doe")
    p.add_argument("--data", default=str(paper.DEFAULT_DATA), help="directory of the transcribed tables")
    p.add_argument("--out", required=True, help="output directory")
    p.set_defaults(func=cmd_paper)
