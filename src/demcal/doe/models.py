"""Polynomial response-surface models: fit, ANOVA, lack of fit, fit statistics, coded and actual
coefficients, backward elimination, stationary point and canonical analysis.

Models are fitted in coded units with statsmodels OLS. A model term is a monomial in the coded
factors, written ``x1``, ``x1:x2``, ``x1^2`` (``x1:x2:x3``, ``x1^2:x2`` also work).

ANOVA conventions follow Design-Expert: each term's sum of squares is the partial (type III) sum of
squares, i.e. the increase of the residual sum of squares when that single term is dropped from the
full model in coded units; ``Model`` is the regression sum of squares over the mean (after blocks);
``Lack of fit`` and ``Pure error`` split the residual using runs repeated at the same factor settings;
``Total`` is the corrected total. Sequential (type I) sums of squares are available on request.
"""

from __future__ import annotations

import itertools
import math
import re
from dataclasses import dataclass, field
from math import comb
from typing import Any

import numpy as np
import pandas as pd
import statsmodels.api as sm
from scipy import stats

from demcal.doe.factors import NAME_PATTERN, Factor, check_unique
from demcal.doe.table import validate_table
from demcal.errors import DemcalError

Term = tuple[int, ...]  # exponent of each factor, in factor order

_ALIASES = {"linear": "linear", "1": "linear", "interaction": "interaction", "2fi": "interaction",
            "quadratic": "quadratic", "2": "quadratic", "full quadratic": "quadratic"}


# ---------------------------------------------------------------------------------------------
# Terms

def term_name(term: Term, names: list[str]) -> str:
    """``(1, 1, 0) -> "x1:x2"``, ``(2, 0, 0) -> "x1^2"``, ``(0, 0, 0) -> "Intercept"``."""
    parts = [n if e == 1 else f"{n}^{e}" for n, e in zip(names, term, strict=True) if e > 0]
    return ":".join(parts) if parts else "Intercept"


def _sort_key(term: Term) -> tuple:
    deg = sum(term)
    nz = [i for i, e in enumerate(term) if e > 0]
    return (deg, -len(nz), nz, [-term[i] for i in nz])


def model_terms(model: str, factors: list[Factor]) -> list[Term]:
    """Terms of a named model (linear, interaction, quadratic) or of a comma list of terms."""
    key = _ALIASES.get(model.strip().lower())
    k = len(factors)
    unit = [tuple(int(i == j) for j in range(k)) for i in range(k)]
    if key == "linear":
        return unit
    inter = [tuple(int(j in (a, b)) for j in range(k)) for a, b in itertools.combinations(range(k), 2)]
    if key == "interaction":
        return unit + inter
    if key == "quadratic":
        return unit + inter + [tuple(2 * int(i == j) for j in range(k)) for i in range(k)]
    return parse_terms(model, factors)


_PART = re.compile(rf"({NAME_PATTERN})(?:\^(\d+))?")


def parse_terms(spec: str | list[str], factors: list[Factor]) -> list[Term]:
    """Parse ``"x1,x2,x1:x2,x3^2"`` into terms (sorted: linear, interactions, powers, higher)."""
    names = [f.name for f in factors]
    items = [s.strip() for s in (spec.split(",") if isinstance(spec, str) else spec)]
    if not items or any(not s for s in items):
        raise DemcalError(f"model {spec!r}: give linear, interaction, quadratic or a comma list of terms "
                          "such as x1,x2,x1:x2,x1^2")
    terms: list[Term] = []
    for item in items:
        exps = [0] * len(names)
        for part in re.split(r"[:*]", item):
            m = _PART.fullmatch(part.strip())
            if not m:
                raise DemcalError(f"model term {item!r}: {part!r} is not a factor name or name^power")
            name, power = m.group(1), int(m.group(2) or 1)
            if name not in names:
                if len(items) == 1 and ":" not in item and "^" not in item:
                    raise DemcalError(
                        f"model {item!r} is not linear, interaction, quadratic or a factor name; "
                        f"factors are {', '.join(names)}"
                    )
                raise DemcalError(f"model term {item!r} names unknown factor {name!r}; "
                                  f"factors are {', '.join(names)}")
            if power < 1:
                raise DemcalError(f"model term {item!r}: power must be >= 1")
            exps[names.index(name)] += power
        t = tuple(exps)
        if t in terms:
            raise DemcalError(f"model term {item!r} is listed twice")
        terms.append(t)
    return sorted(terms, key=_sort_key)


