"""Force-deflection plot of a bending run (PNG, matplotlib's Agg backend)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np

from demcal.experiments.bending.force_curve import CurveError, linear_fit
from demcal.files import write_figure


def plot_force_curve(deflection: np.ndarray, force: np.ndarray, target: float, path: str | Path, *,
                     title: str = "", beam_slope: float | None = None, linear_lo: float = 0.2) -> Path:
    """Force (N) against midspan deflection (mm), with the linear fit and the beam-theory line."""
    out = Path(path)
    fig, ax = plt.subplots(figsize=(6.4, 4.2), dpi=120)
    try:
        ax.plot(deflection * 1e3, force, lw=1.2, label="simulation")
        try:
            fit = linear_fit(deflection, force, linear_lo * target, target)
            x = np.array([linear_lo * target, target])
            ax.plot(x * 1e3, fit.slope * x + fit.intercept, "k--", lw=1,
                    label=f"linear fit, R$^2$ = {fit.r2:.4f}")
        except CurveError:
            pass
        if beam_slope is not None:
            x = np.array([0.0, float(np.max(deflection))])
            ax.plot(x * 1e3, beam_slope * x, ":", color="tab:red", lw=1.2, label="beam theory")
        ax.axvline(target * 1e3, color="0.6", lw=0.8)
        ax.set_xlabel("midspan deflection (mm)")
        ax.set_ylabel("indenter force (N)")
        ax.set_title(title, fontsize=9)
        ax.legend(fontsize=8)
        fig.tight_layout()
        write_figure(fig, out)
    finally:
        plt.close(fig)
    return out
