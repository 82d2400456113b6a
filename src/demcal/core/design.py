"""Design points of a study: which factor values each engine run uses.

The [design] section of a study names a design kind; the standard designs come from the DOE engine
(`demcal.doe`), a `table` design reads factor values (actual units) from a CSV file, and `baseline`
runs the study's own values once. This module only maps a study to a list of points; the statistics
live in demcal.doe.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from demcal.core.errors import DemcalError
from demcal.core.files import read_csv_table
from demcal.core.schema import Field, parameter_fields

DESIGN_FIELDS = {
    "kind": Field(str, "baseline", choices=("baseline", "table"),
                  doc="baseline: the study's values; table: factor values from a CSV file"),
    "file": Field(str, default="", doc="CSV of factor values (actual units) for kind = table"),
}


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
    raise DemcalError(f"{where} kind: unknown design {kind!r}")  # pragma: no cover - schema rejects it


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
                raise DemcalError(f"{at}: {value:g} is outside the factor range [{low:g}, {high:g}]")
            point[name] = value
        points.append(point)
    if not points:
        raise DemcalError(f"{path}: the design table has no rows")
    return points