def design_matrix(coded: np.ndarray, terms: list[Term]) -> np.ndarray:
    """Columns ``1, term_1(x), ..., term_p(x)`` for coded points (n x k)."""
    coded = np.atleast_2d(np.asarray(coded, dtype=float))
    if not terms:
        return np.ones((coded.shape[0], 1))
    exps = np.asarray(terms, dtype=float)  # p x k
    cols = np.prod(np.where(exps[None, :, :] > 0, coded[:, None, :] ** exps[None, :, :], 1.0), axis=2)
    return np.column_stack([np.ones(coded.shape[0]), cols])


def _contains(big: Term, small: Term) -> bool:
    return big != small and all(b >= s for b, s in zip(big, small, strict=True))


def is_hierarchical(terms: list[Term]) -> bool:
    """True when every term's lower-order parents are in the model."""
    tset = set(terms)
    for t in terms:
        for j, e in enumerate(t):
            if e:
                parent = tuple(v - (i == j) for i, v in enumerate(t))
                if sum(parent) > 0 and parent not in tset:
                    return False
    return True


def coded_to_actual(coefs: dict[Term, float], factors: list[Factor]) -> dict[Term, float]:
    """Expand a polynomial in coded units, z_j = (x_j - c_j)/h_j, into one in actual units."""
    k = len(factors)
    out: dict[Term, float] = {}
    for term, beta in coefs.items():
        per_factor = []
        for j, e in enumerate(term):
            a = 1.0 / factors[j].half_range
            b = -factors[j].center / factors[j].half_range
            per_factor.append([(m, comb(e, m) * a**m * b ** (e - m)) for m in range(e + 1)])
        for combo in itertools.product(*per_factor):
            mono = tuple(m for m, _ in combo)
            val = beta * math.prod(c for _, c in combo)
            out[mono] = out.get(mono, 0.0) + val
    zero = (0,) * k
    out.setdefault(zero, 0.0)
    return out


# ---------------------------------------------------------------------------------------------
# Fit

def _sse(X: np.ndarray, y: np.ndarray) -> float:
    res = sm.OLS(y, X).fit()
    return float(res.ssr)


def _fmt(p: float) -> float:
    return float(p) if p is not None and np.isfinite(p) else float("nan")


