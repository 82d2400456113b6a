"""Effects of two-level designs: effect estimates, sums of squares, percent contribution, alias
classes, Lenth's pseudo standard error for unreplicated designs, and for replicated ones each
effect's standard error from the pure error."""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
import pandas as pd
from scipy import stats

from demcal.doe.factors import Factor, check_unique
from demcal.doe.table import row_name, validate_table
from demcal.errors import DemcalError


@dataclass
class EffectsResult:
    """Effect table plus Lenth statistics; ``table`` has columns ``term, effect, sum_sq,
    contribution_pct, aliases`` and, given the rows' standard errors, ``se, t, p``."""

    table: pd.DataFrame
    lenth_pse: float
    lenth_me: float
    lenth_sme: float
    n_runs: int
    n_center: int
    total_ss: float
    note: str = ""  # what was left out, and why

    def summary(self) -> dict:
        """JSON-ready summary."""
        def clean(v: float) -> float | None:
            return float(v) if np.isfinite(v) else None
        return {"lenth_pse": clean(self.lenth_pse), "lenth_me": clean(self.lenth_me),
                "lenth_sme": clean(self.lenth_sme), "n_runs": self.n_runs, "n_center": self.n_center,
                "total_ss": clean(self.total_ss), "n_effects": len(self.table), "note": self.note}


#: Effects this small against the largest are rounding (a noise-free deck's inert factors give 1e-16).
ROUNDING = 1e-9


def lenth(effects_: np.ndarray | list[float], alpha: float = 0.05) -> tuple[float, float, float]:
    """Lenth's (1989) pseudo standard error, margin of error and simultaneous margin of error.

    s0 = 1.5 median|c|; PSE = 1.5 median{|c| : |c| < 2.5 s0}; ME = t(1-alpha/2, m/3) PSE;
    SME = t(gamma, m/3) PSE with gamma = (1 + (1-alpha)^(1/m)) / 2. With more than half the effects
    0 to rounding (a deck without random elements) the PSE is that rounding, ROUNDING times the
    largest effect: every effect above it stands beyond the (absent) noise, one of 1e-16 does not.
    """
    c = np.abs(np.asarray(effects_, dtype=float))
    m = c.size
    if m < 2:
        return float("nan"), float("nan"), float("nan")
    s0 = 1.5 * np.median(c)
    trimmed = c[c < 2.5 * s0]
    pse = 1.5 * float(np.median(trimmed)) if trimmed.size else 0.0  # empty only when s0 = 0
    pse = max(pse, ROUNDING * float(c.max()))
    d = m / 3.0
    me = float(stats.t.ppf(1 - alpha / 2, d)) * pse
    gamma = (1 + (1 - alpha) ** (1 / m)) / 2
    sme = float(stats.t.ppf(gamma, d)) * pse
    return pse, me, sme


def _word(idx: tuple[int, ...], names: list[str]) -> str:
    return ":".join(names[i] for i in idx)


