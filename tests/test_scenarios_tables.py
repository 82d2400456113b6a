"""`demcal scenarios record --tables-only`: the measurement and signal-to-noise tables written again
from the recorded pools and designs, with no engine (docs/scenarios.md, "What is recorded")."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
from tests.conftest import demcal_cli

SCEN = Path(__file__).resolve().parents[1] / "studies" / "scenarios"


@pytest.fixture
def copy(tmp_path: Path) -> Path:
    shutil.copytree(SCEN, tmp_path / "scenarios")
    return tmp_path / "scenarios"


def test_the_tables_written_again_are_the_recorded_ones(copy, tmp_path):
    """The committed measurements and signal-to-noise of a scenario are what its pool gives: written again
    from it they come out byte for byte (a lab's realisation is drawn with a fixed seed)."""
    for table in ("measurements", "snr"):
        (copy / "recorded" / f"cohesion-heap-size-{table}.csv").unlink()
    done = demcal_cli("scenarios", "record", str(copy / "scenarios.toml"), "--tables-only", "--only",
                      "cohesion-heap-size", "--runs-dir", str(tmp_path / "runs"))
    assert done.returncode == 0, done.stderr[-2000:]
    for table in ("measurements", "snr"):
        name = f"cohesion-heap-size-{table}.csv"
        assert (copy / "recorded" / name).read_text() == (SCEN / "recorded" / name).read_text(), name
    assert not (tmp_path / "runs").exists() or not any((tmp_path / "runs").rglob("in.deck"))


def test_a_response_the_pool_lacks_is_named(copy, tmp_path):
    study = copy / "heap-size.toml"
    text = study.read_text()
    study.write_text(text.replace("\nresponses = [", '\nresponses = ["repose_angle_sd_deg", ', 1))
    assert study.read_text() != text
    drop_column(copy / "recorded" / "cohesion-heap-size-pool.csv", "repose_angle_sd_deg")
    done = demcal_cli("scenarios", "record", str(copy / "scenarios.toml"), "--tables-only", "--only",
                      "cohesion-heap-size", "--runs-dir", str(tmp_path / "runs"))
    assert done.returncode != 0
    assert "cohesion-heap-size-pool.csv has no column repose_angle_sd_deg" in done.stderr, done.stderr[-2000:]


def drop_column(path: Path, column: str) -> None:
    lines = path.read_text().splitlines()
    at = lines[0].split(",").index(column)
    path.write_text("\n".join(",".join(c for i, c in enumerate(line.split(",")) if i != at) for line in lines) + "\n")


def test_a_response_the_designs_lack_is_named_and_nothing_is_written(copy, tmp_path):
    drop_column(copy / "recorded" / "heap-size-simulations.csv", "heap_mean_height_m")
    before = (copy / "recorded" / "cohesion-heap-size-measurements.csv").read_text()
    done = demcal_cli("scenarios", "record", str(copy / "scenarios.toml"), "--tables-only", "--only",
                      "cohesion-heap-size", "--runs-dir", str(tmp_path / "runs"))
    assert done.returncode != 0
    assert "heap-size-simulations.csv: no column 'heap_mean_height_m'" in done.stderr, done.stderr[-2000:]
    assert "Traceback" not in done.stderr
    assert (copy / "recorded" / "cohesion-heap-size-measurements.csv").read_text() == before


def test_the_record_modes_exclude_each_other(tmp_path):
    done = demcal_cli("scenarios", "record", str(SCEN / "scenarios.toml"), "--tables-only", "--pools-only")
    assert done.returncode != 0
    assert "--pools-only and --tables-only exclude each other" in done.stderr, done.stderr[-2000:]
    done = demcal_cli("scenarios", "check", str(SCEN / "scenarios.toml"), "--tables-only")
    assert done.returncode != 0 and "--tables-only applies to `scenarios record`" in done.stderr


def test_run_options_are_refused_where_nothing_runs():
    done = demcal_cli("scenarios", "record", str(SCEN / "scenarios.toml"), "--tables-only", "--backend", "slurm")
    assert done.returncode != 0
    assert "--backend slurm: `scenarios record --tables-only` runs no engine" in done.stderr, done.stderr[-2000:]
