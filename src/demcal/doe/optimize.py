"""Optimisation on fitted surfaces: reaching a target response inside the factor box, desirability
for several responses, and paths of steepest ascent/descent."""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import numpy as np
import pandas as pd
from scipy import optimize as sopt

from demcal.doe.designs import coded_name
from demcal.doe.models import FitResult
from demcal.errors import DemcalError


def _box(fit: FitResult, bounds: list[tuple[float, float]] | None) -> np.ndarray:
    k = len(fit.factors)
    if bounds is None:
        return np.array([(-1.0, 1.0)] * k)
    b = np.asarray(bounds, dtype=float)
    if b.shape != (k, 2) or np.any(b[:, 0] >= b[:, 1]):
        raise DemcalError("bounds must give one (low, high) pair in coded units per factor, low < high")
    return b


def _ball(radius: float | None) -> list[dict]:
    """SLSQP's constraint of the ball |x| <= radius about the design centre (coded units); none for None."""
    if radius is None:
        return []
    if not radius > 0:
        raise DemcalError(f"radius must be > 0 coded units (got {radius!r})")
    return [{"type": "ineq", "fun": lambda x: radius**2 - float(x @ x), "jac": lambda x: -2 * x}]


def _inside(x: np.ndarray, box: np.ndarray, radius: float | None) -> np.ndarray:
    """Points (rows) moved into the box and, given a radius, onto the ball where they lie beyond it."""
    x = np.clip(x, box[:, 0], box[:, 1])
    if radius is not None:
        norm = np.linalg.norm(x, axis=-1, keepdims=True)
        x = np.where(norm > radius, x * radius / np.maximum(norm, 1e-300), x)
    return x


def _starts(box: np.ndarray, n_random: int, rng: np.random.Generator, radius: float | None = None) -> np.ndarray:
    k = box.shape[0]
    levels = [np.array([lo, (lo + hi) / 2, hi]) for lo, hi in box]
    grid = np.array(list(itertools.product(*levels))) if 3**k <= 729 else np.empty((0, k))
    rand = box[:, 0] + rng.random((n_random, k)) * (box[:, 1] - box[:, 0])
    return _inside(np.vstack([grid, rand]), box, radius)


def response_range(fit: FitResult, bounds: list[tuple[float, float]] | None = None,
                   seed: int = 0, radius: float | None = None) -> dict:
    """Smallest and largest prediction of ``fit`` inside the coded box (and, given a ``radius``, the
    ball of that radius about the centre), with their locations."""
    box = _box(fit, bounds)
    rng = np.random.default_rng(seed)
    starts = _starts(box, 20, rng, radius)
    cons = _ball(radius)
    out = {}
    for sense, sgn in (("min", 1.0), ("max", -1.0)):
        vals = sgn * fit.predict_coded(starts)
        best_x, best_v = None, np.inf
        for x0 in starts[np.argsort(vals)[:8]]:
            r = sopt.minimize(lambda x, s=sgn: s * fit.predict_coded(x[None, :])[0], x0,
                              jac=lambda x, s=sgn: s * fit.gradient_coded(x), bounds=box, constraints=cons,
                              method="SLSQP" if cons else "L-BFGS-B")
            x = _inside(r.x, box, radius)
            v = sgn * float(fit.predict_coded(x[None, :])[0])
            if v < best_v:
                best_x, best_v = x, v
        out[sense] = (sgn * best_v, best_x)
    return out


@dataclass
class TargetResult:
    """Result of :func:`optimize_to_target`.

    ``best`` is the point on the target contour closest to the design centre (coded distance), or,
    when the target cannot be reached inside the box, the box point whose prediction is nearest to the
    target. ``solutions`` spreads further points over the target contour.
    """

    target: float
    reachable: bool
    best: dict
    solutions: pd.DataFrame
    model_min: float
    model_max: float
    message: str
    extra: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        """JSON-ready form (for summary.json)."""
        return {"target": self.target, "reachable": self.reachable, "message": self.message,
                "model_range_in_box": [self.model_min, self.model_max], **self.best}


