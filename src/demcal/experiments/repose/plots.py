"""Figures of measured heaps (PNG files, drawn off-screen with matplotlib's Agg backend).

Every figure of a heap draws lengths in mm on equal axis scales: a flank of 23 deg looks like 23 deg.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from demcal.errors import DemcalError
from demcal.experiments.repose.heap import ReposeResult
from demcal.files import write_figure

if TYPE_CHECKING:  # matplotlib loads only when a figure is drawn (`_pyplot`)
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

__all__ = ["plot_heap_profile", "plot_heap_profiles", "plot_heap_views"]


def _pyplot():
    import matplotlib  # imported here: it costs half a second that most commands do not need

    matplotlib.use("Agg")  # no display on compute nodes; must precede pyplot
    import matplotlib.pyplot as plt

    return plt


def _save(fig: Figure, out: Path) -> Path:
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        write_figure(fig, out)
    except OSError as err:
        raise DemcalError(f"cannot write plot {out}: {err.strerror or err}") from err
    return out


def _sector_colour(index: int):
    import matplotlib

    return matplotlib.colormaps["tab10"](index % 10)


def _draw_profile(ax: Axes, result: ReposeResult, target_deg: float | None = None) -> None:
    """Surface points (grey when not fitted, one discrete colour per sector when fitted), each
    sector's fitted line (thin, same colour), the mean fitted flank across the fitted band, the band's
    bounds and, if given, a line at the target angle through the middle of the fitted flank. Equal axis scales, mm."""
    prof = result.profile
    used = prof.in_fit
    ax.scatter(prof.radius_m[~used] * 1e3, prof.height_m[~used] * 1e3, s=5, c="0.75", lw=0,
               label="surface points not fitted")
    for sector in range(result.n_sectors):
        mine = used & (prof.sector == sector)
        if mine.any():
            ax.scatter(prof.radius_m[mine] * 1e3, prof.height_m[mine] * 1e3, s=9, lw=0,
                       color=_sector_colour(sector), label=f"sector {sector}")
    lo, hi = (f * result.height_m for f in result.fit_range)
    top = max(float(np.max(prof.height_m, initial=0.0)), result.height_m)
    right = float(np.max(prof.radius_m, initial=0.0))
    for fit in result.sectors:  # each sector's own flank line over its fitted points, thin, in its colour
        mine = used & (prof.sector == fit.index)
        if fit.ok and mine.any():
            r = np.array([prof.radius_m[mine].min(), prof.radius_m[mine].max()])
            ax.plot(r * 1e3, (fit.intercept_m + fit.slope * r) * 1e3, color=_sector_colour(fit.index), lw=0.8,
                    alpha=0.8)
    if math.isfinite(result.angle_deg) and result.angle_deg > 0:
        slope = -math.tan(math.radians(result.angle_deg))
        r_hi, r_lo, r_floor = ((h - result.intercept_m) / slope for h in (hi, lo, 0.0))
        ax.plot(np.array([r_hi, r_lo]) * 1e3, np.array([hi, lo]) * 1e3, c="C3", lw=2.2,
                label=f"fitted flank, mean of sectors: {result.angle_deg:.1f} deg")
        ax.plot(np.array([r_lo, r_floor]) * 1e3, np.array([lo, 0.0]) * 1e3, c="C3", lw=1, ls="--")
        right = max(right, r_floor)
        if target_deg is not None and math.isfinite(target_deg) and 0 < target_deg < 90:
            mid_h = (lo + hi) / 2.0
            mid_r = (mid_h - result.intercept_m) / slope
            t = -math.tan(math.radians(target_deg))
            h = np.array([min(top, hi + 0.25 * (hi - lo)), max(0.0, lo - 0.25 * (hi - lo))])
            ax.plot((mid_r + (h - mid_h) / t) * 1e3, h * 1e3, c="k", lw=1.4, ls=(0, (5, 3)),
                    label=f"target angle: {target_deg:.1f} deg")
    for h in (lo, hi):
        ax.axhline(h * 1e3, c="0.5", lw=0.6, ls=":")
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlim(0, 1.05 * right * 1e3 if right > 0 else None)
    ax.set_ylim(0, 1.1 * top * 1e3 if top > 0 else None)
    ax.set_xlabel("radius from heap axis (mm)")
    ax.set_ylabel("height (mm)")


def _spread_text(result: ReposeResult) -> str:
    return (f"spread over {result.n_sectors_used} sectors (sd): {result.angle_sd_deg:.1f} deg"
            if math.isfinite(result.angle_sd_deg) else f"{result.n_sectors_used} sector(s) fitted")


def plot_heap_profile(result: ReposeResult, path: str | Path, *, title: str | None = None,
                      target_deg: float | None = None) -> Path:
    """Draw one heap's surface profile and its fitted flank, and save it as a PNG.

    Surface points of all sectors are plotted against their radius from the heap axis (mm, equal
    scales): grey where not used, one colour per sector where used in that sector's line fit. The mean
    fitted line (mean slope and intercept over the sectors) is drawn across the fitted height band;
    `target_deg` adds a line at that angle through the middle of the fitted flank.

    Returns the path written. Raises DemcalError when the file cannot be written.
    """
    plt = _pyplot()
    out = Path(path)
    fig, ax = plt.subplots(figsize=(7.5, 4.0), dpi=120)
    try:
        _draw_profile(ax, result, target_deg)
        ax.set_title(title or f"heap profile: {result.angle_deg:.1f} deg, height {result.height_m * 1e3:.1f} mm, "
                              f"base radius {result.base_radius_m * 1e3:.1f} mm", fontsize=10)
        ax.text(0.99, 0.97, _spread_text(result), transform=ax.transAxes, ha="right", va="top", fontsize=8)
        # The figure as tall as the equal-scaled axes need, the legend below them.
        (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
        fig.set_size_inches(7.5, 2.0 + 6.4 * (y1 - y0) / max(x1 - x0, 1e-12))
        fig.legend(*ax.get_legend_handles_labels(), loc="lower center", ncol=4, fontsize=7.5, frameon=False)
        fig.tight_layout(rect=(0, 0.9 / fig.get_size_inches()[1], 1, 1))
        _save(fig, out)
    finally:
        plt.close(fig)
    return out


def plot_heap_profiles(heaps: Sequence[tuple[str, ReposeResult]], path: str | Path, *, title: str,
                       target_deg: float | None = None) -> Path:
    """The profiles of several heaps (every seed of a condition), one panel each, on the same axes
    ranges and equal scales; each panel titled by its label (the seed) and its angle. `title` names
    the condition. Returns the path written."""
    if not heaps:
        raise DemcalError("no heaps to plot")
    plt = _pyplot()
    out = Path(path)
    n = len(heaps)
    fig, axes = plt.subplots(n, 1, figsize=(7.5, 1.2 + 2.5 * n), dpi=110, squeeze=False, sharex=True,
                             sharey=True)
    try:
        right = top = 0.0
        for ax, (label, heap) in zip(axes[:, 0], heaps, strict=True):
            _draw_profile(ax, heap, target_deg)
            right, top = max(right, ax.get_xlim()[1]), max(top, ax.get_ylim()[1])
            ax.set_title(f"{label}: {heap.angle_deg:.1f} deg; {_spread_text(heap)}", fontsize=9)
        for ax in axes[:, 0]:
            ax.set_xlim(0, right)
            ax.set_ylim(0, top)
            if ax is not axes[-1, 0]:
                ax.set_xlabel("")
        handles: dict[str, object] = {}
        for ax in axes[:, 0]:
            for h, lab in zip(*ax.get_legend_handles_labels(), strict=True):
                key = "fitted flank, mean of sectors" if lab.startswith("fitted flank") else lab
                handles.setdefault(key, h)
        ordered = sorted(handles, key=lambda k: (not k.startswith(("fitted", "target")), k))
        fig.suptitle(title, fontsize=10)
        # The top strip keeps the title off the first panels' titles, the bottom one holds the legend.
        fig.tight_layout(rect=(0, 0.75 / (1.2 + 2.5 * n), 1, 1 - 0.35 / (1.2 + 2.5 * n)))
        fig.legend([handles[k] for k in ordered], ordered, loc="lower center", ncol=4, fontsize=7.5,
                   frameon=False)
        _save(fig, out)
    finally:
        plt.close(fig)
    return out


def plot_heap_views(x: np.ndarray, y: np.ndarray, z: np.ndarray, radius: np.ndarray, path: str | Path, *,
                    title: str, floor_z: float = 0.0) -> Path:
    """A side view (x-z) and a top view (x-y) of a heap's spheres, mm, equal scales, centred on the
    heap's centroid. Spheres below the floor (fallen off the plate) are left out. Returns the path."""
    plt = _pyplot()
    out = Path(path)
    keep = z >= floor_z
    x, y, z, radius = x[keep], y[keep], z[keep], radius[keep]
    if len(x) == 0:
        raise DemcalError("no spheres above the floor")
    cx, cy = float(np.mean(x)), float(np.mean(y))
    xs, ys, zs = (x - cx) * 1e3, (y - cy) * 1e3, (z - floor_z) * 1e3
    reach = float(np.max(np.hypot(xs, ys))) + float(np.max(radius)) * 1e3
    top = float(np.max(zs)) + float(np.max(radius)) * 1e3
    side_h = max(top, 1e-9) * 1.15
    fig, (side, above) = plt.subplots(2, 1, figsize=(6.0, 1.0 + 4.6 * (1.0 + side_h / (2.0 * reach))), dpi=110,
                                      gridspec_kw={"height_ratios": [side_h / (2.0 * reach), 1.0]},
                                      layout="constrained")
    try:
        order = np.argsort(ys)  # far spheres first, near ones drawn over them
        near = side.scatter(xs[order], zs[order], c=ys[order], cmap="Greys", vmin=-1.6 * reach, vmax=reach,
                            lw=0.2, edgecolors="0.3")
        side.set_aspect("equal", adjustable="box")
        side.set_xlim(-reach, reach)
        side.set_ylim(0, side_h)
        side.set_xlabel("x (mm)")
        side.set_ylabel("z (mm)")
        side.set_title("side view (x-z), looking along +y; darker spheres are nearer", fontsize=9)
        order = np.argsort(zs)
        sc = above.scatter(xs[order], ys[order], c=zs[order], cmap="viridis", lw=0.2, edgecolors="0.3")
        above.set_aspect("equal", adjustable="box")
        above.set_xlim(-reach, reach)
        above.set_ylim(-reach, reach)
        above.set_xlabel("x (mm)")
        above.set_ylabel("y (mm)")
        above.set_title("top view (x-y), coloured by height", fontsize=9)
        fig.colorbar(sc, ax=above, label="height above the plate (mm)", shrink=0.8)
        fig.suptitle(title, fontsize=10)
        # Markers as large as the spheres: points per mm of each axes once the layout is fixed.
        fig.canvas.draw()
        for ax, points, r in ((side, near, radius[np.argsort(ys)]), (above, sc, radius[np.argsort(zs)])):
            per_mm = ax.get_window_extent().width / fig.dpi * 72.0 / (2.0 * reach)
            points.set_sizes((2.0 * r * 1e3 * per_mm) ** 2)
        _save(fig, out)
    finally:
        plt.close(fig)
    return out
