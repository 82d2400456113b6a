"""The diagnosis's figures (PNG, written where the diagnosis folder asks): measured vs simulated and
the residuals per condition (`residuals.png`, and `demcal diagnose`'s comparison plot), the power of
the tests against each candidate's size (`power.png`) and the model ladder (`ladder.png`)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from demcal.diagnosis import power
from demcal.files import write_figure


def plot_residuals(before: pd.DataFrame, after: pd.DataFrame | None, name: str, best: str | None,
                   conditions: Sequence[str], path: Path) -> None:
    """Measured vs simulated (calibrated) against the first varied condition, per response: the
    current model and, beside it, the best candidate; below, the z-scores of the current model."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    responses = sorted(before["response"].unique())
    cond = next((c for c in conditions if before[c].nunique() > 1), conditions[0] if conditions else None)
    # One condition axis for every response, so that a response measured at fewer levels is drawn
    # where its levels lie in the series, and the side-by-side offsets are alike in every panel.
    fig, axes = plt.subplots(2, len(responses), figsize=(5.5 * len(responses), 7), squeeze=False, sharex=True)
    every = before[cond].to_numpy(dtype=float) if cond else np.zeros(1)
    span = float(every.max() - every.min()) or (abs(float(every.max())) or 1.0)
    axes[0][0].set_xlim(every.min() - 0.1 * span, every.max() + 0.1 * span)
    for i, response in enumerate(responses):
        top, bottom = axes[0][i], axes[1][i]
        part = before[before["response"] == response]
        x = part[cond].to_numpy(dtype=float) if cond else np.zeros(len(part))
        top.errorbar(x, part["meas_mean"], yerr=part["meas_se"], fmt="s", color="k", capsize=4,
                     label="measured (mean ± se)")
        top.errorbar(x - 0.015 * span, part["sim_mean"], yerr=part["sim_se"], fmt="o", color="tab:blue", capsize=3,
                     label=f"simulated, {name} (calibrated)")
        if after is not None:
            other = after[after["response"] == response]
            top.errorbar(other[cond].to_numpy(dtype=float) + 0.015 * span if cond else np.zeros(len(other)),
                         other["sim_mean"], yerr=other["sim_se"], fmt="^", color="tab:green", capsize=3,
                         label=f"simulated, + {best} (calibrated)")
        top.set_ylabel(response)
        top.set_title(f"{response}: measured and simulated")
        top.legend(fontsize=7)
        bottom.axhspan(-2, 2, color="0.9", zorder=0, label="|z| < 2")
        bottom.axhline(0, color="0.5", lw=1)
        # The normal score the tests judge (a Student t of few seeds and replicates mapped to the normal),
        # so that the |z| < 2 band means what it says.
        z = "z_normal" if "z_normal" in part else "z_score"
        bottom.plot(x, part[z], "o", color="tab:blue", label=name)
        if after is not None:
            bottom.plot(other[cond].to_numpy(dtype=float) if cond else np.zeros(len(other)), other[z], "^",
                        color="tab:green", label=f"+ {best}")
        bottom.set_xlabel(cond or "condition")
        bottom.set_ylabel("z (normal score of (sim - meas) / noise)" if z == "z_normal" else "z = (sim - meas) / noise")
        bottom.legend(fontsize=7)
    fig.tight_layout()
    write_figure(fig, path, dpi=110)
    plt.close(fig)


