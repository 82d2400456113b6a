"""How much the measured repose angle moves with the analysis settings, on real heaps.

Measures every given heap (a `dump custom` file with x y z radius, e.g. a repose run's `final.dump`)
again and again, changing one setting of `demcal.experiments.repose.heap.measure_repose` at a time while the others keep
the values a run uses (`demcal.experiments.repose.heap_settings`; outside a run folder the
`demcal.experiments.repose.heap` defaults):

* `n_sectors`: azimuthal sectors, 4 to 16;
* `fit_range` low end (flank band bottom, fraction of the heap height) and high end (band top);
* `bin_width`: radial bin width, in median sphere diameters;
* `refine`: detrended re-selections of the surface points;
* `estimator`: the mean of the sector angles against one line through the flank points of all
  sectors (`angle_pooled_deg`), both with the run's settings.

For each heap it prints the angle at every value (`-` where the measurement refuses the heap), then a
summary per setting and heap size: the mean over heaps of the angle's range over the swept values and
of the step between neighbouring values, against the scatter of the angle between seeds of the same
size (standard deviation over the heaps of that size, with the run's settings).

Usage:
    python benchmarks/heap_settings.py runs/STUDY/*/final.dump
    python benchmarks/heap_settings.py --markdown runs/STUDY/*/final.dump   (tables for the docs)
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from demcal.engine.dump import read_last_snapshot
from demcal.errors import DemcalError
from demcal.experiments.repose.heap import measure_repose

SWEEPS: dict[str, list[Any]] = {
    "n_sectors": list(range(4, 17)),
    "fit_low": [0.1, 0.15, 0.2, 0.25, 0.3, 0.35, 0.4],
    "fit_high": [0.6, 0.7, 0.8, 0.9, 1.0],
    "bin_width_d": [0.5, 0.75, 1.0, 1.25, 1.5, 2.0, 3.0],
    "refine": [0, 1, 2, 3],
    "grids": [1, 2, 3, 4, 6, 8],
}


def base_settings(dump: Path) -> tuple[dict[str, Any], str, int | None]:
    """The settings a run would use for this dump, a label, and the run's segment count."""
    params = dump.parent / "params.json"
    if params.is_file():
        from demcal.experiments.repose.experiment import run_heap_settings

        settings, segments = run_heap_settings(dump.parent)
        seed = json.loads(params.read_text()).get("seed")
        return settings, f"{segments} seg, seed {seed}", segments
    from demcal.experiments.repose.heap import default_settings

    return default_settings(), dump.name, None


def measure(snap: Any, settings: dict[str, Any], diameter: float) -> tuple[float, float]:
    """(mean angle, pooled angle) in deg; nan when the heap is refused with these settings."""
    opts = dict(settings)
    bw = opts.pop("bin_width_d", None)
    if bw is not None:
        opts["bin_width"] = bw * diameter
    try:
        res = measure_repose(snap["x"], snap["y"], snap["z"], snap["radius"], **opts)
    except DemcalError:
        return math.nan, math.nan
    return res.angle_deg, res.angle_pooled_deg


def sweep(dump: Path, overrides: dict[str, Any]) -> dict[str, Any]:
    """Angles of one heap over every swept value."""
    snap = read_last_snapshot(dump, columns=("x", "y", "z", "radius"))
    diameter = 2.0 * float(np.median(snap["radius"]))
    base, label, segments = base_settings(dump)
    base.update(overrides)
    base_angle, pooled = measure(snap, base, diameter)
    out: dict[str, Any] = {"label": label, "segments": segments, "base": base, "angle": base_angle,
                           "pooled": pooled, "sweeps": {}}
    low, high = base["fit_range"]
    for name, values in SWEEPS.items():
        angles = []
        for v in values:
            s = dict(base)
            if name == "fit_low":
                s["fit_range"] = (v, high)
            elif name == "fit_high":
                s["fit_range"] = (low, v)
            elif name == "bin_width_d":
                s["bin_width"] = None
                s["bin_width_d"] = v
            else:
                s[name] = v
            angles.append(measure(snap, s, diameter)[0])
        out["sweeps"][name] = angles
    return out


def _fmt(v: float, digits: int = 1) -> str:
    return "-" if not math.isfinite(v) else f"{v:.{digits}f}"


def _stats(angles: list[float]) -> tuple[float, float]:
    a = np.array(angles, dtype=float)
    a = a[np.isfinite(a)]
    if len(a) < 2:
        return math.nan, math.nan
    return float(a.max() - a.min()), float(np.abs(np.diff(a)).mean())


