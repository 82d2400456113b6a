"""The generic stage engine (`demcal stage`) on designs with known answers: an evaluator double whose
angle follows a known polynomial of the six factors plus seeded noise; stage files with errors."""

from __future__ import annotations

import io
import json
import math
import re
from pathlib import Path

import pandas as pd
import pytest
from tests.conftest import small_study_text
from tests.stage_doubles import PolynomialEvaluator, run_stage_resuming

from demcal import doe
from demcal.calibration import stage
from demcal.cli import main
from demcal.core.design import resolve_generators
from demcal.doe.table import read_table
from demcal.errors import DemcalError
from demcal.report.calibration_page import read_stage

ROOT = Path(__file__).resolve().parents[1]
SS, ST = "contacts.stalk-stalk.", "contacts.stalk-steel."
X = [SS + "restitution", SS + "static_friction", SS + "rolling_friction",
     ST + "restitution", ST + "static_friction", ST + "rolling_friction"]
RANGES = [(0.3, 0.7), (0.5, 0.9), (0.05, 0.15), (0.3, 0.7), (0.5, 0.9), (0.05, 0.15)]
FACTORS = [doe.Factor(n, lo, hi) for n, (lo, hi) in zip(X, RANGES, strict=True)]

STAGE = """
[stage]
study = "study.toml"
response = "repose_angle_deg"
seeds = [1, 2]
steps = ["screen", "steepest", "response_surface", "optimise", "validate"]

[factors]
""" + "".join(f'"{n}" = [{lo}, {hi}]\n' for n, (lo, hi) in zip(X, RANGES, strict=True)) + """
[screen]
kind = "fractional"
generators = "x5=x1*x2*x3, x6=x2*x3*x4"
min_factors = 3
max_factors = 3

[steepest]
steps = 4

[response_surface]
kind = "bbd"
half_width = 0.5
center = 3

[optimise]

[validate]
"""


def c(p: dict[str, float], i: int) -> float:
    """Coded value of factor i (1-based) at a point (its midpoint when the point does not set it)."""
    f = FACTORS[i - 1]
    return float(f.to_coded(p.get(f.name, f.center)))


def angle(p: dict[str, float]) -> float:
    """x1, x2, x3 matter (x2 with curvature, x1 x2 interacting), x4..x6 less than the noise."""
    return (25 - 3 * c(p, 1) + 4 * c(p, 2) + 5 * c(p, 3) + 1.0 * c(p, 1) * c(p, 2) - 1.5 * c(p, 2) ** 2
            + 0.002 * c(p, 4) + 0.001 * c(p, 5) - 0.001 * c(p, 6))


def write(tmp: Path, target: float | None = 30.0, text: str = STAGE, name: str = "stage.toml") -> Path:
    study = small_study_text(name="st")
    if target is not None:
        study += f"\n[targets]\nrepose_angle_deg = {target}\n"
    (tmp / "study.toml").write_text(study)
    path = tmp / name
    path.write_text(text)
    return path


def run(path: Path, tmp: Path, law=angle, noise: float = 0.05):
    cfg = stage.load_stage(path)
    made: list[PolynomialEvaluator] = []

    def evaluator(study):
        made.append(PolynomialEvaluator({"repose_angle_deg": law, "lost_fraction": lambda p: 0.0},
                                        seeds=study.seeds, noise=noise))
        return made[-1]

    summary = stage.run_stage(cfg, None, tmp / "runs", None, stream=io.StringIO(), evaluator=evaluator)
    return summary, made[0], tmp / "runs" / "st" / cfg.name


def test_generators_name_factors_by_position_or_path() -> None:
    assert resolve_generators("x5=x1*x2*x3, x6=-x2*x3*x4", X) == [
        f"{X[4]}={X[0]}*{X[1]}*{X[2]}", f"{X[5]}=-{X[1]}*{X[2]}*{X[3]}"]
    assert resolve_generators([f"{X[4]}={X[0]}*{X[1]}"], X) == [f"{X[4]}={X[0]}*{X[1]}"]


def test_the_screening_design_is_the_papers_table_8(tmp_path: Path) -> None:
    cfg = stage.load_stage(write(tmp_path))
    design = doe.fractional_factorial(cfg.factors, resolve_generators(cfg.options["screen"]["generators"], X))
    paper = read_table(ROOT / "tests" / "data" / "doe" / "paper_table08_fractional.csv")
    cols = [col for col in paper.columns if col.startswith("x")][:6]
    table = paper[cols].astype(float).round(6).to_numpy()
    assert sorted(map(tuple, design[X].round(6).to_numpy())) == sorted(map(tuple, table))


