"""The mixture experiment on the real engine: the demo study's small heap (about 20 s on one core)."""

from __future__ import annotations

import math
from pathlib import Path

import pandas as pd
import pytest

from demcal.cli import main
from demcal.engine.dump import read_dump

pytestmark = pytest.mark.engine
DEMO = Path(__file__).resolve().parents[1] / "studies" / "mixture-demo.toml"


def test_demo_mixture_pours_both_kinds_into_a_measurable_heap(engine, tmp_path):
    runs = tmp_path / "runs"
    assert main(["run", str(DEMO), "--runs-dir", str(runs), "--workers", "1"]) == 0
    table = pd.read_csv(runs / "mixture-demo" / "results.csv")
    assert list(table["status"]) == ["done"], table["reason"].tolist()
    row = table.iloc[0]
    assert math.isfinite(row["repose_angle_deg"]) and 5.0 < row["repose_angle_deg"] < 70.0
    assert row["heap_height_m"] > 0.005 and row["lost_fraction"] == 0.0
    # Every poured particle of both kinds is in the final state: 30 segments of 9 spheres and the seeds
    # of 3 spheres, poured in exact numbers by one insertion per kind.
    log = (runs / "mixture-demo" / row["run_id"] / "log.liggghts").read_text()
    assert "demcal: inserted stalk atoms 270" in log
    assert f"demcal: inserted seed atoms {3 * int(row['seeds'])}" in log
    snap = read_dump(runs / "mixture-demo" / row["run_id"] / "final.dump", columns=("type", "z"))
    kinds = pd.Series(snap["type"]).value_counts().to_dict()
    assert kinds == {1: 270, 2: 3 * int(row["seeds"])}
    assert 0 < row["segments_in_heap"] <= 30 and 0 < row["seeds_in_heap"] <= row["seeds"]
    assert 0.0 < row["seed_mass_fraction_in_heap"] < 1.0
    # The poured seed mass is stated (the study gives a mass fraction, so seed_mass reads 0): seeds x
    # the clump mass.
    assert row["seed_mass"] == 0.0
    assert row["seed_mass_poured_kg"] == pytest.approx(row["seeds"] * row["seed_clump_mass_kg"])
    assert abs(row["seed_clump_volume_error"]) < 0.05
