"""The HTML report of a study: one self-contained page (`templates/report.html.j2`, rendered with
StrictUndefined and autoescaping), its figures inlined as base64 PNG, no external assets."""

from __future__ import annotations

import base64
import datetime
from functools import cache
from typing import TYPE_CHECKING, Any

import jinja2
from markupsafe import Markup, escape

from demcal import __version__
from demcal.engine.deck import template_dir
from demcal.errors import DemcalError
from demcal.report.data import MISSING, fmt
from demcal.report.figures import Figure

if TYPE_CHECKING:
    from demcal.report.content import Report

TEMPLATE = "report.html.j2"


@cache
def _environment(folder: str) -> jinja2.Environment:
    env = jinja2.Environment(loader=jinja2.FileSystemLoader(folder), undefined=jinja2.StrictUndefined,
                             autoescape=True, trim_blocks=True, lstrip_blocks=True)
    env.filters["breakable"] = breakable
    return env


def breakable(text: str) -> Markup:
    """Escaped text that may wrap after each underscore (long column names in narrow headers)."""
    return Markup(str(escape(text)).replace("_", "_<wbr>"))


def image(fig: Figure) -> dict[str, str]:
    """A figure as the page shows it: a data: URI of the PNG and its caption."""
    try:
        raw = fig.path.read_bytes()
    except OSError as err:
        raise DemcalError(f"cannot read figure {fig.path}: {err.strerror or err}") from None
    return {"src": "data:image/png;base64," + base64.b64encode(raw).decode("ascii"), "caption": fig.caption,
            "name": fig.path.name}


def context(report: Report) -> dict[str, Any]:
    data, study = report.data, report.data.study
    sections = [{"title": s.group.title, "slug": s.group.slug, "runs": len(s.group.runs),
                 "done": len(s.group.done), "summary": data.summary_table(s.group),
                 "seeds": data.seeds_table(s.group), "figures": [image(f) for f in s.figures],
                 "problems": s.problems} for s in report.sections]
    cost = {k: fmt(v) for k, v in data.cost.items()}
    return {
        "study": {"name": study.name, "experiment": study.experiment, "description": study.description,
                  "file": study.path.name, "seeds": ", ".join(map(str, study.seeds)),
                  "measurements": study.measurements.name if study.measurements else None},
        "cost": cost,
        "results_notes": data.results_notes,
        "sections": sections,
        "comparison": data.comparison_cells(),
        "comparison_figure": image(report.comparison_figure) if report.comparison_figure else None,
        "quality": data.quality_table(),
        "parameters": data.parameters_table(),
        "parameters_source": data.parameters.attrs.get("source", "runs"),
        "missing": MISSING,
        "generated": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC"),
        "version": __version__,
    }


def render_page(template: str, page_context: dict[str, Any]) -> str:
    """An HTML page from a report template of the templates folder (StrictUndefined, autoescaped);
    DemcalError naming the template when it is missing or the context lacks one of its values."""
    try:
        return _environment(str(template_dir())).get_template(template).render(**page_context)
    except jinja2.TemplateNotFound:
        raise DemcalError(f"report template {template_dir() / template} not found") from None
    except jinja2.UndefinedError as err:
        raise DemcalError(f"report template {template}: {err.message}") from None


def render(report: Report) -> str:
    return render_page(TEMPLATE, context(report))
