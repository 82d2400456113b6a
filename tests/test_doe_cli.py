"""`demcal doe ...` through the real dispatcher: outputs, and one clear error per bad input."""

import json
from pathlib import Path

import pandas as pd
import pytest

from demcal.cli import main
from demcal.doe import DesirabilityGoal, desirability_optimize, fit, parse_factors, read_table
from published import assert_rounds_to

DATA = Path(__file__).parent / "data" / "doe"
STALK = "x1=0.4:0.6,x2=0.6:0.8,x3=0.075:0.125"


def test_design_fractional_writes_csv_and_prints_aliases(tmp_path, capsys):
    out = tmp_path / "design.csv"
    rc = main(
        [
            "doe",
            "design",
            "fractional",
            "--factors",
            "x1=0.3:0.7,x2=0.5:0.9,x3=0.05:0.15,x4=0.3:0.7,x5=0.5:0.9,x6=0.05:0.15",
            "--generators",
            "x5=x1*x2*x3,x6=x2*x3*x4",
            "--seed",
            "1",
            "--out",
            str(out),
        ]
    )
    assert rc == 0
    d = pd.read_csv(out)
    t8 = pd.read_csv(DATA / "paper_table08_fractional.csv", comment="#")
    assert d[["x1", "x5", "x6"]].to_numpy().tolist() == t8[["x1", "x5", "x6"]].to_numpy().tolist()
    assert "resolution 4" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("kind", "extra", "runs"),
    [
        ("bbd", ["--center", "5"], 17),
        ("ccd", ["--alpha", "face"], 17),  # 8 + 6 + the 3 centre points a study's design has
        ("factorial", [], 8),
        ("pb", [], 4),
        ("levels", [], 5),
    ],
)
def test_design_kinds(tmp_path, kind, extra, runs):
    out = tmp_path / f"{kind}.csv"
    assert main(["doe", "design", kind, "--factors", STALK, "--out", str(out), *extra]) == 0
    assert len(pd.read_csv(out)) == runs


def test_analyze_writes_tables_summary_and_plots(tmp_path):
    out = tmp_path / "fit"
    rc = main(
        [
            "doe",
            "analyze",
            str(DATA / "paper_table11_bbd.csv"),
            "--factors",
            STALK,
            "--response",
            "angle",
            "--model",
            "quadratic",
            "--target",
            "39.08",
            "--out",
            str(out),
        ]
    )
    assert rc == 0
    an = pd.read_csv(out / "anova.csv")
    assert an.columns.tolist() == ["source", "df", "sum_sq", "mean_sq", "F", "p"]
    assert {"Model", "x1", "x1:x2", "x1^2", "Residual", "Lack of fit", "Pure error", "Total"} <= set(
        an.source
    )
    co = pd.read_csv(out / "coefficients.csv")
    assert co.columns.tolist()[:3] == ["term", "coded", "actual"]
    assert_rounds_to(co.set_index("term").loc["x2:x3", "actual"], "1131")
    s = json.loads((out / "summary.json").read_text())
    for key in (
        "r2",
        "adj_r2",
        "pred_r2",
        "model_F",
        "model_p",
        "lack_of_fit_F",
        "lack_of_fit_p",
        "stationary_point",
        "adeq_precision",
    ):
        assert key in s
    assert_rounds_to(s["lack_of_fit_F"], "1.79")
    assert s["optimum"]["reachable"] is True
    assert s["optimum"]["predicted"] == pytest.approx(39.08, abs=1e-5)
    assert set(s["optimum"]["factors"]) == {"x1", "x2", "x3"}
    assert (out / "diagnostics.png").stat().st_size > 1000
    assert (out / "contour_x1_x2.png").exists()


