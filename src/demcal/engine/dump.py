"""Read LIGGGHTS/LAMMPS `dump custom` text files.

A snapshot in such a file looks like::

    ITEM: TIMESTEP
    40000
    ITEM: NUMBER OF ATOMS
    200
    ITEM: BOX BOUNDS pp pp fm
    -0.05 0.05
    -0.05 0.05
    0 0.15
    ITEM: ATOMS id type x y z radius
    65 1 0.00317223 -0.049046 0.00328758 0.002
    ...

and a file may hold many snapshots one after the other. The few header lines are parsed in Python; the
numeric block is handed in one piece to the C parser of pandas, so reading costs about as much as a plain
`pandas.read_csv` of the same numbers. The last snapshot of a multi-snapshot file is found by searching
backwards from the end of the (memory-mapped) file, so the earlier snapshots are never parsed.

Values are returned as written by the engine, i.e. in the deck's units (SI for demcal decks: m, m/s, ...).
"""

from __future__ import annotations

import gzip
import io
import mmap
import os
from collections.abc import Iterator, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass
from itertools import pairwise
from pathlib import Path

import numpy as np
import pandas as pd

from demcal.errors import DemcalError

__all__ = [
    "DEFAULT_REQUIRED",
    "Snapshot",
    "iter_snapshots",
    "read_dump",
    "read_last_snapshot",
    "write_dump",
]

#: Columns the repose measurement needs; checked by default so that a wrong dump fails early.
DEFAULT_REQUIRED: tuple[str, ...] = ("x", "y", "z", "radius")

# Per-atom columns that LIGGGHTS writes as integers; all others are read as float64.
_INTEGER_COLUMNS = frozenset({"id", "type", "mol", "proc", "procp1", "ix", "iy", "iz"})

# Header items that carry exactly one value line before the next item.
_ONE_LINE_ITEMS = ("TIMESTEP", "NUMBER OF ATOMS", "TIME", "UNITS")

_TRAILING = "__trailing__"
# Threaded parsing of in-memory blocks: at most this many pieces, each at least this large.
_PARSE_THREADS = max(1, min(4, os.cpu_count() or 1))
_PIECE_BYTES = 4 * 1024 * 1024
_SNAPSHOT_MARK = b"ITEM: TIMESTEP"


@dataclass(frozen=True)
class Snapshot:
    """One timestep of a dump file.

    Attributes:
        timestep: the engine's step counter.
        n_atoms: number of atoms in the snapshot (rows of `atoms`).
        box: box bounds in length units (m), shape (3, 2) as [[xlo, xhi], [ylo, yhi], [zlo, zhi]];
            for a triclinic box shape (3, 3), the third column holding the tilt factors xy, xz, yz.
        boundary: boundary flags of the three axes as written in the header, e.g. ("pp", "pp", "fm").
        atoms: one row per atom, columns named as in the `ITEM: ATOMS` header (or the requested subset);
            integer columns (id, type, ...) as int64, all others float64.
        source: the file the snapshot was read from.
    """

    timestep: int
    n_atoms: int
    box: np.ndarray
    boundary: tuple[str, ...]
    atoms: pd.DataFrame
    source: Path

    @property
    def columns(self) -> list[str]:
        """Names of the per-atom columns, in file order."""
        return list(self.atoms.columns)

    @property
    def triclinic(self) -> bool:
        """True when the box has tilt factors."""
        return self.box.shape[1] == 3

    def __getitem__(self, name: str) -> np.ndarray:
        """One per-atom column as a numpy array (a view when possible)."""
        if name not in self.atoms.columns:
            raise DemcalError(f"{self.source}: no column {name!r} in dump "
                              f"(columns: {' '.join(self.columns)})")
        return self.atoms[name].to_numpy()


@dataclass(frozen=True)
class _Header:
    timestep: int
    n_atoms: int
    box: np.ndarray
    boundary: tuple[str, ...]
    columns: tuple[str, ...]
    start: int  # byte offset of the snapshot's first header line
    data_start: int  # byte offset of the first atom line


