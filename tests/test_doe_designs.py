"""Designs: what pyDOE3 returns, our standard order, alias structure, paper design tables."""

from pathlib import Path

import numpy as np
import pandas as pd
import pyDOE3
import pytest

from demcal.doe import designs
from demcal.doe.factors import Factor, parse_factors
from demcal.errors import DemcalError

DATA = Path(__file__).parent / "data" / "doe"


def read(name: str) -> pd.DataFrame:
    return pd.read_csv(DATA / name, comment="#")


def coded(df: pd.DataFrame, names: list[str]) -> np.ndarray:
    return df[[f"{n}_coded" for n in names]].to_numpy()


# ---- pyDOE3 conventions this package relies on

def test_pydoe3_ff2n_varies_first_column_slowest():
    d = pyDOE3.ff2n(3)
    assert d.tolist()[:2] == [[-1, -1, -1], [-1, -1, 1]]
    assert d.shape == (8, 3)


def test_pydoe3_bbdesign_pairs_and_centre_points():
    d = pyDOE3.bbdesign(3, center=5)
    assert d.shape == (17, 3)
    assert d[:4].tolist() == [[-1, -1, 0], [-1, 1, 0], [1, -1, 0], [1, 1, 0]]
    assert np.all(d[12:] == 0)


def test_pydoe3_ccdesign_layout():
    d = pyDOE3.ccdesign(2, center=(0, 5), alpha="rotatable", face="ccc")
    assert d.shape == (13, 2)
    assert np.allclose(d[4:8], [[-np.sqrt(2), 0], [np.sqrt(2), 0], [0, -np.sqrt(2)], [0, np.sqrt(2)]])
    assert np.all(d[8:] == 0)


def test_pydoe3_fracfact_generator_columns():
    d = pyDOE3.fracfact("a b c abc")
    assert np.array_equal(d[:, 3], d[:, 0] * d[:, 1] * d[:, 2])


# ---- our designs

def test_full_factorial_is_in_yates_order_with_centres():
    f = parse_factors("A=10:20,B,C")
    d = designs.full_factorial(f, center=2, seed=3)
    assert coded(d, ["A", "B", "C"])[:4].tolist() == [[-1, -1, -1], [1, -1, -1], [-1, 1, -1], [1, 1, -1]]
    assert d["A"].tolist()[:2] == [10, 20]
    assert d.point_type.tolist()[-2:] == ["center", "center"]
    assert sorted(d.run_order) == list(range(1, 11))
    assert d.std_order.tolist() == list(range(1, 11))


def test_run_order_is_reproducible_from_seed():
    f = parse_factors("A,B,C")
    a = designs.full_factorial(f, seed=7).run_order.tolist()
    assert a == designs.full_factorial(f, seed=7).run_order.tolist()
    assert a != designs.full_factorial(f, seed=8).run_order.tolist()


def test_box_behnken_matches_paper_table_11_order():
    t11 = read("paper_table11_bbd.csv")
    f = parse_factors("x1=0.4:0.6,x2=0.6:0.8,x3=0.075:0.125")
    d = designs.box_behnken(f, center=5, seed=1)
    assert np.allclose(d[["x1", "x2", "x3"]].to_numpy(), t11[["x1", "x2", "x3"]].to_numpy())


def test_ccd_reproduces_paper_table_5_coded_design():
    t5 = read("paper_table05_ccd.csv")
    d = designs.central_composite([Factor("x10", 5e8, 7e8), Factor("x11", 5e8, 7e8)], alpha="rotatable",
                                  center=5, seed=0)
    assert np.allclose(coded(d, ["x10", "x11"]), t5[["x10", "x11"]].to_numpy())
    assert d.attrs["alpha"] == pytest.approx(np.sqrt(2))
    assert d["x10"].iloc[4] == pytest.approx(6e8 - np.sqrt(2) * 1e8)


@pytest.mark.parametrize(("alpha", "expected"), [("face", 1.0), ("spherical", np.sqrt(3)),
                                                 ("rotatable", 8**0.25), (1.5, 1.5), ("1.2", 1.2)])
def test_ccd_alpha_options(alpha, expected):
    d = designs.central_composite(parse_factors("a,b,c"), alpha=alpha, center=(2, 3))
    ax = coded(d, ["a", "b", "c"])[d.point_type == "axial"]
    assert np.abs(ax).max() == pytest.approx(expected)
    assert len(d) == 8 + 2 + 6 + 3
    assert d.point_type.tolist()[8:10] == ["center", "center"]


def test_ccd_blocks():
    d = designs.central_composite(parse_factors("a,b"), center=6, blocks=True)
    assert d.groupby("block").size().to_dict() == {1: 7, 2: 7}


def test_fractional_reproduces_paper_table_8_and_its_alias_structure():
    t8 = read("paper_table08_fractional.csv")
    f = parse_factors("x1=0.3:0.7,x2=0.5:0.9,x3=0.05:0.15,x4=0.3:0.7,x5=0.5:0.9,x6=0.05:0.15")
    gens = designs.identify_generators(t8, f, base=["x1", "x2", "x3", "x4"])
    assert [str(g) for g in gens] == ["x5=x1*x2*x3", "x6=x2*x3*x4"]
    d = designs.fractional_factorial(f, "x5=x1*x2*x3,x6=x2*x3*x4", seed=0)
    names = [x.name for x in f]
    assert np.allclose(d[names].to_numpy(), t8[names].to_numpy())
    al = d.attrs["alias"]
    assert al.resolution == 4
    assert al.defining_relation == ["x1*x2*x3*x5", "x1*x4*x5*x6", "x2*x3*x4*x6"]
    assert al.aliases["x1*x2"] == ["x3*x5"]
    assert sorted(al.aliases["x1*x5"]) == ["x2*x3", "x4*x6"]
    assert al.aliases["x1"] == ["x2*x3*x5", "x4*x5*x6"]