def plot_power(detect: pd.DataFrame, path: Path, units: Mapping[str, str] | None = None) -> None:
    """The probability that the diagnosis finds each candidate against the value of its parameter
    (`search.detection`), one panel per candidate, the threshold level and the absent value marked (where
    the probability is the tests' false-alarm rate, at most their alpha); green, the estimate with more
    measurements per condition. `units`: each parameter path's SI unit, for its axis."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    factor = power.replicates_factor(detect)
    more, detect = detect[factor > 1], detect[factor == 1]
    groups = list(detect.groupby(["effect", "parameter"], sort=False))
    fig, axes = plt.subplots(1, max(1, len(groups)), figsize=(4.2 * max(1, len(groups)), 3.6), squeeze=False)
    for ax, ((name, parameter), part) in zip(axes[0], groups, strict=False):
        if parameter:
            off = float(part["absent_at"].iloc[0])
            label = "95% lower bound to estimate"
            for x, est, low in _sides_from(part, off, ("power", "power_at_least")):
                ax.fill_between(x, low, est, color="tab:blue", alpha=0.2, lw=0, label=label)
                ax.plot(x, est, "o-", color="tab:blue", ms=3)
                label = None
            for (k, extra), dash in zip(more[(more["effect"] == name) & (more["parameter"] == parameter)]
                                        .groupby("replicates_factor"), ("--", "-."), strict=False):
                lbl = f"{k:g} x the measurements (estimate)"
                for x, est in _sides_from(extra, off, ("power",)):
                    ax.plot(x, est, dash, color="tab:green", lw=1.2, label=lbl)
                    lbl = None
            ax.axvline(off, color="0.5", ls=":", label="absent")
            unit = (units or {}).get(parameter, "")
            ax.set_xlabel(f"{parameter} ({unit})" if unit and unit != "-" else parameter)
            # A few ticks, small values with a common power of ten: 0.0018 to 0.0024 m would run together. Plain
            # text, not mathtext, whose STIX fonts a font cache built by another matplotlib may lack.
            ax.xaxis.set_major_locator(MaxNLocator(5))
            ax.ticklabel_format(axis="x", style="sci", scilimits=(-2, 4), useMathText=False)
        else:
            ax.bar([0], part["power"], color="tab:blue", alpha=0.3, label="estimate")
            ax.bar([0], part["power_at_least"], color="tab:blue", label="95% lower bound")
            ax.set_xticks([0], ["switched on"])
        ax.axhline(power.LEVEL, color="tab:red", ls="--", lw=1, label=f"{power.LEVEL:.0%}")
        ax.set_ylim(0, 1.02)
        ax.set_title(name)
        ax.set_ylabel("probability its misfit is seen")
        ax.legend(fontsize=7)
    fig.tight_layout()
    write_figure(fig, path, dpi=110)
    plt.close(fig)


def plot_ladder(ladder: pd.DataFrame, before: pd.DataFrame | None, after: pd.DataFrame | None,
                conditions: Sequence[str], path: Path) -> None:
    """Left: chi2/dof and held-out RMSE (z units) rung by rung against the noise level (1) and the
    1.3 band; right: measured vs simulated per condition, first and last rung."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    responses = sorted(before["response"].unique()) if before is not None else []
    fig, axes = plt.subplots(1, 1 + len(responses), figsize=(5.0 * (1 + len(responses)), 4.2), squeeze=False)
    ax = axes[0][0]
    x = np.arange(len(ladder))
    ax.axhspan(0, 1.0, color="0.92", zorder=0, label="noise level")
    ax.axhline(1.3, color="0.6", ls="--", lw=1, label="1.3 x noise")
    ax.plot(x, ladder["held_out_rmse_z"], "o-", color="tab:red", label="held-out RMSE / noise")
    ax.plot(x, np.sqrt(ladder["chi2_per_dof"].astype(float)), "s--", color="tab:blue", label="sqrt(chi2 / dof)")
    if "confirmed_chi2" in ladder and ladder["confirmed_chi2"].notna().any():
        conf = np.sqrt(ladder["confirmed_chi2"].astype(float) / ladder["confirmed_dof"].astype(float))
        ax.plot(x, conf, "D", color="k", mfc="none", label="confirmed by live runs")
    ax.set_xticks(x)
    ax.set_xticklabels([m.replace(".", "\n+ ") for m in ladder["model"]], fontsize=8)
    ax.set_ylabel("error in noise units")
    ax.set_title("model ladder: the error rung by rung")
    ax.legend(fontsize=7)
    cond = next((c for c in conditions if before is not None and before[c].nunique() > 1), None)
    for i, response in enumerate(responses):
        ax = axes[0][1 + i]
        for table, colour, name, dx in ((before, "tab:blue", ladder["model"].iloc[0], -0.01),
                                        (after, "tab:green", ladder["model"].iloc[-1], 0.01)):
            if table is None:
                continue
            part = table[table["response"] == response]
            xs = part[cond].to_numpy(dtype=float) if cond else np.zeros(len(part))
            span = (xs.max() - xs.min()) or 1.0
            ax.errorbar(xs + dx * span, part["sim_mean"], yerr=part["sim_se"], fmt="o", color=colour, capsize=3,
                        label=f"simulated, {name}")
        part = before[before["response"] == response]
        xs = part[cond].to_numpy(dtype=float) if cond else np.zeros(len(part))
        ax.errorbar(xs, part["meas_mean"], yerr=part["meas_se"], fmt="s", color="k", capsize=4,
                    label="measured (mean ± se)")
        if cond:  # ticks at the measured levels only: matplotlib's own ran together on small metric spans
            levels = sorted(set(xs))
            ax.set_xticks(levels, [f"{v:g}" for v in levels], fontsize=8)
        else:  # one measured condition: no axis to read, only the two rungs beside the measurement
            ax.set_xticks([])
            ax.set_xlim(-0.05, 0.05)
        ax.set_xlabel(cond or "the one measured condition")
        ax.set_ylabel(response)
        ax.set_title(f"{response}: first and last rung")
        ax.legend(fontsize=7)
    fig.tight_layout()
    write_figure(fig, path, dpi=110)
    plt.close(fig)


