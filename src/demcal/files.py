"""Reading the files users write (study and stage files, design tables, measurements) and writing
demcal's own files whole.

Every problem in a file read becomes one DemcalError naming the file: missing, a directory,
unreadable, not UTF-8, binary, empty, or not a table. CSV rows keep the line number they have in the
file, so that an error can point at the line an editor shows. Every file written goes through a
temporary file and a rename, so a reader sees the old file or the new one, never half of it.
"""

from __future__ import annotations

import io
import math
import os
import re
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from demcal.errors import DemcalError

if TYPE_CHECKING:
    import pandas as pd


def read_text_file(path: Path, what: str) -> str:
    """The text of a UTF-8 file; DemcalError naming the file when it is missing, a directory,
    unreadable, not UTF-8 or binary (NUL bytes)."""
    if path.is_dir():
        raise DemcalError(f"{path}: {what} is a directory, not a file")
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise DemcalError(f"{path}: {what} not found") from None
    except (OSError, ValueError) as err:  # ValueError: a NUL character in the path
        raise DemcalError(f"{path}: cannot read the {what}: {getattr(err, 'strerror', None) or err}") from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as err:
        raise DemcalError(f"{path}: {what} is not UTF-8 text (byte 0x{data[err.start]:02x} at offset "
                          f"{err.start})") from None
    if "\x00" in text:
        line = text.count("\n", 0, text.index("\x00")) + 1
        raise DemcalError(f"{path}: {what} is binary, not text (a NUL byte on line {line})")
    return text.removeprefix("\ufeff")  # a byte-order mark, as some spreadsheets write


def read_json_object(path: Path, what: str) -> dict[str, Any]:
    """The JSON object a file holds; DemcalError naming the file when it is unreadable (as
    `read_text_file`), not JSON, or not an object."""
    import json

    text = read_text_file(path, what)
    try:
        data = json.loads(text)
    except json.JSONDecodeError as err:
        raise DemcalError(f"{path}: {what} is not valid JSON ({err.msg}, line {err.lineno})") from None
    if not isinstance(data, dict):
        raise DemcalError(f"{path}: {what} must hold a JSON object")
    return data


def one_line(err: BaseException) -> str:
    """An exception's message with its line breaks folded, for a one-line error."""
    return " ".join(str(err).split())


def read_csv_table(path: Path, what: str, comments: bool = False) -> pd.DataFrame:
    """A CSV file with a header line, every cell as stripped text; the index is each row's line number.

    Blank lines are left out but counted; with `comments`, so is everything from a `#` to the end of
    its line (a whole line's comment or one after the cells). Raises
    DemcalError (naming the file) as `read_text_file` does, and when the file is empty, a row has more
    cells than the header, or a column name is empty or repeated.
    """
    import pandas as pd

    text = read_text_file(path, what)
    lines = text.splitlines()
    if comments:
        lines = [line.split("#", 1)[0] for line in lines]
    # pandas finds no columns above a leading blank line, so those lines are counted here instead.
    skip = next((i for i, line in enumerate(lines) if line.strip()), len(lines))
    text = "\n".join(lines[skip:])
    if not text.strip():
        raise DemcalError(f"{path}: {what} is empty")
    if "\t" in lines[skip] and "," not in lines[skip]:
        raise DemcalError(f"{path} line {1 + skip}: {what} separates its header by tabs: demcal reads "
                          "comma-separated files (save it as CSV, comma-delimited)")
    if ";" in lines[skip] and "," not in lines[skip]:
        # Spreadsheets of decimal-comma locales separate cells by ';' (and write 39,5 for 39.5).
        raise DemcalError(f"{path} line {1 + skip}: {what} separates its header by ';': demcal reads "
                          "comma-separated files with a decimal point (a spreadsheet saved in a decimal-comma "
                          "locale?)")
    try:
        raw = pd.read_csv(io.StringIO(text), header=None, dtype=str, keep_default_na=False,
                          skip_blank_lines=False)
    except (pd.errors.ParserError, pd.errors.EmptyDataError) as err:
        # pandas counts the lines of the text it was given, below the blank ones left out.
        why = re.sub(r"\bline (\d+)", lambda m: f"line {int(m.group(1)) + skip}", one_line(err))
        ragged = re.search(r"Expected (\d+) fields in line (\d+), saw (\d+)", why)
        if ragged:
            why = f"line {ragged.group(2)} has {ragged.group(3)} cells where the header has {ragged.group(1)}"
        raise DemcalError(f"{path}: {what} is not a CSV table: {why}") from None
    raw = raw.fillna("").apply(lambda col: col.str.strip())
    raw.index = raw.index + 1 + skip  # line numbers, counted from 1
    raw = raw[(raw != "").any(axis=1)]
    header = list(raw.iloc[0])
    for i, name in enumerate(header):
        if not name:
            raise DemcalError(f"{path} line {raw.index[0]}: column {i + 1} of the header has no name")
        if name in header[:i]:
            raise DemcalError(f"{path} line {raw.index[0]}: column {name!r} appears twice")
    table = raw.iloc[1:].copy()
    table.columns = header
    return table


# mkstemp creates files readable by the owner only; written files get the usual umask instead.
UMASK = os.umask(0)
os.umask(UMASK)


def atomic_write(path: Path, data: str | bytes) -> None:
    """Write text or bytes so that readers see the old file or the new one, never half of it."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data.encode() if isinstance(data, str) else data)
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, 0o666 & ~UMASK)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_figure(fig: Any, path: Path, **savefig: Any) -> Path:
    """A matplotlib figure as a PNG at `path`, written as `atomic_write` writes (a crash mid-render
    leaves the old image, never half of one); `savefig` are the options of `Figure.savefig`."""
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", **savefig)
    atomic_write(path, buffer.getvalue())
    return path


def check_out_dir(out_dir: Path) -> None:
    """An output folder a command may make: one that is no file, inside a folder that exists (a
    misspelt path above it is refused, not created)."""
    if out_dir.exists() and not out_dir.is_dir():
        raise DemcalError(f"--out {out_dir} exists and is not a directory")
    if not out_dir.parent.is_dir():
        there = next((p for p in out_dir.parents if p.exists()), None)
        if there is not None and not there.is_dir():
            raise DemcalError(f"--out {out_dir}: {there} is a file, not a folder")
        raise DemcalError(f"--out {out_dir}: no folder {out_dir.parent}; create it first")


def check_out_file(path: Path) -> None:
    """An output file a command may write: not a folder, in a folder that exists (a misspelt folder is
    refused, not created)."""
    if path.is_dir():
        raise DemcalError(f"--out {path} is a directory; give a file name")
    if not path.parent.is_dir():
        raise DemcalError(f"--out {path}: no folder {path.parent}; create it first")


def write_outputs(out_dir: Path, files: Mapping[str, str | bytes]) -> None:
    """Write several prepared files into `out_dir` (DemcalError if it is not a folder)."""
    check_out_dir(out_dir)
    for name, data in files.items():
        atomic_write(out_dir / name, data)


def json_ready(value: Any) -> Any:
    """A value JSON can hold without NaN: numpy scalars as Python numbers, NaN and infinities as null,
    keys as strings, tuples as lists (recursively)."""
    if isinstance(value, dict):
        return {str(k): json_ready(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_ready(v) for v in value]
    if hasattr(value, "item") and not isinstance(value, str | bytes):  # a numpy scalar
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value
