"""Scheduling overhead of the Slurm backend on the single-node test cluster, printing figures (no
assertions).

1. Empty tasks: an array of N tasks that do nothing (`true`): submission to the last task's end, per
   task, and the first task's latency (sbatch until it leaves PENDING).
2. Engine runs: N identical copies of one small prepared repose run (40 segments), executed
   (a) here with `demcal execute`, as many at a time as the node has CPUs, and (b) as one array
   through demcal's batch script, alternating (a) and (b) REPEATS times. Prints the best wall times,
   their ratio (goal <= 1.1), and the time Slurm adds per task beyond the runs' own wall times
   (which takes out most of the noise of a shared machine); and whether every final dump is
   byte-identical (the engine on one core is deterministic for identical inputs).

Uses the cluster SLURM_CONF points at, else starts one with scripts/slurm-cluster.sh (root) and
stops it at the end. Usage: python benchmarks/slurm_overhead.py [N [REPEATS]]   (default 4 runs, 2 repeats)
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from demcal.cli import main as demcal_main
from demcal.execution import slurm

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from tests.conftest import small_study_text  # noqa: E402 - the test suite's small study

SCRIPT = ROOT / "scripts" / "slurm-cluster.sh"
POLL_S = 0.25


def _cluster_running() -> bool:
    if not os.environ.get("SLURM_CONF"):
        return False
    out = subprocess.run(["sinfo", "-h", "-o", "%t"], capture_output=True, text=True)
    return out.returncode == 0 and bool(out.stdout.strip())


def _start_cluster(folder: Path) -> float | None:
    folder.chmod(0o755)
    started = time.perf_counter()
    proc = subprocess.run(["bash", str(SCRIPT), "start", str(folder)], capture_output=True, text=True)
    if proc.returncode != 0:
        print(f"slurm overhead: skipped, no test cluster ({proc.stderr.strip().splitlines()[-1]})")
        return None
    os.environ["SLURM_CONF"] = str(folder / "slurm.conf")
    return time.perf_counter() - started


def empty_tasks(folder: Path, n: int) -> None:
    logs = folder / "empty"
    logs.mkdir()
    script = logs / "empty.sbatch"
    script.write_text(f"#!/bin/bash\n#SBATCH --output={logs}/%A_%a.out\ntrue\n")
    started = time.perf_counter()
    job = slurm.submit(script, n)
    first = None
    while True:
        states = slurm.poll(job, n)
        if first is None and any(s.state != "PENDING" for s in states.values()):
            first = time.perf_counter() - started
        if len(states) == n and all(s.finished for s in states.values()):
            break
        time.sleep(POLL_S)
    total = time.perf_counter() - started
    print(f"empty tasks: {n} in {total:.2f} s, {total / n:.2f} s per task; first task left PENDING "
          f"{first:.2f} s after sbatch (polling every {POLL_S} s)")


def _run_local(dirs: list[Path], lanes: int) -> float:
    started = time.perf_counter()
    queue, running = list(dirs), []
    while queue or running:
        while queue and len(running) < lanes:
            # A session of its own, as slurmstepd gives each task: with the kernel's autogroup
            # scheduling, a session's share of a busy machine does not depend on its process count.
            running.append(subprocess.Popen([sys.executable, "-m", "demcal.cli", "execute", str(queue.pop(0))],
                                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                            start_new_session=True))
        time.sleep(0.05)
        running = [p for p in running if p.poll() is None]
    return time.perf_counter() - started


def _walls(dirs: list[Path]) -> float:
    """Sum of the engine runs' own wall times (demcal execute's, from status.json)."""
    return sum(json.loads((d / "status.json").read_text())["wall_time_s"] for d in dirs)


def engine_runs(folder: Path, n: int, repeats: int) -> None:
    study = folder / "bench.toml"
    study.write_text(small_study_text(name="bench", segments=40, diameter=0.04, height=0.1))
    runs = folder / "runs"
    demcal_main(["run", str(study), "--dry-run", "--runs-dir", str(runs)])
    (prepared,) = [p for p in (runs / "bench").iterdir() if (p / "params.json").is_file()]
    lanes = os.cpu_count() or 1
    times: dict[str, list[float]] = {"local": [], "slurm": []}
    excess: dict[str, list[float]] = {"local": [], "slurm": []}
    dumps: set[bytes] = set()
    failed: list[int] = []
    # Alternate local and cluster batches (L S S L ...) so that a change in the machine's load
    # affects both alike; the best of each is compared.
    order = [k for r in range(repeats) for k in (("local", "slurm") if r % 2 == 0 else ("slurm", "local"))]
    for i, kind in enumerate(order):
        dirs = [shutil.copytree(prepared, folder / f"{kind}-{i}" / f"{j}") for j in range(n)]
        started = time.perf_counter()
        if kind == "local":
            _run_local(dirs, lanes)
        else:
            script, _ = slurm.write_array(folder / f"logs-{i}", slurm.ClusterResources(), dirs, job_name="bench")
            states = slurm.wait_array(slurm.submit(script, n), n, interval=POLL_S)
            failed += [t for t, st in states.items() if not st.ok]
        elapsed = time.perf_counter() - started
        times[kind].append(elapsed)
        # Wall time beyond what the engine runs themselves took, per task of a lane.
        excess[kind].append((elapsed - _walls(dirs) / lanes) / (n / lanes))
        dumps |= {(d / "final.dump").read_bytes() for d in dirs if (d / "final.dump").is_file()}
    t_local, t_slurm = min(times["local"]), min(times["slurm"])
    added = min(excess["slurm"]) - min(excess["local"])
    print(f"engine runs: {n} x 40 segments, {lanes} at a time, best of {repeats}: local {t_local:.1f} s "
          f"(all: {', '.join(f'{t:.1f}' for t in times['local'])}), Slurm array {t_slurm:.1f} s "
          f"(all: {', '.join(f'{t:.1f}' for t in times['slurm'])}), ratio {t_slurm / t_local:.3f} (goal <= 1.1)")
    print(f"overhead beyond the engine runs' own wall time, per task: local {min(excess['local']):.2f} s, "
          f"Slurm {min(excess['slurm']):.2f} s: Slurm adds {added:+.2f} s per task"
          f"{'; FAILED tasks ' + str(failed) if failed else ''}")
    print(f"determinism: {len(dumps)} distinct final dump(s) among {len(order) * n} identical runs "
          f"({'all identical' if len(dumps) == 1 else 'NOT identical'})")


def main(argv: list[str]) -> None:
    n = int(argv[0]) if argv else 4
    repeats = int(argv[1]) if len(argv) > 1 else 2
    with tempfile.TemporaryDirectory(prefix="demcal-slurm-bench-") as tmp:
        folder = Path(tmp)
        folder.chmod(0o755)  # munged (user munge) must reach a cluster's socket below it
        own = None
        if not _cluster_running():
            if os.geteuid() != 0:
                print("slurm overhead: skipped (no cluster at SLURM_CONF, and only root can start one)")
                return
            own = folder / "slurm-cluster"
            own.mkdir()
            started = _start_cluster(own)
            if started is None:
                return
            print(f"test cluster started in {started:.2f} s")
        try:
            empty_tasks(folder, 2 * n)
            engine_runs(folder, n, repeats)
        finally:
            if own is not None:
                subprocess.run(["bash", str(SCRIPT), "stop", str(own)], capture_output=True)


if __name__ == "__main__":
    main(sys.argv[1:])