def test_stage_screens_climbs_fits_and_meets_a_reachable_target(tmp_path: Path) -> None:
    summary, ev, out = run(write(tmp_path, 30.0), tmp_path)
    # Screening: x1..x3 beyond Lenth's ME go on; x4..x6 fixed at their midpoints.
    factors = pd.read_csv(out / "screen_factors.csv").set_index("factor")
    assert set(summary["screen"]["goes_on"]) == set(X[:3]) and set(summary["screen"]["active"]) == set(X[:3])
    assert factors.loc[X[3], "decision"] == "fixed at its midpoint" and factors.loc[X[3], "value"] == 0.5
    effects = pd.read_csv(out / "screen_effects.csv").set_index("term")
    assert effects.loc[X[2], "effect"] == pytest.approx(10, abs=0.2)
    assert len(pd.read_csv(out / "screen_design.csv")) == 16
    # Two seeds a point: the pure error (noise sd 0.05) gives each effect its se and p, and says which
    # effects stand above the seed noise.
    noise = summary["screen"]["seed_noise"]
    assert noise["dof"] == 16 and 0.02 < noise["sd"] < 0.08
    assert factors["effect_se"].to_numpy() == pytest.approx(noise["sd"] / 8**0.5)  # 2 sd / sqrt(32 runs)
    assert set(X[:3]) <= set(noise["beyond"]) and (factors.loc[X[:3], "p_pure_error"] < 1e-6).all()
    # Steepest ascent (the centre, 25, is below 30) to the box edge; x1 falls as its effect is negative.
    path = pd.read_csv(out / "steepest_path.csv")
    assert summary["steepest"]["ascent"] and len(path) == 5
    assert path[X[0]].is_monotonic_decreasing and path[X[2]].is_monotonic_increasing
    assert path[[f"{n}_coded" for n in X[:3]]].abs().max().max() == pytest.approx(1.0)
    # Box-Behnken around the best step, inside the ranges; the quadratic recovered; lack of fit tested.
    design = pd.read_csv(out / "surface_design.csv")
    assert len(design) == 15 and (design["n"] == 2).all()
    for name, (lo, hi) in zip(X[:3], RANGES[:3], strict=True):
        assert lo - 1e-12 <= design[name].min() and design[name].max() <= hi + 1e-12
    anova = pd.read_csv(out / "surface_anova.csv").set_index("source" if "source" in
                                                              pd.read_csv(out / "surface_anova.csv") else "term")
    assert {"Lack of fit", "Pure error"} <= set(anova.index)
    assert len(pd.read_csv(out / "surface_runs.csv")) == 30
    # The optimum meets the target on the true law; the validation runs confirm it.
    assert summary["optimum"]["reachable"]
    assert angle(summary["optimum"]["point"]) == pytest.approx(30.0, abs=0.15)
    assert summary["validation"]["measured"] == pytest.approx(30.0, abs=0.2) and summary["validation"]["n"] == 2
    # The validation runs set the fixed factors at their midpoints.
    vrun = [ev.seen[r] for r in summary["validation"]["run_ids"].split(";")]
    assert all(r[X[4]] == pytest.approx(0.7) for r in vrun)
    calib = pd.read_csv(out / "calibration.csv")
    assert list(calib.columns) == ["name", "value", "unit"] and list(calib.name) == X
    assert calib.set_index("name").loc[X[5], "value"] == pytest.approx(0.1)
    assert json.loads((out / "summary.json").read_text())["reachable"] is True
    for name in ("optimum.csv", "validation.csv", "steepest_coefficients.csv", "surface_coefficients.csv"):
        assert (out / name).is_file()
    # The double gives a repeated centre point the same runs: 16 + 5 + 13 + 1 points x 2 seeds.
    assert summary["engine_runs"] == 2 * (16 + 5 + 13 + 1)


def test_the_optimum_of_a_rotatable_ccd_stays_inside_the_factor_ranges(tmp_path: Path) -> None:
    """A CCD over the whole ranges (half width 1) reaches +-1.68 coded with its axial points; an
    unreachable target would put the closest point in a corner of that cube, outside every range.
    It is sought inside the ranges instead, so calibration.csv holds only values the file allows."""
    ccd = STAGE.replace('kind = "bbd"\nhalf_width = 0.5', 'kind = "ccd"\nhalf_width = 1.0')
    ccd = ccd.replace(f'"{X[0]}" = [0.3, 0.7]', f'"{X[0]}" = [0.35, 0.65]')  # axial points stay below 1
    summary, _, out = run(write(tmp_path, 60.0, ccd), tmp_path, law=lambda p: angle(p) - 15)
    assert summary["reachable"] is False
    calib = pd.read_csv(out / "calibration.csv").set_index("name")["value"]
    ranges = {n: r for n, r in zip(X, RANGES, strict=True)} | {X[0]: (0.35, 0.65)}
    for name, value in calib.items():
        low, high = ranges[name]
        assert low - 1e-9 <= value <= high + 1e-9, (name, value)
    # The surface's axial points did go beyond the ranges: the bounds are the ranges', not the design's.
    design = pd.read_csv(out / "surface_design.csv")
    assert any(design[n].max() > ranges[n][1] + 1e-9 or design[n].min() < ranges[n][0] - 1e-9
               for n in summary["response_surface"]["box"])