def _point(fit: FitResult, x: np.ndarray) -> dict:
    pred = float(fit.predict_coded(x[None, :])[0])
    return {"factors": {f.name: float(f.to_actual(v)) for f, v in zip(fit.factors, x, strict=True)},
            "coded": {f.name: float(v) for f, v in zip(fit.factors, x, strict=True)},
            "predicted": pred, "distance_from_center": float(np.linalg.norm(x))}


def _row(p: dict, cols: list[str], fit: FitResult) -> dict:
    coded = {c: p["coded"][f.name] for c, f in zip(cols, fit.factors, strict=True)}
    return {**p["factors"], **coded, "predicted": p["predicted"],
            "distance_from_center": p["distance_from_center"]}


def _project(fit: FitResult, target: float, anchor: np.ndarray, x0: np.ndarray, box: np.ndarray,
             tol: float, radius: float | None = None) -> np.ndarray | None:
    cons = {"type": "eq", "fun": lambda x: fit.predict_coded(x[None, :])[0] - target,
            "jac": lambda x: fit.gradient_coded(x)}
    r = sopt.minimize(lambda x: float(((x - anchor) ** 2).sum()), x0, jac=lambda x: 2 * (x - anchor),
                      constraints=[cons, *_ball(radius)], bounds=box, method="SLSQP",
                      options={"maxiter": 200, "ftol": 1e-12})
    x = _inside(r.x, box, radius)
    if abs(fit.predict_coded(x[None, :])[0] - target) <= tol:
        return x
    return None


def optimize_to_target(fit: FitResult, target: float, bounds: list[tuple[float, float]] | None = None,
                       n_solutions: int = 10, seed: int = 0, tol: float | None = None,
                       radius: float | None = None) -> TargetResult:
    """Factor settings (inside the coded box, default -1..+1 = low..high, and given a ``radius`` inside
    the ball of that radius about the design centre, where a design's points lie) whose predicted
    response equals ``target``.

    The target is usually met on a whole surface; the reported ``best`` solution is the one closest
    to the design centre, and ``solutions`` holds up to ``n_solutions`` well-spread points of the
    contour (``best`` first). When the target lies outside the range the model reaches in the box,
    ``reachable`` is False and ``best`` is the box point that comes nearest.
    """
    if not np.isfinite(target):
        raise DemcalError("target must be a finite number")
    box = _box(fit, bounds)
    rng = np.random.default_rng(seed)
    rr = response_range(fit, bounds, seed, radius)
    lo, x_lo = rr["min"]
    hi, x_hi = rr["max"]
    scale = max(abs(hi - lo), abs(target), 1.0)
    tol = 1e-7 * scale if tol is None else tol
    cols = [coded_name(f.name) for f in fit.factors]
    if target < lo - tol or target > hi + tol:
        x = x_lo if target < lo else x_hi
        best = _point(fit, x)
        sol = pd.DataFrame([_row(best, cols, fit)])
        where = "factor box" if radius is None else f"factor box within {radius:.4g} coded units of the centre"
        msg = (f"target {target:g} is outside what the model reaches in the {where} "
               f"[{lo:.6g}, {hi:.6g}]; reporting the point there nearest to it")
        return TargetResult(target, False, best, sol, lo, hi, msg)
    starts = _starts(box, 40, rng, radius)
    found: list[np.ndarray] = []
    centre = np.zeros(len(fit.factors))
    best_x, best_d = None, np.inf
    for x0 in starts[np.argsort(np.abs(fit.predict_coded(starts) - target))[:12]]:
        x = _project(fit, target, centre, x0, box, tol * 10, radius)
        if x is not None and np.linalg.norm(x) < best_d:
            best_x, best_d = x, float(np.linalg.norm(x))
    if best_x is None:  # fall back: the segment between the min and max points crosses the target
        t = sopt.brentq(lambda s: fit.predict_coded(((1 - s) * x_lo + s * x_hi)[None, :])[0] - target, 0, 1)
        best_x = (1 - t) * x_lo + t * x_hi
    found.append(best_x)
    anchors = _inside(box[:, 0] + rng.random((2 * n_solutions + 10, len(box))) * (box[:, 1] - box[:, 0]),
                      box, radius)
    for a in anchors:
        x = _project(fit, target, a, a, box, tol * 10, radius)
        if x is not None:
            found.append(x)
    pts = np.array(found)
    chosen = [0]
    while len(chosen) < min(n_solutions, len(pts)):
        d = np.min(np.linalg.norm(pts[:, None, :] - pts[chosen][None, :, :], axis=2), axis=1)
        nxt = int(np.argmax(d))
        if d[nxt] < 1e-6:
            break
        chosen.append(nxt)
    rows = []
    for i in chosen:
        rows.append(_row(_point(fit, pts[i]), cols, fit))
    best = _point(fit, best_x)
    msg = (f"target {target:g} is reached inside the box (model range [{lo:.6g}, {hi:.6g}]); "
           f"the solution closest to the design centre is reported, {len(rows) - 1} more on the contour")
    return TargetResult(target, True, best, pd.DataFrame(rows), lo, hi, msg)


