"""The Markdown report of a study: the tables of `data` and the PNG figures beside it."""

from __future__ import annotations

from typing import TYPE_CHECKING

from demcal.report.data import Table, fmt

if TYPE_CHECKING:
    from demcal.report.content import Report


def table(t: Table) -> list[str]:
    """A Markdown table and its notes (a footnote line each)."""
    def cell(text: str) -> str:
        return text.replace("|", "\\|").replace("\n", " ")

    lines = ["| " + " | ".join(cell(h) for h in t.headers) + " |", "|" + "---|" * len(t.headers)]
    lines += ["| " + " | ".join(cell(c) for c in row) + " |" for row in t.rows]
    lines.append("")
    lines += [f"*{note}*  " for note in t.notes]
    return [*lines, ""] if t.notes else lines


def render(report: Report) -> str:
    data, study, cost = report.data, report.data.study, report.data.cost
    lines = [f"# Study {study.name}: {study.experiment}", ""]
    if study.description:
        lines += [study.description, ""]
    lines += [f"**Note:** {note}.  " for note in data.results_notes] + ([""] if data.results_notes else [])
    lines += [f"Study file {study.path.name}; seeds {', '.join(map(str, study.seeds))}"
              + (f"; measurements {study.measurements.name}" if study.measurements else "") + ".", ""]
    lines += [f"{cost['done']} of {cost['planned']} runs done, {cost['failed']} failed, {cost['pending']} "
              f"pending; {cost['ran']} engine runs of {fmt(cost['mean_wall_s'])} s wall time on average "
              f"({fmt(cost['wall_hours'])} h in all) cost {fmt(cost['cpu_hours'])} CPU hours "
              f"(sum of their wall times times MPI ranks).", ""]
    if data.comparison is not None:
        lines += ["## Simulation vs measurement", "",
                  "Recomputed from results.csv and the measurements when this report was written.", ""]
        lines += table(data.comparison_cells())
        if report.comparison_figure:
            lines += [f"![{report.comparison_figure.caption}]({report.comparison_figure.path.name})", ""]
    for section in report.sections:
        g = section.group
        lines += [f"## {g.title}", "", f"{len(g.done)} of {len(g.runs)} runs done.", ""]
        lines += ["### Responses over seeds", ""]
        lines += table(data.summary_table(g))
        lines += ["### Seed scatter", ""]
        lines += table(data.seeds_table(g))
        for fig in section.figures:
            lines += [f"![{fig.caption}]({fig.path.name})", ""]
        lines += [f"Not drawn: {p}" for p in section.problems]
        if section.problems:
            lines.append("")
    lines += ["## Run quality", ""]
    lines += table(data.quality_table())
    lines += ["## Parameters used", ""]
    lines += table(data.parameters_table())
    return "\n".join(lines).rstrip("\n") + "\n"
