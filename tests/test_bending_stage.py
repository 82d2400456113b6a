"""The stiffness calibration stage, a stage of the stage engine (its bracket step, a CCD, the optimum,
a validation run): its logic on a synthetic force law, and one real short stage."""

from __future__ import annotations

import io
import json
import shutil
from pathlib import Path

import pandas as pd
import pytest
from tests.conftest import BENDING_STAGE, SHORT_BENDING
from tests.stage_doubles import PolynomialEvaluator

from demcal.calibration import stage
from demcal.calibration.steps import find_bracket
from demcal.cli import main
from demcal.errors import DemcalError
from demcal.execution.backends import LocalBackend

KN = "conditions.bond_normal_stiffness"
KT = "conditions.bond_tangential_stiffness"
STUDY = SHORT_BENDING + """
bond_normal_stiffness = 5e8
bond_tangential_stiffness = 5e8
"""
STAGE = BENDING_STAGE  # the shipped stage's steps on the paper's Table 3 range


def _files(tmp: Path, target: float, bracket: str = "", stage_text: str = STAGE) -> Path:
    (tmp / "short.toml").write_text(STUDY + f"\n[targets]\nslope_force_N = {target}\n")
    path = tmp / "stage.toml"
    path.write_text('[stage]\nstudy = "short.toml"\n' + stage_text + ("\n[bracket]\n" + bracket if bracket else ""))
    return path


def test_seeds_for_a_deck_without_a_random_element_are_refused_for_what_they_are(tmp_path: Path) -> None:
    """Two seeds of the bending deck render one run; the runner's words had been "identical inputs (seed 1
    vs 2): give distinct seeds", which they were."""
    path = _files(tmp_path, 0.02)
    path.write_text(path.read_text().replace('study = "short.toml"\n', 'study = "short.toml"\nseeds = [1, 2]\n'))
    with pytest.raises(DemcalError, match=r"\[stage\] seeds: the bending deck has no random element"):
        stage.run_stage(stage.load_stage(path), None, tmp_path / "runs", None, stream=io.StringIO(), dry_run=True,
                        evaluator=lambda study: PolynomialEvaluator({"slope_force_N": lambda p: 0.02}))


def test_find_bracket() -> None:
    assert find_bracket([1, 2, 3, 4], [-0.5, -0.1, 0.2, 0.4]) == (1, 2)
    assert find_bracket([1, 2, 3], [0.3, 0.1, -0.2]) == (1, 2)
    assert find_bracket([1, 2, 3], [-0.3, -0.2, -0.1]) is None


@pytest.mark.parametrize(("target", "bracket", "text", "match"), [
    (0.02, "levels = 1\n", STAGE, r"\[bracket\] levels: must be >= 2"),
    (0.02, "wobble = 1\n", STAGE, "unknown key 'wobble'"),
    (0.02, "refine_ratio = 8\n", STAGE, "refine_ratio"),
    (0.02, "", STAGE.replace('"slope_force_N"', '"peak_force"'), "'peak_force' is not a response"),
    (0.0, "", STAGE, "slope_force_N = 0 has no relative error to judge a point by"),
    (-1.0, "", STAGE,  # no force is negative
     r"\[targets\] slope_force_N: slope_force_N = -1 is outside its physical range \[0, inf\)"),
    (0.02, "", STAGE.replace(f'"{KT}" = [1e8, 1.1e9]', '"conditions.damping_ratio" = [0.0, 0.5]'),
     "damping_ratio: the bracket step continues its path proportionally and needs a range above 0"),
    (0.02, "", STAGE.replace('["bracket", ', '["bracket", "steepest", '), "'steepest' needs 'screen'"),
])
def test_stage_file_validation(tmp_path: Path, target: float, bracket: str, text: str, match: str) -> None:
    with pytest.raises(DemcalError, match=match):
        stage.load_stage(_files(tmp_path, target, bracket, text))


