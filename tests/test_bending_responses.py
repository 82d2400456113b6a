"""Reading a bending run's outputs: responses, and refusals with a reason."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from demcal.experiments import load_study
from demcal.experiments.base import RunFailed
from demcal.experiments.bending.experiment import Bending

ROOT = Path(__file__).resolve().parents[1]


def _run_dir(tmp: Path, log: str, max_deflection: float) -> tuple[Path, object]:
    study = load_study(ROOT / "studies" / "bending" / "bending.toml")
    case = study.cases()[0]
    exp = Bending()
    files = exp.inputs(case)
    run = tmp / "run"
    run.mkdir()
    (run / "bending.json").write_text(files["bending.json"])
    (run / "params.json").write_text(json.dumps(case.record()))
    (run / "log.liggghts").write_text(log)
    d = np.linspace(0, max_deflection, 200)
    rows = [f"{i * 1e-4},{500.0 * x},{x},{x * 1.1}" for i, x in enumerate(d)]
    (run / "force_deflection.csv").write_text("time_s,force_N,deflection_m,indenter_travel_m\n"
                                              + "\n".join(rows) + "\n")
    return run, case


def test_good_run(tmp_path: Path) -> None:
    log = "demcal: atoms at start 2750\ndemcal: deflection 0.00065 m force 0.33 N atoms 2750 time 0.07 s\n"
    run, case = _run_dir(tmp_path, log, 0.65e-3)
    r = Bending().read_responses(run, case)
    assert r["slope_N_per_m"] == pytest.approx(500.0)
    assert r["force_at_deflection_N"] == pytest.approx(0.25, rel=1e-3)
    assert r["lost_fraction"] == 0.0 and r["simulated_time_s"] == pytest.approx(0.07)
    assert r["mass_scale"] > 0 and r["failed"] == 0.0
    Bending().plot(run, tmp_path / "curve.png", title="synthetic")
    assert (tmp_path / "curve.png").stat().st_size > 5000


def test_time_cap_and_lost_particles_are_failures(tmp_path: Path) -> None:
    log = ("demcal: atoms at start 2750\ndemcal: time cap reached before the stop deflection\n"
           "demcal: deflection 0.0003 m force 0.1 N atoms 2750 time 0.3 s\n")
    run, case = _run_dir(tmp_path, log, 0.3e-3)
    with pytest.raises(RunFailed, match="time cap"):
        Bending().read_responses(run, case)
    lost = {"lost_fraction": 150 / 2750}
    assert "5.5% of the particles left the domain" in Bending().limit_failure(lost, 1.0, case.numerics)
    (run / "log.liggghts").write_text("")
    with pytest.raises(RunFailed, match="no 'demcal: atoms at start' line"):
        Bending().read_responses(run, case)
    # A log that is not there, or a message line cut short, is a failed run, not a traceback of the batch.
    (run / "log.liggghts").unlink()
    with pytest.raises(RunFailed, match="the engine's log cannot be read"):
        Bending().read_responses(run, case)
    (run / "log.liggghts").write_text("demcal: atoms at start\n")
    with pytest.raises(RunFailed, match="ends in no number"):
        Bending().read_responses(run, case)
