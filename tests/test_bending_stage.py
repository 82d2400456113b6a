"""The stiffness calibration stage: its logic on a synthetic force law, and one real short stage."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import pandas as pd
import pytest
from tests.conftest import SHORT_BENDING
from tests.stage_doubles import PolynomialEvaluator

from demcal.calibration import bending_stage as calibrate
from demcal.cli import main
from demcal.core.errors import DemcalError
from demcal.execution.backends import LocalBackend

STUDY = SHORT_BENDING + """
bond_normal_stiffness = 5e8
bond_tangential_stiffness = 5e8
"""


def _files(tmp: Path, target: float, stage: str) -> Path:
    (tmp / "short.toml").write_text(STUDY + f"\n[targets]\nslope_force_N = {target}\n")
    path = tmp / "stage.toml"
    path.write_text('[stage]\nstudy = "short.toml"\n' + stage)
    return path


def test_find_bracket() -> None:
    assert calibrate.find_bracket([1, 2, 3, 4], [-0.5, -0.1, 0.2, 0.4]) == (1, 2)
    assert calibrate.find_bracket([1, 2, 3], [0.3, 0.1, -0.2]) == (1, 2)
    assert calibrate.find_bracket([1, 2, 3], [-0.3, -0.2, -0.1]) is None


@pytest.mark.parametrize(("text", "match"), [
    ('levels = [3e8, 1e8]\n', "must increase"),
    ('levels = [1e8]\n', "at least two"),
    ('wobble = 1\n', "unknown key 'wobble'"),
    ('response = "peak_force_N"\n', "response"),
    ('refine_ratio = 8\n', "refine_ratio"),
])
def test_stage_file_validation(tmp_path: Path, text: str, match: str) -> None:
    with pytest.raises(DemcalError, match=match):
        calibrate.load_stage(_files(tmp_path, 0.02, text))


def fake_evaluator(study: Any, engine: Any, root: Any, backend: Any, stream: Any = None) -> PolynomialEvaluator:
    """Evaluator whose 'runs' follow F = c (kn + 0.5 kt), to test the stage's logic without the engine."""
    return PolynomialEvaluator({"slope_force_N": lambda p: 6e-6 * (p[calibrate.KN] + 0.5 * p[calibrate.KT]) / 1e6})


