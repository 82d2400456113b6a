"""Property: however a valid study file is mutated, loading and a dry run either succeed or stop with
one DemcalError; the command line returns 0 or 2, never a traceback.

Mutations act on the parsed TOML (drop, rename, move or retype keys and sections, sections replaced
by values, values replaced by random TOML scalars, lists, tables and strings with control characters)
and on the text (a line duplicated or cut, bytes inserted); the result is written back as TOML.
"""

from __future__ import annotations

import copy
import datetime as dt
import io
import math
import tempfile
import tomllib
from contextlib import redirect_stderr, redirect_stdout
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from tests.conftest import SHORT_BENDING, small_study_text

from demcal.cli import main
from demcal.errors import DemcalError
from demcal.execution import runner
from demcal.experiments import load_study

TABLE = small_study_text() + '\n[factors]\n"contacts.stalk-stalk.restitution" = [0.4, 0.6]\n' \
                             '[design]\nkind = "table"\nfile = "design.csv"\n'
BASES = [small_study_text(seeds="[1, 2]"), SHORT_BENDING + "\n[targets]\nslope_force_N = 0.5\n", TABLE]
DESIGN_CSV = "contacts.stalk-stalk.restitution\n0.4\n0.6\n"
# Studies with more runs than this are loaded and planned, but not written by the CLI dry run.
CLI_RUNS = 8

# -- a small TOML writer for what tomllib reads ----------------------------------------------------


def _string(s: str) -> str:
    """A TOML basic string: quotes, backslashes and control characters escaped."""
    body = "".join(f"\\u{ord(c):04x}" if ord(c) < 0x20 or ord(c) == 0x7F else "\\" + c if c in '"\\' else c
                   for c in s)
    return f'"{body}"'


def _key(k: str) -> str:
    return _string(k)


def _value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
    if isinstance(v, str):
        return _string(v)
    if isinstance(v, dt.datetime | dt.date | dt.time):
        return v.isoformat()
    if isinstance(v, list):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_key(k)} = {_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(type(v))


def dumps(doc: dict[str, Any]) -> str:
    """TOML text of a document: scalars first, then one [table] per nested table of tables."""
    out: list[str] = []

    def table(path: list[str], d: dict[str, Any]) -> None:
        scalars = {k: v for k, v in d.items() if not (isinstance(v, dict) and _is_section(v))}
        subs = {k: v for k, v in d.items() if k not in scalars}
        if path and (scalars or not subs):
            out.append("[" + ".".join(_key(p) for p in path) + "]")
        out.extend(f"{_key(k)} = {_value(v)}" for k, v in scalars.items())
        for k, v in subs.items():
            table([*path, k], v)

    table([], doc)
    return "\n".join(out) + "\n"


def _is_section(d: dict[str, Any]) -> bool:
    # Nested tables are written as [sections] unless they were drawn as inline values.
    return not getattr(d, "inline", False)


class Inline(dict):
    inline = True


# -- strategies --------------------------------------------------------------------------------------

text = st.text(st.characters(exclude_categories=("Cs",)), max_size=12)
control = st.text(st.characters(codec="ascii", max_codepoint=31) | st.sampled_from("x;$&\\\"'\n\r\t"),
                  min_size=1, max_size=6)
scalars = st.one_of(
    st.integers(-(2**63) + 1, 2**63 - 1), st.sampled_from([0, 1, -1, 2, 1000, 10**6, 2**31]),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, -0.0, 1e-310, 5e-324, 1e308, 1.5, 0.5, 1e-5, 1e300, float("nan"), float("inf")]),
    st.booleans(), text, control, st.sampled_from(["repose", "bending", "small", "table", "epsd2", "on"]),
    st.dates(), st.times(), st.datetimes(),
)
values = st.recursive(scalars, lambda inner: st.lists(inner, max_size=4)
                      | st.dictionaries(text, inner, max_size=3).map(Inline), max_leaves=8)


def _paths(doc: dict[str, Any], prefix: tuple[str, ...] = ()) -> list[tuple[str, ...]]:
    out = []
    for k, v in doc.items():
        out.append((*prefix, k))
        if isinstance(v, dict):
            out.extend(_paths(v, (*prefix, k)))
    return out


def _get(doc: dict[str, Any], path: tuple[str, ...]) -> dict[str, Any]:
    for p in path:
        doc = doc[p]
    return doc


