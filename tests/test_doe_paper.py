"""The reference paper's DOE analyses recomputed from its own design tables (tests/data/doe).

Where the paper disagrees with its data, the test asserts what the data give; the discrepancy is
recorded in docs/paper-reproduction.md.
"""

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from demcal.cli.app import main as cli_main
from demcal.doe import Factor, effects, fit, optimize_to_target, parse_factors, read_table, reduce_model
from published import assert_rounds_to, rounds_to

DATA = Path(__file__).parent / "data" / "doe"
STALK = parse_factors("x1=0.4:0.6,x2=0.6:0.8,x3=0.075:0.125")
SEED = parse_factors("x7=0.3:0.7,x8=0.5:0.9,x9=0.3:0.6")


def anova(fr):
    return fr.anova().set_index("source")


def test_rounding_rule_of_printed_values():
    # -0.75375 lies on the boundary of -0.7538: either float neighbour of it rounds to the print
    for v in (-0.7537499999999997, -0.75375, -0.7537500000000003):
        assert rounds_to(v, "-0.7538") and rounds_to(v, "-0.7537")
    assert not rounds_to(-0.75374, "-0.7538") and not rounds_to(-0.75386, "-0.7538")
    assert rounds_to(1131.4999, "1131") and not rounds_to(1131.6, "1131")
    assert rounds_to(0.000025, "0") and rounds_to(5e-5, "0.0001")
    assert not rounds_to(float("nan"), "0.5")
    with pytest.raises(AssertionError, match=r"x7: -0.7536 does not round to the printed -0.7538"):
        assert_rounds_to(-0.7536, "-0.7538", "x7")


# ---- Table 5 / Table 6 / equation 1

@pytest.fixture(scope="module")
def t5():
    return read_table(DATA / "paper_table05_ccd.csv")


def test_table6_anova_from_coded_ccd(t5):
    an = anova(fit(t5, [Factor("x10"), Factor("x11")], "error"))
    published = {"Model": ("52.74", 5, "240.42"), "x10": ("10.05", 1, "229.14"), "x11": ("3.18", 1, "72.44"),
                 "x10:x11": ("17.98", 1, "409.75"), "x10^2": ("10.15", 1, "231.42"),
                 "x11^2": ("14.14", 1, "322.25")}
    for src, (ss, df, f) in published.items():
        assert_rounds_to(an.loc[src, "sum_sq"], ss, src)
        assert an.loc[src, "df"] == df
        assert_rounds_to(an.loc[src, "F"], f, src)
        assert an.loc[src, "p"] < 1e-4
    assert_rounds_to(an.loc["Pure error", "sum_sq"], "0.0002")
    assert an.loc["Pure error", "df"] == 4
    # the paper omits the residual and lack-of-fit rows: lack of fit is overwhelming
    assert an.loc["Lack of fit", "p"] < 1e-6


def test_equation1_is_in_actual_units_of_1e8_and_its_minimum(t5):
    d = t5.copy()
    for c in ("x10", "x11"):
        d[c] = 6 + d[c].astype(float)
    fr = fit(d, parse_factors("x10=5:7,x11=5:7"), "error")
    c = fr.coefficients().set_index("term")["actual"]
    for t, v in {"Intercept": "160.8172", "x10:x11": "2.12", "x10^2": "1.2081", "x11^2": "1.4256"}.items():
        assert_rounds_to(c[t], v, t)
    # the linear coefficients are our values (docs/paper-reproduction.md), not the misprints
    assert_rounds_to(c["x10"], "-26.0965", "x10")  # printed -2.6097
    assert_rounds_to(c["x11"], "-29.1972", "x11")  # printed -2.9197
    assert not rounds_to(c["x10"], "-2.6097") and not rounds_to(c["x11"], "-2.9197")
    sp = fr.stationary_point()
    assert sp["nature"] == "minimum"
    assert_rounds_to(sp["actual"]["x10"], "5.223")  # printed 5 (one significant digit)
    assert_rounds_to(sp["actual"]["x11"], "6.356")  # printed 6.35
    assert_rounds_to(sp["predicted"], "-0.133")
    at = fr.predict(pd.DataFrame({"x10": [5.0], "x11": [6.35]})).iloc[0]
    assert_rounds_to(at, "-0.0696")  # the paper prints the magnitude, 0.07
    assert rounds_to(-at, "0.07")


# ---- Table 8 / Table 9