def force_law() -> PolynomialEvaluator:
    """'Runs' whose force follows F = c (kn + 0.5 kt): the stage's logic without the engine."""
    return PolynomialEvaluator({"slope_force_N": lambda p: 6e-6 * (p[KN] + 0.5 * p[KT]) / 1e6})


def _run(path: Path, root: Path) -> dict:
    return stage.run_stage(stage.load_stage(path), None, root, None, stream=io.StringIO(),
                           evaluator=lambda study: force_law())


def test_stage_logic_extends_refines_and_meets_target(tmp_path: Path) -> None:
    summary = _run(_files(tmp_path, 0.683), tmp_path / "runs")
    br = summary["bracket"]
    # Table 3 levels give at most 0.0099 N: the path is extended, then refined.
    assert br["extensions"] >= 1 and br["refinements"] >= 1
    lo, hi = br["box"][KN]
    assert br["box"][KT] == [lo, hi] and hi / lo <= 2.5
    k_equal = 0.683 / 6e-6 * 1e6 / 1.5
    assert lo <= k_equal <= hi
    # The solution meets the target on the (here exactly linear) force law.
    kn, kt = summary["calibration"][KN], summary["calibration"][KT]
    assert 6e-6 * (kn + 0.5 * kt) / 1e6 == pytest.approx(0.683, rel=1e-4)
    assert summary["validation"]["measured"] == pytest.approx(0.683, rel=1e-4)
    assert summary["reachable"] is True
    folder = tmp_path / "runs" / "bend-short" / "stage"
    ladder = pd.read_csv(folder / "bracket.csv")
    assert list(ladder[KN][:6]) == [1e8, 3e8, 5e8, 7e8, 9e8, 1.1e9]
    assert (ladder[KN] == ladder[KT]).all()
    assert list(ladder.columns) == ["phase", KN, KT, "slope_force_N", "slope_force_N_se", "n", "relative_error",
                                    "abs_relative_error_pct", "run_ids"]
    assert set(ladder.phase) == {"ladder", "extension", "refine1"} | set(ladder.phase)
    design = pd.read_csv(folder / "surface_design.csv")
    assert len(design) == 13 and (design.point_type == "center").sum() == 5
    assert design[f"{KN}_coded"].abs().max() == pytest.approx(2**0.5)
    assert design[KN].min() < lo < hi < design[KN].max()  # the axial points reach beyond the bracket
    assert (folder / "surface_coefficients.csv").is_file() and (folder / "optimum.csv").is_file()
    assert json.loads((folder / "summary.json").read_text())["reachable"] is True
    calib = pd.read_csv(folder / "calibration.csv")
    assert list(calib.name) == [KN, KT] and list(calib.unit) == ["N/m3", "N/m3"]
    assert calib.value.iloc[0] == pytest.approx(kn, rel=1e-5)


def test_stage_gives_up_with_a_clear_message(tmp_path: Path) -> None:
    with pytest.raises(DemcalError, match=r"never reached the target 1e\+06 .* after 1 extensions"):
        _run(_files(tmp_path, 1e6, "max_extensions = 1\n"), tmp_path / "runs")
    # The ladder so far is on disk, for a look at how far it got.
    assert len(pd.read_csv(tmp_path / "runs" / "bend-short" / "stage" / "bracket.csv")) == 7


def test_a_deterministic_deck_runs_one_seed(tmp_path: Path) -> None:
    path = _files(tmp_path, 0.683)
    (tmp_path / "short.toml").write_text((tmp_path / "short.toml").read_text().replace(
        '[study]\n', '[study]\nseeds = [1, 2, 3]\n', 1))
    seen = []

    def evaluator(study):
        seen.append(list(study.seeds))
        return force_law()

    stage.run_stage(stage.load_stage(path), None, tmp_path / "runs", None, stream=io.StringIO(), evaluator=evaluator)
    assert seen == [[1]]


