"""Planning speed: how long `demcal status` takes to plan a study of N runs (render every deck, hash
every run, read every status), for N = 1000 and 20000, and the memory it peaks at. Planning must be
linear in the number of runs. Prints figures; asserts nothing.

Usage: python benchmarks/planning_speed.py [N ...]   (default: 1000 20000)
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def study_text(runs: int) -> str:
    # A 20-value lift-speed series times replicate seeds, as a user scanning a condition would write.
    replicates = max(1, runs // 20)
    speeds = ", ".join(f"{0.01 * (i + 1):.2f}" for i in range(20))
    text = (ROOT / "studies" / "demo.toml").read_text()
    text = text.replace("seeds = [1, 2, 3]", f"replicates = {replicates}")
    text = text.replace('measurements = "demo-measurements.csv"\n', "")
    return text.replace("lift_speed = 0.05 ", f"lift_speed = [{speeds}] ")


def main(sizes: list[int]) -> None:
    print(f"{'runs':>7} {'status wall s':>14} {'ms per run':>11} {'peak MB':>8}")
    with tempfile.TemporaryDirectory() as tmp:
        for n in sizes:
            study = Path(tmp) / f"plan{n}.toml"
            study.write_text(study_text(n).replace('name = "demo"', f'name = "plan{n}"'))
            code = ("import resource, sys; from demcal.cli import main; main(sys.argv[1:]); "
                    "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, file=sys.stderr)")
            start = time.perf_counter()
            out = subprocess.run([sys.executable, "-c", code, "status", str(study), "--runs-dir",
                                  str(Path(tmp) / "runs")], capture_output=True, text=True, check=True)
            wall = time.perf_counter() - start
            peak_mb = int(out.stderr.strip().splitlines()[-1]) / 1024
            print(f"{n:>7} {wall:>14.2f} {1000 * wall / n:>11.3f} {peak_mb:>8.0f}")


if __name__ == "__main__":
    main([int(a) for a in sys.argv[1:]] or [1000, 20000])