def read_dump(
    path: str | Path,
    columns: Sequence[str] | None = None,
    *,
    required: Sequence[str] = DEFAULT_REQUIRED,
) -> Snapshot:
    """Read the first (for a one-snapshot dump: the only) snapshot of a dump file.

    Args:
        path: a `dump custom` text file, optionally gzip-compressed (name ending in `.gz`).
        columns: per-atom columns to keep, in this order; None keeps all columns of the file.
        required: columns that must be present (the default suits the repose measurement; pass () to
            read any dump).

    Raises:
        DemcalError: the file is missing, empty, truncated or malformed, or lacks a required column.
    """
    with _open_buffer(path) as (src, buf):
        header = _parse_header(buf, 0, src)
        return _read_snapshot(src, buf, header, columns, required)


def read_last_snapshot(
    path: str | Path,
    columns: Sequence[str] | None = None,
    *,
    required: Sequence[str] = DEFAULT_REQUIRED,
) -> Snapshot:
    """Read the last snapshot of a dump file without parsing the snapshots before it.

    Arguments and errors as for `read_dump`. A last snapshot that was cut short (the run was killed
    while writing) is an error, not silently replaced by the one before: the caller decides.
    """
    with _open_buffer(path) as (src, buf):
        start = buf.rfind(_SNAPSHOT_MARK)
        # No mark: not a dump, and parsing from 0 gives the precise message. Otherwise optional items
        # (UNITS, TIME) written before TIMESTEP belong to the same snapshot.
        start = 0 if start < 0 else _extend_to_optional_items(buf, start)
        header = _parse_header(buf, start, src)
        return _read_snapshot(src, buf, header, columns, required)


def iter_snapshots(
    path: str | Path,
    columns: Sequence[str] | None = None,
    *,
    required: Sequence[str] = DEFAULT_REQUIRED,
) -> Iterator[Snapshot]:
    """Yield every snapshot of a dump file in file order (each parsed when it is reached)."""
    with _open_buffer(path) as (src, buf):
        pos = 0
        while True:
            header = _parse_header(buf, pos, src)
            yield _read_snapshot(src, buf, header, columns, required)
            nxt = buf.find(b"ITEM:", header.data_start)
            if nxt < 0:
                return
            pos = nxt


def write_dump(
    path: str | Path,
    atoms: Mapping[str, np.ndarray] | pd.DataFrame,
    *,
    timestep: int = 0,
    box: np.ndarray | Sequence[Sequence[float]] | None = None,
    boundary: Sequence[str] = ("pp", "pp", "fm"),
    append: bool = False,
) -> None:
    """Write one snapshot in the layout of LIGGGHTS `dump custom` (for tests, benchmarks and tools).

    Columns are written in the mapping's order; id/type-like columns as integers, others with 9
    significant digits. `box` defaults to the bounding box of x, y, z (m). Each atom line ends with a
    space, as the engine writes it.
    """
    frame = pd.DataFrame(dict(atoms)) if not isinstance(atoms, pd.DataFrame) else atoms
    n = len(frame)
    if box is None:
        box = [[float(frame[c].min()), float(frame[c].max())] if c in frame and n else [0.0, 1.0]
               for c in ("x", "y", "z")]
    box_arr = np.asarray(box, dtype=np.float64)
    lines = [f"ITEM: TIMESTEP\n{int(timestep)}\nITEM: NUMBER OF ATOMS\n{n}\n",
             f"ITEM: BOX BOUNDS {' '.join(boundary)}\n"]
    lines += [" ".join(f"{v:.16g}" for v in row) + "\n" for row in box_arr]
    lines.append(f"ITEM: ATOMS {' '.join(frame.columns)} \n")
    fmt = " ".join("%d" if c in _INTEGER_COLUMNS else "%.9g" for c in frame.columns) + " "
    body = io.StringIO()
    if n:
        np.savetxt(body, frame.to_numpy(dtype=np.float64), fmt=fmt)
    with open(path, "a" if append else "w", encoding="ascii") as fh:
        fh.write("".join(lines))
        fh.write(body.getvalue())