# ---------------------------------------------------------------------------------------------
# Desirability

@dataclass
class DesirabilityGoal:
    """Derringer-Suich goal for one response: ``kind`` is maximize, minimize, target or range;
    ``low``/``high`` bound the acceptable region; ``target`` is used by kind=target."""

    fit: FitResult
    kind: str
    low: float
    high: float
    target: float | None = None
    weight: float = 1.0
    importance: float = 1.0

    def __post_init__(self) -> None:
        if self.kind not in ("maximize", "minimize", "target", "range"):
            raise DemcalError(f"desirability goal {self.kind!r} must be maximize, minimize, target or range")
        if self.low >= self.high:
            raise DemcalError(f"desirability for {self.fit.response}: low must be smaller than high")
        if self.kind == "target" and (self.target is None or not self.low <= self.target <= self.high):
            raise DemcalError(f"desirability for {self.fit.response}: target must lie in [low, high]")

    def d(self, y: np.ndarray) -> np.ndarray:
        """Individual desirability (0..1) of predictions ``y``."""
        y = np.asarray(y, dtype=float)
        lo, hi, w = self.low, self.high, self.weight
        if self.kind == "maximize":
            return np.clip((y - lo) / (hi - lo), 0, 1) ** w
        if self.kind == "minimize":
            return np.clip((hi - y) / (hi - lo), 0, 1) ** w
        if self.kind == "range":
            return ((y >= lo) & (y <= hi)).astype(float)
        t = float(self.target)  # type: ignore[arg-type]
        up = np.clip((y - lo) / (t - lo), 0, 1) ** w if t > lo else (y >= lo).astype(float)
        down = np.clip((hi - y) / (hi - t), 0, 1) ** w if hi > t else (y <= hi).astype(float)
        return np.where(y <= t, up, down)


def overall_desirability(goals: list[DesirabilityGoal], coded: np.ndarray) -> np.ndarray:
    """Weighted geometric mean of the individual desirabilities at coded points."""
    coded = np.atleast_2d(coded)
    total = sum(g.importance for g in goals)
    logd = np.zeros(len(coded))
    zero = np.zeros(len(coded), dtype=bool)
    for g in goals:
        d = g.d(g.fit.predict_coded(coded))
        zero |= d <= 0
        logd += g.importance * np.log(np.maximum(d, 1e-300))
    out = np.exp(logd / total)
    out[zero] = 0.0
    return out


