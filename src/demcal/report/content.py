"""A study's report before it is laid out: the tables gathered once (`data.gather`) and the figures
drawn once (`figures`), which both formats (`html`, `markdown`) lay out."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from demcal.core.study import Study
from demcal.report.data import Group, ReportData, gather
from demcal.report.figures import Figure, comparison_figure, condition_figures


@dataclass
class Section:
    """One condition of the report: its group, figures, and the figures that could not be drawn."""

    group: Group
    figures: list[Figure] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)


@dataclass
class Report:
    data: ReportData
    sections: list[Section]
    comparison_figure: Figure | None


def build(study: Study, base: Path, measurements: Path | None = None) -> Report:
    """Gather the tables and draw the figures into base/report/ (read before anything is written)."""
    data = gather(study, base, measurements)
    out = base / "report"
    out.mkdir(parents=True, exist_ok=True)
    sections = []
    for group in data.groups:
        figures, problems = condition_figures(data, group, out)
        sections.append(Section(group, figures, problems))
    return Report(data, sections, comparison_figure(data, out))
