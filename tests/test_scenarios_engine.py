"""One hidden-effect scenario live on the engine, end to end and at tiny scale: `demcal scenarios record`
runs the study's simulation designs and a pool of heaps with cohesion switched on, writes the small
tables a scenario ships, runs nothing a second time, and `demcal scenarios check` diagnoses noise
realisations of that pool and writes the rates."""

from __future__ import annotations

import subprocess

import pandas as pd
import pytest
from tests.conftest import demcal_cli, small_study_text

# About a minute on two cores; not marked slow, so that `make test` runs the live recording path.
pytestmark = pytest.mark.engine

# Two heap sizes in a narrow tube; one calibrated parameter at three levels; cohesion the one candidate.
DIAGNOSIS = """
[diagnosis]
parameters = { "contacts.stalk-stalk.rolling_friction" = [0.1, 0.5] }
responses = ["heap_height_m", "heap_spread_m"]
candidates = ["cohesion"]
levels = 3
candidate_seeds = [1]
"""

SCENARIO = """
[tiny-cohesion]
study = "study.toml"
hidden = { "physics.cohesion" = "sjkr", "physics.cohesion_energy_density" = 50000.0 }
truth = { "contacts.stalk-stalk.rolling_friction" = 0.25 }
expect = "effect"
effect = "cohesion"
criteria = false
pool_seeds = 3
replicates = 2
"""


def demcal(cwd, *args: str) -> subprocess.CompletedProcess:
    return demcal_cli(*args, cwd=cwd)


CONTROL = """
[tiny-control]
study = "study.toml"
hidden = {}
truth = { "contacts.stalk-stalk.rolling_friction" = 0.25 }
expect = "fits"
criteria = false
pool_seeds = 3
replicates = 2
"""


def test_a_scenario_is_recorded_on_the_engine_and_checked(tmp_path, engine):
    (tmp_path / "study.toml").write_text(
        small_study_text(name="tiny-scenario", seeds="[1, 2]", segments="[40, 60]", diameter=0.045, height=0.12)
        + DIAGNOSIS)
    (tmp_path / "scen.toml").write_text(SCENARIO)
    runs = tmp_path / "runs"
    # Pools alone need the designs recorded first, and say so instead of running them.
    early = demcal(tmp_path, "scenarios", "record", "scen.toml", "--pools-only", "--runs-dir", str(runs))
    assert early.returncode != 0 and "tiny-scenario-simulations.csv" in early.stderr, early.stderr[-2000:]
    assert not runs.exists() or not list(runs.rglob("status.json"))
    first = demcal(tmp_path, "scenarios", "record", "scen.toml", "--workers", "2", "--runs-dir", str(runs))
    assert first.returncode == 0, first.stderr[-3000:]
    rec = tmp_path / "recorded"
    sims = pd.read_csv(rec / "tiny-scenario-simulations.csv")
    # base: 3 levels x 2 heap sizes x 2 seeds; cohesion: its 2 levels above 0 x 3 x 2 heap sizes x 1 seed
    # (its "off" level is the base runs').
    assert sorted(sims.groupby("model")["run_id"].nunique().items()) == [("base", 12), ("cohesion", 12)]
    pool = pd.read_csv(rec / "tiny-cohesion-pool.csv")
    assert sorted(pool["segments"]) == [40, 40, 40, 60, 60, 60] and set(pool["seed"]) == {101, 102, 103}
    assert pool["heap_height_m"].between(0.005, 0.1).all()
    snr = pd.read_csv(rec / "tiny-cohesion-snr.csv")
    assert set(snr["response"]) <= {"heap_height_m", "heap_spread_m"} and len(snr)
    meas = pd.read_csv(rec / "tiny-cohesion-measurements.csv")
    assert set(meas["replicate"]) == {1, 2} and set(meas["segments"]) == {40, 60}
    assert "tiny-cohesion: 6 runs" in first.stderr

    folders = sorted(p.parent.name for p in runs.rglob("status.json"))
    again = demcal(tmp_path, "scenarios", "record", "scen.toml", "--workers", "2", "--runs-dir", str(runs))
    assert again.returncode == 0, again.stderr[-3000:]
    assert sorted(p.parent.name for p in runs.rglob("status.json")) == folders
    assert pd.read_csv(rec / "tiny-cohesion-pool.csv").equals(pool)

    check = demcal(tmp_path, "scenarios", "check", "scen.toml", "--realisations", "3")
    assert check.returncode == 0, check.stderr[-3000:]
    assert "tiny-cohesion" in check.stdout and "misfit detected" in check.stdout
    rows = pd.read_csv(tmp_path / "runs" / "scenarios-check" / "scen" / "realisations.csv")
    assert list(rows["realisation"]) == [0, 1, 2]
    assert set(rows["status"]) <= {"fits", "effect", "unexplained", "tie"}
    assert rows["calibrated:contacts.stalk-stalk.rolling_friction"].between(0.1, 0.5).all()
    # The two tests' p-values: the focused one is the smallest candidate's, Bonferroni-corrected.
    own = rows[[c for c in rows.columns if c.startswith("lr_p:")]]
    assert len(own.columns) >= 1 and rows["p_value"].between(0, 1).all()
    corrected = (own.min(axis=1) * own.notna().sum(axis=1)).clip(upper=1.0)
    assert rows["focused_p"].to_numpy() == pytest.approx(corrected.to_numpy(), nan_ok=True)
    # The power analysis's predictions, each with the chance of a count that low under them.
    line = next(ln for ln in check.stdout.splitlines() if "predicted by the power analysis" in ln)
    assert line.count(" or fewer: ") == 2, line
    assert "power analysis over the 2 counts of the hidden library effects checked here" in check.stdout

    # A scenario added later records its pool alone, on the recorded designs.
    (tmp_path / "scen.toml").write_text(SCENARIO + CONTROL)
    sims_text = (rec / "tiny-scenario-simulations.csv").read_text()
    added = demcal(tmp_path, "scenarios", "record", "scen.toml", "--pools-only", "--only", "tiny-control",
                   "--workers", "2", "--runs-dir", str(runs))
    assert added.returncode == 0, added.stderr[-3000:]
    assert len(list(runs.rglob("status.json"))) == len(folders) + 6
    assert (rec / "tiny-scenario-simulations.csv").read_text() == sims_text
    assert len(pd.read_csv(rec / "tiny-control-pool.csv")) == 6

    # A design given more seeds runs again alone; the recorded pools stay as they were.
    study_text = (tmp_path / "study.toml").read_text()
    (tmp_path / "study.toml").write_text(study_text.replace("candidate_seeds = [1]", "candidate_seeds = [1, 2]"))
    pools = {p.name: p.read_text() for p in rec.glob("*-pool.csv")}
    both = demcal(tmp_path, "scenarios", "record", "scen.toml", "--pools-only", "--designs-only")
    assert both.returncode != 0 and "exclude each other" in both.stderr, both.stderr[-2000:]
    designs = demcal(tmp_path, "scenarios", "record", "scen.toml", "--designs-only", "--workers", "2",
                     "--runs-dir", str(runs))
    assert designs.returncode == 0, designs.stderr[-3000:]
    assert len(list(runs.rglob("status.json"))) == len(folders) + 6 + 12
    sims = pd.read_csv(rec / "tiny-scenario-simulations.csv")
    assert sorted(sims.groupby("model")["run_id"].nunique().items()) == [("base", 12), ("cohesion", 24)]
    assert {p.name: p.read_text() for p in rec.glob("*-pool.csv")} == pools
