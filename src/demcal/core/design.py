"""Design points of a study: which factor values each engine run uses.

The [design] section of a study names a design kind; the standard designs come from the DOE engine
(`demcal.doe`), a `table` design reads factor values (actual units) from a CSV file, and `baseline`
runs the study's own values once. This module only maps a study to a list of points; the statistics
live in demcal.doe.

Kinds: `baseline`, `table` (file), `factorial` (2^k), `fractional` (generators), `pb`
(Plackett-Burman), `ccd` (alpha, ccd_range), `bbd` (Box-Behnken) and `levels` (a levels series, all
factors stepping together from low to high). Every kind but `table` takes `center` centre points.
Generators may name the factors by their parameter paths or as x1, x2, ... in the order of [factors]:
`generators = "x5=x1*x2*x3, x6=x2*x3*x4"`.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from demcal.core.schema import Field, parameter_fields, quote
from demcal.errors import DemcalError
from demcal.files import read_csv_table

# doe.designs.KINDS, spelt out so that a study without a design never imports the DOE engine (a test
# keeps the two equal).
GENERATED = ("factorial", "fractional", "pb", "ccd", "bbd", "levels")
KINDS = ("baseline", "table", *GENERATED)
CENTER_DEFAULT = {"ccd": 3, "bbd": 3}  # the quadratic of a Box-Behnken design needs a centre point


class AlphaField(Field):
    """The CCD axial distance: rotatable, face, spherical or a positive number (coded units)."""

    def check_scalar(self, value: Any, where: str) -> Any:
        if isinstance(value, str):
            if value in ("rotatable", "face", "spherical"):
                return value
            raise DemcalError(f"{where}: must be rotatable, face, spherical or a number > 0 (got {quote(value)})")
        return Field(low=0, low_open=True).check_scalar(value, where)


DESIGN_FIELDS = {
    "kind": Field(str, "baseline", choices=KINDS,
                  doc="baseline: the study's values; table: factor values from a CSV file; factorial, "
                      "fractional, pb, ccd, bbd, levels: the design of demcal.doe over [factors]"),
    "file": Field(str, default="", doc="CSV of factor values (actual units) for kind = table"),
    "generators": Field(str, default="", doc="fractional: e.g. \"x5=x1*x2*x3, x6=x2*x3*x4\" (x1.. in the "
                                             "order of [factors], or the parameter paths)"),
    "center": Field(int, default=-1, low=-1, high=1000,
                    doc="centre points added to the design (default -1: 0, or 3 for ccd and bbd)"),
    "alpha": AlphaField(str, "rotatable", doc="ccd: axial distance, rotatable, face, spherical or a number"),
    "ccd_range": Field(str, "cube", choices=("cube", "axial"),
                       doc="ccd: the [factors] ranges are the factorial cube (axial points lie outside "
                           "them) or the axial extremes (the cube lies inside)"),
    "levels": Field(int, default=5, low=2, high=1000, doc="levels: number of levels of the series"),
}


# The kinds each [design] key is read by; given to another kind it would change nothing.
APPLIES = {"file": ("table",), "generators": ("fractional",), "center": ("factorial", "fractional", "pb", "ccd", "bbd"),
           "alpha": ("ccd",), "ccd_range": ("ccd",), "levels": ("levels",)}


def check_design_keys(raw: Mapping[str, Any], design: Mapping[str, Any], where: str) -> None:
    """Refuse a key of the study's [design] table (`raw`, as written) that its kind does not read."""
    for key, kinds in APPLIES.items():
        if key in raw and design["kind"] not in kinds:
            raise DemcalError(f"{where} {key}: kind = {design['kind']!r} does not read it (only "
                              f"{', '.join(kinds)}); remove it or choose that kind")


def resolve_generators(spec: str | Sequence[str], names: Sequence[str]) -> list[str]:
    """Generators with x1, x2, ... (factors in the given order) replaced by the factor names; names
    themselves pass unchanged. E.g. "x5=x1*x2*x3" -> "c=a*b*x" for names a, b, x, d, c."""
    items = [s.strip() for s in (spec.split(",") if isinstance(spec, str) else spec) if s.strip()]
    alias = {f"x{i}": n for i, n in enumerate(names, start=1) if f"x{i}" not in names}

    def word(token: str) -> str:
        token = token.strip()
        sign = token[0] if token[:1] in ("+", "-") else ""  # not `in "+-"`: the empty string is in every string
        bare = token[len(sign):].strip()
        return sign + alias.get(bare, bare)

    out = []
    for item in items:
        if "=" not in item:
            out.append(item)  # parse_generators names the problem
            continue
        lhs, rhs = item.split("=", 1)
        out.append(f"{word(lhs)}={'*'.join(word(t) for t in re.split(r'[*:]', rhs))}")
    return out


