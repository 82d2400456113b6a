"""The calibration page: one self-contained HTML page (and its Markdown twin) over the stages of a
calibration (`demcal calibration-report STAGE...`, `make report`), laid out from the files each stage
wrote into runs/<study>/<stage>/ (summary.json, its CSV tables, calibration.csv, and results.csv of
the stage's runs), so it never shows a number the tables do not hold.

The page has the final parameters in the paper's form (one row per calibrated parameter, the stage
that set it), and per stage: its decisions, a plot of its path (the steepest path or the bracket's
ladder) against the target, a bar chart of the screening effects against Lenth's margin of error,
the response-surface contours through the optimum with the design points and the target contour
(the quadratic refitted here from the stage's runs), every table, and the engine runs and CPU hours
the stage cost.
"""

from __future__ import annotations

import datetime
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")

import numpy as np
import pandas as pd
from matplotlib.figure import Figure as MplFigure

from demcal import __version__, doe
from demcal.calibration.stage import stage_header
from demcal.core.schema import parameter_fields, parameter_units
from demcal.doe import plots
from demcal.errors import DemcalError
from demcal.execution.runner import default_runs_dir, read_results, study_dir
from demcal.files import atomic_write, check_out_dir, read_csv_table, read_json_object, write_figure
from demcal.report import markdown
from demcal.report.data import MISSING, Table, fmt, frame_table, header, run_cost
from demcal.report.figures import Figure
from demcal.report.html import image, render_page

TEMPLATE = "calibration.html.j2"

#: The stage tables a reader looks at, in the order of the stage's steps, with their titles;
#: surface_runs.csv (every run, the fit's data) and calibration.csv (the final table) are shown otherwise.
TABLES = {
    "screen_factors.csv": "Screening: each factor's effect against Lenth's margin of error, and the decision",
    "screen_design.csv": "Screening design with the response (mean over the seeds)",
    "screen_effects.csv": "Screening: every effect and its alias chain",
    "steepest_coefficients.csv": "First-order fit of the screening data (the steepest path's direction)",
    "steepest_path.csv": "Steepest path: predicted and measured response per step",
    "bracket.csv": "Ladder towards the target (every factor stepping together): the response per level, its "
                   "extensions and refinements",
    "surface_design.csv": "Response-surface design with the response (mean over the seeds)",
    "surface_coefficients.csv": "Quadratic fit: coefficients (coded and actual units)",
    "surface_anova.csv": "ANOVA of the quadratic fit, with lack of fit against the pure error of the seeds",
    "optimum.csv": "Points on the target contour, best (nearest the design centre) first; where the target "
                   "cannot be reached, the closest points",
    "validation.csv": "Validation runs at the calibrated point",
}
#: Columns of the stage tables that are bookkeeping for a reader of the page (the CSV keeps them).
HIDDEN = ("run_ids", "run_id", "abs_relative_error_pct")


@dataclass
class StageView:
    """One stage as the page shows it: what it wrote, read back from its folder."""

    file: Path
    folder: Path
    study: Any
    summary: dict[str, Any] | None  # None: the stage has not finished (no summary.json)
    calibration: pd.DataFrame | None
    tables: list[tuple[str, str, pd.DataFrame]] = field(default_factory=list)  # file, title, table
    cost: dict[str, Any] = field(default_factory=dict)
    command: str = ""  # what runs the stage
    state: str = "not run yet"  # why there is no summary, while there is none

    @property
    def name(self) -> str:
        return self.folder.name

    @property
    def title(self) -> str:
        """study / stage."""
        return f"{self.study.name} / {self.name}"

    @property
    def slug(self) -> str:
        """For anchors and file names: unique over the stages of one page."""
        return f"{self.study.name}-{self.name}"

    @property
    def response(self) -> str:
        return str((self.summary or {}).get("response", ""))

    @property
    def target(self) -> float | None:
        t = (self.summary or {}).get("target")
        return float(t) if t is not None else None

    def table(self, name: str) -> pd.DataFrame | None:
        return next((t for f, _, t in self.tables if f == name), None)


