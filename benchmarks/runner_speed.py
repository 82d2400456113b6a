"""Runner benchmarks on the real engine, printing figures (no assertions).

1. Orchestration overhead: `demcal run` of one small repose deck vs `liggghts` run directly on the
   same rendered deck (goal: ratio <= 1.05).
2. Batch scaling: 4 runs with --workers 1 vs --workers 2 (goal: >= 1.8x on 2 cores).
3. The settle criterion: simulated and wall time saved against a fixed-duration run of the same case
   (both phases run to their caps), and the difference in the measured angle.

Usage: python benchmarks/runner_speed.py [overhead|scaling|settle ...]   (default: all three)
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from demcal.engine.binary import find_engine
from demcal.experiments import load_study
from demcal.experiments.repose.experiment import Repose, measure_final_heap

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from tests.conftest import small_study_text  # noqa: E402 - the test suite's small study

DEMCAL = [sys.executable, "-m", "demcal.cli"]


def _study(folder: Path, name: str, seeds: str = "[1]", numerics: str = "") -> Path:
    path = folder / f"{name}.toml"
    path.write_text(small_study_text(name=name, seeds=seeds, numerics=numerics))
    return path


def _timed(cmd: list[str], cwd: Path) -> float:
    start = time.perf_counter()
    subprocess.run(cmd, cwd=cwd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - start


def overhead(folder: Path) -> None:
    study = _study(folder, "overhead")
    engine = find_engine()
    case = load_study(study).cases()[0]
    direct = folder / "direct"
    for name, text in Repose().inputs(case).items():
        (direct / name).parent.mkdir(parents=True, exist_ok=True)
        (direct / name).write_text(text)
    t_direct = _timed(engine.command(), direct)
    t_demcal = _timed([*DEMCAL, "run", str(study), "--runs-dir", str(folder / "runs")], folder)
    print(f"orchestration: liggghts direct {t_direct:.2f} s, demcal run {t_demcal:.2f} s, "
          f"ratio {t_demcal / t_direct:.3f} (goal <= 1.05)")


def scaling(folder: Path) -> None:
    times = {}
    for workers in (1, 2):
        study = _study(folder, f"scaling{workers}", seeds="[1, 2, 3, 4]")
        times[workers] = _timed([*DEMCAL, "run", str(study), "--runs-dir", str(folder / "runs"),
                                 "--workers", str(workers)], folder)
    print(f"batch of 4: --workers 1 {times[1]:.1f} s, --workers 2 {times[2]:.1f} s, "
          f"speed-up {times[1] / times[2]:.2f}x (goal >= 1.8x on 2 cores; {os.cpu_count()} cores here)")


def settle(folder: Path) -> None:
    out = {}
    caps = "max_fill_time = 1.5\nmax_settle_time = 1.5"
    # Fixed duration: with the shortest phase as long as the cap, each phase runs to its cap.
    for label, numerics in (("criterion", ""), ("fixed", "min_phase_time = 1.5")):
        study = _study(folder, f"settle-{label}", numerics=numerics)
        study.write_text(study.read_text().replace("max_fill_time = 0.8\nmax_settle_time = 1.0", caps))
        runs = folder / "runs"
        wall = _timed([*DEMCAL, "run", str(study), "--runs-dir", str(runs)], folder)
        run_dir = next((runs / f"settle-{label}").glob("*/status.json")).parent
        status = json.loads((run_dir / "status.json").read_text())
        angle = measure_final_heap(run_dir).angle_deg if status["status"] == "done" else float("nan")
        out[label] = (wall, status["responses"].get("simulated_time_s", float("nan")), angle)
    (wc, sc, ac), (wf, sf, af) = out["criterion"], out["fixed"]
    print(f"settle criterion: simulated {sc:.2f} s vs fixed {sf:.2f} s ({100 * (1 - sc / sf):.0f}% saved); "
          f"wall {wc:.1f} s vs {wf:.1f} s ({100 * (1 - wc / wf):.0f}% saved); "
          f"angle {ac:.2f} vs {af:.2f} deg (difference {ac - af:+.2f} deg)")


def main(argv: list[str]) -> None:
    chosen = argv or ["overhead", "scaling", "settle"]
    with tempfile.TemporaryDirectory() as tmp:
        for name in chosen:
            {"overhead": overhead, "scaling": scaling, "settle": settle}[name](Path(tmp))


if __name__ == "__main__":
    main(sys.argv[1:])