def generated_design(design: Mapping[str, Any], factors: Mapping[str, tuple[float, float]], where: str) -> Any:
    """The design table (demcal.doe, standard order) of a generated [design] kind over the factors."""
    from demcal import doe  # the DOE engine is imported only by studies that use it

    kind = design["kind"]
    if not factors:
        raise DemcalError(f"{where} kind: {kind!r} needs [factors] with [low, high] ranges")
    center = design["center"] if design["center"] >= 0 else CENTER_DEFAULT.get(kind, 0)
    if design["generators"] and kind != "fractional":
        raise DemcalError(f"{where} generators: only kind = 'fractional' takes generators")
    alpha = design["alpha"]
    fs = [doe.Factor(name, low, high) for name, (low, high) in factors.items()]
    if kind == "fractional" and not design["generators"]:
        raise DemcalError(f"{where} generators: kind = 'fractional' needs generators, e.g. generators = "
                          "\"x4=x1*x2*x3\"")
    try:
        if kind == "ccd" and design["ccd_range"] == "axial":
            from demcal.doe.designs import ccd_alpha

            a = ccd_alpha(len(fs), alpha)
            fs = [doe.Factor(f.name, f.center - f.half_range / a, f.center + f.half_range / a) for f in fs]
        gens = resolve_generators(design["generators"], list(factors)) if kind == "fractional" else None
        return doe.make_design(kind, fs, generators=gens, center=center, alpha=alpha, levels=design["levels"])
    except DemcalError as err:
        raise DemcalError(f"{where}: {err}") from None


def design_points(design: Mapping[str, Any], factors: Mapping[str, tuple[float, float]], experiment: Any,
                  path: Path) -> list[dict[str, float]]:
    """Factor values (actual units) of every design point of a study's validated [design] and
    [factors] (`path`: the study file), in standard order."""
    kind = design["kind"]
    where = f"{path} [design]"
    if kind == "baseline":
        if factors:
            raise DemcalError(f"{where}: factors are given but kind = 'baseline' runs no design; "
                              "choose a design kind or remove [factors]")
        return [{}]
    if kind == "table":
        return _table_points(design, factors, experiment, path, where)
    if kind in GENERATED:
        return _generated_points(design, factors, experiment, where)
    raise DemcalError(f"{where} kind: unknown design {kind!r}")  # pragma: no cover - schema rejects it


def _generated_points(design: Mapping[str, Any], factors: Mapping[str, tuple[float, float]], experiment: Any,
                      where: str) -> list[dict[str, float]]:
    table = generated_design(design, factors, where)
    fields = parameter_fields(experiment)
    points = []
    for std, (_, row) in enumerate(table.iterrows(), start=1):
        point = {}
        for name in factors:
            value = float(row[name])
            if fields[name].kind is int:
                if not math.isclose(value, round(value), abs_tol=1e-9):
                    raise DemcalError(f"{where}: design point {std} {name} = {value:g} is not a whole number; "
                                      "give the count factor a range the design maps to whole numbers")
                value = round(value)
            # Axial points of a CCD may leave the [factors] range: the key's own rules still hold.
            point[name] = fields[name].check(value, f"{where} (point {std} of the {design['kind']} design) {name}")
        points.append(point)
    return points


def _table_points(design: Mapping[str, Any], factors: Mapping[str, tuple[float, float]], experiment: Any,
                  study_path: Path, where: str) -> list[dict[str, Any]]:
    if not design["file"]:
        raise DemcalError(f"{where}: kind = 'table' needs file = 'design.csv'")
    path = study_path.parent / design["file"]
    if not path.exists():
        raise DemcalError(f"{where} file: {path} not found")
    table = read_csv_table(path, "design table")
    missing = [f for f in factors if f not in table.columns]
    if missing:
        raise DemcalError(f"{path}: no column for factor {missing[0]!r}")
    fields = parameter_fields(experiment)
    # A column of a parameter that [factors] does not list would be read as nothing: every row the
    # study's own value, one baseline run per row.
    unlisted = [c for c in table.columns if c in fields and c not in factors]
    if unlisted:
        raise DemcalError(f"{path}: column {unlisted[0]!r} is a parameter the study's [factors] does not list, "
                          "so its values would go unused: give it a range in [factors] (or drop the column)")
    if not factors:
        raise DemcalError(f"{where}: kind = 'table' needs [factors]: the parameters the table's columns vary, "
                          "each with its range")
    points = []
    for line, row in table.iterrows():
        point = {}
        for name, (low, high) in factors.items():
            at = f"{path} line {line} {name}"
            cell = row[name]
            try:
                number = float(cell)
            except ValueError:
                raise DemcalError(f"{at}: not a number ({cell!r})") from None
            # The factor's own schema: finite, a whole number for a count such as segments.
            value = fields[name].check(number, at)
            if not low <= value <= high:
                # A rotatable CCD designed on these ranges puts its axial points beyond them.
                axial = (" (a CCD's axial points lie outside the cube its ranges span: design it with `--alpha "
                         "face`, or give the study the axial extent as the range)"
                         if "point_type" in table.columns and str(row["point_type"]) == "axial" else "")
                raise DemcalError(f"{at}: {value:g} is outside the factor range [{low:g}, {high:g}]{axial}")
            point[name] = value
        points.append(point)
    if not points:
        raise DemcalError(f"{path}: the design table has no rows")
    return points
