"""Softer particles: a heap at its study's shear moduli against stiffer ones, in one batch.

A usual DEM speed-up is a particle shear modulus below the material's: the timestep is a fraction of
the Rayleigh time, which grows as 1 / sqrt(G), and the angle of repose of a bulk barely moves with the
particles' stiffness (Lommen et al. 2014, Particuology 12:107-112). The demo calibration profile
(studies/calibrate-demo/) simulates its stalks and seeds at a quarter of the shear moduli its
reference gives; this benchmark measures what that saves and whether it moves the responses.

The study runs as a two-point design over the shear moduli of its particle materials (every material
but the steel of the walls): the study's own values, and `--stiffer` times them, with the same seeds.
`--set PATH=VALUE` changes a value of the study first (e.g. a corner of the calibration ranges). Both
arms run in one `demcal run` batch on the real engine, so they see the same machine.

Prints per arm the runs done and failed, the mean wall time per run, and the mean and sd over seeds of
the repose angle, the heap height and the heap spread; then the speed ratio and the change of each
mean against its standard error. No assertions. The figures in docs/performance.md ("Softer
particles") came from it.

Usage: python benchmarks/softer_particles.py [--study FILE] [--stiffer 4] [--seeds 20] [--workers 2]
       [--set contacts.stalk-stalk.static_friction=0.9 ...] [--keep DIR]
"""

from __future__ import annotations

import argparse
import math
import re
import subprocess
import sys
import tempfile
import tomllib
from pathlib import Path

import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
STUDY = ROOT / "studies" / "calibrate-demo" / "repose.toml"
DEMCAL = [sys.executable, "-m", "demcal.cli"]
WALLS = {"steel"}
RESPONSES = {"repose_angle_deg": ("angle", "deg", 1.0), "heap_height_m": ("height", "mm", 1e3),
             "heap_spread_m": ("spread", "mm", 1e3)}


def set_value(text: str, path: str, value: str) -> str:
    """The study text with the key `path` (section.key, e.g. contacts.stalk-stalk.static_friction) set."""
    section, _, key = path.rpartition(".")
    pattern = re.compile(rf"(^\[{re.escape(section)}\][^\[]*?^{re.escape(key)}\s*=)[^\n#]*", re.M | re.S)
    if not pattern.search(text):
        raise SystemExit(f"--set {path}: the study has no key {key!r} in [{section}]")
    return pattern.sub(lambda m: f"{m.group(1)} {value}  ", text, count=1)


def design_study(text: str, folder: Path, name: str, seeds: int, stiffer: float) -> Path:
    """The study as a two-point table design over its particle materials' shear moduli."""
    materials = tomllib.loads(text)["materials"]
    moduli = {f"materials.{m}.shear_modulus": float(v["shear_modulus"])
              for m, v in materials.items() if m not in WALLS}
    text = re.sub(r'^name = ".*"$', f'name = "{name}"', text, count=1, flags=re.M)
    text = re.sub(r"^seeds = .*$", f"seeds = {list(range(1, seeds + 1))}", text, count=1, flags=re.M)
    text = re.sub(r"^measurements = .*\n", "", text, flags=re.M)
    table = pd.DataFrame([moduli, {p: stiffer * g for p, g in moduli.items()}])
    table.to_csv(folder / f"{name}-arms.csv", index=False)
    factors = "\n".join(f'"{p}" = [{g!r}, {stiffer * g!r}]' for p, g in moduli.items())
    study = folder / f"{name}.toml"
    study.write_text(f'{text}\n[factors]\n{factors}\n\n[design]\nkind = "table"\nfile = "{name}-arms.csv"\n')
    return study


def main(argv: list[str]) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--study", type=Path, default=STUDY, help="a repose or mixture study file")
    parser.add_argument("--stiffer", type=float, default=4.0, help="shear moduli of the reference arm, "
                        "as a multiple of the study's (default 4: the reference values of the demo profile)")
    parser.add_argument("--seeds", type=int, default=20, help="seeds per arm (1 to N; default 20)")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--set", action="append", default=[], metavar="PATH=VALUE")
    parser.add_argument("--keep", type=Path, help="keep the run folders here (default: a temporary folder)")
    args = parser.parse_args(argv)
    if args.seeds < 2:
        parser.error("--seeds: at least 2 (a change is measured against the seed-to-seed scatter)")
    text = args.study.read_text()
    for item in args.set:
        path, _, value = item.partition("=")
        text = set_value(text, path.strip(), value.strip())

    with tempfile.TemporaryDirectory() as tmp:
        folder = args.keep or Path(tmp)
        folder.mkdir(parents=True, exist_ok=True)
        study = design_study(text, folder, "softer-particles", args.seeds, args.stiffer)
        print(f"{args.study.name}, {args.seeds} seeds per arm, {args.workers} workers" +
              "".join(f", {s}" for s in args.set), flush=True)
        subprocess.run([*DEMCAL, "run", str(study), "--runs-dir", str(folder / "runs"),
                        "--workers", str(args.workers)], cwd=folder, check=True, stdout=subprocess.DEVNULL)
        results = pd.read_csv(folder / "runs" / "softer-particles" / "results.csv")

    moduli = [c for c in results.columns if c.endswith(".shear_modulus")]
    groups = list(results.groupby("point_index"))
    labels = [", ".join(f"{c.split('.')[1]} G {rows[c].iloc[0]:.3g} Pa" for c in moduli) for _, rows in groups]
    width = max(len(s) for s in [*labels, "arm"])
    arms = {}
    print(f"\n{'arm':{width}s} {'done':>4s} {'failed':>6s} {'wall s':>7s}  " +
          "  ".join(f"{label} ({unit})".rjust(20) for label, unit, _ in RESPONSES.values()))
    for label, (point, rows) in zip(labels, groups, strict=True):
        done = rows[rows["status"] == "done"]
        arms[point] = done
        cells = "  ".join(f"{s * done[r].mean():9.2f} +- {s * done[r].std():6.2f} sd"
                          for r, (_, _, s) in RESPONSES.items())
        print(f"{label:{width}s} {len(done):4d} {len(rows) - len(done):6d} {done['wall_time_s'].mean():7.1f}  {cells}")

    soft, stiff = arms[0], arms[1]
    ratio = stiff["wall_time_s"].mean() / soft["wall_time_s"].mean()
    print(f"\nthe study's moduli against {args.stiffer:g}x: {ratio:.2f}x less wall time per run")
    for r, (label, unit, s) in RESPONSES.items():
        a, b = soft[r].dropna(), stiff[r].dropna()
        se = math.sqrt(a.var() / len(a) + b.var() / len(b))
        print(f"{label:7s} change {s * (a.mean() - b.mean()):+.2f} {unit} (standard error {s * se:.2f}; "
              f"{len(a)} and {len(b)} heaps measured)")


if __name__ == "__main__":
    main(sys.argv[1:])