# --------------------------------------------------------------------------------------------------
# internals


@contextmanager
def _open_buffer(path: str | Path) -> Iterator[tuple[Path, mmap.mmap | bytes]]:
    """Give the file's bytes as a memory map (plain files) or a bytes object (gzip files)."""
    src = Path(path)
    if not src.exists():
        raise DemcalError(f"dump file not found: {src}")
    if not src.is_file():
        raise DemcalError(f"dump path is not a file: {src}")
    if src.suffix == ".gz":
        try:
            with gzip.open(src, "rb") as fh:
                data = fh.read()
        except (OSError, EOFError) as err:
            raise DemcalError(f"{src}: cannot decompress gzip dump ({err})") from err
        if not data:
            raise DemcalError(f"{src}: dump file is empty")
        yield src, data
        return
    if src.stat().st_size == 0:
        raise DemcalError(f"{src}: dump file is empty")
    with open(src, "rb") as fh:
        mm = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ)
        try:
            yield src, mm
        finally:
            mm.close()


def _extend_to_optional_items(buf: mmap.mmap | bytes, start: int) -> int:
    """Move `start` back over `ITEM: UNITS` / `ITEM: TIME` blocks written just before TIMESTEP."""
    while start > 0:
        # Each optional item is two lines: "ITEM: X" and its value, ending just before `start`.
        value_start = buf.rfind(b"\n", 0, start - 1) + 1
        if value_start == 0:
            break
        item_start = buf.rfind(b"\n", 0, value_start - 1) + 1
        item = bytes(buf[item_start : value_start - 1]).rstrip(b"\r")
        if item not in (b"ITEM: UNITS", b"ITEM: TIME"):
            break
        start = item_start
    return start


def _next_line(buf: mmap.mmap | bytes, pos: int, src: Path, what: str) -> tuple[str, int]:
    """The line starting at `pos` (without its newline) and the offset of the next line."""
    if pos >= len(buf):
        raise DemcalError(f"{src}: dump is truncated: the file ends where {what} was expected")
    end = buf.find(b"\n", pos)
    if end < 0:
        end = len(buf)
    try:
        text = bytes(buf[pos:end]).decode("ascii").rstrip("\r")
    except UnicodeDecodeError as err:
        raise DemcalError(f"{src}: not a text dump file (non-ASCII bytes near offset {pos})") from err
    return text, end + 1


def _parse_header(buf: mmap.mmap | bytes, start: int, src: Path) -> _Header:
    """Parse the `ITEM:` lines of the snapshot that begins at byte `start`."""
    pos = start
    timestep: int | None = None
    n_atoms: int | None = None
    box: np.ndarray | None = None
    boundary: tuple[str, ...] = ()
    # A header has at most a handful of items; the bound stops a garbage file from looping long.
    for _ in range(16):
        line, pos = _next_line(buf, pos, src, "an 'ITEM:' header line")
        if not line.startswith("ITEM: "):
            raise DemcalError(
                f"{src}: not a LIGGGHTS dump or malformed header: expected an 'ITEM:' line at byte {start}, "
                f"found {line[:60]!r}"
            )
        item = line[6:].strip()
        if item.startswith("ATOMS"):
            columns = tuple(item.split()[1:])
            if timestep is None or n_atoms is None or box is None:
                raise DemcalError(f"{src}: malformed dump header: TIMESTEP, NUMBER OF ATOMS and BOX BOUNDS "
                                  "must come before ATOMS")
            if not columns:
                raise DemcalError(f"{src}: malformed dump header: 'ITEM: ATOMS' names no columns")
            if len(set(columns)) != len(columns):
                raise DemcalError(f"{src}: dump header repeats a column name: {' '.join(columns)}")
            return _Header(timestep, n_atoms, box, boundary, columns, start, pos)
        if item.startswith("BOX BOUNDS"):
            flags = item.split()[2:]
            tilt = flags[:3] == ["xy", "xz", "yz"]
            boundary = tuple(flags[3:] if tilt else flags)
            rows = []
            for axis in "xyz":
                text, pos = _next_line(buf, pos, src, f"the {axis} box bounds")
                rows.append(_floats(text, 3 if tilt else 2, src, f"{axis} box bounds"))
            box = np.array(rows)
        elif item in _ONE_LINE_ITEMS:
            text, pos = _next_line(buf, pos, src, f"the value of ITEM: {item}")
            if item == "TIMESTEP":
                timestep = _integer(text, src, "TIMESTEP")
            elif item == "NUMBER OF ATOMS":
                n_atoms = _integer(text, src, "NUMBER OF ATOMS")
                if n_atoms < 0:
                    raise DemcalError(f"{src}: malformed dump header: negative NUMBER OF ATOMS {n_atoms}")
        else:
            raise DemcalError(f"{src}: unknown dump header item {line!r} (expected a 'dump custom' file)")
    raise DemcalError(f"{src}: malformed dump header: no 'ITEM: ATOMS' line after byte {start}")