def read_stage(stage_file: Path, root: Path) -> StageView:
    """Read a stage's folder (runs/<study>/<stage>/); a stage that has not run yet has no summary."""
    study, name = stage_header(stage_file)
    folder = study_dir(study, root) / name
    # The command that runs it here: with --runs-dir when the runs are not in the study's project's runs/.
    elsewhere = root.resolve() != default_runs_dir(study.path).resolve()
    view = StageView(stage_file, folder, study, None, None,
                     command=f"demcal stage {stage_file}" + (f" --runs-dir {root}" if elsewhere else ""))
    if not (folder / "summary.json").is_file():
        return view
    summary = read_json_object(folder / "summary.json", "stage summary")
    if "stage_file" not in summary:
        # Written by an older demcal (the bending stage's own loop): its command, run again, reads the
        # runs on disk and writes the folder anew.
        view.state = "summary written by an older demcal (it names no stage_file)"
        return view
    if summary.get("complete") is False:
        view.state = "not finished: its last run stopped before the end; run it again (the runs done are kept)"
        return view
    view.summary = summary
    if (folder / "calibration.csv").is_file():
        view.calibration = read_csv_table(folder / "calibration.csv", "calibration table")
    for name, title in TABLES.items():
        if (folder / name).is_file():
            read_csv_table(folder / name, "stage table")  # a clear error for a damaged file
            view.tables.append((name, title, pd.read_csv(folder / name)))
    # The stage's own results table (its runs only); the run folders are the study's.
    if (folder / "results.csv").is_file():
        view.cost = run_cost(study_dir(study, root), read_results(folder))
    return view


def parameter_rows(views: list[StageView]) -> pd.DataFrame:
    """The final parameters in the paper's form: parameter, contact or material pair, value, unit, the
    stage that set it, the parameter's path in the study file, and `final`: "yes", or the later stage
    (in the order given) that sets it again."""
    rows = []
    for v in views:
        if v.calibration is None:
            continue
        fields = parameter_fields(v.study.spec)
        for r in v.calibration.itertuples(index=False):
            path = str(r.name)
            doc = fields[path].doc if path in fields else path
            parts = path.split(".")
            text = doc.split(";")[0].split(", in ")[0].strip()
            rows.append({"parameter": text[:1].upper() + text[1:],
                         "between": parts[1] if parts[0] == "contacts" else "-",
                         "value": float(r.value), "unit": "-" if str(r.unit) in ("", "nan") else str(r.unit),
                         "stage": v.title, "path": path})
    for i, row in enumerate(rows):
        later = [r["stage"] for r in rows[i + 1:] if r["path"] == row["path"]]
        row["final"] = f"no: {later[-1]} sets it again" if later else "yes"
    return pd.DataFrame(rows, columns=["parameter", "between", "value", "unit", "stage", "path", "final"])


def _table(frame: pd.DataFrame, units: dict[str, str] | None = None) -> Table:
    """A stage's table; `units`: the parameter paths' SI units (`parameter_units`), which their names do
    not carry."""
    return frame_table(frame, [c for c in frame.columns if c not in HIDDEN], units)


def _save(fig: MplFigure, path: Path) -> Path:
    fig.tight_layout()
    return write_figure(fig, path, dpi=110)


