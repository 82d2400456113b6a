"""Recompute the DOE tables of the reference paper and set them beside the published values.

`demcal doe paper --out runs/paper-doe [--data tests/data/doe]` (`make paper-doe`) writes one CSV per
published table (``item, quantity, published, recomputed, difference, status, note``), ``all.csv``
and ``summary.md``. A value "matches" when it agrees within half a unit of the last printed digit.
See docs/paper-reproduction.md for the discussion of every discrepancy.
"""

from __future__ import annotations

from dataclasses import dataclass
from decimal import Decimal
from pathlib import Path

import pandas as pd

from demcal.doe.effects import effects
from demcal.doe.factors import Factor, parse_factors
from demcal.doe.models import FitResult, fit
from demcal.doe.optimize import optimize_to_target
from demcal.doe.table import read_table
from demcal.errors import DemcalError

DEFAULT_DATA = Path(__file__).resolve().parents[3] / "tests" / "data" / "doe"

STALK = "x1=0.4:0.6,x2=0.6:0.8,x3=0.075:0.125"
SEED = "x7=0.3:0.7,x8=0.5:0.9,x9=0.3:0.6"
TARGET_STALK = 39.08
TARGET_SEED = 44.63


@dataclass
class Row:
    item: str
    quantity: str
    published: str
    recomputed: float
    note: str = ""
    unique: bool = True  # False: the published value is one of many valid answers (a target contour)

    def as_dict(self) -> dict:
        pub = self.published
        try:
            value = float(pub.lstrip("<"))
            exp = Decimal(pub.lstrip("<")).as_tuple().exponent
            half = 0.5 * 10.0 ** int(exp)  # type: ignore[arg-type]
            # A value exactly on a rounding boundary (-0.75375 printed -0.7538) comes out slightly to either
            # side of it (up to 2e-13 relative here); the slack for that grows with the value (1e-9 of it)
            # but stays at most 1 % of the half unit, so that it never turns a misprint into a match.
            tol = half + min(1e-9 * abs(value), 0.01 * half)
        except (ValueError, ArithmeticError):
            value, tol = float("nan"), 0.0
        if pub.startswith("<"):
            ok = self.recomputed < value
            diff = float("nan")
        else:
            diff = self.recomputed - value
            ok = abs(diff) <= tol
        return {"item": self.item, "quantity": self.quantity, "published": pub,
                "recomputed": self.recomputed, "difference": diff,
                "status": "match" if ok else "discrepancy" if self.unique else "other solution",
                "note": self.note}


def _an(fr: FitResult) -> pd.DataFrame:
    return fr.anova().set_index("source")


def _coef(fr: FitResult, units: str) -> pd.Series:
    return fr.coefficients().set_index("term")[units]


def table6(data: Path) -> list[Row]:
    """Table 6 (ANOVA of the Table 5 CCD) and equation 1."""
    t5 = read_table(data / "paper_table05_ccd.csv")
    coded = fit(t5, [Factor("x10"), Factor("x11")], "error")
    an = _an(coded)
    rows = []
    pub = {"Model": ("52.74", "5", "10.55", "240.42"), "x10": ("10.05", "1", "10.05", "229.14"),
           "x11": ("3.18", "1", "3.18", "72.44"), "x10:x11": ("17.98", "1", "17.98", "409.75"),
           "x10^2": ("10.15", "1", "10.15", "231.42"), "x11^2": ("14.14", "1", "14.14", "322.25")}
    for src, (ss, df, ms, f) in pub.items():
        note = "printed as x11x12" if src == "x10:x11" else ""
        rows += [Row(src, "sum_sq", ss, an.loc[src, "sum_sq"], note), Row(src, "df", df, an.loc[src, "df"]),
                 Row(src, "mean_sq", ms, an.loc[src, "mean_sq"]),
                 Row(src, "F", f, an.loc[src, "F"], "printed under the 'P-value' heading")]
        rows.append(Row(src, "p", "<0.0001", an.loc[src, "p"], "printed under the 'F-value' heading"))
    rows += [Row("Pure error", "sum_sq", "0.0002", an.loc["Pure error", "sum_sq"]),
             Row("Pure error", "df", "4", an.loc["Pure error", "df"]),
             Row("Pure error", "mean_sq", "0.0001", an.loc["Pure error", "mean_sq"])]
    # equation 1, actual units with the stiffness in 1e8 N/m2 (5..7 = coded -1..+1)
    t5a = t5.copy()
    for c in ("x10", "x11"):
        t5a[c] = 6 + t5[c].astype(float)
    act = fit(t5a, parse_factors("x10=5:7,x11=5:7"), "error")
    ca = _coef(act, "actual")
    eq1 = {"Intercept": ("160.8172", ""), "x10": ("-2.6097", "decimal point slipped: -26.0965"),
           "x11": ("-2.9197", "decimal point slipped: -29.1972"), "x10:x11": ("2.12", ""),
           "x10^2": ("1.2081", ""), "x11^2": ("1.4256", "")}
    for t, (v, note) in eq1.items():
        rows.append(Row(f"eq1 {t}", "coefficient (actual, 1e8 N/m2)", v, ca[t], note))
    point = pd.DataFrame({"x10": [5.0], "x11": [6.35]})
    at = float(act.predict(point).iloc[0])
    rows.append(Row("eq1 minimum", "error at x10=5e8, x11=6.35e8", "0.07", at,
                    "the model predicts a negative error there; 0.07 is its magnitude"))
    sp = act.stationary_point()
    assert sp is not None
    rows += [Row("eq1 minimum", "x10 at the model minimum (1e8 N/m2)", "5", sp["actual"]["x10"],
                 f"model minimum {sp['predicted']:.3f} (negative) inside the box"),
             Row("eq1 minimum", "x11 at the model minimum (1e8 N/m2)", "6.35", sp["actual"]["x11"],
                 "6.356 rounds to 6.36")]
    return rows


