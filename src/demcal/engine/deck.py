"""Rendering LIGGGHTS decks from the Jinja templates in `templates/`.

Templates are rendered with StrictUndefined, so a missing value is an error, never an empty string.
Every value that reaches a template is checked first: numbers must be finite, strings must be plain
identifiers or file names. A study value therefore cannot smuggle a deck command into the input.
"""

from __future__ import annotations

import math
import os
import re
import sys
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from functools import cache
from pathlib import Path
from typing import Any

import jinja2
from jinja2 import nodes

from demcal.errors import DemcalError

SAFE_STRING = re.compile(r"[A-Za-z0-9_./+-]*")  # matched whole (fullmatch): no final newline


_SOURCE_TEMPLATES = Path(__file__).resolve().parents[3] / "templates"
INSTALLED = "share/demcal/templates"  # pyproject.toml's data-files: under the install's prefix


@cache
def _installed_templates() -> Path:
    """Where the installed distribution put its templates (a system, venv or --user prefix alike), as
    its record of files says; <sys.prefix>/share/demcal/templates when it lists none."""
    from importlib import metadata

    try:
        files = metadata.files("demcal") or []
    except metadata.PackageNotFoundError:
        files = []
    for f in files:
        if f.as_posix().endswith(f"{INSTALLED}/{f.name}") and f.name.endswith(".j2"):
            return Path(str(f.locate())).parent
    return Path(sys.prefix) / INSTALLED


def template_dir() -> Path:
    """The templates folder: $DEMCAL_TEMPLATES, else `templates/` at the top of the source tree (a
    checkout, installed editable), else the copy an installed package carries (`INSTALLED`)."""
    env = os.environ.get("DEMCAL_TEMPLATES")
    if env:
        return Path(env)
    return _SOURCE_TEMPLATES if _SOURCE_TEMPLATES.is_dir() else _installed_templates()


@cache
def _environment(folder: str) -> jinja2.Environment:
    return jinja2.Environment(loader=jinja2.FileSystemLoader(folder), undefined=jinja2.StrictUndefined,
                              trim_blocks=True, lstrip_blocks=True, keep_trailing_newline=True,
                              autoescape=False)


def check_context(value: Any, where: str = "context") -> None:
    """Raise DemcalError unless every leaf is a finite number, a bool or a safe string."""
    if isinstance(value, bool):
        return
    if isinstance(value, int | float):
        if not math.isfinite(value):
            raise DemcalError(f"deck value {where} is not finite ({value!r})")
    elif isinstance(value, Mapping):
        for k, v in value.items():
            check_context(v, f"{where}.{k}")
    elif isinstance(value, list | tuple):
        for i, v in enumerate(value):
            if type(v) is not float or not math.isfinite(v):  # a finite float needs no call (most leaves)
                check_context(v, f"{where}[{i}]")
    elif isinstance(value, str):
        if not SAFE_STRING.fullmatch(value):
            raise DemcalError(f"deck value {where} = {value!r} is not a plain identifier or file name")
    else:
        raise DemcalError(f"deck value {where} has unsupported type {type(value).__name__}")


@contextmanager
def _template_errors(template: str, where: Path) -> Iterator[None]:
    """A template's problems as one DemcalError naming its file (and line, for a syntax error)."""
    try:
        yield
    except jinja2.TemplateNotFound:
        raise DemcalError(f"template {template} not found in {where}") from None
    except jinja2.TemplateSyntaxError as err:
        raise DemcalError(f"template {where / template} line {err.lineno}: {err.message}") from None
    except jinja2.UndefinedError as err:
        raise DemcalError(f"template {where / template}: {err.message}") from None
    except UnicodeDecodeError:
        raise DemcalError(f"template {where / template}: not UTF-8 text") from None


def template_source(template: str, folder: Path | None = None) -> str:
    """The text of `template`, a file name in `folder` (default: the templates folder, `template_dir`)."""
    where = folder or template_dir()
    env = _environment(str(where))
    with _template_errors(template, where):
        return env.loader.get_source(env, template)[0]


def _trees(template: str, folder: Path | None) -> Iterator[tuple[str, nodes.Template]]:
    """The template's syntax tree, then those of the files it includes, imports or extends by a
    literal name (each once, whatever the cycles; an `ignore missing` include that is absent is
    skipped, as rendering skips it): (file name, tree)."""
    where = folder or template_dir()
    env = _environment(str(where))
    todo: list[tuple[str, str | None, bool]] = [(template, None, False)]  # name, included by, may be absent
    seen = set()
    while todo:
        name, parent, optional = todo.pop()
        if name in seen:
            continue
        with _template_errors(name, where):
            try:
                source = env.loader.get_source(env, name)[0]
            except jinja2.TemplateNotFound:
                if optional:
                    continue
                raise DemcalError(f"template {name} not found in {where}"
                                  + (f" (included by {parent})" if parent else "")) from None
            tree = env.parse(source)
        seen.add(name)
        yield name, tree
        todo += [(str(node.template.value), name, isinstance(node, nodes.Include) and node.ignore_missing)
                 for node in tree.find_all((nodes.Include, nodes.Import, nodes.FromImport, nodes.Extends))
                 if isinstance(node.template, nodes.Const)]


def template_files(template: str, folder: Path | None = None) -> list[str]:
    """The file names a deck is rendered from: `template` and every file it includes, imports or
    extends by a literal name, in `folder` (as for `render`)."""
    return [name for name, _ in _trees(template, folder)]


def keys_read(template: str, variable: str, folder: Path | None = None) -> set[str]:
    """The keys the template reads of the mapping `variable` (`variable.KEY`, `variable["KEY"]`,
    `variable.get("KEY")`), from its syntax tree and those of the files it includes, imports or
    extends by a literal name: comments and plain deck text read nothing. `folder`: as for `render`.
    DemcalError where one of them does not parse."""
    return set().union(*(_keys_in(tree, variable) for _, tree in _trees(template, folder)))


def _keys_in(tree: nodes.Template, variable: str) -> set[str]:
    """The keys one syntax tree reads of the mapping `variable` (see `keys_read`)."""
    out: set[str] = set()
    for node in tree.find_all((nodes.Getattr, nodes.Getitem, nodes.Call)):
        if isinstance(node, nodes.Call):
            call = node.node
            if (isinstance(call, nodes.Getattr) and call.attr == "get" and isinstance(call.node, nodes.Name)
                    and call.node.name == variable and node.args and isinstance(node.args[0], nodes.Const)):
                out.add(str(node.args[0].value))
        elif isinstance(node.node, nodes.Name) and node.node.name == variable:
            if isinstance(node, nodes.Getattr) and node.attr != "get":
                out.add(node.attr)
            elif isinstance(node, nodes.Getitem) and isinstance(node.arg, nodes.Const):
                out.add(str(node.arg.value))
    return out


def render(template: str, context: Mapping[str, Any], folder: Path | None = None) -> str:
    """Render `template`, a file name in `folder` (default: the templates folder, `template_dir`), with
    a checked context."""
    check_context(context)
    where = folder or template_dir()
    with _template_errors(template, where):
        return _environment(str(where)).get_template(template).render(**context)
