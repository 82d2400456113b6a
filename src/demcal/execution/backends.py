"""Backends decide where runs execute; they know nothing about experiments or results.

A backend takes planned runs (each with its `run` folder and a `prepare(engine)` that writes its
inputs), executes the ones still wanted and calls `on_done(run, status)` as each finishes. Its
lifecycle is the same for every backend: `run` (submit and wait), `cancel` (stop what it started,
leaving those runs pending). `LocalBackend` runs them on this machine, one engine process per worker.

Every run folder is claimed by exactly one executor (`RunDir.claim`), so two batches of one study can
run at once: each works on the runs nobody holds, then waits for the ones the other holds and reports
them as they finish, without running anything twice.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from typing import Any, Protocol, TextIO

from demcal.engine.binary import Engine
from demcal.errors import DemcalError
from demcal.execution import driver
from demcal.execution.rundir import Held, RunDir, describe_owner

OnDone = Callable[[RunDir, dict[str, Any]], None]
# Called every TICK seconds with the runs executing now (for progress within runs).
OnTick = Callable[[Sequence[RunDir]], None]
# Seconds between looks at a run folder another batch holds.
HELD_POLL = 1.0
TICK = 2.0


class PlannedRun(Protocol):
    run: RunDir

    def prepare(self, engine: Engine) -> None:
        """Write the run's input files into its folder (called holding the folder's claim)."""

    def status(self) -> dict[str, Any]:
        """The run's status judged by the limits in force now (`driver.classify`)."""


class Backend(Protocol):
    def run(self, jobs: Sequence[PlannedRun], engine: Engine, on_done: OnDone, retry_failed: bool = False,
            stream: TextIO | None = None, on_tick: OnTick | None = None) -> None:
        """Execute every wanted run; call on_done as each finishes (and on_tick now and then with
        the runs executing). Returns when all have finished."""

    def cancel(self) -> None:
        """Stop every engine this backend started; their runs stay pending."""


class LocalBackend:
    """Runs on this machine with `workers` engine processes at a time."""

    name = "local"

    def __init__(self, workers: int):
        if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
            raise DemcalError(f"--workers must be a whole number >= 1 (got {workers!r})")
        self.workers = workers
        self.stopper = driver.Stopper()
        self.active: dict[str, RunDir] = {}
        self.on_tick: OnTick | None = None

    def cancel(self) -> None:
        self.stopper.stop()

    def run(self, jobs: Sequence[PlannedRun], engine: Engine, on_done: OnDone, retry_failed: bool = False,
            stream: TextIO | None = None, on_tick: OnTick | None = None) -> None:
        self.on_tick = on_tick
        held = self._pool(jobs, engine, on_done, retry_failed)
        if held:
            owners = sorted({describe_owner(h) for h in (j.run.holder() for j in held) if h})
            if stream is not None and owners:
                stream.write(f"waiting for {len(held)} run(s) held by another batch: {'; '.join(owners)}\n")
                stream.flush()
        # Runs another executor held when this batch reached them: wait until each is released,
        # report it if that batch finished it, run it here if that batch left it pending.
        while held and not self.stopper.stopped:
            free = [j for j in held if j.run.holder() is None]
            held = [j for j in held if j not in free]
            found = {j.run.id: j.status() for j in free}
            for job in free:
                if not driver.wanted(found[job.run.id], retry_failed):
                    on_done(job.run, found[job.run.id])
            held += self._pool([j for j in free if driver.wanted(found[j.run.id], retry_failed)], engine,
                               on_done, retry_failed)
            if held:
                self.stopper.wait(HELD_POLL)

    def _pool(self, jobs: Sequence[PlannedRun], engine: Engine, on_done: OnDone,
              retry_failed: bool) -> list[PlannedRun]:
        """Execute `jobs` on the workers; return the ones another executor holds."""
        held: list[PlannedRun] = []

        def work(job: PlannedRun) -> dict[str, Any] | None:
            self.active[job.run.id] = job.run
            try:
                return driver.execute(job.run, engine, prepare=lambda: job.prepare(engine),
                                      retry_failed=retry_failed, stopper=self.stopper, status=job.status)
            except Held:
                held.append(job)
                return None
            finally:
                self.active.pop(job.run.id, None)

        if not jobs:
            return held
        pool = ThreadPoolExecutor(max_workers=self.workers)
        futures: dict[Future, PlannedRun] = {}
        try:
            futures = {pool.submit(work, job): job for job in jobs}
            pending = set(futures)
            while pending:
                done, pending = wait(pending, timeout=TICK, return_when=FIRST_COMPLETED)
                if not done and self.on_tick is not None:
                    self.on_tick(list(self.active.values()))
                for fut in done:
                    try:
                        status = fut.result()
                    except driver.Interrupted:
                        continue
                    if status is not None:
                        on_done(futures[fut].run, status)
        except BaseException:
            self.cancel()
            raise
        finally:
            pool.shutdown(wait=True, cancel_futures=True)
        return held
