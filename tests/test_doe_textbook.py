"""Fits, ANOVA, effects and steepest ascent against published textbook results (Montgomery,
Design and Analysis of Experiments; sources in tests/data/doe/README.md)."""

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from demcal.doe import effects, fit, parse_factors, read_table, steepest_path
from demcal.errors import DemcalError
from published import assert_rounds_to

DATA = Path(__file__).parent / "data" / "doe"


def rows(fr, source):
    return fr.anova().set_index("source").loc[source]


@pytest.fixture(scope="module")
def ccd():
    return fit(read_table(DATA / "montgomery_ccd_yield.csv"), parse_factors("time=80:90,temp=170:180"),
               "yield", model="quadratic")


def test_ccd_anova_matches_book(ccd):
    an = ccd.anova().set_index("source")
    published = {  # source: (SS, df, F) as printed (Example 11.2)
        "Model": ("28.25", 5, "79.85"), "time": ("7.92", 1, "111.93"), "temp": ("2.12", 1, "30.01"),
        "time^2": ("13.18", 1, "186.22"), "temp^2": ("6.97", 1, "98.56"), "time:temp": ("0.25", 1, "3.53"),
        "Residual": ("0.50", 7, None), "Lack of fit": ("0.28", 3, "1.78"), "Pure error": ("0.21", 4, None),
        "Total": ("28.74", 12, None),
    }
    for source, (ss, df, f) in published.items():
        assert_rounds_to(an.loc[source, "sum_sq"], ss, source)
        assert an.loc[source, "df"] == df
        if f is not None:
            assert_rounds_to(an.loc[source, "F"], f, source)
    assert_rounds_to(an.loc["time:temp", "p"], "0.1022")
    assert_rounds_to(an.loc["Lack of fit", "p"], "0.2897")


def test_ccd_coefficients_coded_and_actual(ccd):
    c = ccd.coefficients().set_index("term")
    coded = {"Intercept": "79.94", "time": "0.995", "temp": "0.515", "time:temp": "0.25", "time^2": "-1.376",
             "temp^2": "-1.001"}
    actual = {"Intercept": "-1430.52285", "time": "7.80749", "temp": "13.27053", "time:temp": "0.01",
              "time^2": "-0.05505", "temp^2": "-0.04005"}
    for t, v in coded.items():
        assert_rounds_to(c.loc[t, "coded"], v, t)
    for t, v in actual.items():
        assert_rounds_to(c.loc[t, "actual"], v, t)


def test_ccd_fit_statistics_and_stationary_point(ccd):
    s = ccd.summary()
    an = ccd.anova().set_index("source")
    assert s["r2"] == pytest.approx(1 - an.loc["Residual", "sum_sq"] / an.loc["Total", "sum_sq"])
    # R2 and adjusted R2 within what the printed ANOVA allows (residual 0.50 on 7 df, total 28.74 on 12 df,
    # each printed value anywhere within half a unit of its last digit)
    res_lo, res_hi, tot_lo, tot_hi = 0.495, 0.505, 28.735, 28.745
    assert 1 - res_hi / tot_lo <= s["r2"] <= 1 - res_lo / tot_hi
    assert 1 - (res_hi / 7) / (tot_lo / 12) <= s["adj_r2"] <= 1 - (res_lo / 7) / (tot_hi / 12)
    assert s["adeq_precision"] > 4
    # published optimum: time 87 min, temp 176.5 F, yield 80.21 (a maximum)
    assert_rounds_to(s["stationary_point"]["time"], "87")
    assert_rounds_to(s["stationary_point"]["temp"], "176.5")
    assert_rounds_to(s["stationary_response"], "80.21")
    assert s["stationary_nature"] == "maximum"
    # PRESS from the hat matrix equals an explicit leave-one-out refit
    d = read_table(DATA / "montgomery_ccd_yield.csv")
    f = parse_factors("time=80:90,temp=170:180")
    press = 0.0
    for i in range(len(d)):
        fi = fit(d.drop(index=i).reset_index(drop=True), f, "yield")
        press += (float(d["yield"].iloc[i]) - fi.predict(d.iloc[[i]].astype(float)).iloc[0]) ** 2
    assert s["press"] == pytest.approx(press, rel=1e-9)


