"""The steps a calibration stage strings together, each pure given an evaluator.

Every step takes an evaluator (`calibration.evaluator.Evaluator`, or any object with its
`evaluate` / `evaluate_runs`), the factors as `demcal.doe.Factor` (actual ranges) and the response,
and returns a small dataclass of pandas tables a stage writes as CSV. A factor's name is the study's
parameter path (`contacts.stalk-stalk.restitution`); `base` holds parameters the stage fixes at every
point. The statistics are those of `demcal.doe`.

- `measure`   the rows of any design table, with the response (mean, standard error, n over seeds)
- `bracket`   a ladder towards a target, continued and refined until two neighbouring levels
              straddle it (the bond-stiffness stage's first step)
- `screen`    a two-level fractional factorial or Plackett-Burman design and its effects (Lenth's ME)
- `steepest`  the path of steepest ascent (descent) of a first-order fit, other factors at midpoints
- `response_surface`  a CCD or BBD, its quadratic fit, ANOVA with lack of fit against pure error
- `optimise`  the point on the target contour nearest the design centre, or plainly the closest one
- `validate`  live runs at a point (the optimum)
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import pandas as pd

from demcal import doe
from demcal.core.samples import pooled_variance, sample_stats
from demcal.errors import DemcalError


class PointEvaluator(Protocol):
    def evaluate(self, points: Sequence[Mapping[str, float]], conditions: Any = None) -> pd.DataFrame: ...

    def evaluate_runs(self, points: Sequence[Mapping[str, float]], conditions: Any = None) -> pd.DataFrame: ...


def _points(design: pd.DataFrame, names: Sequence[str], base: Mapping[str, float] | None) -> list[dict[str, float]]:
    return [{**(base or {}), **{n: float(row[n]) for n in names}} for _, row in design.iterrows()]


def with_target_errors(table: pd.DataFrame, response: str, target: float | None) -> pd.DataFrame:
    """The table with each row's relative error to the target (`relative_error`, and
    `abs_relative_error_pct` in %) where a target is given and the table has none yet; a copy."""
    if target is None or "relative_error" in table:
        return table
    table = table.copy()
    table["relative_error"] = (table[response] - target) / target
    table["abs_relative_error_pct"] = 100 * table["relative_error"].abs()
    return table


def measure(ev: PointEvaluator, design: pd.DataFrame, factors: Sequence[doe.Factor], response: str,
            target: float | None = None, base: Mapping[str, float] | None = None,
            conditions: Any = None) -> pd.DataFrame:
    """The design table (one row per point, factor columns by name) with `response`, `<response>_se`,
    `n` (the runs that measured `response`: its standard error's count), `run_ids` and, given a
    target, `relative_error` and `abs_relative_error_pct`."""
    names = [f.name for f in factors]
    values = ev.evaluate(_points(design, names, base), conditions)
    out = design.reset_index(drop=True).copy()
    for col in (response, f"{response}_se", "run_ids"):
        out[col] = values[col].to_numpy()
    # Not the point's runs: one that could not measure this response (a flat heap) adds nothing to it.
    out["n"] = values[f"{response}_n"].to_numpy()
    return with_target_errors(out, response, target)


def find_bracket(levels: Sequence[float], errors: Sequence[float]) -> tuple[int, int] | None:
    """Indices (i, i+1) of the first neighbouring levels (sorted) whose signed errors straddle zero."""
    for i in range(len(levels) - 1):
        if errors[i] == 0:
            return i, i + 1
        if errors[i] < 0 <= errors[i + 1] or errors[i] > 0 >= errors[i + 1]:
            return i, i + 1
    return None


@dataclass
class Bracket:
    table: pd.DataFrame               # phase, factor values, response, its se, n, run_ids, errors to the target
    box: list[doe.Factor] | None      # each factor between the two levels that straddle it; None: no bracket
    extensions: int
    refinements: int


def bracket(ev: PointEvaluator, factors: Sequence[doe.Factor], response: str, target: float, levels: int = 6,
            max_extensions: int = 4, overshoot: float = 1.5, refine_ratio: float = 2.5, refine_levels: int = 6,
            max_refinements: int = 3, base: Mapping[str, float] | None = None) -> Bracket:
    """Step every factor from its low to its high together in `levels` equal steps (the paper's Table
    3 ladder of kn = kt) and measure the response. While no two neighbouring levels straddle the
    target, continue the path beyond the end towards it (upwards where the response rises along the
    ladder and lies below the target, or falls and lies above it), every factor times one ratio: the
    one that would reach the target were the response proportional to the factors (or to their
    inverse, where it falls), times `overshoot` (at most `max_extensions` levels). A bracket wider
    than `refine_ratio` (its high over its low) is refined by a ladder of `refine_levels` levels
    across it (at most `max_refinements` times). Factors and target must be positive (a proportional
    path). Values on the path are rounded to 4 significant digits
    beyond the first ladder, so that a resumed stage finds its runs."""
    lead = factors[0].name

    def run(points: pd.DataFrame, phase: str) -> pd.DataFrame:
        out = measure(ev, points, factors, response, target, base=base)
        out.insert(0, "phase", phase)
        return out

    def straddle(rows: pd.DataFrame) -> tuple[pd.Series, pd.Series] | None:
        rows = rows.sort_values(lead, kind="stable")
        found = find_bracket(list(rows[lead]), list(rows["relative_error"]))
        return None if found is None else (rows.iloc[found[0]], rows.iloc[found[1]])

    def four(v: float) -> float:
        return float(f"{v:.4g}")

    table = run(pd.DataFrame({f.name: [float(f"{v:.12g}") for v in np.linspace(f.low, f.high, levels)]
                              for f in factors}), "ladder")
    ends = straddle(table)
    extensions = 0
    while ends is None and extensions < max_extensions:
        rows = table.sort_values(lead, kind="stable")
        below = rows["relative_error"].iloc[-1] < 0  # the target lies above every level run so far
        rising = rows[response].iloc[-1] >= rows[response].iloc[0]
        up = below == rising
        edge = rows.iloc[-1] if up else rows.iloc[0]
        y = float(edge[response])
        ratio = (target / y if rising else y / target) if y > 0 else (10.0 if up else 0.1)
        step = (float(np.clip(ratio * overshoot, 1.5, 1e5)) if up
                else float(np.clip(ratio / overshoot, 1e-5, 1 / 1.5)))
        table = pd.concat([table, run(pd.DataFrame([{f.name: four(edge[f.name] * step) for f in factors}]),
                                      "extension")], ignore_index=True)
        extensions += 1
        ends = straddle(table)
    refinements = 0
    while ends is not None and ends[1][lead] / ends[0][lead] > refine_ratio and refinements < max_refinements:
        lo, hi = ends
        inner = pd.DataFrame({f.name: [four(v) for v in np.linspace(lo[f.name], hi[f.name], refine_levels)[1:-1]]
                              for f in factors})
        table = pd.concat([table, run(inner, f"refine{refinements + 1}")], ignore_index=True)
        refinements += 1
        ends = straddle(table)  # the outer pair still straddles the target: never None here
    keep = ["phase", *(f.name for f in factors), response, f"{response}_se", "n", "relative_error",
            "abs_relative_error_pct", "run_ids"]
    box = None if ends is None else [doe.Factor(f.name, float(ends[0][f.name]), float(ends[1][f.name]))
                                     for f in factors]
    return Bracket(table[keep], box, extensions, refinements)


@dataclass
class Screen:
    design: pd.DataFrame   # the design with the response
    effects: pd.DataFrame  # term, effect, sum_sq, contribution_pct, aliases, [se, t, p], active (|effect| > ME)
    lenth: dict[str, float] = field(default_factory=dict)  # pse, me, sme
    noise: dict[str, float] = field(default_factory=dict)  # sd (pooled seed-to-seed), dof: the pure error


def screen(ev: PointEvaluator, factors: Sequence[doe.Factor], response: str, kind: str = "fractional",
           generators: str | Sequence[str] | None = None, center: int = 0,
           base: Mapping[str, float] | None = None, alpha: float = 0.05) -> Screen:
    """A two-level screening design (`fractional` with generators, `factorial`, or `pb`), its effects
    and Lenth's margin of error; `active` marks effects beyond the ME. With seed replicates the effects
    also carry their standard error, t and p from the pure error (`pure_error`)."""
    design = screen_design(factors, kind, generators, center)
    data = measure(ev, design, factors, response, base=base)
    sd, dof = pure_error(data, response)
    res = doe.effects(data, list(factors), response, max_order=1 if kind == "pb" else None, alpha=alpha,
                      se=None if dof == 0 else sd / np.sqrt(data["n"].to_numpy(dtype=float)), dof=dof or None)
    table = res.table.copy()
    table["active"] = table["effect"].abs() > res.lenth_me if np.isfinite(res.lenth_me) else False
    return Screen(data, table, {"pse": res.lenth_pse, "me": res.lenth_me, "sme": res.lenth_sme},
                  {"sd": sd, "dof": dof})


def screen_design(factors: Sequence[doe.Factor], kind: str = "fractional",
                  generators: str | Sequence[str] | None = None, center: int = 0) -> pd.DataFrame:
    """The two-level design of `screen` (standard order), before anything runs."""
    if kind not in ("fractional", "factorial", "pb"):
        raise DemcalError(f"screening design {kind!r}: use fractional, factorial or pb")
    return doe.make_design(kind, list(factors), generators=generators, center=center)


def pure_error(table: pd.DataFrame, response: str) -> tuple[float, int]:
    """The pooled seed-to-seed standard deviation of `response` over the points of a `measure` table
    (from each point's `<response>_se` and `n`, in the response's unit) and its degrees of freedom,
    the sum of n - 1; (nan, 0) without replicates."""
    n = table["n"].to_numpy(dtype=float)
    se = table[f"{response}_se"].to_numpy(dtype=float)
    var, dof = pooled_variance(n * se**2, np.where(np.isfinite(se), n - 1, 0.0))  # s^2 = n se^2
    return float(np.sqrt(var)), dof


@dataclass
class Steepest:
    path: pd.DataFrame          # step, distance, factor values, predicted, measured response
    coefficients: pd.DataFrame  # of the first-order fit


def steepest(ev: PointEvaluator, data: pd.DataFrame, factors: Sequence[doe.Factor], response: str,
             steps: int = 5, step: float = 1.0, ascent: bool = True, others: Sequence[doe.Factor] = (),
             base: Mapping[str, float] | None = None) -> Steepest:
    """Fit a first-order model to `data` (e.g. a screen's design), follow its steepest path from the
    centre (`steps` steps of `step` coded units) and measure the response along it; the `others`
    (factors not on the path) sit at their midpoints."""
    fit = doe.fit(data, list(factors), response, model="linear")
    path = doe.steepest_path(fit, distances=[i * step for i in range(steps + 1)], ascent=ascent)
    fixed = {**(base or {}), **{f.name: f.center for f in others}}
    measured = measure(ev, path, factors, response, base=fixed)
    return Steepest(measured, fit.coefficients())


@dataclass
class Surface:
    design: pd.DataFrame         # the design with the response (mean over seeds per row)
    fit: doe.FitResult
    coefficients: pd.DataFrame
    anova: pd.DataFrame          # with lack of fit against pure error where points repeat
    runs: pd.DataFrame           # one row per design row x seed: the data of the fit


def response_surface(ev: PointEvaluator, factors: Sequence[doe.Factor], response: str, kind: str = "ccd",
                     alpha: float | str = "rotatable", center: int = 5, target: float | None = None,
                     base: Mapping[str, float] | None = None,
                     check: Any = None) -> Surface:
    """A central composite (`ccd`, axial distance `alpha`) or Box-Behnken (`bbd`) design, the quadratic
    fit of the response on every seed's run (so the seeds' replicates give the pure error that lack of
    fit is tested against) and its ANOVA. `check(design)` may reject a design before anything runs."""
    if kind not in ("ccd", "bbd"):
        raise DemcalError(f"response surface design {kind!r}: use ccd or bbd")
    design = doe.make_design(kind, list(factors), alpha=alpha, center=center)
    if check is not None:
        check(design)
    names = [f.name for f in factors]
    runs = ev.evaluate_runs(_points(design, names, base))
    design = design.reset_index(drop=True)
    data = design.iloc[runs["point"].to_numpy()].reset_index(drop=True)
    data[response] = runs[response].to_numpy(dtype=float)
    data["seed"] = runs["seed"].to_numpy()
    data["run_id"] = runs["run_id"].to_numpy()
    # The design table from the same runs (no second evaluation): mean, se and n over seeds per row, as
    # `sample_stats` gives them (a deterministic deck's identical seeds have se 0, not 1e-17).
    groups = data.groupby(runs["point"].to_numpy(), sort=True)
    stats = np.array([sample_stats(part[response]) for _, part in groups], dtype=float).reshape(-1, 4)
    table = design.copy()
    table[response], table[f"{response}_se"], table["n"] = stats[:, 0], stats[:, 2], stats[:, 3].astype(int)
    table["run_ids"] = groups["run_id"].agg(";".join).to_numpy()
    table = with_target_errors(table, response, target)
    # One engine run is one observation: a deterministic deck renders the replicated centre points as one
    # run (seeds do not enter it), and fitted five times it had weighed the centre five-fold and reported
    # zero pure error on four degrees of freedom it does not have. Seeded replicates are runs of their own.
    fit = doe.fit(data.drop_duplicates("run_id"), list(factors), response, model="quadratic")
    # doe.fit leaves residual degrees of freedom, so the ANOVA always forms (its tests are NaN where
    # a deterministic deck's pure error is zero).
    return Surface(table, fit, fit.coefficients(), fit.anova(), data)


@dataclass
class Optimum:
    solutions: pd.DataFrame     # best first, then more points of the target contour
    point: dict[str, float]     # factor name -> actual value of the best solution
    predicted: float
    reachable: bool
    message: str
    # The standard error of the fitted surface's mean there (nan where the fit leaves no residual
    # freedom). The closest point to an unreachable target is the surface's extreme, chosen where its
    # error happens to favour it: live runs there tend to fall short of the prediction by more than this.
    predicted_se: float = math.nan


def optimise(fit: doe.FitResult, target: float, bounds: Sequence[tuple[float, float]] | None = None,
             radius: float | None = None) -> Optimum:
    """`doe.optimize_to_target`: the point on the target contour nearest the design centre, inside the
    coded `bounds` (default -1..+1) and within `radius` coded units of the centre (None: anywhere in
    them). When the model cannot reach the target there, the message says so and names the closest
    point and the response the model predicts there."""
    sol = doe.optimize_to_target(fit, target, bounds=list(bounds) if bounds is not None else None, radius=radius)
    point = {k: float(v) for k, v in sol.best["factors"].items()}
    predicted = float(sol.best["predicted"])
    predicted_se = float(fit.predict(pd.DataFrame([point]), interval=True)["se_mean"].iloc[0])
    message = sol.message
    if not sol.reachable:
        where = ", ".join(f"{k} = {v:.6g}" for k, v in point.items())
        se = f" +- {predicted_se:.3g} (the surface's standard error)" if predicted_se > 0 else ""
        message = (f"the target {target:g} cannot be reached inside the design region (the model spans "
                   f"[{sol.model_min:.6g}, {sol.model_max:.6g}]); the closest point is {where}, where the "
                   f"model predicts {predicted:.6g}{se}")
    return Optimum(sol.solutions, point, predicted, sol.reachable, message, predicted_se)


@dataclass
class Validation:
    table: pd.DataFrame  # the point, the measured response (mean, se, n), run_ids, errors to the target


def validate(ev: PointEvaluator, point: Mapping[str, float], response: str, target: float | None = None,
             base: Mapping[str, float] | None = None, digits: int = 6) -> Validation:
    """Live runs at a point (every seed of the study); the point is rounded to `digits` significant
    digits, so a resumed stage finds the same runs."""
    rounded = {k: float(f"{v:.{digits}g}") for k, v in point.items()}
    design = pd.DataFrame([rounded])
    factors = [doe.Factor(k) for k in rounded]
    return Validation(measure(ev, design, factors, response, target, base))


__all__ = [
    "Bracket",
    "Optimum",
    "Screen",
    "Steepest",
    "Surface",
    "Validation",
    "bracket",
    "find_bracket",
    "measure",
    "optimise",
    "response_surface",
    "screen",
    "screen_design",
    "steepest",
    "validate",
]