def path_figure(view: StageView, out: Path) -> Figure | None:
    """The measured response along the stage's path (steepest path or the bracket's ladder), the target."""
    y = view.response
    steep, ladder = view.table("steepest_path.csv"), view.table("bracket.csv")
    if steep is None and ladder is None:
        return None
    fig = MplFigure(figsize=(6.0, 3.8))
    ax = fig.add_subplot()
    if steep is not None:
        se = steep.get(f"{y}_se")
        ax.errorbar(steep["step"], steep[y], yerr=se, fmt="o-", capsize=3, label="measured (mean ± se over seeds)")
        ax.plot(steep["step"], steep["predicted"], "s--", color="grey", label="first-order prediction")
        ax.set_xlabel("step along the steepest path (0: the screening centre)")
        caption = ("Steepest path of the screening's first-order fit: the response measured at each step and "
                   "the prediction that chose the direction")
    else:
        assert ladder is not None
        lead = next(iter((view.summary or {}).get("bracket", {}).get("box", {})), ladder.columns[1])
        for phase, rows in ladder.groupby("phase", sort=False):
            ax.plot(rows[lead], rows[y], "o", label=str(phase))
        if ladder[lead].max() > 10 * ladder[lead].min() > 0:
            ax.set_xscale("log")
        others = [c for c in (view.summary or {}).get("bracket", {}).get("box", {}) if c != lead]
        ax.set_xlabel(header(lead, parameter_units(view.study.spec))
                      + (" (the other factors step with it)" if others else ""))
        caption = ("Ladder towards the target: the response at each level (every factor stepping together), "
                   "its extensions and refinements")
    if view.target is not None:
        ax.axhline(view.target, color="red", ls=":", label=f"target {view.target:g}")
        caption += f"; the dotted line is the target {view.target:g}"
    ax.set_ylabel(header(y))
    ax.legend(fontsize=8)
    return Figure(_save(fig, out / f"{view.slug}-path.png"), caption + ".")


def effects_figure(view: StageView, out: Path) -> Figure | None:
    """The screening's main effects, largest first, against Lenth's margin of error."""
    t = view.table("screen_factors.csv")
    if t is None or not len(t):
        return None
    t = t.sort_values("rank")
    fig = MplFigure(figsize=(6.0, 0.45 * len(t) + 1.4))
    ax = fig.add_subplot()
    colours = ["#2a7" if str(d).startswith("goes on") else "#999" for d in t["decision"]]
    se = t["effect_se"].to_numpy(dtype=float) if "effect_se" in t else np.full(len(t), np.nan)
    noise = bool(np.isfinite(se).all())
    ax.barh(range(len(t)), t["effect"].abs(), color=colours, xerr=2 * se if noise else None,
            error_kw={"ecolor": "#333", "capsize": 3, "lw": 1})
    ax.set_yticks(range(len(t)), [str(n) for n in t["factor"]], fontsize=8)
    ax.invert_yaxis()
    me = float(t["lenth_me"].iloc[0])
    if math.isfinite(me):
        ax.axvline(me, color="red", ls="--", label=f"Lenth's ME {me:.3g}")
        ax.legend(fontsize=8)
    ax.set_xlabel(f"|effect| on {header(view.response)}")
    return Figure(_save(fig, out / f"{view.slug}-effects.png"),
                  "Screening: the size of each main effect (green: goes on to the next step; grey: fixed at "
                  "its midpoint) against Lenth's margin of error (dashed)"
                  + ("; the error bars are two standard errors of the effect from the seed replicates." if noise
                     else "."))


def _surface_data(view: StageView) -> tuple[pd.DataFrame, list[doe.Factor], dict[str, float]] | None:
    """The fit's data, its factors (the design box) and the optimum."""
    s = view.summary or {}
    file = view.folder / "surface_runs.csv"
    if file.is_file() and "response_surface" in s:
        runs = pd.read_csv(file)
        factors = [doe.Factor(n, float(lo), float(hi)) for n, (lo, hi) in s["response_surface"]["box"].items()]
        point = (s.get("optimum") or {}).get("point") or {}
        return runs, factors, point
    return None


