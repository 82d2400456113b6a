"""Cost of one repose run: the settings before issue #8 ("Cheaper runs") against the current defaults.

Runs the demo case (studies/demo.toml, 350 segments) on the real engine in up to three arms, one
engine process at a time so that the arms see the same machine:

* `before`: the old settings and the old deck (templates/repose.lmp.j2 of git revision OLD_DECK,
  rendered with the current code), i.e. a run as it was before the work;
* `old settings`: the current deck with the old settings, given explicitly as [numerics] overrides;
* `new`: the current deck with the current defaults.

The old settings are written out below (OLD_NUMERICS), so the comparison stays reproducible after
the defaults change. The deck revision needs git and this repository's history; without them, or with
--no-old-deck, the `before` arm is left out.

Prints, per arm and seed, the wall and CPU time of the run (engine and measurement), the simulated
time, the repose angle and the heap height, then per arm the means and the ratios of wall and CPU time
against `before` (or `old settings`), and the change of the mean angle against the seed-to-seed
standard deviation. No assertions. The figures in docs/performance.md ("Run cost") came from it.

Usage: python benchmarks/run_cost.py [--seeds 1,2,3] [--segments 350] [--no-old-deck] [--keep DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import re
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "studies" / "demo.toml"
DEMCAL = [sys.executable, "-m", "demcal.cli"]
# The last revision before the run-cost work: its repose deck is the `before` arm's.
OLD_DECK = "bad6e8b"
# Every [numerics] setting the run-cost work studied, at its value before the work.
OLD_NUMERICS = {
    "timestep_fraction": 0.2,
    "pour_fraction": 0.06,
    "settle_velocity": 0.01,
    "check_interval": 0.01,
    "min_phase_time": 0.1,
}


def study_text(name: str, seed: int, segments: int, numerics: dict[str, float]) -> str:
    """The demo study as a one-seed study `name`: without its measurements, with `segments` and
    with the keys of OLD_NUMERICS set to `numerics` (a key missing there takes the current default)."""
    text = DEMO.read_text()
    text = re.sub(r'^name = ".*"$', f'name = "{name}"', text, count=1, flags=re.M)
    text = re.sub(r"^seeds = .*$", f"seeds = [{seed}]", text, count=1, flags=re.M)
    text = re.sub(r"^measurements = .*\n", "", text, count=1, flags=re.M)
    text = re.sub(r"^segments = \d+", f"segments = {segments}", text, count=1, flags=re.M)
    head, sep, rest = text.partition("[numerics]\n")
    block, blank, tail = rest.partition("\n\n")
    kept = [line for line in block.splitlines() if line.split("=")[0].strip() not in OLD_NUMERICS]
    lines = kept + [f"{k} = {v!r}" for k, v in numerics.items()]
    return head + sep + "\n".join(lines) + blank + tail


def old_templates(folder: Path) -> Path | None:
    """A templates folder holding the repose deck of OLD_DECK, or None without git or history."""
    try:
        text = subprocess.run(["git", "-C", str(ROOT), "show", f"{OLD_DECK}:templates/repose.lmp.j2"],
                              capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        return None
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "repose.lmp.j2").write_text(text)
    return folder


def run_arm(folder: Path, name: str, seed: int, segments: int, numerics: dict[str, float],
            templates: Path | None) -> dict[str, float]:
    study = folder / f"{name}.toml"
    study.write_text(study_text(name, seed, segments, numerics))
    env = None if templates is None else {**os.environ, "DEMCAL_TEMPLATES": str(templates)}
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    started = time.perf_counter()
    subprocess.run([*DEMCAL, "run", str(study), "--runs-dir", str(folder / "runs"), "--workers", "1"],
                   cwd=folder, env=env, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    wall = time.perf_counter() - started
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    status = json.loads(next((folder / "runs" / name).glob("*/status.json")).read_text())
    if status["status"] != "done":
        raise SystemExit(f"{name}: the run failed: {status.get('reason')}")
    r = status["responses"]
    return {"wall": wall, "cpu": after.ru_utime + after.ru_stime - before.ru_utime - before.ru_stime,
            "sim": r["simulated_time_s"], "angle": r["repose_angle_deg"], "height": r["heap_height_m"],
            "hertz": r["timestep_hertz_fraction"]}


def _sd(values: list[float]) -> float:
    return statistics.stdev(values) if len(values) > 1 else float("nan")


def main(argv: list[str]) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", default="1", help="comma-separated insertion seeds (default 1)")
    parser.add_argument("--segments", type=int, default=350)
    parser.add_argument("--no-old-deck", action="store_true", help="leave out the `before` arm")
    parser.add_argument("--keep", type=Path, help="keep the run folders here (default: a temporary folder)")
    args = parser.parse_args(argv)
    seeds = [int(s) for s in args.seeds.split(",")]

    with tempfile.TemporaryDirectory() as tmp:
        folder = args.keep or Path(tmp)
        folder.mkdir(parents=True, exist_ok=True)
        arms: list[tuple[str, dict[str, float], Path | None]] = []
        templates = None if args.no_old_deck else old_templates(folder / "old-templates")
        if templates is not None:
            arms.append(("before", OLD_NUMERICS, templates))
        elif not args.no_old_deck:
            print(f"(no `before` arm: git cannot show {OLD_DECK}:templates/repose.lmp.j2 here)")
        arms += [("old settings", OLD_NUMERICS, None), ("new", {}, None)]

        results: dict[str, list[dict[str, float]]] = {label: [] for label, _, _ in arms}
        print(f"demo case, {args.segments} segments, seeds {seeds}, one engine process at a time")
        print(f"{'arm':13s} {'seed':>4s} {'wall s':>7s} {'cpu s':>7s} {'sim s':>6s} {'angle':>6s} "
              f"{'height mm':>9s} {'hertz':>6s}")
        for seed in seeds:  # arms interleaved, so slow drifts of the machine's load hit them alike
            for label, numerics, tpl in arms:
                name = f"cost-{label.replace(' ', '-')}-s{seed}"
                r = run_arm(folder, name, seed, args.segments, numerics, tpl)
                results[label].append(r)
                print(f"{label:13s} {seed:4d} {r['wall']:7.1f} {r['cpu']:7.1f} {r['sim']:6.2f} "
                      f"{r['angle']:6.2f} {1000 * r['height']:9.1f} {r['hertz']:6.3f}", flush=True)

        ref_label = arms[0][0]
        ref = results[ref_label]
        ref_angle = statistics.mean(r["angle"] for r in ref)
        print(f"\nper arm, mean over {len(seeds)} seed(s); ratios against `{ref_label}`")
        for label, rows in results.items():
            wall, cpu = (statistics.mean(r[k] for r in rows) for k in ("wall", "cpu"))
            angles = [r["angle"] for r in rows]
            line = (f"{label:13s} wall {wall:6.1f} s ({statistics.mean(r['wall'] for r in ref) / wall:4.2f}x "
                    f"faster)  cpu {cpu:6.1f} s ({statistics.mean(r['cpu'] for r in ref) / cpu:4.2f}x)  "
                    f"angle {statistics.mean(angles):5.2f} deg")
            if len(seeds) > 1:
                line += (f" +- {_sd(angles):.2f} (sd), change {statistics.mean(angles) - ref_angle:+.2f} "
                         f"deg against a seed sd of {_sd([r['angle'] for r in ref]):.2f}")
            print(line)


if __name__ == "__main__":
    main(sys.argv[1:])