@dataclass
class FitResult:
    """A fitted polynomial model; build it with :func:`fit`."""

    factors: list[Factor]
    response: str
    terms: list[Term]
    data: pd.DataFrame
    coded: np.ndarray
    y: np.ndarray
    ols: object
    block_col: str | None = None
    block_levels: list[str] = field(default_factory=list)
    removed: list[str] = field(default_factory=list)
    model_spec: str = ""

    # ---- basic properties
    @property
    def names(self) -> list[str]:
        return [f.name for f in self.factors]

    @property
    def term_names(self) -> list[str]:
        """Model term names in order (without the intercept)."""
        return [term_name(t, self.names) for t in self.terms]

    @property
    def params(self) -> np.ndarray:
        """Coded coefficients: intercept then terms (block effects excluded)."""
        return np.asarray(self.ols.params)[: 1 + len(self.terms)]

    @property
    def n(self) -> int:
        return len(self.y)

    @property
    def df_resid(self) -> int:
        return round(float(self.ols.df_resid))

    @property
    def mse(self) -> float:
        return float(self.ols.ssr / self.df_resid) if self.df_resid > 0 else float("nan")

    def _block_matrix(self) -> np.ndarray:
        if not self.block_col:
            return np.zeros((self.n, 0))
        return _sum_coding(self.data[self.block_col].astype(str).to_numpy(), self.block_levels)

    def _X(self) -> np.ndarray:
        return np.column_stack([design_matrix(self.coded, self.terms), self._block_matrix()])

    # ---- prediction
    def predict_coded(self, coded: np.ndarray) -> np.ndarray:
        """Predicted response at coded points (n x k), averaged over blocks."""
        return design_matrix(coded, self.terms) @ self.params

    def gradient_coded(self, coded: np.ndarray) -> np.ndarray:
        """Gradient of the fitted surface w.r.t. the coded factors at one point."""
        x = np.asarray(coded, dtype=float)
        g = np.zeros(len(self.factors))
        for beta, t in zip(self.params[1:], self.terms, strict=True):
            for j, e in enumerate(t):
                if e:
                    val = e * x[j] ** (e - 1)
                    for i, ei in enumerate(t):
                        if i != j and ei:
                            val *= x[i] ** ei
                    g[j] += beta * val
        return g

    def to_coded(self, actual: pd.DataFrame) -> np.ndarray:
        """Coded matrix of a DataFrame with one column per factor (actual units)."""
        missing = [n for n in self.names if n not in actual.columns]
        if missing:
            raise DemcalError(f"prediction points lack factor column(s) {', '.join(missing)}")
        return np.column_stack([f.to_coded(actual[f.name].to_numpy(dtype=float)) for f in self.factors])

    def predict(self, actual: pd.DataFrame, interval: bool = False, alpha: float = 0.05) -> pd.Series | pd.DataFrame:
        """Predicted response at points given in actual units.

        With ``interval=True`` returns a DataFrame with ``predicted, se_mean, ci_low, ci_high,
        pi_low, pi_high`` (confidence interval of the mean and prediction interval of one new run).
        """
        coded = self.to_coded(actual)
        if not interval:
            return pd.Series(self.predict_coded(coded), index=actual.index, name=self.response)
        X = np.column_stack([design_matrix(coded, self.terms),
                             np.zeros((len(coded), self._block_matrix().shape[1]))])
        pred = self.ols.get_prediction(X).summary_frame(alpha=alpha)
        return pd.DataFrame({
            "predicted": pred["mean"].to_numpy(), "se_mean": pred["mean_se"].to_numpy(),
            "ci_low": pred["mean_ci_lower"].to_numpy(), "ci_high": pred["mean_ci_upper"].to_numpy(),
            "pi_low": pred["obs_ci_lower"].to_numpy(), "pi_high": pred["obs_ci_upper"].to_numpy(),
        }, index=actual.index)

    # ---- coefficients
    def actual_coefficients(self) -> dict[str, float]:
        """Coefficients of the same polynomial in actual units (block effects excluded)."""
        coefs = {(0,) * len(self.factors): float(self.params[0])}
        for t, b in zip(self.terms, self.params[1:], strict=True):
            coefs[t] = float(b)
        act = coded_to_actual(coefs, self.factors)
        return {term_name(t, self.names): v for t, v in sorted(act.items(), key=lambda kv: _sort_key(kv[0]))}

    def coefficients(self) -> pd.DataFrame:
        """Table ``term, coded, actual, std_err, t, p, vif`` (coded statistics).

        For a non-hierarchical model the actual-units polynomial contains terms that are not in the
        coded model; they appear as extra rows with ``coded`` empty.
        """
        bse = np.asarray(self.ols.bse)[: 1 + len(self.terms)]
        tv = np.asarray(self.ols.tvalues)[: 1 + len(self.terms)]
        pv = np.asarray(self.ols.pvalues)[: 1 + len(self.terms)]
        names = ["Intercept", *self.term_names]
        act = self.actual_coefficients()
        X = design_matrix(self.coded, self.terms)
        vif = [float("nan"), *_vif(X)]
        rows = []
        for i, nm in enumerate(names):
            rows.append({"term": nm, "coded": float(self.params[i]), "actual": act.pop(nm, 0.0),
                         "std_err": _fmt(bse[i]), "t": _fmt(tv[i]), "p": _fmt(pv[i]), "vif": vif[i]})
        for nm, v in act.items():
            if abs(v) > 0:
                rows.append({"term": nm, "coded": float("nan"), "actual": v, "std_err": float("nan"),
                             "t": float("nan"), "p": float("nan"), "vif": float("nan")})
        return pd.DataFrame(rows)

    def equation(self, units: str = "coded", digits: int = 6) -> str:
        """The fitted polynomial as text, in ``coded`` or ``actual`` units."""
        if units == "coded":
            pairs = list(zip(["Intercept", *self.term_names], self.params, strict=True))
        else:
            pairs = list(self.actual_coefficients().items())
        out = f"{self.response} = "
        for i, (nm, v) in enumerate(pairs):
            val = f"{abs(v):.{digits}g}"
            sign = ("-" if v < 0 else "") if i == 0 else (" - " if v < 0 else " + ")
            out += sign + (val if nm == "Intercept" else f"{val}*{nm.replace(':', '*')}")
        return out

    # ---- ANOVA
    def _pure_error(self) -> tuple[float, int]:
        keys = [tuple(np.round(r, 9)) for r in self.coded]
        if self.block_col:
            keys = [(*k, b) for k, b in zip(keys, self.data[self.block_col].astype(str), strict=True)]
        groups: dict[tuple, list[float]] = {}
        for k, v in zip(keys, self.y, strict=True):
            groups.setdefault(k, []).append(float(v))
        ss = sum(float(((np.array(g) - np.mean(g)) ** 2).sum()) for g in groups.values())
        return ss, self.n - len(groups)

    def anova(self, kind: str = "type3") -> pd.DataFrame:
        """ANOVA table ``source, df, sum_sq, mean_sq, F, p``; ``kind`` is ``type3`` (partial, as
        Design-Expert prints) or ``sequential`` (type I, terms in model order)."""
        if kind not in ("type3", "sequential"):
            raise DemcalError(f"ANOVA kind {kind!r} must be type3 or sequential")
        X = self._X()
        p_terms = len(self.terms)
        B = self._block_matrix()
        ones = np.ones((self.n, 1))
        sse_full = float(self.ols.ssr)
        sst = float(((self.y - self.y.mean()) ** 2).sum())
        sse_blocks = _sse(np.column_stack([ones, B]), self.y) if B.shape[1] else sst
        dfe = self.df_resid
        mse = sse_full / dfe if dfe > 0 else float("nan")

        def row(source: str, df: int, ss: float, test: bool = True) -> dict:
            ms = ss / df if df > 0 else float("nan")
            f = ms / mse if test and df > 0 and dfe > 0 and mse > 0 else float("nan")
            p = float(stats.f.sf(f, df, dfe)) if np.isfinite(f) else float("nan")
            return {"source": source, "df": df, "sum_sq": ss, "mean_sq": ms, "F": f, "p": p}

        rows = []
        if B.shape[1]:
            rows.append(row("Block", B.shape[1], sst - sse_blocks, test=False))
        rows.append(row("Model", p_terms, sse_blocks - sse_full))
        if kind == "type3":
            for i, nm in enumerate(self.term_names):
                keep = [c for c in range(X.shape[1]) if c != i + 1]
                rows.append(row(nm, 1, _sse(X[:, keep], self.y) - sse_full))
        else:
            prev = sse_blocks
            base = np.column_stack([ones, B])
            for i, nm in enumerate(self.term_names):
                cur_X = np.column_stack([base, X[:, 1: i + 2]])
                cur = _sse(cur_X, self.y)
                rows.append(row(nm, 1, prev - cur))
                prev = cur
        rows.append(row("Residual", dfe, sse_full, test=False))
        ss_pe, df_pe = self._pure_error()
        df_lof = dfe - df_pe
        if df_pe > 0 and df_lof > 0:
            ms_pe = ss_pe / df_pe
            lof = sse_full - ss_pe
            f = (lof / df_lof) / ms_pe if ms_pe > 0 else float("nan")
            rows.append({"source": "Lack of fit", "df": df_lof, "sum_sq": lof, "mean_sq": lof / df_lof,
                         "F": f,
                         "p": float(stats.f.sf(f, df_lof, df_pe)) if np.isfinite(f) else float("nan")})
            rows.append(row("Pure error", df_pe, ss_pe, test=False))
        rows.append(row("Total", self.n - 1, sst, test=False))
        return pd.DataFrame(rows, columns=["source", "df", "sum_sq", "mean_sq", "F", "p"])

    # ---- statistics
    def press(self) -> float:
        """Prediction error sum of squares; NaN when a run has leverage 1."""
        h = self.ols.get_influence().hat_matrix_diag
        if np.any(h > 1 - 1e-10):
            return float("nan")
        return float(((np.asarray(self.ols.resid) / (1 - h)) ** 2).sum())

    def adequate_precision(self) -> float:
        """Design-Expert's signal-to-noise ratio: range of predictions over the design points divided
        by the average standard error of prediction, sqrt(p * MSE / n)."""
        fitted = np.asarray(self.ols.fittedvalues)
        p = self._X().shape[1]
        if not np.isfinite(self.mse) or self.mse <= 0:
            return float("nan")
        return float((fitted.max() - fitted.min()) / math.sqrt(p * self.mse / self.n))

    def stationary_point(self) -> dict | None:
        """Stationary point and canonical analysis of a second-order model (coded and actual), or None
        when the model has terms of degree > 2, no quadratic part, or a singular quadratic part."""
        k = len(self.factors)
        if any(sum(t) > 2 for t in self.terms):
            return None
        b = np.zeros(k)
        Bm = np.zeros((k, k))
        for beta, t in zip(self.params[1:], self.terms, strict=True):
            nz = [j for j, e in enumerate(t) if e]
            if sum(t) == 1:
                b[nz[0]] = beta
            elif len(nz) == 1:
                Bm[nz[0], nz[0]] = beta
            else:
                Bm[nz[0], nz[1]] = Bm[nz[1], nz[0]] = beta / 2
        if not Bm.any():
            return None
        eig, vec = np.linalg.eigh(Bm)
        if np.min(np.abs(eig)) < 1e-12 * max(1.0, np.max(np.abs(eig))):
            return None
        xs = -0.5 * np.linalg.solve(Bm, b)
        ys = float(self.predict_coded(xs[None, :])[0])
        nature = "maximum" if np.all(eig < 0) else "minimum" if np.all(eig > 0) else "saddle point"
        return {
            "coded": {n: float(v) for n, v in zip(self.names, xs, strict=True)},
            "actual": {f.name: float(f.to_actual(v)) for f, v in zip(self.factors, xs, strict=True)},
            "predicted": ys, "nature": nature, "eigenvalues": [float(e) for e in eig],
            "eigenvectors": [[float(v) for v in vec[:, i]] for i in range(k)],
            "inside_design": bool(np.all(np.abs(xs) <= np.abs(self.coded).max(axis=0) + 1e-9)),
        }

    def summary(self) -> dict:
        """Fit statistics as a JSON-ready dict (NaN becomes None)."""
        an = self.anova()
        model = an[an.source == "Model"].iloc[0]
        lof = an[an.source == "Lack of fit"]
        pe = an[an.source == "Pure error"]
        sst = float(an[an.source == "Total"].sum_sq.iloc[0])
        ss_blk = float(an[an.source == "Block"].sum_sq.sum())
        sse = float(self.ols.ssr)
        denom = sst - ss_blk
        r2 = 1 - sse / denom if denom > 0 else float("nan")
        dft = self.n - 1 - (len(self.block_levels) - 1 if self.block_col else 0)
        adj = 1 - (sse / self.df_resid) / (denom / dft) if self.df_resid > 0 and denom > 0 else float("nan")
        press = self.press()
        sp = self.stationary_point()
        out = {
            "response": self.response, "model": self.model_spec, "terms": self.term_names,
            "removed_terms": list(self.removed), "n_runs": self.n, "df_model": len(self.terms),
            "df_residual": self.df_resid,
            "r2": r2, "adj_r2": adj, "pred_r2": 1 - press / denom if np.isfinite(press) and denom > 0 else float("nan"),
            "press": press, "adeq_precision": self.adequate_precision(),
            "std_dev": math.sqrt(self.mse) if np.isfinite(self.mse) else float("nan"),
            "mean": float(self.y.mean()),
            "cv_pct": (100 * math.sqrt(self.mse) / abs(self.y.mean())
                       if np.isfinite(self.mse) and self.y.mean() else float("nan")),
            "model_F": float(model.F), "model_p": float(model.p),
            "lack_of_fit_F": float(lof.F.iloc[0]) if len(lof) else float("nan"),
            "lack_of_fit_p": float(lof.p.iloc[0]) if len(lof) else float("nan"),
            "pure_error_df": int(pe.df.iloc[0]) if len(pe) else 0,
            "hierarchical": is_hierarchical(self.terms),
            "equation_coded": self.equation("coded"), "equation_actual": self.equation("actual"),
            "stationary_point": sp["actual"] if sp else None,
            "stationary_point_coded": sp["coded"] if sp else None,
            "stationary_response": sp["predicted"] if sp else None,
            "stationary_nature": sp["nature"] if sp else None,
            "eigenvalues": sp["eigenvalues"] if sp else None,
            "factors": {f.name: ({"low": f.low, "high": f.high} if not f.coded_only else "coded")
                        for f in self.factors},
        }
        return _json_clean(out)