def contour_figures(view: StageView, out: Path) -> list[Figure]:
    """The quadratic response surface through the optimum, one plot per factor pair."""
    got = _surface_data(view)
    if got is None:
        return []
    data, factors, point = got
    data = data.dropna(subset=[view.response])
    fit = doe.fit(data, factors, view.response, model="quadratic")
    mark = np.array([f.to_coded(point[f.name]) for f in factors]) if point else None
    coded = np.column_stack([f.to_coded(data[f.name].to_numpy(dtype=float)) for f in factors])
    extent = max(1.0, float(np.abs(coded).max()))
    figures = []
    for name, png in plots.contour_plots(fit, view.target, at=mark, mark=mark, points=coded,
                                         extent=extent).items():
        path = out / f"{view.slug}-{name}"
        path.write_bytes(png)
        figures.append(Figure(path, "The quadratic fit of the response surface (refitted from the stage's runs) "
                                    "over the design box, the other factors at the optimum; dots: design points, "
                                    "star: the optimum, red line: the target contour (absent when the target "
                                    "lies outside the plotted range)."))
    return figures


def _decisions(view: StageView) -> list[str]:
    """The stage's decisions in sentences, from its summary."""
    s = view.summary or {}
    lines = []
    if s.get("inherited"):
        lines.append("Inherited from the stages it uses ([[uses]]): "
                     + ", ".join(f"{k} = {fmt(v)}" for k, v in s["inherited"].items()) + ".")
    if "screen" in s:
        sc = s["screen"]
        lines.append(f"Screening: Lenth's ME {fmt(sc['lenth']['me'])}; active: {', '.join(sc['active']) or 'none'}; "
                     f"going on: {', '.join(sc['goes_on'])}.")
        noise = sc.get("seed_noise") or {}
        if noise.get("dof"):
            lines.append(f"Seed noise: the seed-to-seed sd of {view.response} is {fmt(noise['sd'])} "
                         f"({noise['dof']} dof); beyond it at p < {noise.get('alpha', 0.05):g}: "
                         f"{', '.join(noise['beyond']) or 'no effect'}.")
    if "steepest" in s:
        st = s["steepest"]
        lines.append(f"Steepest {'ascent' if st['ascent'] else 'descent'}: step {st['best_step']} is nearest the "
                     f"target ({view.response} = {fmt(st['best_response'])}).")
    if "response_surface" in s:
        rs = s["response_surface"]
        lines.append(f"Response surface ({rs['kind']}): R2 {fmt(rs['r2'])}, "
                     f"lack of fit p = {fmt(rs['lack_of_fit_p'])}.")
    if "bracket" in s:
        br = s["bracket"]
        box = "; ".join(f"{name} {fmt(lo)} to {fmt(hi)}" for name, (lo, hi) in br["box"].items())
        lines.append(f"The ladder bracketed the target between {box} ({_count(br['extensions'], 'extension')}, "
                     f"{_count(br['refinements'], 'refinement')}).")
    message = (s.get("optimum") or {}).get("message")
    if message:
        lines.append(f"Optimum: {message}")
    if "validation" in s:
        v = s["validation"]
        rel = v.get("relative_error")
        optimum = s.get("optimum") or {}
        predicted, predicted_se = optimum.get("predicted"), optimum.get("predicted_se")
        se = f" ± {fmt(v['se'])} (se)" if v.get("se") is not None else ""
        lines.append(f"Validation: {view.response} measured {fmt(v['measured'])}{se} over {_count(v['n'], 'run')}"
                     + (f" where the model predicted {fmt(predicted)}" if predicted is not None else "")
                     + (f" ± {fmt(predicted_se)}" if predicted_se is not None else "")
                     + (f", {100 * rel:+.2f}% from the target" if rel is not None else "") + "."
                     + (f" The runs differ from the surface by {fmt(v['surface_difference'])} ± "
                        f"{fmt(v['surface_difference_se'])}." if "surface_difference" in v else
                        " With one run there is no standard error to weigh the runs against the surface's "
                        "prediction." if v["n"] == 1 and predicted is not None else ""))
    if s.get("retries"):
        lines.append(f"Retried with a new seed ({_count(len(s['retries']), 'unusable run')}; the retry takes the run's "
                     "place in its point's mean): "
                     + "; ".join(f"{r['run_id']} ({r['reason']}) by {r['retry_run_id']}" for r in s["retries"]) + ".")
    if s.get("left_out"):
        lines.append(f"Left out of their points' means (failed again after a retry with a new seed; each point kept "
                     f"its other seeds): {'; '.join(s['left_out'])}.")
    if s.get("reachable") is False:
        lines.append("The target cannot be reached inside the design region: the calibrated point is the closest one.")
    return lines