def plot_comparison(comparison: pd.DataFrame, conditions: Sequence[str], path: Path) -> None:
    """Measured and simulated means with their standard errors per response, against the first measured
    condition, and below them the z-scores: the plot of `demcal diagnose` on a study without a
    [diagnosis] section."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    responses = list(dict.fromkeys(comparison["response"]))
    x_name = next((c for c in conditions if comparison[c].nunique() > 1), None)
    fig, axes = plt.subplots(2, len(responses), figsize=(5.5 * len(responses), 7), squeeze=False)
    for i, response in enumerate(responses):
        part = comparison[comparison["response"] == response]
        x = part[x_name].to_numpy(dtype=float) if x_name else np.arange(len(part), dtype=float)
        top, bottom = axes[0][i], axes[1][i]
        # Where a measurement has no scatter of its own, its se is the seeds' lent to it (`noise_lent`).
        lent = bool(part["noise_lent"].astype(bool).any()) if "noise_lent" in part else False
        top.errorbar(x, part["meas_mean"], yerr=part["meas_se"].fillna(0), fmt="s", color="k", capsize=4,
                     label="measured (mean ± se" + (", the runs' seed scatter lent)" if lent else " over replicates)"))
        top.errorbar(x, part["sim_mean"], yerr=part["sim_se"].fillna(0), fmt="o", color="tab:blue", capsize=4,
                     label="simulated (mean ± se over seeds)")
        top.set_ylabel(response)
        top.legend(fontsize=8)
        top.set_title(f"{response}: measured and simulated")
        bottom.axhline(0.0, color="0.5", lw=1)
        bottom.plot(x, part["z_score"], "o", color="tab:red")
        bottom.axhspan(-2, 2, color="0.9", zorder=0, label="|z| < 2")
        bottom.set_ylabel("z = (sim - meas) / se")
        bottom.set_xlabel(x_name or ("the one measured condition" if len(part) == 1 else "measured condition"))
        bottom.legend(fontsize=8)
        if not x_name:
            for ax in (top, bottom):
                ax.set_xticks(x if len(part) > 1 else [])
    fig.tight_layout()
    write_figure(fig, path, dpi=110)
    plt.close(fig)


def _sides_from(part: pd.DataFrame, off: float, columns: Sequence[str]) -> list[tuple[np.ndarray, ...]]:
    """Per side of the absent value `off` holding rows of `part`: the values from `off` outwards and each
    of `columns` along them. Not drawn from a point at `off` itself: the tests' false-alarm rate there is
    at most alpha but below it (they share alpha), and a curve started at alpha fell as the effect grew."""
    out = []
    for side in (part[part["value"] < off], part[part["value"] > off]):
        if len(side):
            x = side["value"].to_numpy(dtype=float)
            order = np.argsort(np.abs(x - off))
            out.append((x[order], *(side[c].to_numpy(dtype=float)[order] for c in columns)))
    return out