def test_ccd_predict_matches_equation_and_intervals(ccd):
    pts = pd.DataFrame({"time": [85.0, 87.0], "temp": [175.0, 176.5]})
    c = ccd.coefficients().set_index("term")["actual"]
    t, T = pts.time, pts.temp
    manual = (c["Intercept"] + c["time"] * t + c["temp"] * T + c["time:temp"] * t * T
              + c["time^2"] * t**2 + c["temp^2"] * T**2)
    assert np.allclose(ccd.predict(pts), manual)
    iv = ccd.predict(pts, interval=True)
    assert np.all(iv.pi_low < iv.ci_low) and np.all(iv.ci_high < iv.pi_high)


def test_sequential_anova_adds_up_to_model(ccd):
    seq = ccd.anova("sequential").set_index("source")
    terms = ccd.term_names
    assert seq.loc[terms, "sum_sq"].sum() == pytest.approx(seq.loc["Model", "sum_sq"])
    # the last term's sequential SS equals its partial SS
    partial = ccd.anova().set_index("source").loc[terms[-1], "sum_sq"]
    assert seq.loc[terms[-1], "sum_sq"] == pytest.approx(partial)


def test_first_order_fit_and_steepest_ascent():
    d = read_table(DATA / "montgomery_first_order_yield.csv")
    f = parse_factors("time=30:40,temp=150:160")
    r = fit(d, f, "yield", model="linear")
    c = r.coefficients().set_index("term")["coded"]
    for t, v in {"Intercept": "40.44", "time": "0.775", "temp": "0.325"}.items():
        assert_rounds_to(c[t], v, t)
    an = r.anova().set_index("source")
    assert_rounds_to(an.loc["Model", "sum_sq"], "2.8250")
    assert_rounds_to(an.loc["Pure error", "sum_sq"], "0.1720")
    assert_rounds_to(an.loc["Residual", "sum_sq"], "0.1772")
    # interaction and curvature single-df SS (published 0.0025 and 0.0027)
    r2 = fit(d, f, "yield", model="time,temp,time:temp,time^2")
    an2 = r2.anova().set_index("source")
    assert_rounds_to(an2.loc["time:temp", "sum_sq"], "0.0025")
    assert_rounds_to(an2.loc["time^2", "sum_sq"], "0.0027")
    # path: 5 min steps of time, temperature 0.42 coded (about 2 F) per step: 40 min/157 F, 45/159 ...
    path = steepest_path(r, base="time", base_step=5, steps=5)
    assert_rounds_to(path["temp_coded"].iloc[1], "0.42")
    assert path["time"].tolist() == [35, 40, 45, 50, 55, 60]
    assert np.round(path["temp"]).tolist() == [155, 157, 159, 161, 163, 165]
    # A step's sign had been dropped without a word (the same path as +5): the direction is the slope's.
    with pytest.raises(DemcalError, match=r"step is a size, > 0 \(got -5\).*--descent"):
        steepest_path(r, base="time", base_step=-5, steps=5)