def _count(n: int, word: str) -> str:
    """"1 run", "3 runs"."""
    return f"{n} {word}{'' if n == 1 else 's'}"


def _context(views: list[StageView], out: Path) -> dict[str, Any]:
    stages = []
    for v in views:
        if v.summary is None:
            stages.append({"name": v.title, "slug": v.slug, "file": v.file.name, "done": False,
                           "how": v.command, "state": v.state})
            continue
        figures = [f for f in (effects_figure(v, out), path_figure(v, out)) if f is not None]
        figures += contour_figures(v, out)
        cost = {k: fmt(c) for k, c in v.cost.items()}
        units = parameter_units(v.study.spec)
        stages.append({"name": v.title, "slug": v.slug, "file": v.file.name, "done": True,
                       "study": v.study.name,
                       "response": header(v.response), "target": fmt(v.target), "decisions": _decisions(v),
                       "figures": [image(f) for f in figures], "cost": cost,
                       "engine_runs": v.summary.get("engine_runs"),
                       "tables": [{"title": title, "file": name, "table": _table(t, units)}
                                  for name, title, t in v.tables],
                       "folder": str(v.folder)})
    final = parameter_rows(views)
    return {"stages": stages, "parameters": _table(final), "missing": MISSING, "version": __version__,
            "generated": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")}


def _markdown(context: dict[str, Any]) -> str:
    lines = ["# Calibration", "", "## Final parameters", "", *markdown.table(context["parameters"])]
    for s in context["stages"]:
        lines += [f"## Stage {s['name']} ({s['file']})", ""]
        if not s["done"]:
            lines += [f"{s['state'][:1].upper()}{s['state'][1:]}: `{s['how']}` runs it.", ""]
            continue
        lines += [f"- {d}" for d in s["decisions"]]
        c = s["cost"]
        lines += [f"- {s['engine_runs']} engine runs; {c.get('cpu_hours', MISSING)} CPU hours.", ""]
        for f in s["figures"]:
            lines += [f"![{f['caption']}]({f['name']})", ""]
        for t in s["tables"]:
            lines += [f"### {t['title']} ({t['file']})", "", *markdown.table(t["table"])]
    return "\n".join(lines) + "\n"


def write_calibration_report(stage_files: list[Path], root: Path, out: Path) -> dict[str, Path]:
    """Write out/report.html (self-contained), out/report.md and the PNG figures for the given stages
    in order (a stage not run yet is named with the command that runs it); DemcalError when no stage
    has run."""
    views = [read_stage(Path(f), root) for f in stage_files]
    if not any(v.summary for v in views):
        states = "; ".join(f"{v.folder / 'summary.json'}: {v.state}" for v in views)
        raise DemcalError(f"no stage has finished: {states}"
                          + " (run each with `demcal stage STAGE`, in order, with the same --runs-dir)")
    check_out_dir(out)
    out.mkdir(exist_ok=True)
    context = _context(views, out)
    page = render_page(TEMPLATE, context)
    paths = {"html": out / "report.html", "markdown": out / "report.md"}
    atomic_write(paths["html"], page)
    atomic_write(paths["markdown"], _markdown(context))
    return paths


__all__ = ["StageView", "parameter_rows", "read_stage", "write_calibration_report"]