def table9(data: Path) -> list[Row]:
    """Table 9 (effects of the Table 8 fraction)."""
    t8 = read_table(data / "paper_table08_fractional.csv")
    f = parse_factors("x1=0.3:0.7,x2=0.5:0.9,x3=0.05:0.15,x4=0.3:0.7,x5=0.5:0.9,x6=0.05:0.15")
    res = effects(t8, f, "angle").table.set_index("term")
    pub = {"x1": ("-2.99", "35.76", "9.8", "3"), "x2": ("3.71", "55.06", "15.08", "2"),
           "x3": ("4.61", "85.01", "23.29", "1"), "x4": ("1.34", "7.18", "1.97", "4"),
           "x5": ("0.54", "1.14", "0.31", "6"), "x6": ("-1.22", "5.9", "1.62", "5")}
    mains = res.loc[list(pub)]
    rank = mains["effect"].abs().rank(ascending=False)
    rows = []
    for t, (e, ms, pct, order) in pub.items():
        rows += [Row(t, "effect", e, res.loc[t, "effect"]), Row(t, "mean_sq", ms, res.loc[t, "sum_sq"]),
                 Row(t, "contribution_pct", pct, res.loc[t, "contribution_pct"]),
                 Row(t, "order of significance", order, rank[t])]
    return rows


def table10(data: Path) -> list[Row]:
    """Table 10: printed relative errors of the climbing series."""
    t10 = read_table(data / "paper_table10_climb.csv")
    rows = []
    for _, r in t10.iterrows():
        rel = 100 * abs(float(r["angle"]) - TARGET_STALK) / TARGET_STALK
        rows.append(Row(f"run {r['run']}", "relative error % to 39.08", r["error"].rstrip("%"), rel))
    return rows


def _bbd_rows(an: pd.DataFrame, pub: dict[str, tuple[str, ...]]) -> list[Row]:
    rows = []
    for src, (df, ms, f, p) in pub.items():
        rows += [Row(src, "df", df, an.loc[src, "df"]), Row(src, "mean_sq", ms, an.loc[src, "mean_sq"])]
        if f:
            rows.append(Row(src, "F", f, an.loc[src, "F"]))
        if p:
            rows.append(Row(src, "p", p, an.loc[src, "p"]))
    return rows