@pytest.mark.engine
def test_short_stage_on_the_engine(tmp_path: Path) -> None:
    if shutil.which("liggghts") is None:
        pytest.skip("LIGGGHTS not installed")
    from demcal.engine.binary import find_engine

    path = _files(tmp_path, 0.02, "levels = 2\n", STAGE.replace("= [1e8, 1.1e9]", "= [5e8, 1e9]"))
    summary = stage.run_stage(stage.load_stage(path), find_engine(), tmp_path / "runs", LocalBackend(2),
                              stream=io.StringIO())
    assert summary["bracket"]["extensions"] == 1
    # The validation run at the calibrated point meets the target within 1%.
    assert summary["validation"]["measured"] == pytest.approx(0.02, rel=0.01)
    results = pd.read_csv(tmp_path / "runs" / "bend-short" / "stage" / "results.csv")
    assert len(results) == summary["engine_runs"] and (results.status == "done").all()


def test_shipped_study_and_stage_files_load() -> None:
    from demcal.experiments import load_study
    from demcal.experiments.bending.experiment import Bending

    root = Path(__file__).resolve().parents[1] / "studies" / "bending"
    cfg = stage.load_stage(root / "stage.toml")
    assert cfg.target == pytest.approx(0.683)
    assert cfg.steps == ["bracket", "response_surface", "optimise", "validate"]
    assert [(f.name, f.low, f.high) for f in cfg.factors] == [(KN, 1e8, 1.1e9), (KT, 1e8, 1.1e9)]
    assert cfg.options["bracket"]["levels"] == 6
    study = load_study(cfg.study_path)
    files = Bending().inputs(study.cases()[0])
    assert {"in.deck", "stalk.data", "bending.json"} <= set(files)
    meshes = sorted(name for name in files if name.startswith("meshes/"))
    assert [m.rsplit("-", 1)[0] for m in meshes] == ["meshes/bending-indenter", "meshes/bending-support-left",
                                                      "meshes/bending-support-right"]


def test_command_line_errors_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "stage.toml"
    bad.write_text("[stage]\n")
    assert main(["stage", str(bad)]) == 2
    assert "missing value" in capsys.readouterr().err
    assert main(["stage", str(tmp_path / "none.toml")]) == 2


def test_a_stage_file_of_any_name_writes_where_the_report_reads(tmp_path: Path) -> None:
    # The folder is the stage file's stem, as for every stage: a file not named stage.toml was once
    # written to stage/ and reported "not run yet".
    from demcal.report.calibration_page import read_stage, write_calibration_report

    path = _files(tmp_path, 0.683).rename(tmp_path / "stiffness.toml")
    _run(path, tmp_path / "runs")
    assert (tmp_path / "runs" / "bend-short" / "stiffness" / "calibration.csv").is_file()
    view = read_stage(path, tmp_path / "runs")
    assert view.summary is not None and view.calibration is not None
    assert view.table("bracket.csv") is not None and view.command == f"demcal stage {path}"
    page = write_calibration_report([path], tmp_path / "runs", tmp_path / "page")
    html = page["html"].read_text()
    assert "The ladder bracketed the target between" in html and "Ladder towards the target" in html


def test_a_folder_written_by_the_former_bending_stage_reads_as_not_run(tmp_path: Path) -> None:
    # Its summary had "bracket": [lo, hi] and no stage_file: the page names the command again (which
    # finds the runs on disk) instead of failing on the old form.
    from demcal.report.calibration_page import read_stage

    path = _files(tmp_path, 0.683)
    _run(path, tmp_path / "runs")
    folder = tmp_path / "runs" / "bend-short" / "stage"
    (folder / "summary.json").write_text(json.dumps({"bracket": [1e9, 2e9], "kn": 1.5e9, "kt": 1.5e9}))
    view = read_stage(path, tmp_path / "runs")
    assert view.summary is None and view.command.startswith(f"demcal stage {path}")
