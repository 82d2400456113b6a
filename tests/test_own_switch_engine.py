"""A user's own effect, written as a template switch and a few lines of the study file, diagnosed and
added on the real engine at tiny scale: its runs carry the switch's deck line, the base runs do not, and
adding it puts a confirmed rung with its calibrated value on the ladder."""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd
import pytest
from tests.conftest import demcal_cli, small_study_text
from tests.test_own_switch import DECLARE, EFFECT, own_template
from tests.test_own_switch import DIAGNOSIS as OWN_DIAGNOSIS

pytestmark = pytest.mark.engine  # about two minutes on 2 cores: the proof that an own effect runs end to end

# The fast tests' diagnosis of the drag, on heap height, with five levels of one seed: the quadratic
# surfaces then have residuals to estimate the seed noise from.
DIAGNOSIS = OWN_DIAGNOSIS + 'responses = ["heap_height_m"]\nlevels = 5\n' + EFFECT


def decks(folder: Path, run_ids: pd.Series) -> list[str]:
    return [next(folder.rglob(f"{rid}/in.deck")).read_text() for rid in run_ids]


def test_an_own_effect_is_diagnosed_and_added_on_the_engine(tmp_path, engine):
    own_template(tmp_path)
    text = small_study_text(name="tiny-drag", segments=[40, 50, 60], diameter=0.045, height=0.12).replace(
        "seeds = [1]", 'seeds = [1]\nmeasurements = "meas.csv"\ntemplate = "repose-drag.lmp.j2"', 1)
    study = tmp_path / "study.toml"
    study.write_text(text + DECLARE + DIAGNOSIS)
    # Heights above what these heaps reach without drag (drag builds taller heaps), in the summary form.
    pd.DataFrame({"experiment": "repose", "segments": [40, 50, 60], "response": "heap_height_m",
                  "mean": [0.022, 0.0235, 0.025], "sd": 0.001, "n": 4}).to_csv(tmp_path / "meas.csv",
                                                                                   index=False)
    runs = tmp_path / "runs"
    first = demcal_cli("diagnose", str(study), "--runs-dir", str(runs), "--workers", "2", "--json")
    assert first.returncode == 0, first.stderr
    folder = runs / "tiny-drag"
    judged = pd.read_csv(folder / "diagnosis" / "candidates.csv")
    assert list(judged["effect"]) == ["air_drag"]
    sims = pd.read_csv(folder / "simulations.csv")
    drag = sims[sims["model"] == "air_drag"]
    base = sims[sims["model"] == "base"]
    assert len(base) == 15 and drag["physics.air_drag"].max() == pytest.approx(4e-5)
    # The base runs are the effect's off slice: the candidate's design runs only where the drag is on.
    on = drag[drag["physics.air_drag"] > 0]
    assert all("fix drag all viscous" in d for d in decks(folder, on["run_id"]))
    assert not any("fix drag" in d for d in decks(folder, base["run_id"]))
    added = demcal_cli("add-effect", str(study), "air_drag", "--runs-dir", str(runs), "--workers", "2")
    assert added.returncode == 0, added.stderr
    ladder = pd.read_csv(folder / "ladder.csv")
    assert list(ladder["model"]) == ["base", "air_drag"]
    assert ladder["confirmed_runs"].iloc[-1] == 3  # the calibrated point at each heap size, one seed
    assert 0.0 <= json.loads(ladder["parameters"].iloc[-1])["physics.air_drag"] <= 4e-5
    assert json.loads((folder / "diagnosis" / "model.json").read_text()) == {"effects": ["air_drag"]}
