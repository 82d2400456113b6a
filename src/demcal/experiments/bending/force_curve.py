"""Post-processing of a three-point bending force-deflection curve.

Responses: the force at a given midspan deflection (the paper's 0.5 mm), the slope and R^2 of a
straight-line fit over the linear part, and, when a failure criterion is set, the peak force and its
deflection. Forces in N, deflections in m, slopes in N/m.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from demcal.errors import DemcalError


class CurveError(DemcalError):
    """The curve cannot give the requested response (too short, not loaded, NaN)."""


@dataclass(frozen=True)
class LinearFit:
    slope: float  # N/m
    intercept: float  # N
    r2: float
    n_points: int


def read_curve(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Read the deck's force-deflection CSV: columns time (s), force (N), deflection (m), ...

    Returns (time, deflection, force); rows are in time order. Raises CurveError for an empty or
    non-numeric file.
    """
    path = Path(path)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # an empty file is reported below instead
            data = np.loadtxt(path, delimiter=",", comments="#", skiprows=1, ndmin=2)
    except (OSError, ValueError) as err:
        raise CurveError(f"cannot read force-deflection curve {path.name}: {err}") from err
    if data.shape[0] < 3 or data.shape[1] < 3:
        raise CurveError(f"force-deflection curve {path.name} has {data.shape[0]} rows; need at least 3")
    if not np.all(np.isfinite(data[:, :3])):
        raise CurveError(f"force-deflection curve {path.name} contains NaN or inf")
    return data[:, 0], data[:, 2], data[:, 1]


def force_at(deflection: np.ndarray, force: np.ndarray, target: float) -> float:
    """Force (N) where the deflection first reaches `target` (m), linearly interpolated."""
    deflection = np.asarray(deflection, dtype=float)
    force = np.asarray(force, dtype=float)
    hit = np.flatnonzero(deflection >= target)
    if len(hit) == 0:
        raise CurveError(f"the deflection never reached {target:.4g} m (max {np.max(deflection):.4g} m)")
    i = int(hit[0])
    if i == 0:
        return float(force[0])
    d0, d1 = deflection[i - 1], deflection[i]
    w = 0.0 if d1 == d0 else (target - d0) / (d1 - d0)
    return float(force[i - 1] + w * (force[i] - force[i - 1]))


def linear_fit(deflection: np.ndarray, force: np.ndarray, lo: float, hi: float) -> LinearFit:
    """Least-squares line F = slope * delta + intercept over lo <= delta <= hi (m), up to the first
    time delta reaches hi (later unloading or failure is not part of the linear part)."""
    deflection = np.asarray(deflection, dtype=float)
    force = np.asarray(force, dtype=float)
    hit = np.flatnonzero(deflection >= hi)
    end = int(hit[0]) + 1 if len(hit) else len(deflection)
    sel = np.flatnonzero((deflection[:end] >= lo) & (deflection[:end] <= hi))
    if len(sel) < 3:
        raise CurveError(f"only {len(sel)} points with deflection in [{lo:.3g}, {hi:.3g}] m; need 3")
    x, y = deflection[sel], force[sel]
    A = np.column_stack([x, np.ones_like(x)])
    (slope, intercept), *_ = np.linalg.lstsq(A, y, rcond=None)
    resid = y - (slope * x + intercept)
    ss_tot = float(np.sum((y - y.mean()) ** 2))
    r2 = 1.0 - float(np.sum(resid**2)) / ss_tot if ss_tot > 0 else float("nan")
    return LinearFit(float(slope), float(intercept), r2, len(sel))


@dataclass(frozen=True)
class Peak:
    force: float  # N
    deflection: float  # m
    failed: bool  # the criterion was met after the peak


def peak_force(deflection: np.ndarray, force: np.ndarray, drop_fraction: float) -> Peak:
    """Peak force (N, at its deflection in m), with failure defined as the force falling below
    (1 - drop_fraction) of the running maximum. Without such a drop the largest force is returned
    with failed=False (the stalk did not fail within the test)."""
    if not 0 < drop_fraction < 1:
        raise CurveError(f"failure drop_fraction must be in (0, 1), got {drop_fraction}")
    force = np.asarray(force, dtype=float)
    run_max = np.maximum.accumulate(force)
    dropped = np.flatnonzero(force < (1.0 - drop_fraction) * run_max)
    end = int(dropped[0]) if len(dropped) else len(force)
    i = int(np.argmax(force[:end]))
    return Peak(float(force[i]), float(np.asarray(deflection)[i]), bool(len(dropped)))


def responses(deflection: np.ndarray, force: np.ndarray, target: float = 0.5e-3, linear_lo: float = 0.2,
              failure_drop: float | None = None) -> dict[str, float]:
    """All responses of one curve.

    target: deflection (m) of the force response; the linear part spans linear_lo * target .. target
    (the first part is left out: the contacts settle there while the indenter speed ramps up).
    Returns force_at_deflection (N), slope (N/m), slope_force (slope * target, N: the force at the
    target deflection that the fitted line gives, free of a constant offset), linear_r2, max_deflection
    (m) and, with a failure criterion, peak_force (N), peak_deflection (m), failed (0/1).
    """
    if not target > 0:
        raise CurveError(f"target deflection must be > 0 m, got {target}")
    fit = linear_fit(deflection, force, linear_lo * target, target)
    out = {
        "force_at_deflection": force_at(deflection, force, target),
        "slope": fit.slope,
        "slope_force": fit.slope * target,
        "linear_r2": fit.r2,
        "max_deflection": float(np.max(deflection)),
    }
    if failure_drop is not None:
        pk = peak_force(deflection, force, failure_drop)
        out.update(peak_force=pk.force, peak_deflection=pk.deflection, failed=float(pk.failed))
    for key, val in out.items():
        if not math.isfinite(val):
            raise CurveError(f"response {key} is not finite ({val})")
    return out
