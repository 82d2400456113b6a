"""The runner on the real engine: a small heap, reuse of finished runs, failures, resume after kill."""

from __future__ import annotations

import io
import json
import shutil
import time
from pathlib import Path

import pandas as pd
import pytest
from tests.conftest import small_study_text

from demcal.cli import main

pytestmark = pytest.mark.engine
ROOT = Path(__file__).resolve().parents[1]
# A heap of 100 segments; the stiffer rolling friction makes the small heap a clear cone.
HEAP = dict(segments=100, diameter=0.05, height=0.15)


def heap_study(**kw) -> str:
    text = small_study_text(**{**HEAP, **kw})
    return text.replace("rolling_friction = 0.079", "rolling_friction = 0.3").replace(
        "lift_speed = 0.1", "lift_speed = 0.05")


def results(runs: Path, name: str) -> pd.DataFrame:
    return pd.read_csv(runs / name / "results.csv")


def test_small_heap_runs_and_is_not_run_twice(engine, write_study, tmp_path, capsys):
    study = write_study(heap_study(name="heap"))
    runs = tmp_path / "runs"
    assert main(["run", str(study), "--runs-dir", str(runs), "--workers", "1"]) == 0
    table = results(runs, "heap")
    assert list(table["status"]) == ["done"], table["reason"].tolist()
    row = table.iloc[0]
    assert 10.0 < row["repose_angle_deg"] < 60.0
    assert row["heap_height_m"] > 0.01 and row["base_radius_m"] > row["heap_height_m"]
    assert row["n_particles"] == 900 and row["lost_fraction"] == 0.0
    run = runs / "heap" / row["run_id"]
    for name in ("in.deck", "params.json", "engine.txt", "command.txt", "README.md", "status.json",
                 "log.liggghts", "final.dump"):
        assert (run / name).is_file(), name
    first = json.loads((run / "status.json").read_text())
    assert first["status"] == "done" and first["responses"]["repose_angle_deg"] == row["repose_angle_deg"]
    # The measurement command agrees with the runner: a run's dump is measured with the run's settings.
    capsys.readouterr()
    assert main(["measure", "repose", str(run / "final.dump"), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["angle_deg"] == pytest.approx(row["repose_angle_deg"])

    # Comparison with a measurement, and the report with its heap plot.
    measured = tmp_path / "measured.csv"
    measured.write_text("experiment,replicate,response,value\nrepose,1,repose_angle_deg,39.08\n"
                        "repose,2,repose_angle_deg,40.08\n")
    assert main(["compare", str(study), "--runs-dir", str(runs), "--measurements", str(measured)]) == 0
    comparison = pd.read_csv(runs / "heap" / "comparison.csv").iloc[0]
    assert comparison["sim_mean"] == pytest.approx(row["repose_angle_deg"])
    assert comparison["meas_mean"] == pytest.approx(39.58) and comparison["meas_n"] == 2
    assert comparison["difference"] == pytest.approx(row["repose_angle_deg"] - 39.58)
    assert main(["report", str(study), "--runs-dir", str(runs), "--measurements", str(measured)]) == 0
    report = (runs / "heap" / "report" / "report.md").read_text()
    assert "repose_angle_deg" in report and "Simulation vs measurement" in report
    png = next((runs / "heap" / "report").glob("*.png"))
    assert png.read_bytes()[:4] == b"\x89PNG"

    started = time.time()
    assert main(["run", str(study), "--runs-dir", str(runs)]) == 0
    assert time.time() - started < 5.0  # nothing ran
    assert json.loads((run / "status.json").read_text()) == first


def test_broken_deck_fails_with_reason_and_the_batch_goes_on(engine, write_study, tmp_path, monkeypatch):
    templates = tmp_path / "templates"
    shutil.copytree(ROOT / "templates", templates)
    deck = templates / "repose.lmp.j2"
    # Only the 41-segment condition gets an unknown command: the other run must still finish.
    deck.write_text(deck.read_text().replace(
        "fix integr all multisphere",
        "{% if segments == 41 %}fix broken all no_such_style\n{% endif %}fix integr all multisphere"))
    monkeypatch.setenv("DEMCAL_TEMPLATES", str(templates))
    from demcal.engine import deck as deck_module

    deck_module._environment.cache_clear()
    try:
        study = write_study(heap_study(name="broken").replace("segments = 100", "segments = [41, 100]"))
        runs = tmp_path / "runs"
        assert main(["run", str(study), "--runs-dir", str(runs), "--workers", "2"]) == 1
    finally:
        deck_module._environment.cache_clear()
    table = results(runs, "broken").set_index("segments")
    assert table.loc[100, "status"] == "done"
    assert table.loc[41, "status"] == "failed"
    assert "ERROR" in table.loc[41, "reason"] and "no_such_style" in table.loc[41, "reason"]
    assert pd.isna(table.loc[41, "repose_angle_deg"])  # a failed run is never data
    status = json.loads((runs / "broken" / table.loc[41, "run_id"] / "status.json").read_text())
    assert status["log_tail"]


def test_timeout_is_a_recorded_failure(engine, write_study, tmp_path, capsys):
    study = write_study(heap_study(name="slow", numerics="timeout = 1.0"))
    runs = tmp_path / "runs"
    assert main(["run", str(study), "--runs-dir", str(runs)]) == 1
    table = results(runs, "slow")
    assert table["status"].tolist() == ["failed"]
    assert table["reason"].iloc[0].startswith("timeout")
    capsys.readouterr()
    assert main(["status", str(study), "--runs-dir", str(runs)]) == 0
    out = capsys.readouterr().out
    assert "failed" in out and "timeout" in out
    # A failed run is kept as it is, unless asked to retry.
    status_file = runs / "slow" / table["run_id"].iloc[0] / "status.json"
    first = json.loads(status_file.read_text())
    assert main(["run", str(study), "--runs-dir", str(runs)]) == 1
    assert json.loads(status_file.read_text()) == first
    assert main(["run", str(study), "--runs-dir", str(runs), "--retry-failed"]) == 1
    retried = json.loads(status_file.read_text())
    assert retried["status"] == "failed" and retried["started"] > first["finished"]


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_progress_shows_each_running_run_phase_on_the_same_line(engine, write_study, tmp_path):
    from demcal.execution.backends import LocalBackend
    from demcal.execution.runner import run_study
    from demcal.experiments import load_study

    stream = _Terminal()
    study = load_study(write_study(heap_study(name="progress")))
    table = run_study(study, engine, tmp_path / "runs", LocalBackend(1), stream=stream)
    assert table["status"].tolist() == ["done"]
    frames = stream.getvalue().split("\r")
    phases = {f.split(": ")[1].split()[0] for f in frames if ": " in f and " done" not in f.split(": ")[-1]}
    # Refreshed every 2 s while the engine runs, with the phase and simulated time read from its log.
    assert {"fill", "lift", "settle"} & phases, frames[:5]
    assert any("s (at most" in f or "of at most" in f for f in frames)