def test_stage_logic_extends_refines_and_meets_target(tmp_path: Path,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(calibrate, "Evaluator", fake_evaluator)
    cfg = calibrate.load_stage(_files(tmp_path, 0.683, ""))
    summary = calibrate.run_stage(cfg, engine=None, root=tmp_path / "runs", backend=LocalBackend(1))  # type: ignore[arg-type]
    # Table 3 levels give at most 0.0099 N: the path is extended, then refined.
    assert summary["extensions"] >= 1 and summary["refinements"] >= 1
    lo, hi = summary["bracket"]
    assert hi / lo <= 2.5
    k_equal = 0.683 / 6e-6 * 1e6 / 1.5
    assert lo <= k_equal <= hi
    # The solution meets the target on the (here exactly linear) force law.
    assert 6e-6 * (summary["kn"] + 0.5 * summary["kt"]) / 1e6 == pytest.approx(0.683, rel=1e-4)
    assert summary["verified"] == pytest.approx(0.683, rel=1e-4)
    stage_dir = tmp_path / "runs" / "bend-short" / "stage"
    ascent = pd.read_csv(stage_dir / "ascent.csv")
    assert list(ascent.kn[:6]) == [1e8, 3e8, 5e8, 7e8, 9e8, 1.1e9]
    assert (ascent.kn == ascent.kt).all()
    assert list(ascent.columns) == ["phase", "kn", "kt", "response", "relative_error", "abs_relative_error_pct",
                                    "run_id"]
    ccd = pd.read_csv(stage_dir / "ccd.csv")
    assert len(ccd) == 13 and (ccd.point_type == "center").sum() == 5
    assert ccd.kn_coded.abs().max() == pytest.approx(2**0.5)
    assert {"slope_force_N", "relative_error", "run_id"} <= set(ccd.columns)
    assert (stage_dir / "ccd_coefficients.csv").is_file() and (stage_dir / "solution.csv").is_file()
    assert json.loads((stage_dir / "summary.json").read_text())["reachable"] is True
    calib = pd.read_csv(stage_dir / "calibration.csv")
    assert list(calib.name) == [calibrate.KN, calibrate.KT] and list(calib.unit) == ["N/m3", "N/m3"]
    assert calib.value.iloc[0] == pytest.approx(summary["kn"], rel=1e-5)


def test_stage_gives_up_with_a_clear_message(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(calibrate, "Evaluator", fake_evaluator)
    cfg = calibrate.load_stage(_files(tmp_path, 1e6, "max_extensions = 1\n"))
    with pytest.raises(DemcalError, match="never reached the target"):
        calibrate.run_stage(cfg, engine=None, root=tmp_path / "runs", backend=LocalBackend(1))  # type: ignore[arg-type]


@pytest.mark.engine
def test_short_stage_on_the_engine(tmp_path: Path) -> None:
    if shutil.which("liggghts") is None:
        pytest.skip("LIGGGHTS not installed")
    from demcal.engine.binary import find_engine

    cfg = calibrate.load_stage(_files(tmp_path, 0.02, "levels = [5e8, 1e9]\n"))
    summary = calibrate.run_stage(cfg, find_engine(), tmp_path / "runs", backend=LocalBackend(2))
    assert summary["extensions"] == 1
    # The verification run at the calibrated point meets the target within 1%.
    assert summary["verified"] == pytest.approx(0.02, rel=0.01)
    results = pd.read_csv(tmp_path / "runs" / "bend-short" / "results.csv")
    assert len(results) == summary["engine_runs"] and (results.status == "done").all()


def test_shipped_study_and_stage_files_load() -> None:
    from demcal.experiments import load_study
    from demcal.experiments.bending.experiment import Bending

    root = Path(__file__).resolve().parents[1] / "studies" / "bending"
    cfg = calibrate.load_stage(root / "stage.toml")
    study = load_study(cfg.study_path)
    assert calibrate.stage_target(study, cfg.response) == pytest.approx(0.683)
    assert cfg.levels == [1e8, 3e8, 5e8, 7e8, 9e8, 1.1e9]
    files = Bending().inputs(study.cases()[0])
    assert {"in.deck", "stalk.data", "bending.json"} <= set(files)
    meshes = sorted(name for name in files if name.startswith("meshes/"))
    assert [m.rsplit("-", 1)[0] for m in meshes] == ["meshes/bending-indenter", "meshes/bending-support-left",
                                                      "meshes/bending-support-right"]


def test_command_line_errors_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "stage.toml"
    bad.write_text("[stage]\n")
    assert main(["bending-stage", str(bad)]) == 2
    assert "missing value 'study'" in capsys.readouterr().err
    assert main(["bending-stage", str(tmp_path / "none.toml")]) == 2


def test_a_stage_file_of_any_name_writes_where_the_report_reads(tmp_path: Path,
                                                                monkeypatch: pytest.MonkeyPatch) -> None:
    # The folder is the stage file's stem, as for every stage: a file not named stage.toml was once
    # written to stage/ and reported "not run yet".
    from demcal.report.calibration_page import read_stage

    monkeypatch.setattr(calibrate, "Evaluator", fake_evaluator)
    path = _files(tmp_path, 0.683, "").rename(tmp_path / "stiffness.toml")
    calibrate.run_stage(calibrate.load_stage(path), engine=None, root=tmp_path / "runs",  # type: ignore[arg-type]
                        backend=LocalBackend(1))
    assert (tmp_path / "runs" / "bend-short" / "stiffness" / "calibration.csv").is_file()
    view = read_stage(path, tmp_path / "runs")
    assert view.summary is not None and view.calibration is not None
