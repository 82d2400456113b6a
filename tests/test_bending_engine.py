"""Real LIGGGHTS bending runs of a short stalk through the runner."""

from __future__ import annotations

import shutil
from pathlib import Path

import pandas as pd
import pytest
from tests.conftest import SHORT_BENDING

from demcal.engine.binary import find_engine
from demcal.execution import runner
from demcal.execution.backends import LocalBackend
from demcal.experiments import load_study

pytestmark = pytest.mark.engine

SHORT_STUDY = SHORT_BENDING + """
outer_diameter = 0.00445
wall_thickness = 0.0005
bond_normal_stiffness = [5e8, 1e9]
bond_tangential_stiffness = [5e8, 1e9]
"""


@pytest.fixture(scope="module")
def short_results(tmp_path_factory: pytest.TempPathFactory) -> pd.DataFrame:
    if shutil.which("liggghts") is None:
        pytest.skip("LIGGGHTS not installed")
    tmp = tmp_path_factory.mktemp("bending")
    path = tmp / "short.toml"
    path.write_text(SHORT_STUDY)
    study = load_study(path)
    table = runner.run_study(study, find_engine(), tmp / "runs", scheduler=LocalBackend(2))
    table.attrs["runs"] = str(tmp / "runs" / study.name)
    return table


def _row(table: pd.DataFrame, kn: float, kt: float) -> pd.Series:
    sel = table[(table.bond_normal_stiffness == kn) & (table.bond_tangential_stiffness == kt)]
    assert len(sel) == 1
    return sel.iloc[0]


def test_runs_complete_with_smooth_linear_curves(short_results: pd.DataFrame) -> None:
    assert list(short_results.status) == ["done"] * 4, short_results.reason.tolist()
    assert (short_results.linear_r2 > 0.98).all()
    assert (short_results.lost_fraction == 0).all()


def test_force_proportional_to_bond_stiffness(short_results: pd.DataFrame) -> None:
    soft = _row(short_results, 5e8, 5e8)
    stiff = _row(short_results, 1e9, 1e9)
    for col in ("force_at_deflection_N", "slope_force_N"):
        assert stiff[col] / soft[col] == pytest.approx(2.0, rel=0.05)
    # Each stiffness on its own raises the force, by less than doubling both.
    kn_only = _row(short_results, 1e9, 5e8).slope_force_N
    kt_only = _row(short_results, 5e8, 1e9).slope_force_N
    assert soft.slope_force_N < kn_only < stiff.slope_force_N
    assert soft.slope_force_N < kt_only < stiff.slope_force_N


def test_agrees_with_beam_theory(short_results: pd.DataFrame) -> None:
    # Stated tolerance (docs/bending.md): 6% between the fitted slope of the discrete stalk and the
    # equivalent Timoshenko beam (bending + shear) on this 40 mm span.
    for _, row in short_results.iterrows():
        assert row.slope_force_N == pytest.approx(row.beam_force_N, rel=0.06)
        assert row.force_at_deflection_N == pytest.approx(row.beam_force_N, rel=0.06)


def test_run_record_and_plot(short_results: pd.DataFrame, tmp_path: Path) -> None:
    from demcal.experiments.bending.experiment import Bending

    row = _row(short_results, 5e8, 5e8)
    # Automatic mass scaling makes the stalk's first mode complete 3 periods before the target.
    assert row.quasi_static_periods == pytest.approx(3.0)
    assert 0 < row.mass_scale < 1
    run_dir = Path(short_results.attrs["runs"]) / row.run_id
    assert (run_dir / "force_deflection.csv").is_file() and (run_dir / "bending.json").is_file()
    png = tmp_path / "curve.png"
    Bending().plot(run_dir, png, title="short stalk")
    assert png.stat().st_size > 5000


@pytest.mark.slow
def test_full_size_stalk_matches_beam_theory(tmp_path: Path) -> None:
    """The paper's geometry (250 mm stalk, 150 mm span) at a stiffness near the calibrated one."""
    if shutil.which("liggghts") is None:
        pytest.skip("LIGGGHTS not installed")
    src = Path(__file__).resolve().parents[1] / "studies" / "bending" / "bending.toml"
    text = src.read_text().replace("bond_normal_stiffness = 5e8", "bond_normal_stiffness = 4e12").replace(
        "bond_tangential_stiffness = 6.35e8", "bond_tangential_stiffness = 4e12")
    path = tmp_path / "full.toml"
    path.write_text(text)
    table = runner.run_study(load_study(path), find_engine(), tmp_path / "runs")
    row = table.iloc[0]
    assert row.status == "done", row.reason
    assert row.linear_r2 > 0.99
    assert row.slope_force_N == pytest.approx(row.beam_force_N, rel=0.06)
    assert row.force_at_deflection_N == pytest.approx(row.beam_force_N, rel=0.06)
