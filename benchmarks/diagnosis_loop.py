"""Cost of the diagnosis loop at the scale of the shipped scenarios: the engine runs and engine time
of each model version's design (from the run folders' status.json, when the runs are on disk), and
the wall time of the steps that need no engine (surrogates, calibration, candidates, verdict) on the
recorded tables, per diagnosis, and of a scenario check's realisations diagnosed one at a time
against side by side on every core. Prints figures; asserts nothing.

Usage: python benchmarks/diagnosis_loop.py [RUNS_DIR]   (default: runs/)
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
SCEN = ROOT / "studies" / "scenarios"


def engine_cost(runs: Path, study: str) -> None:
    folder = runs / study / "simulations"
    if not folder.is_dir():
        print(f"{study}: no run folders under {folder} (run `make scenarios`): engine cost not measured")
        return
    print(f"{study}: engine runs and engine time per model version's own design")
    print(f"  {'model':20s} {'runs':>5} {'engine s':>9} {'s per run':>9}")
    total_runs, total_s = 0, 0.0
    for model in sorted(p for p in folder.iterdir() if p.is_dir()):
        walls = []
        for status in model.glob("*/status.json"):
            st = json.loads(status.read_text())
            if st.get("status") == "done" and st.get("wall_time_s"):
                walls.append(float(st["wall_time_s"]))
        total_runs += len(walls)
        total_s += sum(walls)
        print(f"  {model.name:20s} {len(walls):5d} {sum(walls):9.0f} {np.mean(walls) if walls else 0:9.1f}")
    print(f"  {'all':20s} {total_runs:5d} {total_s:9.0f}   = {total_s / 3600:.2f} CPU hours, "
          f"{total_s / 2 / 60:.0f} min on 2 cores")


def offline_cost(study_file: Path, pool: Path, repeats: int = 5) -> None:
    from demcal.diagnosis import scenarios as sc
    from demcal.diagnosis.loop import settings_for
    from demcal.diagnosis.search import search
    from demcal.experiments import load_study

    study = load_study(study_file)
    sims = pd.read_csv(SCEN / "recorded" / f"{study.name}-simulations.csv", dtype={"run_id": str})
    responses = list(study.extra["diagnosis"]["responses"])
    settings = settings_for(study, pd.DataFrame({"response": responses}))
    table = pd.read_csv(pool)
    times = []
    for r in range(repeats):
        obs = sc.realise(table, study.varied_conditions, responses, np.random.default_rng(r))
        t0 = time.perf_counter()
        search(settings, study, obs, sims, [])
        times.append(time.perf_counter() - t0)
    print(f"{study.name}: search over {len(settings.candidates)} candidates on the recorded designs: "
          f"{np.median(times):.2f} s per diagnosis (median of {repeats})")


def check_cost(scenario_name: str, realisations: int = 20) -> None:
    from demcal.diagnosis import scenarios as sc
    from demcal.diagnosis.loop import read_recorded, settings_for
    from demcal.experiments import load_study

    scenario = {s.name: s for s in sc.load_scenarios(SCEN / "scenarios.toml")}[scenario_name]
    study = load_study(scenario.study)
    tables = (SCEN / "recorded" / f"{study.name}-simulations.csv", SCEN / "recorded" / f"{scenario.pool_name}-pool.csv")
    if not all(t.exists() for t in tables):
        print(f"{scenario_name}: not recorded yet (make scenarios): scenarios check not timed")
        return
    sims = read_recorded(tables[0])
    pool = pd.read_csv(tables[1], dtype={"run_id": str})
    settings = settings_for(study, pd.DataFrame({"response": list(study.extra["diagnosis"]["responses"])}))
    cores = os.cpu_count() or 1
    walls, rows = {}, {}
    for workers in sorted({1, cores}):
        t0 = time.perf_counter()
        rows[workers] = sc.check(scenario, study, settings, sims, pool, realisations, scenario.replicates,
                                 workers=workers)
        walls[workers] = time.perf_counter() - t0
    same = all(rows[1].equals(r) for r in rows.values())
    print(f"scenarios check of {scenario_name}, {realisations} realisations: "
          + ", ".join(f"{w} worker(s) {walls[w]:.1f} s" for w in walls)
          + f"; ratio {walls[1] / walls[cores]:.2f}x; rows {'identical' if same else 'DIFFER'}")


def main() -> None:
    runs = Path(sys.argv[1]) if len(sys.argv) > 1 else ROOT / "runs"
    for study in ("heap-size", "tube"):
        engine_cost(runs, study)
    for study_file, pool in ((SCEN / "heap-size.toml", SCEN / "recorded" / "cohesion-heap-size-pool.csv"),
                             (SCEN / "tube.toml", SCEN / "recorded" / "plate-friction-tube-pool.csv")):
        if pool.exists():
            offline_cost(study_file, pool)
        else:
            print(f"{pool} not recorded yet (make scenarios)")
    check_cost("negative-control")


if __name__ == "__main__":
    main()
