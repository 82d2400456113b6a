"""Every study and stage file shipped in studies/ is valid: a study loads, and a stage plans its first
runs without the engine (or, when it builds on an earlier stage that has not run, names what to run)."""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from demcal.experiments import load_study

ROOT = Path(__file__).resolve().parents[1]
FILES = sorted((ROOT / "studies").rglob("*.toml"))


def _kind(path: Path) -> str:
    return next((k for k in ("study", "stage") if k in tomllib.loads(path.read_text())), "")


STUDIES = [p for p in FILES if _kind(p) == "study"]
STAGES = [p for p in FILES if _kind(p) == "stage"]


def _id(path: Path) -> str:
    return str(path.relative_to(ROOT / "studies"))


def test_the_shipped_files_are_found():
    assert len(STUDIES) >= 8 and len(STAGES) >= 6


@pytest.mark.parametrize("path", STUDIES, ids=_id)
def test_every_shipped_study_loads(path):
    study = load_study(path)
    assert study.cases()


@pytest.mark.parametrize("path", STAGES, ids=_id)
def test_every_shipped_stage_plans_its_runs(path, tmp_path):
    stage = tomllib.loads(path.read_text())
    out = subprocess.run([sys.executable, "-m", "demcal.cli", "stage", str(path), "--dry-run",
                          "--runs-dir", str(tmp_path)], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    if stage.get("uses"):
        # Its earlier stage has not run in this empty runs folder: checked all the same, and the plan
        # says what produces the earlier result.
        assert "not there yet:" in out.stdout and "calibration.csv" in out.stdout, out.stdout
