"""Speed of the three-point bending deck.

Prints particle-timesteps per second of the bending deck (one LIGGGHTS process) and a table of how
the wall time of a full bending run grows with stalk length (span = 0.6 length, as the paper's
150 mm on 250 mm) and particle radius. Each case runs the rendered deck for a fixed number of
timesteps in a temporary folder; the full-run estimate is the deck's expected step count (to the stop
deflection, with automatic mass scaling) times the measured time per step.

Usage: python benchmarks/bending_speed.py [--steps 4000] [--quick]
"""

from __future__ import annotations

import argparse
import math
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from demcal.engine.binary import find_engine
from demcal.experiments import load_study
from demcal.experiments.bending.experiment import Bending

ROOT = Path(__file__).resolve().parents[1]


def measure(conditions: dict[str, float], steps: int, binary: str) -> dict[str, float]:
    """Run `steps` timesteps of the bending deck for the default study with `conditions` changed."""
    study = load_study(ROOT / "studies" / "bending" / "bending.toml")
    case = study.case({}, {**study.condition_series[0], **conditions}, seed=1)
    exp = Bending()
    run = exp.setup(case)
    files = exp.inputs(case)
    chunk = run.check_every
    chunks = max(1, math.ceil(steps / chunk))
    # Cut the loading loop after a fixed number of chunks: the rest of the deck is unchanged.
    deck = re.sub(r"^variable chunk loop \d+", f"variable chunk loop {chunks}", files["in.deck"],
                  flags=re.MULTILINE)
    deck = deck.replace('if "${defl} >=', 'if "0 >', 1)
    files["in.deck"] = deck
    with tempfile.TemporaryDirectory() as tmp:
        for name, text in files.items():
            (Path(tmp) / name).write_text(text)
        t0 = time.perf_counter()
        proc = subprocess.run([binary, "-in", "in.deck", "-log", "log.liggghts"], cwd=tmp,
                              stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
        wall = time.perf_counter() - t0
        if proc.returncode != 0:
            raise SystemExit(f"LIGGGHTS failed for {conditions}: see its log")
        loop = sum(float(m) for m in re.findall(r"^Loop time of ([0-9.eE+-]+)",
                                                (Path(tmp) / "log.liggghts").read_text(), re.MULTILINE))
    n = run.stalk.n_particles
    done = chunks * chunk
    per_step = loop / done
    return {"particles": n, "bonds": len(run.stalk.bonds), "steps": done, "wall_s": wall, "loop_s": loop,
            "rate": n * done / loop, "expected_steps": run.expected_steps,
            "full_run_s": run.expected_steps * per_step + (wall - loop)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=4000, help="timesteps per measurement")
    parser.add_argument("--quick", action="store_true", help="the default stalk only")
    args = parser.parse_args(argv)
    binary = find_engine().binary
    print(f"engine: {find_engine().version}, one process")
    base = measure({}, args.steps, binary)
    print(f"default stalk (250 mm, r 0.5 mm, {base['particles']} particles, {base['bonds']} bonds): "
          f"{base['rate']:.3g} particle-timesteps/s; a full run needs {base['expected_steps']:.3g} steps, "
          f"about {base['full_run_s']:.0f} s")
    if args.quick:
        return 0
    print()
    print("| length (mm) | span (mm) | particle radius (mm) | particles | bonds | steps of a full run "
          "| particle-steps/s | full run (s) |")
    print("|---|---|---|---|---|---|---|---|")
    cases = [(L, 0.5e-3) for L in (0.05, 0.1, 0.15, 0.25)] + [(0.25, r) for r in (0.75e-3, 1.0e-3)]
    for length, radius in cases:
        cond = {"length": length, "span": 0.6 * length, "particle_radius": radius, "bond_radius": radius}
        m = measure(cond, args.steps, binary)
        print(f"| {length * 1e3:.0f} | {0.6 * length * 1e3:.0f} | {radius * 1e3:.2f} | {m['particles']} | "
              f"{m['bonds']} | {m['expected_steps']:.3g} | {m['rate']:.3g} | {m['full_run_s']:.0f} |")
        sys.stdout.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