def test_an_unreachable_target_is_said_plainly_with_the_closest_point(tmp_path: Path) -> None:
    summary, _, out = run(write(tmp_path, 39.08), tmp_path, law=lambda p: angle(p) - 15)
    opt = summary["optimum"]
    assert not opt["reachable"] and summary["reachable"] is False
    assert "cannot be reached inside the design region" in opt["message"]
    assert "closest point is" in opt["message"] and f"predicts {opt['predicted']:.6g}" in opt["message"]
    # The steepest path ran to the box edge; the response surface sits in the corner of the ranges.
    assert summary["steepest"]["best_step"] == 4
    calib = pd.read_csv(out / "calibration.csv").set_index("name")["value"]
    assert calib[X[2]] == pytest.approx(opt["point"][X[2]], rel=1e-5)
    assert summary["validation"]["measured"] < 39.08
    # No farther from the box's centre than the BBD's points (sqrt 2 coded): its cube's corners, at sqrt 3,
    # hold no point.
    box = summary["response_surface"]["box"]
    coded = [(opt["point"][n] - (lo + hi) / 2) / ((hi - lo) / 2) for n, (lo, hi) in box.items()]
    assert math.hypot(*coded) == pytest.approx(2**0.5, abs=1e-6)
    # The surface's standard error there, and how far the live runs fall from its prediction.
    assert opt["predicted_se"] > 0 and f"+- {opt['predicted_se']:.3g} (the surface's standard error)" in opt["message"]
    v = summary["validation"]
    assert v["surface_difference"] == pytest.approx(v["measured"] - opt["predicted"])
    assert v["surface_difference_se"] == pytest.approx(math.hypot(v["se"], opt["predicted_se"]))
    lines = stage.describe(summary)
    assert any("cannot be reached" in line for line in lines)
    assert any("differ from the surface's prediction by" in line for line in lines)


def test_too_few_active_factors_are_filled_by_the_largest_effects(tmp_path: Path) -> None:
    law = lambda p: 25 + 6 * c(p, 3)  # noqa: E731  only x3 matters
    summary, _, out = run(write(tmp_path, 28.0), tmp_path, law=law, noise=0.05)
    factors = pd.read_csv(out / "screen_factors.csv").set_index("factor")
    assert summary["screen"]["active"] == [X[2]] and len(summary["screen"]["goes_on"]) == 3
    filled = factors[factors.decision.str.contains("largest effects")]
    assert len(filled) == 3 - len(summary["screen"]["active"])