def test_table9_effects_mean_squares_and_contributions():
    t8 = read_table(DATA / "paper_table08_fractional.csv")
    f = parse_factors("x1=0.3:0.7,x2=0.5:0.9,x3=0.05:0.15,x4=0.3:0.7,x5=0.5:0.9,x6=0.05:0.15")
    res = effects(t8, f, "angle")
    tab = res.table.set_index("term")
    assert len(tab) == 15  # 16 runs, 15 alias classes
    # x5's effect is 0.535 and x6's -1.215: exactly on the rounding boundary of the printed 0.54 / -1.22
    published = {"x1": ("-2.99", "35.76", "9.8"), "x2": ("3.71", "55.06", "15.08"),
                 "x3": ("4.61", "85.01", "23.29"), "x4": ("1.34", "7.18", "1.97"),
                 "x5": ("0.54", "1.14", "0.31"), "x6": ("-1.22", "5.9", "1.62")}
    for t, (e, ms, pct) in published.items():
        assert_rounds_to(tab.loc[t, "effect"], e, t)
        assert_rounds_to(tab.loc[t, "sum_sq"], ms, t)
        assert_rounds_to(tab.loc[t, "contribution_pct"], pct, t)
    order = tab.loc[list(published), "effect"].abs().sort_values(ascending=False).index.tolist()
    assert order == ["x3", "x2", "x1", "x4", "x6", "x5"]
    # interactions aliased in pairs, e.g. x1:x2 = x3:x5 (resolution IV)
    assert tab.loc["x1:x2", "aliases"].split(" = ")[0] == "x3:x5"
    # a large aliased interaction chain that the paper does not discuss
    assert_rounds_to(tab.loc["x1:x3", "contribution_pct"], "9.83")
    assert_rounds_to(res.total_ss, "365.05")


# ---- Table 10

def test_table10_relative_errors():
    t10 = read_table(DATA / "paper_table10_climb.csv")
    angle = t10["angle"].astype(float)
    rel = 100 * (angle - 39.08).abs() / 39.08
    ok = [rounds_to(r, printed) for r, printed in zip(rel, t10["error"].astype(str), strict=True)]
    assert ok == [True, True, True, False, True]
    assert_rounds_to(rel.iloc[3], "10.16")  # printed 10.24
    assert int(rel.idxmin()) == 2  # run 3 is closest to the target, as the paper says


# ---- Table 11 / Table 12 / equations 2 and 3 / optimum

@pytest.fixture(scope="module")
def t11():
    return read_table(DATA / "paper_table11_bbd.csv")


def test_table12_anova(t11):
    fr = fit(t11, STALK, "angle")
    an = anova(fr)
    published = {"Model": ("8.51", "177.66"), "x1": ("0.32", "6.76"), "x2": ("14.12", "294.77"),
                 "x1:x2": ("16.48", "344.00"), "x1:x3": ("0.03", "0.57"), "x2:x3": ("31.98", "667.37"),
                 "x1^2": ("0.02", "0.46"), "x2^2": ("0.01", "0.20"), "x3^2": ("0.08", "1.72"),
                 "Lack of fit": ("0.06", "1.79")}
    for src, (ms, f) in published.items():
        assert_rounds_to(an.loc[src, "mean_sq"], ms, src)
        assert_rounds_to(an.loc[src, "F"], f, src)
    assert_rounds_to(an.loc["x3", "mean_sq"], "13.57")
    assert_rounds_to(an.loc["x3", "F"], "283.24")  # printed 238.24
    assert not rounds_to(an.loc["x3", "F"], "238.24")
    # p-values to four decimals, as docs/paper-reproduction.md gives them (the paper prints x1's as 0.04)
    for src, p in {"x1": "0.0354", "x1:x3": "0.4756", "x1^2": "0.5186", "x2^2": "0.6696", "x3^2": "0.2308",
                   "Lack of fit": "0.2883"}.items():
        assert_rounds_to(an.loc[src, "p"], p, src)
    assert an.loc["Residual", "df"] == 7
    assert_rounds_to(an.loc["Residual", "mean_sq"], "0.048")  # printed 0.05
    assert an.loc["Pure error", "df"] == 4
    assert_rounds_to(an.loc["Pure error", "mean_sq"], "0.0358")  # printed 0.04
    assert an.loc["Total", "df"] == 16