def test_negative_generator_and_resolution_iii():
    f = parse_factors("a,b,c,d")
    d = designs.fractional_factorial(f, "d=-a*b")
    c = coded(d, ["a", "b", "c", "d"])
    assert np.array_equal(c[:, 3], -c[:, 0] * c[:, 1])
    assert d.attrs["alias"].resolution == 3
    assert d.attrs["alias"].defining_relation == ["-a*b*d"]


def test_plackett_burman_is_orthogonal():
    d = designs.plackett_burman(parse_factors("a,b,c,d,e,f,g"))
    c = coded(d, list("abcdefg"))
    assert c.shape == (8, 7)
    assert np.allclose(c.T @ c, 8 * np.eye(7))


def test_levels_series_reproduces_paper_table_10_design():
    t10 = read("paper_table10_climb.csv")
    d = designs.levels_series(parse_factors("x1=0.3:0.7,x2=0.5:0.9,x3=0.05:0.15"), 5)
    assert np.allclose(d[["x1", "x2", "x3"]].to_numpy(), t10[["x1", "x2", "x3"]].to_numpy())


@pytest.mark.parametrize(("spec", "msg"), [
    ("x5=x1*x9", "unknown factor"), ("x5=x1", "two or more"),
    ("x5 x1*x2", "must look like"), ("x4=x5*x1,x5=x1*x2", "generated"),
    # One word twice (any order or sign): x4 and x5 aliased with each other, a screen that had spent its
    # runs before it failed (or, the same word, ended in pyDOE3's traceback).
    ("x4=x1*x2*x3,x5=x3*x2*x1", "resolution II"), ("x4=x1*x2*x3,x5=-x1*x2*x3", "resolution II"),
    ("x4=x1*x2*x3,x5=x1*x2*x3", "resolution II"),
])
def test_bad_generators(spec, msg):
    f = parse_factors("x1,x2,x3,x4,x5")
    with pytest.raises(DemcalError, match=msg):
        designs.fractional_factorial(f, spec)


def test_bad_factor_ranges():
    with pytest.raises(DemcalError, match=r"low .* must be smaller than high"):
        parse_factors("x1=0.7:0.3")
    with pytest.raises(DemcalError, match="not a number"):
        parse_factors("x1=a:0.3")
    with pytest.raises(DemcalError, match="more than once"):
        parse_factors("x1,x1")


def test_a_design_without_a_seed_is_the_same_table_every_time():
    # A stage run again must write the same tables (its run order included).
    f = [Factor("a", 0, 1), Factor("b", 0, 1), Factor("c", 0, 1)]
    pd.testing.assert_frame_equal(designs.box_behnken(f), designs.box_behnken(f))
    assert designs.box_behnken(f).equals(designs.box_behnken(f, seed=0))


def test_every_design_kind_is_made_by_one_function_that_studies_stages_and_the_cli_name_alike():
    from demcal.core.design import GENERATED
    from demcal.doe.designs import KINDS, make_design

    assert GENERATED == KINDS
    factors = [Factor("x1", 0.0, 1.0), Factor("x2", 0.0, 1.0), Factor("x3", 0.0, 1.0)]
    sizes = {kind: len(make_design(kind, factors, generators="x3=x1*x2" if kind == "fractional" else None,
                                   center=1, levels=4))
             for kind in KINDS}
    # 2^3 + 1, 2^(3-1) + 1, PB of 4 runs + 1, CCD 8 + 6 + 1, BBD 12 + 1, and 4 levels.
    assert sizes == {"factorial": 9, "fractional": 5, "pb": 5, "ccd": 15, "bbd": 13, "levels": 4}
    with pytest.raises(DemcalError, match="a fractional design needs generators"):
        make_design("fractional", factors)
    with pytest.raises(DemcalError, match="only the fractional design takes generators"):
        make_design("ccd", factors, generators="x3=x1*x2")
    with pytest.raises(DemcalError, match="unknown design kind 'lhs'"):
        make_design("lhs", factors)


def test_effects_of_a_plackett_burman_design_are_its_main_effects():
    """Its interactions are partly aliased, not effects: taken as effects (1023 of them for 12 runs and
    11 factors) they had set Lenth's PSE to 2.35, and a main effect of 4 went unmarked."""
    from demcal.doe.effects import effects

    f = parse_factors(",".join(f"x{i}" for i in range(1, 12)))
    d = designs.plackett_burman(f)
    rng = np.random.default_rng(3)
    d["y"] = 10 + 2.0 * d["x2"] + rng.normal(0.0, 0.2, len(d))  # an effect (high - low) of 4
    res = effects(d, f, "y")
    assert len(res.table) == 11 and "main effects only" in res.note
    top = res.table.loc[res.table["effect"].abs().idxmax()]
    assert top["term"] == "x2" and abs(top["effect"]) > res.lenth_me
    # A full factorial short of a run is said the same way, and its interactions are there when asked for.
    g = parse_factors("a,b,c,d")
    full = designs.full_factorial(g)
    full["y"] = 10 + 2.0 * full["a"] + 3.0 * full["a"] * full["b"]
    assert len(effects(full, g, "y").table) == 15 and not effects(full, g, "y").note
    short = effects(full.iloc[1:], g, "y")
    assert len(short.table) == 4 and "a factorial short of a run" in short.note
    assert "a:b" in set(effects(full.iloc[1:], g, "y", max_order=4).table["term"])
