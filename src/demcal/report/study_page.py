"""A study's report page: its content (`content.build`) laid out as the self-contained HTML page and
the Markdown, and written into runs/<study>/report/."""

from __future__ import annotations

from pathlib import Path

from demcal.core.study import Study
from demcal.files import atomic_write
from demcal.report import html, markdown
from demcal.report.content import build


def write_report(study: Study, base: Path, measurements: Path | None = None) -> dict[str, Path]:
    """Write base/report/report.html (self-contained), report.md and their PNG figures; return the
    paths of the two pages by format."""
    report = build(study, base, measurements)
    out = base / "report"
    paths = {"html": out / "report.html", "markdown": out / "report.md"}
    atomic_write(paths["markdown"], markdown.render(report))
    atomic_write(paths["html"], html.render(report))
    return paths