def effects(data: pd.DataFrame, factors: list[Factor], response: str, max_order: int | None = None,
            alpha: float = 0.05, se: np.ndarray | None = None, dof: float | None = None) -> EffectsResult:
    """Effects of a two-level (full or regular fractional) factorial.

    Factor values must code to -1/+1; rows with every factor at 0 are centre points and are left out
    of the effect estimates (they still count in ``n_center``). Every interaction word up to
    ``max_order`` (default: all) is formed; words with identical or sign-reversed columns are
    aliases and share one row, named by the first word in standard order. By default a design with more
    distinct columns than its runs less one (interactions partly aliased, as in a Plackett-Burman
    design or a factorial short of a run) gives its main effects only, and says so in ``note``. ``contribution_pct`` is
    each sum of squares as a percentage of the corrected total sum of squares of the factorial runs.

    ``se`` gives each row's standard error (a row that is the mean of replicate runs: the pure error
    over the square root of its count, in the response's unit): each effect, a difference of two means
    of rows, then has its standard error ``se``, ``t`` = effect / se and the two-sided ``p`` of a t
    distribution with ``dof`` degrees of freedom (the pure error's; None: the normal distribution).
    Lenth's statistics stay beside them; they need no replicates.
    """
    check_unique(factors)
    clean = validate_table(data, factors, response)
    coded = np.column_stack([f.to_coded(clean[f.name].to_numpy()) for f in factors])
    y = clean[response].to_numpy(dtype=float)
    center = np.all(np.abs(coded) < 1e-9, axis=1)
    X, yf = coded[~center], y[~center]
    bad = ~np.isclose(np.abs(X), 1.0, atol=1e-6)
    if bad.any():
        i, j = np.argwhere(bad)[0]
        row = int(np.flatnonzero(~center)[i])
        f = factors[j]
        value = clean[f.name].to_numpy()[row]
        if abs(X[i, j]) < 1e-9:
            others = ", ".join(f"{g.name} = {clean[g.name].to_numpy()[row]:g}" for g in factors
                               if abs(coded[row, factors.index(g)]) > 1e-9)
            raise DemcalError(
                f"effects need a two-level design: {row_name(clean, row)} has factor {f.name} at its centre "
                f"level {value:g} but is not a centre point ({others}); centre levels are allowed only in "
                "rows with every factor at its centre (fit a three-level design with `doe analyze`)")
        raise DemcalError(
            f"effects need a two-level design: factor {f.name} has value {value:g} in {row_name(clean, row)}, "
            f"which is not its low ({float(f.to_actual(-1.0)):g}), high ({float(f.to_actual(1.0)):g}) or "
            f"centre ({f.center:g}) level"
        )
    X = np.sign(X)
    row_se = None if se is None else _row_se(se, len(y))[~center]
    n = len(yf)
    if n < 2:
        raise DemcalError("effects need at least two factorial runs")
    names = [f.name for f in factors]
    k = len(factors)
    seen = _effect_columns(X, names, k if max_order is None else min(max_order, k))
    note = ""
    if max_order is None and len(seen) > n - 1:
        # More distinct columns than n runs hold as independent contrasts: not a regular fraction, whose
        # interactions are each one alias of another column, but one whose interactions are partly aliased
        # (a Plackett-Burman design, or a factorial short of a run): they are no separate effects, and
        # Lenth's PSE over them is meaningless (a 12-run, 11-factor design had given 1023 "effects").
        note = (f"{len(seen)} effect columns in {n} factorial runs, more than their {n - 1} independent "
                "contrasts (interactions partly aliased: a Plackett-Burman design, or a factorial short of a "
                "run): main effects only; give max_order to form interactions all the same")
        seen = _effect_columns(X, names, 1)
    rows = []
    sst = float(((yf - yf.mean()) ** 2).sum())
    for entry in seen.values():
        col = entry["col"]
        plus, minus = col > 0, col < 0
        if plus.sum() == 0 or minus.sum() == 0:
            continue
        eff = float(yf[plus].mean() - yf[minus].mean())
        contrast = float(col @ yf)
        ss = contrast**2 / n if plus.sum() == minus.sum() else float(
            plus.sum() * minus.sum() / n * eff**2)
        row = {"term": entry["term"], "effect": eff, "sum_sq": ss,
               "contribution_pct": 100 * ss / sst if sst > 0 else float("nan"), "aliases": " = ".join(entry["aliases"])}
        if row_se is not None:
            var = (row_se[plus] ** 2).sum() / plus.sum() ** 2 + (row_se[minus] ** 2).sum() / minus.sum() ** 2
            s = float(np.sqrt(var))
            tval = eff / s if s > 0 else float("nan")
            tail = stats.norm.sf(abs(tval)) if dof is None else stats.t.sf(abs(tval), dof)
            row.update(se=s, t=tval, p=float(2 * tail))
        rows.append(row)
    columns = ["term", "effect", "sum_sq", "contribution_pct", "aliases"] + ([] if row_se is None else ["se", "t", "p"])
    table = pd.DataFrame(rows, columns=columns)
    pse, me, sme = lenth(table["effect"].to_numpy(), alpha) if len(table) >= 2 else (float("nan"),) * 3
    return EffectsResult(table=table, lenth_pse=pse, lenth_me=me, lenth_sme=sme, n_runs=len(y),
                         n_center=int(center.sum()), total_ss=sst, note=note)


def _effect_columns(X: np.ndarray, names: list[str], top: int) -> dict[tuple, dict]:
    """The distinct contrast columns of every word up to order `top` of the +-1 matrix X (runs x
    factors): words with identical or sign-reversed columns are aliases and share one entry, named by
    the first in standard order; a constant column (a word of the defining relation) is none."""
    seen: dict[tuple, dict] = {}
    for order in range(1, top + 1):
        for idx in itertools.combinations(range(len(names)), order):
            col = np.prod(X[:, list(idx)], axis=1)
            if np.all(col == col[0]):
                continue  # a word of the defining relation
            key = tuple(col.astype(int))
            neg = tuple((-col).astype(int))
            if key in seen:
                seen[key]["aliases"].append(_word(idx, names))
            elif neg in seen:
                seen[neg]["aliases"].append("-" + _word(idx, names))
            else:
                seen[key] = {"term": _word(idx, names), "col": col, "aliases": []}
    return seen


def _row_se(se: np.ndarray, n_rows: int) -> np.ndarray:
    out = np.asarray(se, dtype=float).ravel()
    if out.size != n_rows:
        raise DemcalError(f"effects: {out.size} standard errors for {n_rows} data rows")
    if not (np.isfinite(out) & (out >= 0)).all():
        raise DemcalError("effects: the rows' standard errors must be finite numbers >= 0")
    return out