def _json_clean(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _json_clean(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_json_clean(v) for v in obj]
    if isinstance(obj, float | np.floating):
        return float(obj) if np.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    return obj


def _vif(X: np.ndarray) -> list[float]:
    out = []
    for j in range(1, X.shape[1]):
        others = np.delete(X, j, axis=1)
        y = X[:, j]
        sse = _sse(others, y)
        sst = float(((y - y.mean()) ** 2).sum())
        out.append(float("inf") if sse <= 1e-12 * max(sst, 1.0) else sst / sse if sst > 0 else float("nan"))
    return out


def _sum_coding(values: np.ndarray, levels: list[str]) -> np.ndarray:
    m = np.zeros((len(values), len(levels) - 1))
    for i, v in enumerate(values):
        idx = levels.index(v)
        if idx == len(levels) - 1:
            m[i, :] = -1
        else:
            m[i, idx] = 1
    return m


def fit(data: pd.DataFrame, factors: list[Factor], response: str, model: str | list[str] = "quadratic",
        blocks: str | None = None, reduce: float | None = None) -> FitResult:
    """Fit a polynomial model by least squares in coded units.

    ``data`` holds one column per factor (actual units; coded for factors without a range) and the
    response. ``model`` is ``linear``, ``interaction``, ``quadratic`` or a term list such as
    ``"x1,x2,x1:x2,x2^2"``. ``blocks`` names a column whose levels enter as fixed block effects.
    ``reduce`` runs :func:`reduce_model` at that p-value. Raises DemcalError for bad input or when the
    data cannot estimate every term (singular fit).
    """
    check_unique(factors)
    clean = validate_table(data, factors, response, blocks)
    spec = model if isinstance(model, str) else ",".join(model)
    terms = model_terms(spec, factors) if isinstance(model, str) else parse_terms(model, factors)
    if not terms:
        raise DemcalError("the model has no terms")
    coded = np.column_stack([f.to_coded(clean[f.name].to_numpy()) for f in factors])
    y = clean[response].to_numpy(dtype=float)
    result = _fit_terms(clean, factors, response, terms, coded, y, blocks, spec)
    if reduce is not None:
        result = reduce_model(result, reduce)
    return result


def _fit_terms(clean: pd.DataFrame, factors: list[Factor], response: str, terms: list[Term],
               coded: np.ndarray, y: np.ndarray, blocks: str | None, spec: str,
               removed: list[str] | None = None) -> FitResult:
    names = [f.name for f in factors]
    levels: list[str] = []
    Bm = np.zeros((len(y), 0))
    if blocks:
        levels = sorted(set(clean[blocks].astype(str)), key=lambda s: (len(s), s))
        Bm = _sum_coding(clean[blocks].astype(str).to_numpy(), levels) if len(levels) > 1 else Bm
        if len(levels) < 2:
            levels = []
            blocks = None
    X = np.column_stack([design_matrix(coded, terms), Bm])
    rank = np.linalg.matrix_rank(X)
    if rank < X.shape[1]:
        bad = []
        r = 0
        for j in range(X.shape[1]):
            rr = np.linalg.matrix_rank(X[:, : j + 1])
            if rr == r:
                bad.append(("Intercept" if j == 0 else term_name(terms[j - 1], names)) if j <= len(terms)
                           else f"block {levels[j - 1 - len(terms)]}")
            r = rr
        distinct = len({tuple(np.round(row, 9)) for row in coded})
        raise DemcalError(
            f"model {spec!r} cannot be fitted to {response!r}: term(s) {', '.join(bad)} cannot be "
            f"estimated (singular fit; the data have {distinct} distinct factor settings for "
            f"{X.shape[1]} coefficients)"
        )
    if len(y) <= X.shape[1]:
        raise DemcalError(
            f"model {spec!r} for {response!r} needs more than {X.shape[1]} runs to leave a residual; "
            f"the data have {len(y)}"
        )
    ols = sm.OLS(y, X).fit()
    return FitResult(factors=list(factors), response=response, terms=list(terms), data=clean,
                     coded=coded, y=y, ols=ols, block_col=blocks, block_levels=levels,
                     removed=list(removed or []), model_spec=spec)


def reduce_model(result: FitResult, alpha: float = 0.05) -> FitResult:
    """Backward elimination: repeatedly drop the term with the largest type III p-value above
    ``alpha`` among the terms that no other model term contains (so hierarchy is kept)."""
    if not 0 < alpha < 1:
        raise DemcalError(f"--reduce p-value must be between 0 and 1, got {alpha}")
    cur = result
    removed = list(result.removed)
    while len(cur.terms) > 1:
        an = cur.anova().set_index("source")
        cands = [(float(an.loc[term_name(t, cur.names), "p"]), t) for t in cur.terms
                 if not any(_contains(u, t) for u in cur.terms)]
        cands = [c for c in cands if np.isfinite(c[0]) and c[0] > alpha]
        if not cands:
            break
        _, worst = max(cands, key=lambda c: c[0])
        removed.append(term_name(worst, cur.names))
        terms = [t for t in cur.terms if t != worst]
        cur = _fit_terms(cur.data, cur.factors, cur.response, terms, cur.coded, cur.y, cur.block_col,
                         result.model_spec, removed)
    return cur
