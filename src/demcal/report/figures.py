"""The figures of a report, as PNG files in the report folder: per condition the experiment's own
figures (for repose: the profiles of every seed, a side and a top view of one heap), and the
measured-vs-simulated chart. Both formats show the same files (the HTML page inlines them)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from demcal.core.samples import sample_stats
from demcal.files import write_figure
from demcal.report.data import Group, ReportData


@dataclass(frozen=True)
class Figure:
    path: Path
    caption: str


def condition_figures(data: ReportData, group: Group, out: Path) -> tuple[list[Figure], list[str]]:
    """The experiment's figures of one condition (`Experiment.condition_figures`) and a line for each
    run that could not be drawn."""
    runs = [(row.seed, row.run_id, data.base / row.run_id) for row in group.done.itertuples()]
    if not runs:
        # Said, not left blank: a section without figures would read as a condition with nothing to show.
        states = group.runs["status"].value_counts()
        return [], [f"no run of this condition has finished ({', '.join(f'{n} {s}' for s, n in states.items())})"]
    figures, problems = data.experiment.condition_figures(runs, out, group.slug, group.title, group.target)
    return [Figure(path, caption) for path, caption in figures], problems


def comparison_figure(data: ReportData, out: Path) -> Figure | None:
    """Measured vs simulated, per condition and measured response: the simulated mean with its
    standard error over seeds, the measured mean with its standard error over replicates (the two
    sources of noise), and every single seed and replicate as a small dot."""
    if data.comparison is None or not any(g.measured for g in data.groups):
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    meas = data.measurements
    conds = [c for c in data.comparison.columns if c in data.experiment.conditions]
    responses = list(dict.fromkeys(r for g in data.groups for r in g.measured))
    groups = [g for g in data.groups if g.measured]
    # Many conditions or design points: one response per row, the labels slanted, the page's width kept.
    many = len(groups) > 4
    width = min(14.0, max(5.5, 2.6 + 1.6 * len(groups)))
    rows, cols = (len(responses), 1) if many else (1, len(responses))
    fig, axes = plt.subplots(rows, cols, figsize=(width * cols, 4.0 * rows + (1.2 * rows if many else 0.0)),
                             dpi=110, squeeze=False)
    try:
        for ax, response in zip(axes.ravel(), responses, strict=True):
            shown = [g for g in groups if response in g.measured]
            labelled: set[str] = set()  # each legend entry on the first point drawn, whichever condition it is

            def label(kind: str, text: str, seen: set[str] = labelled) -> str | None:
                if kind in seen:
                    return None
                seen.add(kind)
                return text

            for i, g in enumerate(shown):
                row = g.measured[response]
                sim = g.done[response].dropna().astype(float)
                # Single replicates only where the file gives them; the summary form has means only.
                obs = (_select(meas[meas["response"] == response], {c: row[c] for c in conds})["value"]
                       if meas is not None and "value" in meas.columns else pd.Series(dtype=float))
                se_sim = sample_stats(sim)[2]
                ax.scatter(np.full(len(obs), i - 0.15), obs, s=14, c="C0", alpha=0.45, lw=0)
                ax.scatter(np.full(len(sim), i + 0.15), sim, s=14, c="C3", alpha=0.45, lw=0)
                ax.errorbar(i - 0.15, row["meas_mean"], yerr=_err(row["meas_se"]), fmt="s", c="C0", capsize=4,
                            label=label("measured", "measured: mean ± SE over replicates"))
                if len(sim):
                    ax.errorbar(i + 0.15, float(sim.mean()), yerr=_err(se_sim), fmt="o", c="C3", capsize=4,
                                label=label("simulated", "simulated: mean ± SE over seeds"))
            ax.set_xticks(range(len(shown)), [g.title for g in shown], fontsize=8,
                          rotation=25 if many else 0, ha="right" if many else "center")
            ax.set_xlim(-0.6, len(shown) - 0.4)
            ax.set_ylabel(data.header(response))
            ax.legend(fontsize=7.5, loc="best")
        fig.suptitle("measured vs simulated per condition (small dots: single replicates and seeds)", fontsize=10)
        fig.tight_layout()
        path = out / "measured-vs-simulated.png"
        out.mkdir(parents=True, exist_ok=True)
        write_figure(fig, path)
    finally:
        plt.close(fig)
    return Figure(path, "Measured and simulated means per condition with their standard errors (over the "
                        "measurement's replicates; over the simulation's seeds); small dots are the single "
                        "values.")


def _select(table: pd.DataFrame, at: dict) -> pd.DataFrame:
    mask = np.ones(len(table), dtype=bool)
    for c, v in at.items():
        mask &= np.isclose(table[c].astype(float), float(v))
    return table[mask]


def _err(se: float) -> float | None:
    return se if isinstance(se, float) and math.isfinite(se) else None