def table12(data: Path) -> list[Row]:
    """Table 12 (ANOVA of the Table 11 Box-Behnken), equations 2 and 3, the stalk optimum."""
    t11 = read_table(data / "paper_table11_bbd.csv")
    f = parse_factors(STALK)
    full = fit(t11, f, "angle")
    an = _an(full)
    pub = {"Model": ("9", "8.51", "177.66", "<0.0001"), "x1": ("1", "0.32", "6.76", "0.04"),
           "x2": ("1", "14.12", "294.77", "<0.0001"), "x3": ("1", "13.57", "238.24", "<0.0001"),
           "x1:x2": ("1", "16.48", "344.00", "<0.0001"), "x1:x3": ("1", "0.03", "0.57", "0.4756"),
           "x2:x3": ("1", "31.98", "667.37", "<0.0001"), "x1^2": ("1", "0.02", "0.46", "0.5186"),
           "x2^2": ("1", "0.01", "0.20", "0.6696"), "x3^2": ("1", "0.08", "1.72", "0.2308"),
           "Residual": ("7", "0.05", "", ""), "Lack of fit": ("3", "0.06", "1.79", "0.2883"),
           "Pure error": ("4", "0.04", "", "")}
    rows = _bbd_rows(an, pub)
    rows.append(Row("Total", "df", "16", an.loc["Total", "df"]))
    for r in rows:
        if r.item == "x3" and r.quantity == "F":
            r.note = "digits transposed: 283.24"
    eq2_terms = "x1,x2,x3,x1:x2,x2:x3,x3^2"
    red = fit(t11, f, "angle", model=eq2_terms)
    ca = _coef(red, "actual")
    for t, v in {"Intercept": "52.19", "x1": "144.11", "x2": "-24.89", "x3": "-696.93", "x1:x2": "-203",
                 "x2:x3": "1131", "x3^2": "-213.33"}.items():
        rows.append(Row(f"eq2 {t}", "coefficient (actual)", v, ca[t], f"refit with terms {eq2_terms}"))
    err = fit(t11, f, "error")
    ce = _coef(err, "actual")
    for t, v in {"Intercept": "30.34", "x1": "434.61", "x2": "-127.07", "x3": "-1635.61", "x1:x2": "-519.5",
                 "x1:x3": "85", "x2:x3": "2152", "x1^2": "-74.33", "x2^2": "104.93", "x3^2": "914.8"}.items():
        rows.append(Row(f"eq3 {t}", "coefficient (actual)", v, ce[t], "full quadratic of the error column"))
    opt = pd.DataFrame({"x1": [0.551], "x2": [0.797], "x3": [0.079]})
    rows.append(Row("optimum x=(0.551,0.797,0.079)", "angle by eq2 (target 39.08)", "39.08",
                    float(red.predict(opt).iloc[0]), "the published optimum does not meet the target"))
    rows.append(Row("optimum x=(0.551,0.797,0.079)", "angle by the full model", "39.08",
                    float(full.predict(opt).iloc[0])))
    rows.append(Row("optimum x=(0.551,0.797,0.079)", "error % by eq3", "0.255",
                    float(err.predict(opt).iloc[0])))
    best = optimize_to_target(red, TARGET_STALK).best
    for n, v in zip(("x1", "x2", "x3"), ("0.551", "0.797", "0.079"), strict=True):
        rows.append(Row("target 39.08 on eq2", f"{n} closest to the centre", v, best["factors"][n],
                        "one of many points on the 39.08 contour", unique=False))
    return rows


