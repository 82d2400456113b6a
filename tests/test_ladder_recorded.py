"""The model ladder on the shipped heap-size recordings (no engine): the base rung that `diagnose`
writes and the "was" that `add-effect` prints are one chi2, however many candidates are scored."""

from __future__ import annotations

from pathlib import Path

import pandas as pd
import pytest

from demcal.diagnosis.loop import add_effect, run_diagnosis
from demcal.experiments import load_study

REC = Path(__file__).resolve().parents[1] / "studies" / "scenarios" / "recorded"


def test_the_base_rung_has_one_chi2_in_diagnose_and_add_effect(tmp_path: Path) -> None:
    study = load_study(Path(__file__).resolve().parents[1] / "studies" / "scenarios" / "heap-size.toml")
    meas, sims = REC / "cohesion-heap-size-measurements.csv", REC / "heap-size-simulations.csv"
    base = tmp_path / "heap-size"
    found, _ = run_diagnosis(study, base, None, None, measurements=meas, run=False, recorded=sims)
    chi2 = found.current.calibration.chi2
    ladder, text = add_effect(study, base, "cohesion", None, None, measurements=meas, live=False, recorded=sims)
    assert list(ladder["model"]) == ["base", "cohesion"]
    assert ladder["chi2"].iloc[0] == pytest.approx(chi2, rel=1e-9)
    assert f"(was {chi2:.3g} on {found.current.calibration.dof})" in text
    assert pd.read_csv(base / "ladder.csv")["chi2"].iloc[0] == pytest.approx(chi2, rel=1e-6)
