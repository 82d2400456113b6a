"""PNG plots (returned as bytes so the caller decides where and how to write them)."""

from __future__ import annotations

import io
import itertools

import matplotlib

matplotlib.use("Agg")

import numpy as np
from matplotlib.figure import Figure
from scipy import stats

from demcal.doe.effects import EffectsResult
from demcal.doe.models import FitResult


def _png(fig: Figure) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    return buf.getvalue()


def half_normal_plot(result: EffectsResult) -> bytes:
    """Half-normal probability plot of |effects| with Lenth's margin of error."""
    tab = result.table.assign(abs_effect=result.table["effect"].abs()).sort_values("abs_effect")
    m = len(tab)
    q = stats.norm.ppf(0.5 + 0.5 * (np.arange(1, m + 1) - 0.5) / m)
    fig = Figure(figsize=(6, 4.5))
    ax = fig.add_subplot()
    ax.scatter(tab["abs_effect"], q)
    for x, yq, name in zip(tab["abs_effect"], q, tab["term"], strict=True):
        if np.isfinite(result.lenth_me) and x > result.lenth_me:
            ax.annotate(name, (x, yq), textcoords="offset points", xytext=(4, -3), fontsize=8)
    if np.isfinite(result.lenth_me):
        ax.axvline(result.lenth_me, ls="--", color="gray", label=f"Lenth ME = {result.lenth_me:.3g}")
        ax.legend(loc="lower right")
    ax.set_xlabel("|effect|")
    ax.set_ylabel("half-normal quantile")
    ax.set_title("Half-normal plot of effects")
    return _png(fig)


def diagnostics_plot(fit: FitResult) -> bytes:
    """Predicted vs observed and normal probability plot of the residuals."""
    fitted = np.asarray(fit.ols.fittedvalues)
    resid = np.asarray(fit.ols.resid)
    fig = Figure(figsize=(10, 4.5))
    ax1, ax2 = fig.subplots(1, 2)
    ax1.scatter(fit.y, fitted)
    lo, hi = min(fit.y.min(), fitted.min()), max(fit.y.max(), fitted.max())
    ax1.plot([lo, hi], [lo, hi], color="gray", lw=1)
    ax1.set_xlabel(f"observed {fit.response}")
    ax1.set_ylabel("predicted")
    ax1.set_title("Predicted vs observed")
    order = np.argsort(resid)
    q = stats.norm.ppf((np.arange(1, len(resid) + 1) - 0.5) / len(resid))
    ax2.scatter(resid[order], q)
    ax2.set_xlabel("residual")
    ax2.set_ylabel("normal quantile")
    ax2.set_title("Normal plot of residuals")
    fig.tight_layout()
    return _png(fig)


def contour_plots(fit: FitResult, target: float | None = None, at: np.ndarray | None = None,
                  mark: np.ndarray | None = None, points: np.ndarray | None = None,
                  extent: float = 1.0) -> dict[str, bytes]:
    """One contour plot per factor pair, actual units on the axes, over +-`extent` coded units.

    The other factors are held at `at` (coded; default the centre). `mark` (coded) is drawn as a star
    (an optimum), `points` (coded, one row per point) as dots (the design); the `target` contour in red.
    """
    out: dict[str, bytes] = {}
    k = len(fit.factors)
    held = np.zeros(k) if at is None else np.asarray(at, dtype=float)
    for i, j in itertools.combinations(range(k), 2):
        g = np.linspace(-extent, extent, 41)
        gi, gj = np.meshgrid(g, g)
        pts = np.tile(held, (gi.size, 1))
        pts[:, i], pts[:, j] = gi.ravel(), gj.ravel()
        z = fit.predict_coded(pts).reshape(gi.shape)
        fi, fj = fit.factors[i], fit.factors[j]
        fig = Figure(figsize=(5.5, 4.5))
        ax = fig.add_subplot()
        cs = ax.contourf(fi.to_actual(gi), fj.to_actual(gj), z, levels=15, cmap="viridis")
        fig.colorbar(cs, ax=ax, label=fit.response)
        if target is not None and z.min() <= target <= z.max():
            ax.contour(fi.to_actual(gi), fj.to_actual(gj), z, levels=[target], colors="red")
        # Markers on the box's edge stay whole (clip_on) and above the filled contours (zorder).
        if points is not None:
            ax.scatter(fi.to_actual(points[:, i]), fj.to_actual(points[:, j]), s=14, c="white",
                       edgecolors="black", linewidths=0.6, label="design points", clip_on=False, zorder=3)
        if mark is not None:
            ax.scatter([fi.to_actual(mark[i])], [fj.to_actual(mark[j])], marker="*", s=180, c="red",
                       edgecolors="black", linewidths=0.6, label="optimum", clip_on=False, zorder=4)
        if points is not None or mark is not None:  # below the axes, where it hides no point
            ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=2, fontsize=7, frameon=False)
        ax.set_xlabel(fi.name)
        ax.set_ylabel(fj.name)
        others = [f.name for f in fit.factors if f not in (fi, fj)]
        where = "the centre" if at is None else "the optimum"
        ax.set_title(f"{fit.response} ({', '.join(others)} at {where})" if others else fit.response, fontsize=9)
        fig.tight_layout()
        out[f"contour_{fi.name}_{fj.name}.png"] = _png(fig)
    return out