def test_equation2_is_the_refit_of_a_reduced_model(t11):
    fr = fit(t11, STALK, "angle", model="x1,x2,x3,x1:x2,x2:x3,x3^2")
    c = fr.coefficients().set_index("term")["actual"]
    # the intercept is 52.185, exactly on the rounding boundary of the printed 52.19
    published = {"Intercept": "52.19", "x1": "144.11", "x2": "-24.89", "x3": "-696.93", "x1:x2": "-203",
                 "x2:x3": "1131", "x3^2": "-213.33"}
    for t, v in published.items():
        assert_rounds_to(c[t], v, t)
    # backward elimination at p = 0.05 (hierarchical) also drops x3^2, which eq. 2 keeps
    red = reduce_model(fit(t11, STALK, "angle"), 0.05)
    assert red.term_names == ["x1", "x2", "x3", "x1:x2", "x2:x3"]
    assert red.removed == ["x2^2", "x1^2", "x1:x3", "x3^2"]


def test_equation3_is_the_full_quadratic_of_the_error_column(t11):
    c = fit(t11, STALK, "error").coefficients().set_index("term")["actual"]
    # x1^2 is -74.325 and x2^2 104.925: exactly on the rounding boundaries of the printed -74.33 / 104.93
    published = {"Intercept": "30.34", "x1": "434.61", "x2": "-127.07", "x3": "-1635.61", "x1:x2": "-519.5",
                 "x1:x3": "85", "x2:x3": "2152", "x1^2": "-74.33", "x2^2": "104.93", "x3^2": "914.8"}
    for t, v in published.items():
        assert_rounds_to(c[t], v, t)


def test_published_stalk_optimum_misses_the_target(t11):
    eq2 = fit(t11, STALK, "angle", model="x1,x2,x3,x1:x2,x2:x3,x3^2")
    full = fit(t11, STALK, "angle")
    err = fit(t11, STALK, "error")
    pub = pd.DataFrame({"x1": [0.551], "x2": [0.797], "x3": [0.079]})
    assert_rounds_to(eq2.predict(pub).iloc[0], "37.43")  # printed 39.08
    assert_rounds_to(full.predict(pub).iloc[0], "37.40")
    assert_rounds_to(err.predict(pub).iloc[0], "0.179")  # printed 0.255 %
    res = optimize_to_target(eq2, 39.08, n_solutions=6)
    assert res.reachable
    assert res.best["predicted"] == pytest.approx(39.08, abs=1e-5)
    # our values to the digits docs/paper-reproduction.md gives (0.527, 0.778, 0.0818)
    assert_rounds_to(res.best["factors"]["x1"], "0.527")
    assert_rounds_to(res.best["factors"]["x2"], "0.778")
    assert_rounds_to(res.best["factors"]["x3"], "0.0818")
    assert np.allclose(res.solutions["predicted"], 39.08, atol=1e-5)
    assert res.solutions["distance_from_center"].min() >= res.best["distance_from_center"] - 1e-6


# ---- Table 14 / its ANOVA / equations 4-6 / optimum

@pytest.fixture(scope="module")
def t14():
    return read_table(DATA / "paper_table14_bbd.csv")


def test_table14_anova_and_r2(t14):
    fr = fit(t14, SEED, "angle")
    an = anova(fr)
    published = {"Model": ("2.28", "390.43", None), "x7": ("4.55", "777.04", None),
                 "x8": ("13.47", "2302.51", None), "x9": ("2.41", "411.85", None),
                 "x7:x8": ("0", "0.0043", "0.9497"), "x7:x9": ("0.0144", "2.46", "0.1606"),
                 "x8:x9": ("0.024", "4.11", "0.0823"), "x7^2": ("0.025", "4.27", "0.0777"),
                 "x8^2": ("0.0149", "2.55", "0.1544"), "x9^2": ("0.0438", "7.49", "0.0291"),
                 "Lack of fit": ("0.0026", "0.3150", "0.8151")}
    for src, (ms, f, p) in published.items():
        assert_rounds_to(an.loc[src, "mean_sq"], ms, src)
        assert_rounds_to(an.loc[src, "F"], f, src)
        if p is not None:
            assert_rounds_to(an.loc[src, "p"], p, src)
    assert_rounds_to(an.loc["Residual", "mean_sq"], "0.0058")
    assert_rounds_to(an.loc["Pure error", "mean_sq"], "0.0083")
    assert_rounds_to(fr.summary()["r2"], "0.9980")
    # the text swaps the squared terms: x9^2 is the significant one, x7^2 is not
    assert an.loc["x9^2", "p"] < 0.05 < an.loc["x7^2", "p"]


