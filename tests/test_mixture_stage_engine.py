"""The stalk-seed stage's logic on the real engine at tiny scale: the demo mixture heap (30 segments and
150 seeds, about 20 s a run), a Box-Behnken design over the three stalk-seed factors with one centre
point and one seed, the optimum and a validation run, with the stalk stage's result taken from its
calibration.csv ([[uses]]); the same stage again runs nothing."""

from __future__ import annotations

import io
import json
from pathlib import Path

import pandas as pd
import pytest
from tests.stage_doubles import run_stage_resuming

from demcal.calibration import stage
from demcal.errors import DemcalError
from demcal.execution.backends import LocalBackend

ROOT = Path(__file__).resolve().parents[1]
SS, SD = "contacts.stalk-stalk.", "contacts.stalk-seed."
# What the stalk stage hands on (values inside the stalk study's ranges, not the mixture study's own).
STALK = {SS + "restitution": 0.45, SS + "static_friction": 0.85, SS + "rolling_friction": 0.12}

MIXTURE_STAGE = """
[stage]
study = "mixture.toml"
response = "repose_angle_deg"
seeds = [1]
steps = ["response_surface", "optimise", "validate"]

[[uses]]
stage = "stalk.toml"
make = "repose-stalk"

[factors]
"contacts.stalk-seed.restitution" = [0.3, 0.7]
"contacts.stalk-seed.static_friction" = [0.5, 0.9]
"contacts.stalk-seed.rolling_friction" = [0.3, 0.6]

[response_surface]
kind = "bbd"
center = 1

[optimise]

[validate]
"""


@pytest.mark.engine
@pytest.mark.slow
def test_the_mixture_stage_fits_a_bbd_on_the_engine_with_the_stalk_stage_fixed(tmp_path: Path, engine) -> None:
    (tmp_path / "mixture.toml").write_text((ROOT / "studies" / "calibrate-demo" / "mixture.toml").read_text())
    (tmp_path / "repose.toml").write_text((ROOT / "studies" / "calibrate-demo" / "repose.toml").read_text())
    # The stalk stage as far as a later stage reads it: its study (for the folder) and calibration.csv.
    (tmp_path / "stalk.toml").write_text('[stage]\nstudy = "repose.toml"\n')
    (tmp_path / "mixture-stage.toml").write_text(MIXTURE_STAGE)
    root = tmp_path / "runs"
    cfg = stage.load_stage(tmp_path / "mixture-stage.toml")
    with pytest.raises(DemcalError, match=r"run `make repose-stalk` \(`demcal stage .*stalk.toml`\) first"):
        stage.run_stage(cfg, engine, root, LocalBackend(2), stream=io.StringIO())
    stalk_out = root / "calibrate-demo" / "stalk"
    stalk_out.mkdir(parents=True)
    pd.DataFrame({"name": list(STALK), "value": list(STALK.values()), "unit": "-"}).to_csv(
        stalk_out / "calibration.csv", index=False)

    summary = run_stage_resuming(cfg, engine, root)
    out = root / "calibrate-demo-mixture" / "mixture-stage"
    for name in ("surface_design.csv", "surface_runs.csv", "surface_coefficients.csv", "optimum.csv",
                 "validation.csv", "calibration.csv", "summary.json"):
        assert (out / name).is_file(), name
    assert summary["inherited"] == STALK
    results = pd.read_csv(out / "results.csv", dtype={"run_id": str})
    done = results[results.status == "done"]
    # 13 BBD points and the validation point, each once (a failed run's retry is listed beside it)
    assert len(done) == 14
    for rid in done["run_id"]:  # every run carries the stalk stage's contacts
        params = json.loads((root / "calibrate-demo-mixture" / rid / "params.json").read_text())
        assert all(params["contacts"]["stalk-stalk"][k.split(".")[-1]] == pytest.approx(v) for k, v in STALK.items())
    design = pd.read_csv(out / "surface_design.csv")
    assert len(design) == 13 and design["repose_angle_deg"].notna().all()
    calib = pd.read_csv(out / "calibration.csv").set_index("name")
    assert set(calib.index) == {SD + "restitution", SD + "static_friction", SD + "rolling_friction"}
    for name, (low, high) in {SD + "restitution": (0.3, 0.7), SD + "static_friction": (0.5, 0.9),
                              SD + "rolling_friction": (0.3, 0.6)}.items():
        assert low <= calib.loc[name, "value"] <= high
    assert summary["optimum"]["message"]
    # Everything is on disk: the same stage again runs no engine.
    again = run_stage_resuming(cfg, engine, root)
    assert again["engine_runs"] == summary["engine_runs"]
    assert len(pd.read_csv(out / "results.csv")) == len(results)
