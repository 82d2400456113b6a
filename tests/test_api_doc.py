"""docs/api.md: its Python cells run, in order and in one namespace, on a study of 100 segments."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from tests.conftest import small_study_text

pytestmark = pytest.mark.engine
DOC = Path(__file__).resolve().parents[1] / "docs" / "api.md"
# The paths the cells use, replaced by the test's own.
STUDY_LINE = 'study_file = "studies/demo.toml"'
RUNS_LINE = 'runs_dir = Path("runs")'


def cells(text: str) -> list[str]:
    return re.findall(r"^```python\n(.*?)^```", text, flags=re.MULTILINE | re.DOTALL)


def test_the_doc_has_the_cells_the_test_expects() -> None:
    code = cells(DOC.read_text())
    assert len(code) >= 5
    assert code[0].count(STUDY_LINE) == 1 and code[0].count(RUNS_LINE) == 1
    for name in ("load_study", "run_study(study, find_engine(), Path(runs_dir), LocalBackend(1))",
                 "comparison_table", "load_measurements", "read_dump", "measure_repose"):
        assert name in "".join(code), name


def test_api_doc_cells_run_on_a_tiny_study(engine, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MPLBACKEND", "Agg")
    monkeypatch.chdir(tmp_path)
    (tmp_path / "measured.csv").write_text("experiment,replicate,response,value\n"
                                           "repose,1,repose_angle_deg,39.08\n")
    # The runner tests' small heap with 120 segments instead of 100 (about 10 s): 40 segments make a
    # heap too low to measure, and of 100 some seeds leave too few flank points for the 4-sector
    # measurement of the last cell. The stiffer rolling friction makes the small heap a clear cone.
    text = small_study_text(name="api", segments=120, diameter=0.05, height=0.15)
    text = text.replace('experiment = "repose"\n', 'experiment = "repose"\nmeasurements = "measured.csv"\n')
    text = text.replace("rolling_friction = 0.079", "rolling_friction = 0.3").replace(
        "lift_speed = 0.1", "lift_speed = 0.05")
    study = tmp_path / "api.toml"
    study.write_text(text)
    runs = tmp_path / "runs"

    namespace: dict = {}
    for i, cell in enumerate(cells(DOC.read_text())):
        cell = cell.replace(STUDY_LINE, f"study_file = {str(study)!r}").replace(
            RUNS_LINE, f"runs_dir = Path({str(runs)!r})")
        exec(compile(cell, f"docs/api.md cell {i + 1}", "exec"), namespace)

    results = namespace["results"]
    assert list(results["status"]) == ["done"], results["reason"].tolist()
    angle = results["repose_angle_deg"].iloc[0]
    assert (runs / "api" / "results.csv").is_file()
    assert namespace["comparison"]["sim_mean"].iloc[0] == pytest.approx(angle)
    assert namespace["comparison"]["meas_mean"].iloc[0] == pytest.approx(39.08)
    # The heap measured in the notebook is the one in results.csv, with the run's settings.
    assert namespace["heap"].angle_deg == pytest.approx(angle, abs=1e-9)
    assert namespace["coarser"].n_sectors == 4
    for png in ("heap-profile.png", "heap-surface.png"):
        assert (tmp_path / png).read_bytes()[:4] == b"\x89PNG"