def test_equations_4_5_6_units(t14):
    full = fit(t14, SEED, "angle")
    c = full.coefficients().set_index("term")
    # eq. 4 is in coded units: the printed values, then ours as docs/paper-reproduction.md gives them.
    # x7 is -0.75375 and x9 0.54875, exactly on the rounding boundaries of the printed -0.7538 / 0.5488.
    eq4 = {"Intercept": ("43.74", "43.744"), "x7": ("-0.7538", "-0.75375"), "x8": ("1.3", "1.2975"),
           "x9": ("0.5488", "0.54875"), "x7:x8": ("0.0025", "0.0025"), "x7:x9": ("0.06", "0.06"),
           "x8:x9": ("0.0775", "0.0775"), "x7^2": ("-0.077", "-0.077"), "x8^2": ("-0.0595", "-0.0595"),
           "x9^2": ("-0.102", "-0.102")}
    for t, (printed, ours) in eq4.items():
        assert_rounds_to(c.loc[t, "coded"], printed, t)
        assert_rounds_to(c.loc[t, "coded"], ours, t)
    # eq. 6 is the same model in actual units, not the error model (x7^2 -1.925 is on a boundary)
    eq6 = {"Intercept": ("38.6", "38.598"), "x7": ("-2.79", "-2.7875"), "x8": ("7.38", "7.3763"),
           "x9": ("4.93", "4.93"), "x7:x8": ("0.06", "0.0625"), "x7:x9": ("2", "2.0"),
           "x8:x9": ("2.58", "2.5833"), "x7^2": ("-1.93", "-1.925"), "x8^2": ("-1.49", "-1.4875"),
           "x9^2": ("-4.53", "-4.5333")}
    for t, (printed, ours) in eq6.items():
        assert_rounds_to(c.loc[t, "actual"], printed, t)
        assert_rounds_to(c.loc[t, "actual"], ours, t)
    err = fit(t14, SEED, "error").coefficients().set_index("term")["actual"]
    assert abs(err["Intercept"] - 38.6) > 10
    # eq. 5: backward elimination at 0.05 keeps exactly x7, x8, x9, x9^2
    red = fit(t14, SEED, "angle", reduce=0.05)
    assert red.term_names == ["x7", "x8", "x9", "x9^2"]
    cr = red.coefficients().set_index("term")["coded"]
    eq5 = {"Intercept": ("43.68", "43.683"), "x7": ("-0.7538", "-0.75375"), "x8": ("1.3", "1.2975"),
           "x9": ("0.5488", "0.54875"), "x9^2": ("-0.1096", "-0.1096")}
    for t, (printed, ours) in eq5.items():
        assert_rounds_to(cr[t], printed, t)
        assert_rounds_to(cr[t], ours, t)


def test_stalk_seed_optimum_lies_on_the_target_contour(t14):
    full = fit(t14, SEED, "angle")
    pub = pd.DataFrame({"x7": [0.434], "x8": [0.884], "x9": [0.339]})
    pred = full.predict(pub).iloc[0]
    assert_rounds_to(pred, "44.63")
    assert 100 * abs(pred - 44.63) / 44.63 < 0.01  # printed error 0.255 %
    res = optimize_to_target(full, 44.63, n_solutions=5)
    assert res.reachable
    assert res.best["distance_from_center"] < np.linalg.norm(full.to_coded(pub)[0])
    unreachable = optimize_to_target(full, 60.0, n_solutions=3)
    assert not unreachable.reachable
    assert "outside" in unreachable.message
    assert unreachable.best["predicted"] == pytest.approx(unreachable.model_max)


def test_paper_reproduction_report(tmp_path):
    out = tmp_path / "paper-doe"
    assert cli_main(["doe", "paper", "--out", str(out)]) == 0
    assert {p.name for p in out.iterdir()} >= {"summary.md", "all.csv", "table12_eq2_eq3.csv"}
    allrows = pd.read_csv(out / "all.csv")
    bad = allrows[allrows.status == "discrepancy"]
    assert set(bad["item"]) >= {"x3", "eq1 x10", "eq1 x11", "run 4"}
    assert (allrows.status == "match").sum() > 180
    # values exactly on the rounding boundary of their print match whichever side the float lands on
    on_boundary = allrows.set_index(["item", "quantity"]).loc[
        [("x5", "effect"), ("x6", "effect"), ("Pure error", "mean_sq"), ("eq2 Intercept", "coefficient (actual)"),
         ("eq3 x1^2", "coefficient (actual)"), ("eq3 x2^2", "coefficient (actual)"),
         ("eq4 x7", "coefficient (coded)"), ("eq4 x9", "coefficient (coded)"), ("eq5 x7", "coefficient (coded)"),
         ("eq5 x9", "coefficient (coded)"), ("eq6 x7^2", "coefficient (actual)")]]
    assert (on_boundary.status == "match").all(), on_boundary
    assert "Values that differ" in (out / "summary.md").read_text()
