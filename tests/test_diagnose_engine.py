"""`demcal diagnose` and `demcal add-effect` on the real engine, at tiny scale: the designs run once,
a second diagnosis runs nothing, the files are written, and adding an effect puts a confirmed rung on
the ladder."""

from __future__ import annotations

import json

import pandas as pd
import pytest
from tests.conftest import demcal_cli, small_study_text

pytestmark = pytest.mark.engine

# Five levels of one seed: the quadratic surfaces then have residuals to estimate the seed noise from.
DIAGNOSIS = """
[diagnosis]
parameters = { "contacts.stalk-stalk.rolling_friction" = [0.1, 0.5] }
responses = ["heap_height_m"]
candidates = ["rolling_model"]
levels = 5
"""


def test_diagnose_then_add_effect_on_the_engine(tmp_path, engine):
    text = small_study_text(name="tiny-diag", segments=[40, 60], diameter=0.045, height=0.12).replace(
        'seeds = [1]', 'seeds = [1]\nmeasurements = "meas.csv"') + DIAGNOSIS
    study = tmp_path / "study.toml"
    study.write_text(text)
    # Measured heights a little above what these heaps reach: a misfit of some size, in the summary form.
    pd.DataFrame({"experiment": "repose", "segments": [40, 60], "response": "heap_height_m",
                  "mean": [0.021, 0.024], "sd": [0.001, 0.001], "n": [4, 4]}).to_csv(tmp_path / "meas.csv",
                                                                                   index=False)
    runs = tmp_path / "runs"
    first = demcal_cli("diagnose", str(study), "--runs-dir", str(runs), "--workers", "2", "--json")
    assert first.returncode == 0, first.stderr
    out = json.loads(first.stdout)
    assert out["status"] in ("fits", "effect", "unexplained", "tie")
    folder = runs / "tiny-diag" / "diagnosis"
    for name in ("residuals.csv", "candidates.csv", "verdict.json", "bias.csv", "misfit.json", "summary.md",
                 "residuals.png", "report.html", "power.csv", "power.png"):
        assert (folder / name).is_file(), name
    # A switch without a parameter: one power, of the global test (the focused one needs a nested model),
    # for the measurements as taken and as if measured 2 and 4 times as often.
    detect = pd.read_csv(folder / "power.csv")
    assert set(detect["effect"]) == {"rolling_model"} and detect["focused_power"].isna().all()
    assert list(detect["replicates_factor"]) == [1.0, 2.0, 4.0]
    assert ((detect["power_at_least"] >= 0.0) & (detect["power_at_least"] <= detect["power"])
            & (detect["power"] <= 1.0)).all()
    sims = pd.read_csv(runs / "tiny-diag" / "simulations.csv")
    # base: 5 levels x 2 heap sizes x 1 seed; rolling_model: the same points with cdt.
    assert sorted(sims.groupby("model")["run_id"].nunique().items()) == [("base", 10), ("rolling_model", 10)]
    folders = {p.name for p in (runs / "tiny-diag" / "simulations").rglob("status.json")}
    again = demcal_cli("diagnose", str(study), "--runs-dir", str(runs), "--workers", "2")
    assert again.returncode == 0, again.stderr
    assert "0 left" not in again.stderr or "done" in again.stderr
    assert {p.name for p in (runs / "tiny-diag" / "simulations").rglob("status.json")} == folders
    added = demcal_cli("add-effect", str(study), "rolling_model", "--runs-dir", str(runs), "--workers", "2")
    assert added.returncode == 0, added.stderr
    ladder = pd.read_csv(runs / "tiny-diag" / "ladder.csv")
    assert list(ladder["model"]) == ["base", "rolling_model"]
    assert ladder["confirmed_runs"].iloc[-1] == 2  # the calibrated point at both heap sizes, one seed
    assert (runs / "tiny-diag" / "ladder.png").is_file()
    assert json.loads((folder / "model.json").read_text()) == {"effects": ["rolling_model"]}
    twice = demcal_cli("add-effect", str(study), "rolling_model", "--runs-dir", str(runs))
    assert twice.returncode == 2 and "already in the model" in twice.stderr