FACTORS = [0, -1, 0.5, 0.9, 1.1, 2, 10, 1e3, 1e-3, 1e100, 1e-100, 1e300, 1e-300]


def _scaled(draw, value: Any) -> Any:
    """A number near or far from `value`, of the same type where it can be."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        return draw(values)
    new = value * draw(st.sampled_from(FACTORS)) if value else draw(st.sampled_from(FACTORS))
    if isinstance(value, int) and math.isfinite(new) and abs(new) < 2**62 and draw(st.booleans()):
        return int(new)
    return float(new)


@st.composite
def mutated_study(draw) -> str | bytes:
    """The text of a mutated study."""
    doc = copy.deepcopy(tomllib.loads(draw(st.sampled_from(BASES))))
    for _ in range(draw(st.integers(1, 2))):
        paths = _paths(doc)
        if not paths:
            break
        leaves = [q for q in paths if not isinstance(_get(doc, q), dict)] or paths
        op = draw(st.sampled_from(["scale"] * 6 + ["series"] * 3 + ["retype"] * 2 + [
            "drop", "rename", "move", "add", "section-as-value", "drop-section"]))
        path = draw(st.sampled_from(paths if op in ("section-as-value", "drop-section") else leaves))
        parent, key = _get(doc, path[:-1]), path[-1]
        if op == "scale":
            parent[key] = _scaled(draw, parent[key])
        elif op == "series":
            parent[key] = [_scaled(draw, parent[key]) for _ in range(draw(st.integers(0, 4)))]
        elif op == "retype":
            parent[key] = draw(values)
        elif op == "drop":
            del parent[key]
        elif op == "rename":
            name = draw(text)
            while name in parent:
                name += "_"
            parent[name] = parent.pop(key)
        elif op == "move":
            tables = [q for q in paths if isinstance(_get(doc, q), dict)]
            if tables:
                _get(doc, draw(st.sampled_from(tables)))[key] = parent.pop(key)
        elif op == "add":
            (parent if draw(st.booleans()) else doc)[draw(text)] = draw(values)
        elif op == "section-as-value":
            doc[path[0]] = draw(scalars)
        else:
            del doc[path[0]]
    out = dumps(doc)
    tomllib.loads(out)  # the writer must produce TOML
    how = draw(st.sampled_from(["as-is"] * 6 + ["duplicate-line", "cut", "bytes"]))
    lines = out.splitlines(keepends=True)
    if how == "duplicate-line" and lines:
        i = draw(st.integers(0, len(lines) - 1))
        out = "".join([*lines[: i + 1], lines[i], *lines[i + 1:]])
    elif how == "cut":
        out = out[: draw(st.integers(0, len(out)))]
    elif how == "bytes":
        at = draw(st.integers(0, len(out)))
        data = out.encode()
        return data[:at] + draw(st.binary(min_size=1, max_size=8)) + data[at:]
    return out


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(mutated_study())
def test_a_mutated_study_loads_or_fails_with_one_demcal_error(engine, content):
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        path = root / "study.toml"
        path.write_bytes(content if isinstance(content, bytes) else content.encode())
        (root / "design.csv").write_text(DESIGN_CSV)
        runs = None
        try:
            study = load_study(path)
            runs = len(runner.plan(study, engine, root / "planned"))
            event("loaded and planned")
        except DemcalError as err:
            assert "\n" not in str(err)
            event(f"refused: {str(err).split(': ', 1)[-1][:30]}")
        assert not (root / "planned").exists()  # planning writes nothing
        if runs is not None and runs > CLI_RUNS:
            return
        err = io.StringIO()
        with redirect_stderr(err), redirect_stdout(io.StringIO()):
            code = main(["run", str(path), "--dry-run", "--runs-dir", str(root / "runs")])
        assert code == (0 if runs is not None else 2), err.getvalue()
        assert "Traceback" not in err.getvalue()
        if code == 2:
            assert err.getvalue().count("\n") == 1 and err.getvalue().startswith("demcal: error: ")
            assert not (root / "runs").exists()


@pytest.mark.parametrize("base", BASES, ids=["repose", "bending", "table"])
def test_the_writer_round_trips_the_base_studies(base):
    doc = tomllib.loads(base)
    assert tomllib.loads(dumps(doc)) == doc
