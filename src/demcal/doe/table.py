"""Reading and validating the CSV data table of a designed experiment."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from demcal.doe.factors import Factor
from demcal.errors import DemcalError
from demcal.files import read_csv_table


def read_table(path: str | Path) -> pd.DataFrame:
    """Read a CSV data table; lines starting with ``#`` are comments. Cells stay as text until
    :func:`validate_table` checks them, so that the error can name the bad cell by its line in the
    file (comments and blank lines counted)."""
    p = Path(path)
    df = read_csv_table(p, "data file", comments=True)
    if df.empty:
        raise DemcalError(f"{p}: data file has no data rows")
    lines = [int(line) for line in df.index]
    df = df.reset_index(drop=True)
    df.attrs["source"] = str(p)
    df.attrs["lines"] = lines
    return df


def row_name(table: pd.DataFrame, row: int) -> str:
    """How an error names row `row` (0-based) of a data table: its line in the file it was read from
    (`read_table`), else its place among the data rows."""
    lines = table.attrs.get("lines")
    return f"line {lines[row]}" if lines else f"data row {row + 1}"


def _numeric_column(df: pd.DataFrame, col: str, where: str, allow_missing: bool = False) -> pd.Series:
    raw = df[col]
    if raw.dtype.kind in "if":
        values = raw.astype(float)
        bad = values.isna() if not allow_missing else pd.Series(False, index=raw.index)
        if bad.any():
            row = int(np.flatnonzero(bad.to_numpy())[0])
            raise DemcalError(f"{where}: column {col!r} has a missing value in {row_name(df, row)}")
        return values
    text = raw.astype(str).str.strip()
    missing = text.isin(["", "nan", "NaN", "NA", "na", "None"])
    if missing.any() and not allow_missing:
        row = int(np.flatnonzero(missing.to_numpy())[0])
        raise DemcalError(f"{where}: column {col!r} has a missing value in {row_name(df, row)}")
    values = pd.to_numeric(text.where(~missing, np.nan), errors="coerce")
    bad = values.isna() & ~missing
    if bad.any():
        row = int(np.flatnonzero(bad.to_numpy())[0])
        raise DemcalError(f"{where}: column {col!r} has a non-numeric cell {text.iloc[row]!r} in {row_name(df, row)}")
    if np.isinf(values).any():
        row = int(np.flatnonzero(np.isinf(values).to_numpy())[0])
        raise DemcalError(f"{where}: column {col!r} has an infinite value in {row_name(df, row)}")
    return values.astype(float)


def validate_table(df: pd.DataFrame, factors: list[Factor], responses: list[str] | str,
                   blocks: str | None = None) -> pd.DataFrame:
    """Return a clean numeric copy with the factor, response and block columns.

    Raises DemcalError naming the column (and row) when a factor or response column is missing,
    a cell is not numeric, or a response is missing.
    """
    where = df.attrs.get("source", "data table")
    resp = [responses] if isinstance(responses, str) else list(responses)
    both = [r for r in resp if r in {f.name for f in factors}]
    if both:
        raise DemcalError(f"{where}: {both[0]!r} is both a factor and the response: a factor cannot be fitted "
                          "on itself; name the measured column as the response")
    needed = [f.name for f in factors] + resp + ([blocks] if blocks else [])
    absent = [c for c in needed if c not in df.columns]
    if absent:
        kind = ["factor" if c in {f.name for f in factors} else "block" if c == blocks else "response"
                for c in absent]
        listing = ", ".join(f"{k} {c!r}" for k, c in zip(kind, absent, strict=True))
        raise DemcalError(f"{where}: no column for {listing}; columns are {', '.join(map(str, df.columns))}")
    out = pd.DataFrame(index=range(len(df)))
    for f in factors:
        out[f.name] = _numeric_column(df, f.name, where).to_numpy()
    for r in resp:
        out[r] = _numeric_column(df, r, where).to_numpy()
        if len(out) > 1 and (out[r] == out[r].iloc[0]).all():
            raise DemcalError(f"{where}: response {r!r} has the same value ({out[r].iloc[0]:g}) in every "
                              "row: there is nothing to fit")
    if blocks:
        out[blocks] = df[blocks].astype(str).str.strip().to_numpy()
        if (out[blocks] == "").any():
            raise DemcalError(f"{where}: block column {blocks!r} has an empty cell")
    out.attrs["source"] = where
    if "lines" in df.attrs:
        out.attrs["lines"] = df.attrs["lines"]
    return out