def _integer(text: str, src: Path, what: str) -> int:
    try:
        return int(text.strip())
    except ValueError:
        raise DemcalError(f"{src}: malformed dump header: {what} is {text[:40]!r}, not an integer") from None


def _floats(text: str, count: int, src: Path, what: str) -> list[float]:
    parts = text.split()
    try:
        values = [float(p) for p in parts]
    except ValueError:
        values = []
    if len(values) != count:
        raise DemcalError(f"{src}: malformed dump header: {what} {text[:60]!r} (expected {count} numbers)")
    return values


def _read_snapshot(
    src: Path,
    buf: mmap.mmap | bytes,
    header: _Header,
    columns: Sequence[str] | None,
    required: Sequence[str],
) -> Snapshot:
    wanted = list(columns) if columns is not None else list(header.columns)
    missing = [c for c in dict.fromkeys([*wanted, *required]) if c not in header.columns]
    if missing:
        raise DemcalError(
            f"{src}: dump lacks required column(s) {', '.join(missing)} "
            f"(its 'ITEM: ATOMS' header has: {' '.join(header.columns)})"
        )

    if header.n_atoms == 0:
        atoms = pd.DataFrame({c: np.empty(0, dtype=_dtype(c)) for c in wanted})
        return Snapshot(header.timestep, 0, header.box, header.boundary, atoms, src)

    names = list(header.columns)
    first_line_end = buf.find(b"\n", header.data_start, header.data_start + 65536)
    first_line = bytes(buf[header.data_start : first_line_end if first_line_end >= 0 else len(buf)])
    if first_line.rstrip(b"\r").endswith(b" "):
        # LIGGGHTS ends every atom line with a space, which the single-space separator turns into one
        # more (empty) field; name it so that it can be dropped.
        names.append(_TRAILING)
    where = f"{src}: snapshot at timestep {header.timestep}"

    frame = None
    at_eof = False
    remainder = len(buf) - header.data_start
    if (header.start == 0 and isinstance(buf, mmap.mmap)
            and remainder <= 2.5 * header.n_atoms * (len(first_line) + 1) + 4096):
        # Probably a one-snapshot file. pandas' reader of a plain path (parallel for large files) is about
        # twice as fast as any buffer, so try it on the rest of the file without first scanning it for a
        # next snapshot: if there is one, its 'ITEM:' line cannot be parsed as a number and the careful
        # path below takes over.
        skip = bytes(buf[: header.data_start]).count(b"\n")
        try:
            frame = pd.read_csv(src, sep=" ", skiprows=skip, header=None, names=names, dtype=np.float64)
            at_eof = True
        except (ValueError, pd.errors.ParserError):
            frame = None
    if frame is None:
        # The atom block runs to the next ITEM line (next snapshot) or to the end of the file.
        end = buf.find(b"ITEM:", header.data_start)
        at_eof = end < 0
        if at_eof:
            end = len(buf)
        block = bytes(buf[header.data_start : end])
        try:
            frame = _parse_block(block, names)
        except (ValueError, pd.errors.ParserError) as err:
            raise DemcalError(f"{where}: malformed atom lines ({_bad_cell(block, names) or _short(err)})") from None

    if len(frame) != header.n_atoms:
        if len(frame) < header.n_atoms and at_eof:
            raise DemcalError(f"{where}: dump is truncated: header says {header.n_atoms} atoms, "
                              f"the file holds {len(frame)} atom lines")
        raise DemcalError(f"{where}: malformed: header says {header.n_atoms} atoms, the snapshot has "
                          f"{len(frame)} atom lines")
    if at_eof and not buf[-1:] == b"\n":
        # Every atom line is terminated by the engine; a missing final newline means the write stopped
        # mid-line, and the last number may be cut short.
        raise DemcalError(f"{where}: dump is truncated: the last atom line is incomplete")
    if _TRAILING in frame.columns:
        extra = frame[_TRAILING].notna().to_numpy()
        if extra.any():
            raise DemcalError(f"{where}: malformed: atom line {int(np.flatnonzero(extra)[0]) + 1} has more "
                              f"fields than the {len(header.columns)} columns of the header")
    if wanted != list(frame.columns):
        frame = frame[wanted]
    for name in wanted:
        bad = np.isnan(frame[name].to_numpy())
        if bad.any():
            raise DemcalError(f"{where}: missing or NaN value in column {name!r} at atom line "
                              f"{int(np.flatnonzero(bad)[0]) + 1} (a failed run writes nan; a cut file "
                              "leaves fields empty)")
    ints = [c for c in wanted if c in _INTEGER_COLUMNS]
    if ints:
        frame = frame.astype({c: np.int64 for c in ints})
    return Snapshot(header.timestep, header.n_atoms, header.box, header.boundary, frame, src)


