"""Test doubles of the stage engine: an evaluator whose responses follow known functions plus seeded
noise, and a backend that 'runs' a job by writing the status a finished run would write. They test the
logic of the steps, the stages and the evaluator without the engine. Beside them, the one way the engine
tests start a stage again after an outside signal. Nothing in demcal imports this module."""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
import pandas as pd

from demcal.calibration.evaluator import summarise

Law = Callable[[Mapping[str, float]], float]


class PolynomialEvaluator:
    """`evaluate` / `evaluate_runs` of the stage engine's evaluator on known response laws (by response
    name, functions of the point's parameter paths), plus Gaussian noise of `noise` standard deviation
    drawn from the point and the seed, so the same run always gives the same value."""

    def __init__(self, laws: Mapping[str, Law], seeds: Sequence[int] = (1,), noise: float = 0.0):
        self.laws, self.seeds, self.noise = dict(laws), list(seeds), noise
        self.seen: dict[str, dict[str, Any]] = {}
        self.calls: list[int] = []
        self.left_out: list[str] = []  # a law never fails
        self.retries: list[dict[str, Any]] = []
        self.ran = 0  # no engine runs

    @property
    def responses(self) -> list[str]:
        return list(self.laws)

    @property
    def run_ids(self) -> list[str]:
        return list(self.seen)

    def evaluate_runs(self, points: Sequence[Mapping[str, float]], conditions: Any = None) -> pd.DataFrame:
        self.calls.append(len(points))
        rows = []
        for i, point in enumerate(points):
            for replicate, seed in enumerate(self.seeds, start=1):
                key = json.dumps([sorted(point.items()), seed])
                rid = hashlib.sha256(key.encode()).hexdigest()[:12]
                rng = np.random.default_rng(int(rid, 16))
                row = {"point": i, "condition": 0, **point, "replicate": replicate, "seed": seed,
                       "run_id": rid, "retry": 0}
                row.update({name: law(point) + self.noise * rng.standard_normal()
                            for name, law in self.laws.items()})
                self.seen.setdefault(rid, row)
                rows.append(row)
        return pd.DataFrame(rows)

    def evaluate(self, points: Sequence[Mapping[str, float]], conditions: Any = None) -> pd.DataFrame:
        return summarise(self.evaluate_runs(points, conditions), self.responses)

    def write_results(self) -> None:
        pass

    def dry_run(self, points: Any = None) -> None:
        pass


class StatusBackend:
    """A backend that finishes each job at once by writing its status.json: `outcome(job)` returns
    the responses of a done run, or a string, the reason of a failed one. Records the jobs it ran."""

    name = "status"

    def __init__(self, outcome: Callable[[Any], dict[str, float] | str]):
        self.outcome = outcome
        self.ran: list[str] = []

    def cancel(self) -> None:
        pass

    def run(self, jobs: Sequence[Any], engine: Any, on_done: Any, retry_failed: bool = False,
            stream: Any = None, on_tick: Any = None) -> None:
        for job in jobs:
            job.prepare(engine)
            result = self.outcome(job)
            status = ({"status": "failed", "reason": result, "responses": {}} if isinstance(result, str)
                      else {"status": "done", "reason": "", "responses": result})
            status["wall_time_s"] = 0.1
            job.run.write_status(status)
            self.ran.append(job.run.id)
            on_done(job.run, status)


def run_stage_resuming(cfg: Any, engine: Any, root: Any, attempts: int = 3) -> dict[str, Any]:
    """`stage.run_stage` on the real engine with two workers, started again (as a user would) when a
    run was stopped by a signal from outside demcal; such a run runs again on resuming."""
    import io

    from demcal.calibration import stage
    from demcal.errors import DemcalError
    from demcal.execution.backends import LocalBackend

    for attempt in range(attempts):
        try:
            return stage.run_stage(cfg, engine, root, LocalBackend(2), stream=io.StringIO())
        except DemcalError as err:
            if "from outside demcal" not in str(err) or attempt == attempts - 1:
                raise
    raise AssertionError("unreachable")