def test_oxygen_purity_design_expert_output():
    d = read_table(DATA / "montgomery_oxygen_purity.csv")
    f = parse_factors("temperature=-225:-215,pressure_ratio=1.1:1.3")
    lin = fit(d, f, "purity", model="linear")
    c = lin.coefficients().set_index("term")
    assert_rounds_to(c.loc["temperature", "coded"], "0.85")
    assert_rounds_to(c.loc["pressure_ratio", "coded"], "0.25")
    assert_rounds_to(c.loc["temperature", "actual"], "0.17")
    assert_rounds_to(c.loc["pressure_ratio", "actual"], "2.5")
    # the printed ANOVA has a curvature term; temperature^2 is 1 at factorial and 0 at centre points
    cur = fit(d, f, "purity", model="temperature,pressure_ratio,temperature^2")
    an = cur.anova().set_index("source")
    published = {"temperature": ("2.890", "48.17", "0.0023"), "pressure_ratio": ("0.250", "4.17", "0.1108"),
                 "temperature^2": ("0.080", "1.33", "0.3125"), "Lack of fit": ("0.040", "0.60", "0.4950")}
    for s, (ss, fv, p) in published.items():
        assert_rounds_to(an.loc[s, "sum_sq"], ss, s)
        assert_rounds_to(an.loc[s, "F"], fv, s)
        assert_rounds_to(an.loc[s, "p"], p, s)
    assert an.loc["Residual", "df"] == 4 and an.loc["Pure error", "df"] == 3
    assert_rounds_to(an.loc["Residual", "sum_sq"], "0.24")
    assert_rounds_to(an.loc["Pure error", "sum_sq"], "0.20")
    cc = cur.coefficients().set_index("term")["coded"]
    # Design-Expert prints intercept 84.00 (factorial mean) and centre-point coefficient +0.20
    assert_rounds_to(cc["Intercept"] + cc["temperature^2"], "84.00")
    assert_rounds_to(-cc["temperature^2"], "0.20")


def test_filtration_effects_and_lenth():
    d = read_table(DATA / "montgomery_filtration.csv")
    res = effects(d, parse_factors("A,B,C,D"), "rate")
    e = res.table.set_index("term")["effect"]
    published = {"A": "21.625", "B": "3.125", "C": "9.875", "D": "14.625", "A:B": "0.125", "A:C": "-18.125",
                 "A:D": "16.625", "B:C": "2.375", "B:D": "-0.375", "C:D": "-1.125", "A:B:C": "1.875",
                 "A:B:D": "4.125", "A:C:D": "-1.625", "B:C:D": "-2.625", "A:B:C:D": "1.375"}
    assert len(e) == 15
    for t, v in published.items():
        assert_rounds_to(e[t], v, t)
    ss = res.table.set_index("term")["sum_sq"]
    assert_rounds_to(ss["A"], "1870.5625")
    assert res.total_ss == pytest.approx(ss.sum())
    # Lenth: s0 = 1.5 * 2.625, trimmed median 1.75, PSE = 2.625, ME = t(0.975, 5) * PSE = 6.75
    assert_rounds_to(res.lenth_pse, "2.625")
    assert_rounds_to(res.lenth_me, "6.75")


def test_effect_standard_errors_from_replicates_give_the_books_f_tests():
    # Montgomery Example 6.1 (a 2^2 design, 3 replicates): the treatment totals 80, 100, 60, 90, effects
    # A 8.33, B -5.00, AB 1.67, MS_E 3.92 on 8 dof and F 53.15, 19.13, 2.13. A t test of an effect on the
    # pure error is that F test: t^2 = F.
    means = pd.DataFrame({"A": [-1, 1, -1, 1], "B": [-1, -1, 1, 1], "y": [80 / 3, 100 / 3, 60 / 3, 90 / 3]})
    mse = 3.92  # as printed: the book divides by the rounded MS_E
    res = effects(means, parse_factors("A,B"), "y", se=np.full(4, (mse / 3) ** 0.5), dof=8)
    t = res.table.set_index("term")
    for term, effect, f in (("A", "8.33", "53.15"), ("B", "-5.00", "19.13"), ("A:B", "1.67", "2.13")):
        assert_rounds_to(t.loc[term, "effect"], effect, term)
        assert_rounds_to(t.loc[term, "t"] ** 2, f, term)
    assert t.loc["A", "p"] == pytest.approx(stats.f.sf(t.loc["A", "t"] ** 2, 1, 8))
    with pytest.raises(DemcalError, match="3 standard errors for 4 data rows"):
        effects(means, parse_factors("A,B"), "y", se=np.ones(3))