def _parse_block(block: bytes, names: list[str]) -> pd.DataFrame:
    """Parse atom lines held in memory; large blocks in pieces on several threads.

    pandas parses an in-memory buffer on one thread only; its C tokenizer releases the GIL, so a few
    pieces cut at line ends run in parallel (about 1.6x on 2 cores for a 14 MB block).
    """
    pieces = min(_PARSE_THREADS, len(block) // _PIECE_BYTES)
    if pieces < 2:
        return pd.read_csv(io.BytesIO(block), sep=" ", header=None, names=names, dtype=np.float64)
    cuts = [0]
    for i in range(1, pieces):
        cut = block.find(b"\n", len(block) * i // pieces)
        if cut < 0 or cut + 1 <= cuts[-1]:
            break
        cuts.append(cut + 1)
    cuts.append(len(block))

    def parse(span: tuple[int, int]) -> pd.DataFrame:
        return pd.read_csv(io.BytesIO(block[span[0] : span[1]]), sep=" ", header=None, names=names,
                           dtype=np.float64)

    with ThreadPoolExecutor(len(cuts) - 1) as pool:
        parts = list(pool.map(parse, pairwise(cuts)))
    return pd.concat(parts, ignore_index=True)


def _bad_cell(block: bytes, names: list[str]) -> str:
    """Where the first cell that is not a number is: 'atom line N column NAME: 'TEXT'' ('' if none)."""
    for i, line in enumerate(block.decode("ascii", errors="replace").splitlines(), start=1):
        for name, cell in zip(names, line.split(" "), strict=False):
            if name == _TRAILING:
                continue
            try:
                float(cell)
            except ValueError:
                return f"atom line {i} column {name!r}: {cell[:20]!r} is not a number"
    return ""


def _dtype(column: str) -> type:
    return np.int64 if column in _INTEGER_COLUMNS else np.float64


def _short(err: Exception) -> str:
    text = str(err).strip().splitlines()
    return text[-1] if text else type(err).__name__