def test_analyze_reduce_and_sequential(tmp_path):
    out = tmp_path / "fit"
    assert (
        main(
            [
                "doe",
                "analyze",
                str(DATA / "paper_table14_bbd.csv"),
                "--factors",
                "x7=0.3:0.7,x8=0.5:0.9,x9=0.3:0.6",
                "--response",
                "angle",
                "--reduce",
                "0.05",
                "--anova",
                "sequential",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    s = json.loads((out / "summary.json").read_text())
    assert s["terms"] == ["x7", "x8", "x9", "x9^2"]
    assert s["anova"] == "sequential"


def test_analyze_terms_and_blocks(tmp_path):
    data = pd.read_csv(DATA / "montgomery_ccd_yield.csv", comment="#")
    data["blk"] = ["a"] * 4 + ["a", "a", "b", "b", "b"] + ["b"] * 4
    src = tmp_path / "blocked.csv"
    data.to_csv(src, index=False)
    out = tmp_path / "fit"
    assert (
        main(
            [
                "doe",
                "analyze",
                str(src),
                "--factors",
                "time=80:90,temp=170:180",
                "--response",
                "yield",
                "--model",
                "time,temp,time^2,temp^2",
                "--blocks",
                "blk",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    an = pd.read_csv(out / "anova.csv").set_index("source")
    assert "Block" in an.index
    total = an.loc["Total", "sum_sq"]
    assert an.loc[["Block", "Model", "Residual"], "sum_sq"].sum() == pytest.approx(total)


def test_effects_command(tmp_path):
    out = tmp_path / "eff"
    assert (
        main(
            [
                "doe",
                "effects",
                str(DATA / "montgomery_filtration.csv"),
                "--factors",
                "A,B,C,D",
                "--response",
                "rate",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    e = pd.read_csv(out / "effects.csv")
    assert e.columns.tolist()[:4] == ["term", "effect", "sum_sq", "contribution_pct"]
    s = json.loads((out / "summary.json").read_text())
    assert_rounds_to(s["lenth_pse"], "2.625")
    assert (out / "half_normal.png").exists()


def test_steepest_command(tmp_path):
    out = tmp_path / "path.csv"
    assert (
        main(
            [
                "doe",
                "steepest",
                str(DATA / "montgomery_first_order_yield.csv"),
                "--factors",
                "time=30:40,temp=150:160",
                "--response",
                "yield",
                "--distances",
                "0,0.5,1,1.5",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    p = pd.read_csv(out)
    assert p["distance"].tolist() == pytest.approx([0, 0.5, 1, 1.5])
    ratio = p["temp_coded"].iloc[-1] / p["time_coded"].iloc[-1]
    assert ratio == pytest.approx(0.325 / 0.775)
    assert p["predicted"].is_monotonic_increasing


def test_desirability_two_responses():
    d = read_table(DATA / "paper_table11_bbd.csv")
    f = parse_factors(STALK)
    angle = fit(d, f, "angle")
    err = fit(d, f, "error")
    res = desirability_optimize(
        [
            DesirabilityGoal(angle, "target", 38.0, 41.0, target=39.08),
            DesirabilityGoal(err, "minimize", 0.0, 20.0),
        ],
        seed=1,
    )
    assert 0 < res["desirability"] <= 1
    assert 38.0 <= res["predicted"]["angle"] <= 41.0


# ---- bad input: one DemcalError each, exit code 2, nothing written


def _bad_table(tmp_path, text):
    p = tmp_path / "data.csv"
    p.write_text(text)
    return str(p)


BBD = (DATA / "paper_table11_bbd.csv").read_text()


@pytest.mark.parametrize(
    ("case", "msg"),
    [
        ("non_numeric", "non-numeric cell 'abc'"),
        ("missing_response", "column 'angle' has a missing value in line 12"),
        ("singular", "singular fit"),
        ("unknown_factor", "no column for factor 'x9'"),
        ("low_high", "low (0.6) must be smaller than high (0.4)"),
        ("unknown_response", "no column for response 'height'"),
        ("bad_model", "unknown factor 'x7'"),
        ("no_file", "data file not found"),
    ],
)
def test_analyze_bad_input(tmp_path, capsys, case, msg):
    factors, response, model = STALK, "angle", "quadratic"
    lines = BBD.splitlines()
    if case == "non_numeric":
        row = next(i for i, line in enumerate(lines) if "42.18" in line)
        lines[row] = lines[row].replace("42.18", "abc")
        src = _bad_table(tmp_path, "\n".join(lines))
    elif case == "missing_response":
        lines[11] = ",".join(lines[11].split(",")[:4]) + ",,3.3"
        src = _bad_table(tmp_path, "\n".join(lines))
    elif case == "singular":
        src = _bad_table(
            tmp_path,
            "x1,x2,x3,angle\n0.4,0.6,0.1,1\n0.6,0.6,0.1,2\n0.4,0.8,0.1,3\n0.6,0.8,0.1,4\n"
            "0.5,0.7,0.075,5\n0.5,0.7,0.125,6\n0.5,0.7,0.1,7\n0.5,0.7,0.1,8\n",
        )
    elif case == "unknown_factor":
        factors, src = STALK + ",x9=0:1", str(DATA / "paper_table11_bbd.csv")
    elif case == "low_high":
        factors, src = "x1=0.6:0.4,x2=0.6:0.8,x3=0.075:0.125", str(DATA / "paper_table11_bbd.csv")
    elif case == "unknown_response":
        response, src = "height", str(DATA / "paper_table11_bbd.csv")
    elif case == "bad_model":
        model, src = "x1,x7", str(DATA / "paper_table11_bbd.csv")
    else:
        src = str(tmp_path / "nothing.csv")
    out = tmp_path / "out"
    rc = main(
        [
            "doe",
            "analyze",
            src,
            "--factors",
            factors,
            "--response",
            response,
            "--model",
            model,
            "--target",
            "39",
            "--out",
            str(out),
        ]
    )
    err = capsys.readouterr().err
    assert rc == 2
    assert err.startswith("demcal: error: ")
    assert msg in err
    assert "Traceback" not in err
    assert not out.exists()


def test_design_bad_generators_writes_nothing(tmp_path, capsys):
    out = tmp_path / "design.csv"
    rc = main(
        ["doe", "design", "fractional", "--factors", "a,b,c,d", "--generators", "d=a*b*q", "--out", str(out)]
    )
    assert rc == 2
    assert "unknown factor(s) q" in capsys.readouterr().err
    assert not out.exists()


def test_design_into_a_missing_folder_is_refused_not_created(tmp_path, capsys):
    # A misspelt folder had been created, at any depth (as root, even at the filesystem's root).
    out = tmp_path / "typo" / "sub" / "design.csv"
    assert main(["doe", "design", "factorial", "--factors", "a=0:1,b=0:1", "--out", str(out)]) == 2
    assert f"no folder {out.parent}; create it first" in capsys.readouterr().err
    assert not (tmp_path / "typo").exists()


def test_effects_and_steepest_bad_input_write_nothing(tmp_path, capsys):
    out = tmp_path / "eff"
    rc = main(
        [
            "doe",
            "effects",
            str(DATA / "paper_table11_bbd.csv"),
            "--factors",
            STALK,
            "--response",
            "angle",
            "--out",
            str(out),
        ]
    )
    assert rc == 2
    assert "two-level design" in capsys.readouterr().err
    assert not out.exists()
    path = tmp_path / "path.csv"
    rc = main(
        [
            "doe",
            "steepest",
            str(DATA / "montgomery_first_order_yield.csv"),
            "--factors",
            "time=30:40,temp=150:160",
            "--response",
            "yield",
            "--distances",
            "0,x",
            "--out",
            str(path),
        ]
    )
    assert rc == 2
    assert "--distances entry: 'x' is not a number" in capsys.readouterr().err
    assert not path.exists()


# ---- what analyze and effects tell the user


ANALYZE = ["doe", "analyze", str(DATA / "paper_table11_bbd.csv"), "--factors", STALK, "--response", "angle"]


def test_analyze_prints_the_optimum_it_reports(tmp_path, capsys):
    assert main([*ANALYZE, "--target", "39.08", "--out", str(tmp_path / "fit")]) == 0
    out = capsys.readouterr().out
    s = json.loads((tmp_path / "fit" / "summary.json").read_text())
    assert "the solution closest to the design centre is reported" in out
    for name, value in s["optimum"]["factors"].items():
        assert f"  {name} = {value:.6g}  (coded " in out
    assert "predicted angle = 39.08\n" in out


def test_analyze_without_target_prints_the_stationary_point(tmp_path, capsys):
    assert main([*ANALYZE, "--out", str(tmp_path / "fit")]) == 0
    out = capsys.readouterr().out
    assert "stationary point (saddle point, outside the factor box):" in out
    assert "  x1 = " in out and "predicted angle = " in out


def test_analyze_json_is_one_object_on_stdout(tmp_path, capsys):
    assert main([*ANALYZE, "--target", "39.08", "--json", "--out", str(tmp_path / "fit")]) == 0
    out = capsys.readouterr().out
    assert out.count("\n") == 1
    data = json.loads(out)
    assert set(data) == {"fit", "coefficients", "anova", "optimum", "out", "files"}
    assert data["fit"]["r2"] == pytest.approx(0.9956, abs=1e-4)
    assert data["fit"]["lack_of_fit_F"] == pytest.approx(1.79, abs=0.005)
    coef = {c["term"]: c for c in data["coefficients"]}
    assert coef["x2:x3"]["actual"] == pytest.approx(1131)
    assert coef["Intercept"]["vif"] is None  # NaN in the CSV, null in JSON
    sources = [row["source"] for row in data["anova"]]
    assert sources[0] == "Model" and sources[-1] == "Total" and "Lack of fit" in sources
    assert data["optimum"]["predicted"] == pytest.approx(39.08, abs=1e-5)
    assert set(data["optimum"]["factors"]) == {"x1", "x2", "x3"}
    assert "summary.json" in data["files"] and (tmp_path / "fit" / "summary.json").exists()


def test_analyze_json_without_target_has_no_optimum(tmp_path, capsys):
    assert main([*ANALYZE, "--json", "--out", str(tmp_path / "fit")]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["optimum"] is None and data["fit"]["stationary_nature"] == "saddle point"


def test_effects_names_a_centre_level_outside_a_centre_point(tmp_path, capsys):
    # Box-Behnken row 1 is x1 = 0.4, x2 = 0.6, x3 = 0.1: x3 sits at its centre, the others do not.
    rc = main(["doe", "effects", str(DATA / "paper_table11_bbd.csv"), "--factors", STALK, "--response",
               "angle", "--out", str(tmp_path / "eff")])
    err = capsys.readouterr().err
    assert rc == 2
    # Named by its line in the file, below the four comment lines and the header.
    assert ("line 6 has factor x3 at its centre level 0.1 but is not a centre point "
            "(x1 = 0.4, x2 = 0.6)") in err
    assert "not its low, high or centre level" not in err


def test_effects_names_a_value_off_every_level(tmp_path, capsys):
    src = _bad_table(tmp_path, "A,B,y\n-1,-1,1\n1,-1,2\n-1,1,3\n1,0.5,4\n0,0,2.5\n")
    rc = main(["doe", "effects", src, "--factors", "A,B", "--response", "y", "--out", str(tmp_path / "eff")])
    err = capsys.readouterr().err
    assert rc == 2
    assert "factor B has value 0.5 in line 5, which is not its low (-1), high (1) or centre (0) level" in err


def test_analyze_of_a_results_table_takes_the_runs_that_measured_the_response(tmp_path, capsys):
    """A demcal results.csv lists runs not done and heaps without an angle: they are left out, and
    the fit is that of the finished runs (the paper's Table 11 rows, each a done run here)."""
    paper = read_table(DATA / "paper_table11_bbd.csv")
    runs = paper.assign(status="done")
    extra = paper.iloc[:2].assign(status=["failed", "done"], angle=[float("nan"), float("nan")])
    pd.concat([runs, extra], ignore_index=True).to_csv(tmp_path / "results.csv", index=False)
    args = ["doe", "analyze", "--factors", STALK, "--response", "angle", "--model", "quadratic"]
    assert main([*args[:2], str(tmp_path / "results.csv"), *args[2:], "--out", str(tmp_path / "a")]) == 0
    assert "1 run(s) not done and 1 done without angle" in capsys.readouterr().err
    assert main([*args[:2], str(DATA / "paper_table11_bbd.csv"), *args[2:], "--out", str(tmp_path / "b")]) == 0
    ours = pd.read_csv(tmp_path / "a" / "coefficients.csv")
    theirs = pd.read_csv(tmp_path / "b" / "coefficients.csv")
    pd.testing.assert_frame_equal(ours, theirs)
    # Nothing finished yet: said so, for analyze and effects alike (they had blamed the model or the design).
    pending = runs.assign(status="pending", angle=float("nan"))
    pending.to_csv(tmp_path / "pending.csv", index=False)
    for command in ("analyze", "effects"):
        rest = [*args[2:6], *(args[6:] if command == "analyze" else [])]
        assert main(["doe", command, str(tmp_path / "pending.csv"), *rest, "--out", str(tmp_path / "c")]) == 2
        assert f"no finished run measured angle ({len(runs)} not done, 0 done without it)" in capsys.readouterr().err


def test_a_bad_cell_is_named_by_its_line_in_the_file(tmp_path, capsys):
    # Comment and blank lines are counted: "data row 2" had named file line 5.
    src = _bad_table(tmp_path, "# a design\n\nA,B,y\n-1,-1,1\n\n1,-1,abc\n-1,1,3\n1,1,4\n")
    rc = main(["doe", "analyze", src, "--factors", "A,B", "--response", "y", "--model", "linear",
               "--out", str(tmp_path / "fit")])
    assert rc == 2
    assert "column 'y' has a non-numeric cell 'abc' in line 6" in capsys.readouterr().err


def test_a_results_table_names_the_line_of_its_own_row_and_a_comment_after_the_cells(tmp_path, capsys):
    # The unfinished run of line 2 is left out; the bad cell stays on line 5, not the 4th kept row.
    src = _bad_table(tmp_path, "run_id,status,x1,x2,y\na,failed,-1,-1,\nb,done,1,-1,2\nc,done,-1,1,3\n"
                               "d,done,1,abc,4\ne,done,1,1,5  # the last corner\n")
    rc = main(["doe", "analyze", src, "--factors", "x1,x2", "--response", "y", "--model", "linear",
               "--out", str(tmp_path / "fit")])
    assert rc == 2
    assert "column 'x2' has a non-numeric cell 'abc' in line 5" in capsys.readouterr().err
    # A row with more cells than the header, below blank lines: pandas' line, counted in the file.
    wide = _bad_table(tmp_path, "\n\n\nx1,y\n1,2\n1,2,3\n")
    assert main(["doe", "analyze", wide, "--factors", "x1", "--response", "y", "--model", "linear",
                 "--out", str(tmp_path / "fit2")]) == 2
    assert "line 6 has 3 cells where the header has 2" in capsys.readouterr().err


def test_analyze_prints_its_anova_and_warns_of_data_far_outside_the_ranges(tmp_path, capsys):
    # The help promised the ANOVA, which was never printed; data coded at +105 were analysed silently.
    args = ["doe", "analyze", str(DATA / "paper_table11_bbd.csv"), "--response", "angle", "--model", "quadratic"]
    assert main([*args, "--factors", STALK, "--out", str(tmp_path / "a")]) == 0
    out, err = capsys.readouterr()
    assert "ANOVA (type3 sums of squares):" in out and "Residual" in out
    assert "warning" not in err
    first, _, rest = STALK.partition(":")
    low = float(first.split("=")[1])
    narrow = f"{first}:{low * 1.001:g}{rest[rest.index(','):]}"
    assert main([*args, "--factors", narrow, "--out", str(tmp_path / "b")]) == 0
    assert "are these the ranges the design was made with?" in capsys.readouterr().err


def test_a_descent_starts_at_a_centre_of_zero_not_minus_zero(tmp_path):
    out = tmp_path / "path.csv"
    assert main(["doe", "steepest", str(DATA / "montgomery_first_order_yield.csv"), "--factors",
                 "time=30:40,temp=150:160", "--response", "yield", "--distances", "0,0.5", "--descent",
                 "--out", str(out)]) == 0
    assert out.read_text().splitlines()[1] == "0,0,35,155,0,0,40.44444444"


def test_analyze_into_a_folder_below_a_missing_one_is_refused(tmp_path, capsys):
    out = tmp_path / "typo" / "fit"
    assert main(["doe", "analyze", str(DATA / "paper_table11_bbd.csv"), "--factors", STALK, "--response", "angle",
                 "--out", str(out)]) == 2
    assert f"no folder {out.parent}; create it first" in capsys.readouterr().err
    assert not out.parent.exists()


@pytest.mark.parametrize(("option", "kind"), [(["--blocks"], "ccd"), (["--alpha", "face"], "ccd"),
                                              (["--levels", "3"], "levels")])
def test_a_design_option_of_another_kind_is_refused(tmp_path, capsys, option, kind):
    # `doe design factorial --blocks` had written a factorial, the option unread.
    rc = main(["doe", "design", "factorial", "--factors", "a=0:1,b=0:1", *option, "--out", str(tmp_path / "d.csv")])
    assert rc == 2 and f"{option[0]} only applies to the {kind} design" in capsys.readouterr().err


def test_a_factor_named_as_the_response_is_refused():
    # It had fitted x1 on itself: R2 = 1, F 2.6e29 and negative sums of squares.
    from demcal.doe import Factor, fit
    from demcal.errors import DemcalError

    data = pd.DataFrame({"x1": [0.4, 0.6, 0.4, 0.6], "x2": [0.6, 0.6, 0.8, 0.8], "y": [1.0, 2.0, 3.0, 4.0]})
    with pytest.raises(DemcalError, match="'x1' is both a factor and the response"):
        fit(data, [Factor("x1", 0.4, 0.6), Factor("x2", 0.6, 0.8)], "x1", model="linear")