def desirability_optimize(goals: list[DesirabilityGoal], bounds: list[tuple[float, float]] | None = None,
                          seed: int = 0) -> dict:
    """Maximise the overall desirability over the coded box (all fits must share their factors)."""
    if not goals:
        raise DemcalError("desirability needs at least one goal")
    names = goals[0].fit.names
    if any(g.fit.names != names for g in goals):
        raise DemcalError("all responses in a desirability search must use the same factors")
    box = _box(goals[0].fit, bounds)
    r = sopt.differential_evolution(lambda x: -overall_desirability(goals, x[None, :])[0], box, seed=seed,
                                    tol=1e-8, polish=False, maxiter=150, popsize=10)
    x = r.x
    fit0 = goals[0].fit
    return {"desirability": float(overall_desirability(goals, x[None, :])[0]),
            "factors": {f.name: float(f.to_actual(v)) for f, v in zip(fit0.factors, x, strict=True)},
            "coded": {n: float(v) for n, v in zip(names, x, strict=True)},
            "predicted": {g.fit.response: float(g.fit.predict_coded(x[None, :])[0]) for g in goals},
            "individual": {g.fit.response: float(g.d(g.fit.predict_coded(x[None, :]))[0]) for g in goals}}


# ---------------------------------------------------------------------------------------------
# Steepest ascent / descent

def steepest_path(fit: FitResult, distances: list[float] | None = None, base: str | None = None,
                  base_step: float | None = None, steps: int = 5, ascent: bool = True) -> pd.DataFrame:
    """Path of steepest ascent (or descent) from the design centre of a first-order fit.

    The direction is the gradient at the centre, i.e. the linear coded coefficients b. Either give
    ``distances`` (coded Euclidean distances from the centre), or ``base`` and ``base_step``: the base
    factor moves by ``base_step`` actual units per step and every other factor j moves by
    (b_j / b_base) times the base's coded step (Montgomery's procedure), for ``steps`` steps.
    Rows: ``step, distance``, actual and ``_coded`` columns, ``predicted``.
    """
    b = fit.gradient_coded(np.zeros(len(fit.factors)))
    if not np.any(b):
        raise DemcalError(f"the first-order fit of {fit.response!r} has no slope: no steepest path")
    u = b / np.linalg.norm(b) * (1 if ascent else -1)
    if distances is not None and base is not None:
        raise DemcalError("give either distances or a base factor step, not both")
    if base is not None:
        if base not in fit.names:
            raise DemcalError(f"base factor {base!r} is not one of {', '.join(fit.names)}")
        if base_step is None or base_step == 0 or not np.isfinite(base_step):
            raise DemcalError("a base factor needs a non-zero step")
        if base_step < 0:
            # A sign here had been dropped without a word: the path's direction is the slope's.
            raise DemcalError(f"the base factor's step is a size, > 0 (got {base_step:g}): the path climbs the "
                              "slope, or descends it with descent (--descent)")
        if steps < 1:
            raise DemcalError("steps must be >= 1")
        j = fit.names.index(base)
        if u[j] == 0:
            raise DemcalError(f"base factor {base!r} has no slope on the path; pick another")
        dj = abs(base_step) / fit.factors[j].half_range * np.sign(u[j])
        delta = u / u[j] * dj
        coded = np.array([i * delta for i in range(steps + 1)])
    else:
        if distances is None:
            distances = [float(i) for i in range(steps + 1)]
        d = np.asarray(distances, dtype=float)
        if not np.all(np.isfinite(d)):
            raise DemcalError("distances must be finite numbers")
        coded = d[:, None] * u[None, :]
    out = pd.DataFrame({"step": np.arange(len(coded)), "distance": np.linalg.norm(coded, axis=1)})
    for j, f in enumerate(fit.factors):
        out[f.name] = f.to_actual(coded[:, j])
    for j, f in enumerate(fit.factors):
        out[coded_name(f.name)] = coded[:, j]
    out["predicted"] = fit.predict_coded(coded)
    return out