def report(results: list[dict[str, Any]], markdown: bool, summary_only: bool = False) -> str:
    lines: list[str] = []

    def table(head: list[str], rows: list[list[str]]) -> None:
        if markdown:
            lines.append("| " + " | ".join(head) + " |")
            lines.append("|" + "---|" * len(head))
            lines.extend("| " + " | ".join(r) + " |" for r in rows)
        else:
            widths = [max(len(x) for x in col) for col in zip(head, *rows, strict=True)]
            for r in [head, *rows]:
                lines.append("  ".join(x.rjust(w) for x, w in zip(r, widths, strict=True)))
        lines.append("")

    labels = [r["label"] for r in results]
    for name, values in SWEEPS.items() if not summary_only else ():
        lines.append(f"angle (deg) against {name}:")
        lines.append("")
        table([name, *labels], [[f"{v:g}", *(_fmt(r["sweeps"][name][i]) for r in results)]
                                for i, v in enumerate(values)])
    if not summary_only:
        lines.append("run settings: mean of sectors against pooled line:")
        lines.append("")
        table(["heap", "mean", "pooled", "difference"],
              [[r["label"], _fmt(r["angle"]), _fmt(r["pooled"]), _fmt(r["pooled"] - r["angle"])]
               for r in results])

    by_size: dict[Any, list[dict[str, Any]]] = defaultdict(list)
    for r in results:
        by_size[r["segments"]].append(r)
    sizes = sorted(by_size, key=lambda s: (s is None, s or 0))
    size_names = [f"{s if s is not None else 'other'} seg (n={len(by_size[s])})" for s in sizes]

    # Plateau tables: per value, the mean angle over a size's heaps, the mean of the angle's change from the
    # neighbouring values (half the difference between the values either side; one-sided at the ends), the
    # standard deviation over the heaps (the seed scatter with that value), and how many heaps the
    # measurement refused.
    for name, values in SWEEPS.items():
        rows = []
        for i, v in enumerate(values):
            row = [f"{v:g}"]
            for s in sizes:
                a = np.array([r["sweeps"][name] for r in by_size[s]], dtype=float)
                j0, j1 = max(i - 1, 0), min(i + 1, len(values) - 1)
                local = np.abs(a[:, j1] - a[:, j0]) / (j1 - j0)
                refused = int(np.isnan(a[:, i]).sum())
                ok = a[np.isfinite(a[:, i]), i]
                cell = f"{_fmt(float(ok.mean()) if len(ok) else math.nan)}"
                cell += f" / {_fmt(float(np.nanmean(local)) if np.isfinite(local).any() else math.nan)}"
                cell += f" / {_fmt(float(ok.std(ddof=1)) if len(ok) > 1 else math.nan)}"
                row.append(cell + (f" ({refused} refused)" if refused else ""))
            rows.append(row)
        lines.append(f"plateau of {name}: mean angle / mean change to the neighbouring values / sd over the heaps "
                     "(deg; refused heaps left out):")
        lines.append("")
        table([name, *size_names], rows)

    rows = []
    for name, values in SWEEPS.items():
        row = [f"{name} {values[0]:g}..{values[-1]:g}: range / step"]
        for s in sizes:
            st = [_stats(r["sweeps"][name]) for r in by_size[s]]
            rng = np.nanmean([x[0] for x in st]) if any(math.isfinite(x[0]) for x in st) else math.nan
            step = np.nanmean([x[1] for x in st]) if any(math.isfinite(x[1]) for x in st) else math.nan
            row.append(f"{_fmt(rng)} / {_fmt(step)}")
        rows.append(row)
    row = ["12 sectors vs the run's: mean / max difference"]
    for s in sizes:
        d = [abs(r["sweeps"]["n_sectors"][SWEEPS["n_sectors"].index(12)]
                 - r["sweeps"]["n_sectors"][SWEEPS["n_sectors"].index(r["base"]["n_sectors"])])
             for r in by_size[s] if r["base"]["n_sectors"] in SWEEPS["n_sectors"]]
        d = [v for v in d if math.isfinite(v)]
        row.append(f"{_fmt(float(np.mean(d)))} / {_fmt(float(np.max(d)))}" if d else "-")
    rows.append(row)
    row = ["sd of the angle over 6..12 sectors (mean)"]
    for s in sizes:
        lo, hi = SWEEPS["n_sectors"].index(6), SWEEPS["n_sectors"].index(12)
        d = [np.nanstd(r["sweeps"]["n_sectors"][lo:hi + 1], ddof=1) for r in by_size[s]
             if np.isfinite(r["sweeps"]["n_sectors"][lo:hi + 1]).sum() >= 2]
        row.append(_fmt(float(np.mean(d))) if d else "-")
    rows.append(row)
    row = ["mean of sectors vs pooled line: mean difference"]
    for s in sizes:
        d = [abs(r["pooled"] - r["angle"]) for r in by_size[s] if math.isfinite(r["angle"])]
        row.append(_fmt(float(np.mean(d))) if d else "-")
    rows.append(row)
    row = ["seed scatter: sd of the angle over heaps"]
    for s in sizes:
        a = np.array([r["angle"] for r in by_size[s]], dtype=float)
        a = a[np.isfinite(a)]
        row.append(_fmt(float(a.std(ddof=1))) if len(a) >= 2 else "-")
    rows.append(row)
    row = ["mean angle with the run's settings"]
    for s in sizes:
        a = [r["angle"] for r in by_size[s] if math.isfinite(r["angle"])]
        row.append(_fmt(float(np.mean(a))) if a else "-")
    rows.append(row)
    row = ["heaps refused with the run's settings"]
    for s in sizes:
        row.append(str(sum(not math.isfinite(r["angle"]) for r in by_size[s])))
    rows.append(row)
    head = ["setting", *size_names]
    lines.append("summary (deg; range = largest minus smallest angle over the swept values, step = mean change "
                 "between neighbouring values, both averaged over the heaps of a size):")
    lines.append("")
    table(head, rows)
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dumps", nargs="+", type=Path, help="dump files (a run's final.dump)")
    parser.add_argument("--markdown", action="store_true", help="print Markdown tables")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="change a base setting for every heap, e.g. --set grids=4 --set fit_range=0.2:0.8")
    parser.add_argument("--summary", action="store_true", help="leave out the per-heap tables")
    args = parser.parse_args(argv)
    overrides: dict[str, Any] = {}
    for item in args.set:
        key, _, value = item.partition("=")
        overrides[key] = tuple(float(v) for v in value.split(":")) if ":" in value else json.loads(value)
    results = [sweep(d, overrides) for d in args.dumps]
    results.sort(key=lambda r: (r["segments"] or 0, r["label"]))
    print(report(results, args.markdown, args.summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
