"""Figures of measured responses (PNG files, drawn off-screen with matplotlib's Agg backend)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from demcal.core.errors import DemcalError
from demcal.experiments.repose.heap import ReposeResult

__all__ = ["plot_heap_profile"]


def plot_heap_profile(result: ReposeResult, path: str | Path, *, title: str | None = None) -> Path:
    """Draw the heap surface profile and the fitted flank, and save it as a PNG.

    Surface points of all sectors are plotted against their radius from the heap axis (in mm): grey
    where not used, coloured where used in a sector's line fit. The mean fitted line (mean slope and
    intercept over the sectors) is drawn across the fitted height band, with the angle in the legend.

    Returns the path written. Raises DemcalError when the file cannot be written.
    """
    import matplotlib  # imported here: it costs half a second that most commands do not need

    matplotlib.use("Agg")  # no display on compute nodes; must precede pyplot
    import matplotlib.pyplot as plt

    out = Path(path)
    prof = result.profile
    fig, ax = plt.subplots(figsize=(7.0, 4.2), dpi=120)
    try:
        used = prof.in_fit
        ax.scatter(prof.radius_m[~used] * 1e3, prof.height_m[~used] * 1e3, s=5, c="0.7", lw=0,
                   label="surface points")
        sc = ax.scatter(prof.radius_m[used] * 1e3, prof.height_m[used] * 1e3, s=7, lw=0,
                        c=prof.sector[used], cmap="viridis", vmin=0, vmax=max(result.n_sectors - 1, 1),
                        label="points in the fit")
        slope = -math.tan(math.radians(result.angle_deg))
        lo, hi = (f * result.height_m for f in result.fit_range)
        # The mean line across the fitted height band, extended to the floor as a dashed guide.
        r_hi, r_lo, r_floor = ((h - result.intercept_m) / slope for h in (hi, lo, 0.0))
        ax.plot(np.array([r_hi, r_lo]) * 1e3, np.array([hi, lo]) * 1e3, c="C3", lw=2.2,
                label=f"fit: {result.angle_deg:.2f} ± {result.angle_sd_deg:.2f} deg "
                      f"({result.n_sectors_used} sectors)")
        ax.plot(np.array([r_lo, r_floor]) * 1e3, np.array([lo, 0.0]) * 1e3, c="C3", lw=1, ls="--")
        for h in (lo, hi):
            ax.axhline(h * 1e3, c="0.5", lw=0.6, ls=":")
        ax.set_xlabel("radius from heap axis (mm)")
        ax.set_ylabel("surface height above floor (mm)")
        ax.set_xlim(left=0)
        ax.set_ylim(bottom=0)
        ax.set_title(title or f"heap profile: height {result.height_m * 1e3:.1f} mm, "
                              f"base radius {result.base_radius_m * 1e3:.1f} mm, "
                              f"{result.n_particles} particles", fontsize=10)
        fig.colorbar(sc, ax=ax, label="sector")
        ax.legend(loc="upper right", fontsize=8)
        fig.tight_layout()
        try:
            out.parent.mkdir(parents=True, exist_ok=True)
            fig.savefig(out, format="png")
        except OSError as err:
            raise DemcalError(f"cannot write plot {out}: {err.strerror or err}") from err
    finally:
        plt.close(fig)
    return out
