"""Reading the files users write (study and stage files, design tables, measurements).

Every problem becomes one DemcalError naming the file: missing, a directory, unreadable, not UTF-8,
binary, empty, or not a table. CSV rows keep the line number they have in the file, so that an error
can point at the line an editor shows.
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import TYPE_CHECKING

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


def one_line(err: BaseException) -> str:
    """An exception's message with its line breaks folded, for a one-line error."""
    return " ".join(str(err).split())


def read_csv_table(path: Path, what: str) -> pd.DataFrame:
    """A CSV file with a header line, every cell as stripped text; the index is each row's line number.

    Blank lines are left out but counted. Raises DemcalError (naming the file) as `read_text_file`
    does, and when the file is empty, a row has more cells than the header, or a column name is
    empty or repeated.
    """
    import pandas as pd

    text = read_text_file(path, what)
    if not text.strip():
        raise DemcalError(f"{path}: {what} is empty")
    try:
        raw = pd.read_csv(io.StringIO(text), header=None, dtype=str, keep_default_na=False,
                          skip_blank_lines=False)
    except (pd.errors.ParserError, pd.errors.EmptyDataError) as err:
        raise DemcalError(f"{path}: {what} is not a CSV table: {one_line(err)}") from None
    raw = raw.fillna("").apply(lambda col: col.str.strip())
    raw.index = raw.index + 1  # line numbers, counted from 1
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
