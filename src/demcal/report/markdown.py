"""The report of a study: heap-profile plots of its runs and a Markdown summary of results and,
where measurements exist, the comparison. Reads only what the runner and `compare` wrote."""

from __future__ import annotations

from pathlib import Path

import pandas as pd

from demcal.core.files import atomic_write
from demcal.core.study import Study
from demcal.execution.runner import read_results
from demcal.experiments import EXPERIMENTS
from demcal.experiments.base import RunFailed


def write_report(study: Study, base: Path) -> Path:
    """Write base/report/ (PNG per condition, report.md) and return the Markdown path."""
    results = read_results(base)
    out = base / "report"
    out.mkdir(parents=True, exist_ok=True)
    experiment = EXPERIMENTS[study.experiment]
    done = results[results["status"] == "done"]
    keys = ["point_index", *study.varied_conditions]
    lines = [f"# Study {study.name}", "", study.description, "",
             f"{len(done)} of {len(results)} runs done; "
             f"{int((results['status'] == 'failed').sum())} failed.", ""]
    responses = [r for r in experiment.responses if r in done.columns]
    for key, group in done.groupby(keys):
        label = ", ".join(f"{k} = {v:g}" for k, v in zip(keys, _tuple(key), strict=True))
        stats = group[responses].agg(["mean", "std", "count"]).T
        lines += [f"## {label}", "", "| response | mean | sd over seeds | runs |", "|---|---|---|---|"]
        lines += [f"| {r} | {row['mean']:.4g} | {row['std']:.3g} | {int(row['count'])} |"
                  for r, row in stats.iterrows()]
        lines.append("")
        rid = group["run_id"].iloc[0]
        png = out / f"{experiment.name}-{label.replace(' = ', '').replace(', ', '-')}.png"
        try:
            experiment.plot(base / rid, png, title=f"{study.name}: run {rid}")
        except RunFailed:
            continue
        lines += [f"![{experiment.name} run {rid}]({png.name})", ""]
    comparison = base / "comparison.csv"
    if comparison.exists():
        table = pd.read_csv(comparison)
        lines += ["## Simulation vs measurement", "", "| " + " | ".join(table.columns) + " |",
                  "|" + "---|" * len(table.columns)]
        lines += ["| " + " | ".join(_cell(v) for v in row) + " |" for row in table.itertuples(index=False)]
        lines.append("")
    path = out / "report.md"
    atomic_write(path, "\n".join(lines) + "\n")
    return path


def _cell(value: object) -> str:
    return f"{value:.4g}" if isinstance(value, float) else str(value)


def _tuple(key: object) -> tuple:
    return key if isinstance(key, tuple) else (key,)