def test_a_stage_reruns_nothing_and_a_later_stage_uses_its_calibration(tmp_path: Path) -> None:
    first = write(tmp_path, 30.0)
    later = STAGE.replace("[factors]", '[[uses]]\nstage = "stage.toml"\nmake = "repose-stalk"\n\n[factors]')
    later = later.replace('seeds = [1, 2]', 'seeds = [1, 2]\nname = "later"')
    # Only the two stalk-steel frictions are this stage's factors; the others come from the first.
    later = "\n".join(line for line in later.splitlines() if not any(line.startswith(f'"{n}"') for n in X[:4]))
    later = later.replace('generators = "x5=x1*x2*x3, x6=x2*x3*x4"\n', "").replace('kind = "fractional"',
                                                                                    'kind = "factorial"')
    later = later.replace('"steepest", "response_surface", "optimise", "validate"', '"steepest"')
    later = later.split("[response_surface]")[0].replace("min_factors = 3\nmax_factors = 3\n", "")
    second = tmp_path / "later.toml"
    second.write_text(later)
    with pytest.raises(DemcalError, match=r"needs .*calibration.csv .*run `make repose-stalk` \(`demcal stage "
                                          r".*stage.toml`\) first"):
        run(second, tmp_path)
    # In a runs folder of its own, not the project's runs/ that `make` writes to, the hint is the command
    # for that folder.
    with pytest.raises(DemcalError, match=r"run `demcal stage .*stage.toml --runs-dir .*elsewhere` first"):
        stage.run_stage(stage.load_stage(second), None, tmp_path / "elsewhere", None, stream=io.StringIO(),
                        evaluator=lambda study: None)
    # A dry run checks the later stage all the same (it had demanded the first stage's result), and says
    # what will make the missing one.
    plan = stage.run_stage(stage.load_stage(second), None, tmp_path, None, stream=io.StringIO(), dry_run=True,
                           evaluator=lambda study: PolynomialEvaluator({"repose_angle_deg": angle}))
    assert plan["dry_run"] and "stage.toml --runs-dir" in plan["inherited_missing"][0]
    one, _, first_out = run(first, tmp_path)
    two, ev, out = run(second, tmp_path)
    assert two["inherited"] == {k: v for k, v in one["calibration"].items() if k in X[:4]}
    assert all(row[X[0]] == pytest.approx(one["calibration"][X[0]]) for row in ev.seen.values())
    assert (out / "steepest_path.csv").is_file() and not (out / "optimum.csv").exists()
    # A damaged calibration table of the first stage is named with its line, not a traceback.
    table = first_out / "calibration.csv"
    table.write_text(table.read_text().replace(str(one["calibration"][X[0]]), "abc", 1))
    with pytest.raises(DemcalError, match=r"calibration.csv line 2 value: not a number \('abc'\); run .*stage.toml "
                                          r"again"):
        run(second, tmp_path)
    # The line is the file's own, blank lines counted (a count of rows had said line 2 here).
    lines = table.read_text().splitlines()
    table.write_text("\n".join([lines[0], "", *lines[1:]]) + "\n")
    with pytest.raises(DemcalError, match=r"calibration.csv line 3 value: not a number"):
        run(second, tmp_path)


def test_a_rerun_that_stops_midway_leaves_no_calibration_of_the_run_before(tmp_path: Path) -> None:
    """The tables were overwritten step by step and calibration.csv only at the end: a rerun that failed
    in its response surface (the deck changed since) left the old optimum, validation and calibration,
    and the next stage took them. A stage now clears its tables when it starts."""
    first = write(tmp_path, 30.0)
    one, _, out = run(first, tmp_path)
    assert (out / "calibration.csv").is_file() and one["complete"]

    calls = []

    def failing(p: dict[str, float]) -> float:
        calls.append(p)  # past the screen's runs, every run of a point fails
        if len(calls) > 40:
            raise DemcalError("every run of a point failed")
        return angle(p) + 3.0

    with pytest.raises(DemcalError):
        run(first, tmp_path, law=failing)
    assert not (out / "calibration.csv").exists() and not (out / "optimum.csv").exists()
    assert json.loads((out / "summary.json").read_text())["complete"] is False
    views = read_stage(first, tmp_path / "runs")
    assert views.summary is None and views.state.startswith("not finished")


