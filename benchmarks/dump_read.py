"""Dump reading throughput: demcal.engine.dump.read_dump against pandas.read_csv on the same file.

Writes a realistic single-snapshot `dump custom` file (200k atoms: id type x y z vx vy vz radius, in the
engine's layout) and a 5-snapshot file to a temporary directory, then times the best of several reads:

* `read_dump` (header parsed, columns named, validated) vs `pandas.read_csv(sep=' ', skiprows=9)`
  (raw numbers, no names, no checks) on the one-snapshot file;
* `read_last_snapshot` on the 5-snapshot file, against the same pandas call on a file holding that
  one snapshot.

Prints MB/s and the ratios (goal >= 0.8). Usage: python benchmarks/dump_read.py [N_ATOMS]
"""

from __future__ import annotations

import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pandas as pd

from demcal.engine.dump import read_dump, read_last_snapshot, write_dump


def _atoms(n: int, seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {
        "id": rng.permutation(n) + 1,
        "type": rng.integers(1, 3, n),
        "x": rng.uniform(-0.15, 0.15, n),
        "y": rng.uniform(-0.15, 0.15, n),
        "z": rng.uniform(0.0, 0.2, n),
        "vx": rng.normal(0, 1e-3, n),
        "vy": rng.normal(0, 1e-3, n),
        "vz": rng.normal(0, 1e-3, n),
        "radius": np.full(n, 0.00215),
    }


def _best_interleaved(fns: dict[str, Callable[[], object]], rounds: int = 7) -> dict[str, float]:
    """Best wall time of each function; rounds alternate between them so that load from other
    processes on the machine affects all of them alike."""
    best = dict.fromkeys(fns, float("inf"))
    for _ in range(rounds):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            best[name] = min(best[name], time.perf_counter() - t0)
    return best


def main(n: int = 200_000) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        one = Path(tmp) / "one.liggghts"
        write_dump(one, _atoms(n, 0), timestep=100000)
        many = Path(tmp) / "many.liggghts"
        for i in range(5):
            write_dump(many, _atoms(n, i), timestep=20000 * (i + 1), append=i > 0)
        last_only = Path(tmp) / "last.liggghts"
        write_dump(last_only, _atoms(n, 4), timestep=100000)

        size = one.stat().st_size / 1e6
        # Warm the page cache so that both readers see the same conditions.
        for p in (one, many, last_only):
            p.read_bytes()

        t = _best_interleaved({
            "pandas": lambda: pd.read_csv(one, sep=" ", skiprows=9, header=None),
            "demcal": lambda: read_dump(one),
            "last": lambda: read_last_snapshot(many),
            "pandas_last": lambda: pd.read_csv(last_only, sep=" ", skiprows=9, header=None),
        })
        t_pandas, t_demcal, t_last, t_pandas_last = t["pandas"], t["demcal"], t["last"], t["pandas_last"]

        snap = read_dump(one)
        assert snap.n_atoms == n  # sanity of the benchmark itself, not a performance assertion

        print(f"dump file: {n} atoms x 9 columns, {size:.1f} MB per snapshot")
        print(f"pandas.read_csv(sep=' ', skiprows=9): {size / t_pandas:7.1f} MB/s  ({t_pandas * 1e3:.0f} ms)")
        print(f"demcal read_dump                    : {size / t_demcal:7.1f} MB/s  ({t_demcal * 1e3:.0f} ms)")
        print(f"ratio read_dump / pandas            : {t_pandas / t_demcal:7.2f}  (goal >= 0.8)")
        print(f"demcal read_last_snapshot (5 snaps) : {size / t_last:7.1f} MB/s of the last snapshot "
              f"({t_last * 1e3:.0f} ms; file {many.stat().st_size / 1e6:.0f} MB)")
        print(f"ratio last snapshot / pandas        : {t_pandas_last / t_last:7.2f}  "
              "(pandas on a file holding only that snapshot)")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 200_000)