def table14(data: Path) -> list[Row]:
    """ANOVA of Table 14 (printed as a second 'Table 14'), equations 4-6, stalk-seed optimum."""
    t14 = read_table(data / "paper_table14_bbd.csv")
    f = parse_factors(SEED)
    full = fit(t14, f, "angle")
    an = _an(full)
    pub = {"Model": ("9", "2.28", "390.43", "<0.0001"), "x7": ("1", "4.55", "777.04", "<0.0001"),
           "x8": ("1", "13.47", "2302.51", "<0.0001"), "x9": ("1", "2.41", "411.85", "<0.0001"),
           "x7:x8": ("1", "0", "0.0043", "0.9497"), "x7:x9": ("1", "0.0144", "2.46", "0.1606"),
           "x8:x9": ("1", "0.024", "4.11", "0.0823"), "x7^2": ("1", "0.025", "4.27", "0.0777"),
           "x8^2": ("1", "0.0149", "2.55", "0.1544"), "x9^2": ("1", "0.0438", "7.49", "0.0291"),
           "Residual": ("7", "0.0058", "", ""), "Lack of fit": ("3", "0.0026", "0.3150", "0.8151"),
           "Pure error": ("4", "0.0083", "", "")}
    rows = _bbd_rows(an, pub)
    rows.append(Row("R2", "r2", "0.9980", full.summary()["r2"]))
    cc = _coef(full, "coded")
    for t, v in {"Intercept": "43.74", "x7": "-0.7538", "x8": "1.3", "x9": "0.5488", "x7:x8": "0.0025",
                 "x7:x9": "0.06", "x8:x9": "0.0775", "x7^2": "-0.077", "x8^2": "-0.0595",
                 "x9^2": "-0.102"}.items():
        rows.append(Row(f"eq4 {t}", "coefficient (coded)", v, cc[t]))
    red = fit(t14, f, "angle", reduce=0.05)
    cr = _coef(red, "coded")
    eq5 = {"Intercept": "43.68", "x7": "-0.7538", "x8": "1.3", "x9": "0.5488", "x9^2": "-0.1096"}
    for t, v in eq5.items():
        rows.append(Row(f"eq5 {t}", "coefficient (coded)", v, cr.get(t, float("nan")),
                        f"backward elimination at p=0.05 keeps {', '.join(red.term_names)}"))
    ca = _coef(full, "actual")
    for t, v in {"Intercept": "38.6", "x7": "-2.79", "x8": "7.38", "x9": "4.93", "x7:x8": "0.06",
                 "x7:x9": "2", "x8:x9": "2.58", "x7^2": "-1.93", "x8^2": "-1.49", "x9^2": "-4.53"}.items():
        rows.append(Row(f"eq6 {t}", "coefficient (actual)", v, ca[t],
                        "labelled as the error equation but it is eq. 4 in actual units"))
    opt = pd.DataFrame({"x7": [0.434], "x8": [0.884], "x9": [0.339]})
    pred = float(full.predict(opt).iloc[0])
    rows.append(Row("optimum x=(0.434,0.884,0.339)", "angle by eq4/eq6 (target 44.63)", "44.63", pred))
    rows.append(Row("optimum x=(0.434,0.884,0.339)", "error % of that prediction", "0.255",
                    100 * abs(pred - TARGET_SEED) / TARGET_SEED, "0.255 repeats the stalk-stalk value"))
    best = optimize_to_target(full, TARGET_SEED).best
    for n, v in zip(("x7", "x8", "x9"), ("0.434", "0.884", "0.339"), strict=True):
        rows.append(Row("target 44.63 on eq4", f"{n} closest to the centre", v, best["factors"][n],
                        "one of many points on the 44.63 contour", unique=False))
    return rows


TABLES = {"table06_eq1": table6, "table09": table9, "table10": table10, "table12_eq2_eq3": table12,
          "table14_eq4_eq6": table14}


def reproduce(data: Path = DEFAULT_DATA) -> dict[str, pd.DataFrame]:
    """Every published number beside the recomputed one, grouped by table."""
    if not data.is_dir():
        raise DemcalError(f"paper data directory {data} does not exist (give --data)")
    return {name: pd.DataFrame([r.as_dict() for r in fn(data)]) for name, fn in TABLES.items()}


def summary_markdown(tables: dict[str, pd.DataFrame]) -> str:
    """Short Markdown report: counts per table and the list of discrepancies."""
    lines = ["# Reference paper: recomputed DOE tables", "",
             "| table | values | match | discrepancy | other solution |", "|---|---|---|---|---|"]
    for name, df in tables.items():
        c = df.status.value_counts()
        lines.append(f"| {name} | {len(df)} | {c.get('match', 0)} | {c.get('discrepancy', 0)} | "
                     f"{c.get('other solution', 0)} |")
    lines += ["", "## Values that differ", "",
              "| table | item | quantity | published | recomputed | status | note |",
              "|---|---|---|---|---|---|---|"]
    for name, df in tables.items():
        for _, r in df[df.status != "match"].iterrows():
            lines.append(f"| {name} | {r['item']} | {r['quantity']} | {r['published']} | "
                         f"{r['recomputed']:.6g} | {r['status']} | {r['note']} |")
    lines += ["", "A value matches when it agrees within half a unit of its last printed digit. "
              "See docs/paper-reproduction.md for the causes.", ""]
    return "\n".join(lines)


def output_files(tables: dict[str, pd.DataFrame]) -> dict[str, bytes]:
    """The files `demcal doe paper` writes: one CSV per table, ``all.csv`` and ``summary.md``."""
    files = {f"{k}.csv": v.to_csv(index=False, float_format="%.10g").encode() for k, v in tables.items()}
    files["all.csv"] = pd.concat([v.assign(table=k) for k, v in tables.items()],
                                 ignore_index=True).to_csv(index=False, float_format="%.10g").encode()
    files["summary.md"] = summary_markdown(tables).encode()
    return files