@pytest.mark.parametrize(("edit", "match"), [
    (lambda s: s.replace('steps = ["screen", ', 'steps = ["wobble", "screen", '), "unknown step 'wobble'"),
    # A section's spelling suggested, and a section without keys said as such ("known: " had been empty).
    (lambda s: s.replace("[optimise]", "[optimize]"), r"unknown section \[optimize\] \(did you mean \[optimise\]\?"),
    (lambda s: s.replace("[optimise]", "[optimise]\nfoo = 1"), r"unknown key 'foo' \(this section takes no keys\)"),
    (lambda s: s.replace('"optimise", "validate"]', '"validate"]'), "'validate' needs 'optimise' before it"),
    (lambda s: s.replace('"screen", "steepest"', '"steepest"'), "'steepest' needs 'screen'"),
    (lambda s: s.replace("min_factors = 3\nmax_factors = 3", "min_factors = 2\nmax_factors = 2"),
     "bbd design needs at least 3 factors"),
    (lambda s: s.replace("x6=x2*x3*x4", "x6=x2*x9"), "generators"),
    (lambda s: s.replace("x5=x1*x2*x3, x6=x2*x3*x4", ""), "needs generators"),
    # Malformed generators had ended in an IndexError's traceback.
    (lambda s: s.replace("x6=x2*x3*x4", "x6=x2*x3*"), r"\[screen\] generators: .*must look like"),
    (lambda s: s.replace("x6=x2*x3*x4", "x6="), r"\[screen\] generators: .*must look like"),
    (lambda s: s.replace("x6=x2*x3*x4", "=x2*x3"), r"\[screen\] generators: .*must look like"),
    (lambda s: s.replace("x6=x2*x3*x4", "x6=x2**x3"), r"\[screen\] generators: "),
    (lambda s: s.replace("x6=x2*x3*x4", "x5=x2*x3*x4"), r"generated more than once in the generators$"),
    # A target no run can give: an angle above 90 deg, here and in the study's [targets].
    (lambda s: s.replace('response = "repose_angle_deg"', 'response = "repose_angle_deg"\ntarget = 95.0'),
     r"target: repose_angle_deg = 95 is outside its physical range \[0, 90\]: check the sign convention"),
    (lambda s: s.replace(f'"{X[0]}"', '"contacts.stalk-stalk.wobble"'), "not a parameter of experiment repose"),
    (lambda s: s.replace("[0.3, 0.7]", "[0.7, 0.3]", 1), "low must be below high"),
    (lambda s: s.replace("[0.3, 0.7]", "[0.3, 1.7]", 1), "must be <= 1"),
    (lambda s: s.replace('response = "repose_angle_deg"', 'response = "angle"'), "not a response"),
    (lambda s: s.replace("[validate]", "[validate]\ndigits = 1"), "digits: must be >= 2"),
    (lambda s: s.replace("[steepest]", "[wobble]"), "unknown section \\[wobble\\]"),
    (lambda s: s.replace('steps = ["screen", "steepest", "response_surface", "optimise", "validate"]', ""),
     "missing value 'steps'"),
    (lambda s: s.replace('"optimise", "validate"]', '"optimise"]'), "\\[validate\\]: options of a step"),
    (lambda s: s + '\n[[uses]]\nstage = "none.toml"\n', "none.toml not found"),
])
def test_bad_stage_files_give_one_line_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str], edit,
                                              match: str) -> None:
    path = write(tmp_path, 30.0, edit(STAGE))
    assert main(["stage", str(path), "--dry-run", "--runs-dir", str(tmp_path / "runs")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("demcal: error: ") and err.count("\n") == 1
    assert re.search(match, err), err


def test_a_stage_without_a_target_says_where_to_give_one(tmp_path: Path, capsys) -> None:
    assert main(["stage", str(write(tmp_path, None)), "--dry-run"]) == 2
    assert "need a target: give target = <value> here or [targets] repose_angle_deg" in capsys.readouterr().err


def test_a_target_of_zero_is_refused_before_any_run(tmp_path: Path, capsys) -> None:
    # It had been accepted, and the validation divided by it after all the stage's runs.
    assert main(["stage", str(write(tmp_path, 0.0)), "--dry-run"]) == 2
    assert "target: repose_angle_deg = 0 has no relative error" in capsys.readouterr().err


def test_a_steepest_path_towards_no_target_is_refused_before_the_screening_runs(tmp_path: Path, capsys) -> None:
    # It had been refused only when the path was reached, after all the screening runs.
    text = STAGE.replace('"response_surface", "optimise", "validate"]', '"response_surface"]')
    text = text.split("[optimise]")[0]
    assert main(["stage", str(write(tmp_path, None, text)), "--dry-run"]) == 2
    assert "[steepest] direction = 'target' (the default) needs a target" in capsys.readouterr().err
    ascent = text.replace("[steepest]", '[steepest]\ndirection = "ascent"')
    assert stage.load_stage(write(tmp_path, None, ascent)).target is None


def test_shipped_stage_files_load() -> None:
    for path in (ROOT / "studies" / "calibrate-demo" / "repose-stalk.toml",
                 ROOT / "studies" / "paper" / "repose-stalk.toml"):
        cfg = stage.load_stage(path)
        assert [f.name for f in cfg.factors] == X and cfg.target == pytest.approx(39.08)
        assert [(f.low, f.high) for f in cfg.factors] == RANGES
        assert cfg.steps == ["screen", "steepest", "response_surface", "optimise", "validate"]
    cfg = stage.load_stage(ROOT / "studies" / "calibrate-demo" / "repose-stalk.toml")
    assert cfg.seeds == [1, 2, 3, 4] and cfg.options["response_surface"]["kind"] == "bbd"
    for profile in ("calibrate-demo", "paper"):  # the stalk-seed stage builds on its profile's stalk stage
        cfg = stage.load_stage(ROOT / "studies" / profile / "repose-mixture.toml")
        assert cfg.target == pytest.approx(44.63) and cfg.steps == ["response_surface", "optimise", "validate"]
        assert cfg.options["response_surface"]["half_width"] == 1.0  # the BBD spans the paper's ranges
        assert [u.stage.name for u in cfg.uses] == ["repose-stalk.toml"]
        assert all(u.stage.parent == cfg.path.parent for u in cfg.uses)


@pytest.mark.engine
@pytest.mark.slow
def test_a_short_stalk_stage_on_the_engine_resumes_without_rerunning(tmp_path: Path, engine) -> None:
    """Two stalk-stalk factors on the tiny heap: a 2^2 screen, a two-step steepest path, a face-centred
    CCD, the optimum and one validation run, on the real engine; a second call runs nothing. The
    ranges stay near the heap's reliable point (rolling friction 0.3, static friction 0.8): at
    rolling friction 0.4 a run and its retry left no measurable flank. Two seeds per point: with one,
    a point of the steepest path (0.8, 0.24) whose heap and its retry both held no angle left the
    path with a hole and stopped the stage."""
    from tests.test_interrupts_engine import small_heap

    from demcal.execution.backends import LocalBackend

    (tmp_path / "study.toml").write_text(small_heap("short-stage", "[1, 2]"))
    text = """
[stage]
study = "study.toml"
response = "repose_angle_deg"
target = 30.0
steps = ["screen", "steepest", "response_surface", "optimise", "validate"]

[factors]
"contacts.stalk-stalk.static_friction" = [0.7, 0.8]
"contacts.stalk-stalk.rolling_friction" = [0.2, 0.3]

[screen]
kind = "factorial"
min_factors = 2

[steepest]
steps = 2

[response_surface]
kind = "ccd"
alpha = "face"
half_width = 0.5
center = 1

[optimise]

[validate]
"""
    (tmp_path / "short.toml").write_text(text)
    cfg = stage.load_stage(tmp_path / "short.toml")
    root = tmp_path / "runs"
    summary = run_stage_resuming(cfg, engine, root)
    out = root / "short-stage" / "short"
    for name in ("screen_design.csv", "screen_effects.csv", "screen_factors.csv", "steepest_path.csv",
                 "surface_design.csv", "surface_coefficients.csv", "optimum.csv", "validation.csv",
                 "calibration.csv", "summary.json"):
        assert (out / name).is_file(), name
    results = pd.read_csv(out / "results.csv")
    # The study's own results table is the study's (here: none); the stage keeps its own.
    assert not (root / "short-stage" / "results.csv").exists()
    # At most 2 x (4 + 3 + 9 + 1) runs carry an angle (a failed run, or one whose heap held no angle,
    # has its retry with a new seed listed beside it).
    assert len(results) == summary["engine_runs"] and results.repose_angle_deg.notna().sum() <= 2 * (4 + 3 + 9 + 1)
    assert set(results.status) <= {"done", "failed"}
    assert summary["optimum"]["message"]
    calib = pd.read_csv(out / "calibration.csv").set_index("name")
    assert set(calib.index) == {SS + "static_friction", SS + "rolling_friction"}
    # Everything is on disk: the same stage again runs no engine.
    stamps = {p: p.stat().st_mtime for p in (root / "short-stage").glob("*/status.json")}
    again = stage.run_stage(cfg, engine, root, LocalBackend(2), stream=io.StringIO())
    assert again["calibration"] == summary["calibration"]
    assert {p: p.stat().st_mtime for p in (root / "short-stage").glob("*/status.json")} == stamps


@pytest.mark.parametrize(("change", "study_change", "match"), [
    # A condition series: the steps measure one condition set (a traceback after the screening once).
    ((), ("lift_speed = 0.1", "lift_speed = [0.04, 0.06]"), r"a stage calibrates one condition set; the study "
                                                              r"varies lift_speed"),
    # A whole-number factor: the steepest path puts it between its levels (96.19 segments once).
    ((("[factors]\n", '[factors]\n"conditions.segments" = [90, 100]\n'),), None, r"conditions.segments: a whole "
                                                                             r"number"),
    # A screening design without a residual for the steepest path's first-order fit: 2^(3-1) points of
    # three factors that go on.
    ((("".join(f'"{n}" = [{lo}, {hi}]\n' for n, (lo, hi) in zip(X[3:], RANGES[3:], strict=True))
       + '\n[screen]\nkind = "fractional"\ngenerators = "x5=x1*x2*x3, x6=x2*x3*x4"',
       '\n[screen]\nkind = "fractional"\ngenerators = "x3=x1*x2"'),), None,
     r"\[screen\]: the screening design has 4 points, and the steepest path's first-order fit of up to 3 "
     r"factors needs more than 4; add centre points"),
    # A rotatable CCD whose axial points would leave a range the parameter allows (restitution <= 1).
    ((('kind = "bbd"\nhalf_width = 0.5', 'kind = "ccd"\nhalf_width = 1.0'),
      (f'"{X[0]}" = [0.3, 0.7]', f'"{X[0]}" = [0.3, 0.95]')), None,
     r"\[response_surface\]: a rotatable CCD's axial points \(alpha 1.68\) can reach "
     r"contacts.stalk-stalk.restitution = 1.172"),
])
def test_what_a_stage_cannot_run_is_refused_before_anything_runs(tmp_path: Path, change, study_change,
                                                                  match: str) -> None:
    text = STAGE
    for old, new in change:
        text = text.replace(old, new)
    path = write(tmp_path, 30.0, text)
    if study_change:
        study = tmp_path / "study.toml"
        study.write_text(study.read_text().replace(*study_change))
    with pytest.raises(DemcalError, match=match):
        stage.load_stage(path)


def test_two_stages_of_one_name_on_one_study_do_not_overwrite_each_other(tmp_path: Path) -> None:
    first = write(tmp_path, 30.0)
    run(first, tmp_path)
    (tmp_path / "b").mkdir()
    other = tmp_path / "b" / "other.toml"  # another file, the same study, named as the first
    other.write_text(STAGE.replace('[stage]\nstudy = "study.toml"', '[stage]\nstudy = "../study.toml"\nname = "stage"'))
    with pytest.raises(DemcalError, match=r"holds the tables of the stage .*stage.toml, which has the same name "
                                          r"\('stage'\) on this study as .*other.toml"):
        run(other, tmp_path)


@pytest.mark.parametrize("name", ["../../../escaped", "a b/c", "diagnosis", "slurm", "results.csv", "4b720e38ab963fa2"])
def test_a_stage_name_that_is_no_folder_of_the_studys_runs_is_refused(tmp_path: Path, name: str) -> None:
    # "../../../escaped" had written its results.csv outside the runs folder, even in a dry run;
    # "diagnosis" had taken the study's diagnosis folder.
    path = write(tmp_path, 30.0, STAGE.replace('[stage]\n', f'[stage]\nname = "{name}"\n', 1))
    with pytest.raises(DemcalError, match=r"\[stage\] name: .* is no name for the stage's folder"):
        stage.load_stage(path)


def test_a_file_given_to_the_wrong_command_says_which_command_it_is_for(tmp_path: Path) -> None:
    path = write(tmp_path, 30.0)
    with pytest.raises(DemcalError, match=r"a study file \(it has \[study\]\), not a stage: run it with `demcal run"):
        stage.load_stage(tmp_path / "study.toml")
    from demcal.experiments import load_study

    with pytest.raises(DemcalError, match=r"a stage file \(it has \[stage\]\), not a study: run it with `demcal stage"):
        load_study(path)
    scenarios = Path(__file__).parents[1] / "studies" / "scenarios"
    for name in ("scenarios.toml", "general.toml"):
        hint = rf"a scenario file .*: check it with `demcal scenarios check {scenarios / name}`"
        with pytest.raises(DemcalError, match=hint):
            load_study(scenarios / name)
        with pytest.raises(DemcalError, match=hint):
            stage.load_stage(scenarios / name)
    (tmp_path / "lost.toml").write_text(STAGE.replace('study = "study.toml"', 'study = "lost-study.toml"'))
    with pytest.raises(DemcalError, match=r"lost.toml \[stage\] study: .*lost-study.toml not found"):
        stage.load_stage(tmp_path / "lost.toml")
    (tmp_path / "self.toml").write_text(STAGE + '\n[[uses]]\nstage = "self.toml"\n')
    with pytest.raises(DemcalError, match=r"\[\[uses\]\] 1 stage: names this stage itself"):
        stage.load_stage(tmp_path / "self.toml")
    (tmp_path / "typo.toml").write_text(STAGE.replace(f'"{X[0]}"', '"contacts.stalk-stalk.restitutoin"'))
    with pytest.raises(DemcalError, match=r"not a parameter of experiment repose \(did you mean "
                                          r"contacts.stalk-stalk.restitution"):
        stage.load_stage(tmp_path / "typo.toml")


def mixture_stage_beside_its_studies(tmp_path: Path) -> str:
    """The demo's mixture stage file's text, with copies of its study and of the stalk stage's study (as
    far as it is read at load) in `tmp_path`."""
    for name in ("mixture.toml", "repose.toml"):
        (tmp_path / name).write_text((ROOT / "studies" / "calibrate-demo" / name).read_text())
    (tmp_path / "repose-stalk.toml").write_text('[stage]\nstudy = "repose.toml"\n')
    return (ROOT / "studies" / "calibrate-demo" / "repose-mixture.toml").read_text()


def test_a_stage_factor_the_deck_does_not_use_is_refused_as_a_study_factor_is(tmp_path: Path) -> None:
    # The mixture deck has no cohesion: a stage had accepted the factor and would have spent its whole
    # design on it, where `demcal run` refused it.
    mixture = mixture_stage_beside_its_studies(tmp_path)
    first = next(line for line in mixture.splitlines() if line.startswith('"contacts.'))
    (tmp_path / "s.toml").write_text(mixture.replace(first, '"physics.cohesion_energy_density" = [0.0, 5e4]'))
    with pytest.raises(DemcalError, match=r"s\.toml \[factors\] physics\.cohesion_energy_density: experiment "
                                          r"mixture does not use \[physics\] cohesion_energy_density"):
        stage.load_stage(tmp_path / "s.toml")


def test_a_stage_range_whose_corner_cannot_run_is_named_at_load(tmp_path: Path) -> None:
    # A seed fraction up to 0.95 overfills the tube at its upper end: the dry run, which renders the
    # centre point only, had passed it, and the stage failed later naming the study's [mixture].
    mixture = mixture_stage_beside_its_studies(tmp_path)
    (tmp_path / "mixture.toml").write_text((tmp_path / "mixture.toml").read_text().replace(
        "seed_mass_fraction = 0.37", "seed_mass_fraction = 0.5"))
    wide = mixture.replace('"contacts.stalk-seed.rolling_friction" = [0.3, 0.6] # x9',
                           '"contacts.stalk-seed.rolling_friction" = [0.3, 0.6] # x9\n'
                           '"conditions.seed_mass_fraction" = [0.3, 0.95]')
    (tmp_path / "s.toml").write_text(wide)
    with pytest.raises(DemcalError, match=r"s\.toml \[factors\]: the box's corner .*conditions\.seed_mass_fraction = "
                                          r"0\.95 cannot run: .*would fill"):
        stage.load_stage(tmp_path / "s.toml")
    (tmp_path / "s.toml").write_text(wide.replace("[0.3, 0.95]", "[0.3, 0.5]"))
    assert len(stage.load_stage(tmp_path / "s.toml").factors) == 4


def test_the_dry_run_states_each_steps_engine_runs(tmp_path: Path) -> None:
    # It had said only that the centre point's runs render, which read as the stage's size.
    from demcal.calibration.stage import planned_runs

    cfg = stage.load_stage(write(tmp_path))
    # 2^(6-2) screening; a path of the centre and 4 steps to the box's edge (it had been said to stop
    # early there, which it never does); a BBD of the 3 factors that go on, with 3 centre points; the
    # validation point; each x 2 seeds.
    assert planned_runs(cfg, 2) == [("screen", 32, 32), ("steepest", 10, 10), ("response_surface", 30, 30),
                                    ("validate", 2, 2)]
    loose = stage.load_stage(write(tmp_path, text=STAGE.replace("min_factors = 3\nmax_factors = 3", "min_factors = 3")))
    assert planned_runs(loose, 1)[2] == ("response_surface", 15, 6 * 5 * 2 + 3)  # BBD of 3 to 6 factors


def test_the_pure_error_counts_the_runs_that_measured_the_response_not_every_run():
    """A heap too flat for an angle gives none: the point's standard error comes from the angles its
    other runs gave, and so must the count the pure error multiplies it back by. Counting every run had
    inflated the pooled sd (here by sqrt(3/2) at the point with one angle missing)."""
    from demcal.calibration.evaluator import summarise
    from demcal.calibration.steps import measure, pure_error

    runs = pd.DataFrame({"point": [0, 0, 0, 1, 1, 1], "condition": 0, "seed": [1, 2, 3] * 2,
                         "run_id": list("abcdef"), "replicate": [1, 2, 3] * 2, "retry": 0,
                         "angle": [10.0, 12.0, math.nan, 20.0, 22.0, 24.0]})
    table = summarise(runs, ["angle"])
    assert list(table["n"]) == [3, 3] and list(table["angle_n"]) == [2, 3]

    class Recorded:  # the two points' runs, as the evaluator summarises them
        def evaluate(self, points, conditions=None):
            return table

    data = measure(Recorded(), pd.DataFrame({"x": [0.0, 1.0]}), [doe.Factor("x", 0.0, 1.0)], "angle")
    assert list(data["n"]) == [2, 3]
    sd, dof = pure_error(data, "angle")
    # Point 0: s^2 = 2 on 1 dof; point 1: s^2 = 4 on 2 dof.
    assert dof == 3 and sd == pytest.approx(math.sqrt((2.0 + 2 * 4.0) / 3))
