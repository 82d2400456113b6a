"""The evaluator of a calibration stage: design points in, responses out, through the runner.

`Evaluator.evaluate(points)` maps design points (dicts of parameter path -> value, SI units) x the
study's condition series x its seeds to runs, runs the ones not yet done through the runner and its
backend (each deck rendered once; cached by input hash, so an interrupted stage resumes), and returns
per point x condition the mean, standard error and number of seeds of every response with the run ids.
Every run the evaluator has seen stays listed in its results table (`results`: a stage's own
runs/<study>/<stage>/results.csv, so that `demcal status` of the study or another stage on it never
drops them; by default the study's results.csv).

A failed run is retried once with a new seed, its own seed + the study's largest seed + 10001 (clear
of the study's seeds and of the seeds of repeated points), so that the retry is the same run whenever
the stage runs; when the deck has no random element
the new seed renders the same run, which is then run once more. A run whose retry is already done on
disk keeps it: a stage started again after a run was killed from outside decides on the runs it
decided on before, rather than running the killed one again and taking that instead. A run still
failed after its retry is left out of its point's mean while the point has other seeds (reported on
the stream); a point left with no run raises DemcalError naming the runs and their reasons. The
retries are listed in `Evaluator.retries` (and their runs in the results table). A run that
finished without one of the `require`d responses (a heap too flat to carry an angle) counts as failed
here: a stage cannot fit a design table with a hole in it.
"""

from __future__ import annotations

import dataclasses
import math
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, TextIO

import pandas as pd

from demcal.core.samples import sample_stats
from demcal.core.study import Study
from demcal.engine.binary import Engine
from demcal.errors import DemcalError
from demcal.execution import driver, runner
from demcal.execution.backends import Backend

Point = Mapping[str, float]
RETRY_SEED_GAP = 10_001


class Evaluator:
    """Runs design points of one study and keeps every run it has seen (see the module text)."""

    def __init__(self, study: Study, engine: Engine, root: Path, backend: Backend | None = None,
                 stream: TextIO | None = None, require: Sequence[str] = (), results: Path | None = None):
        self.study, self.engine, self.root = study, engine, root
        self.results = results
        self.require = list(require)
        self.backend, self.stream = backend, stream or sys.stderr
        self.jobs: dict[str, runner.Job] = {}  # every run seen, by id, in the order first seen
        self.retries: list[dict[str, Any]] = []
        self.ran = 0  # runs this evaluator set running (the rest of `jobs` were found done on disk)
        self.missing: list[str] = []  # runs still failed after their retry, of the last evaluation
        self.left_out: list[str] = []  # of every evaluation: runs left out of a point that kept other seeds

    @property
    def responses(self) -> list[str]:
        return list(self.study.spec.responses)

    def evaluate(self, points: Sequence[Point], conditions: Sequence[Mapping[str, Any]] | None = None
                 ) -> pd.DataFrame:
        """One row per point x condition (points outermost, in the order given): the factor values, the
        varied conditions, every response's mean over seeds, `<response>_se` (standard error; NaN for
        one seed) and `n` (the seeds in the mean), and `run_ids` (';'-joined). Failures as in
        `evaluate_runs`."""
        return summarise(self.evaluate_runs(points, conditions), self.responses)

    def evaluate_runs(self, points: Sequence[Point], conditions: Sequence[Mapping[str, Any]] | None = None,
                      strict: bool = True) -> pd.DataFrame:
        """One row per point x condition x seed: `point` and `condition` (indices), the factor values,
        the varied conditions, `replicate`, `seed`, `run_id`, `retry` (1 if the row is a retry of a
        failed run) and every response. A run still failed after its retry is left out and listed in
        `Evaluator.missing` (and, with `strict`, on the stream); with `strict`, a point x condition left
        with no run raises DemcalError naming the runs and their reasons."""
        series = [dict(c) for c in (self.study.condition_series if conditions is None else conditions)]
        subs = [self.study.with_points(points, conditions=c) for c in series]
        planned = [runner.plan(sub, self.engine, self.root) for sub in subs]
        every = [j for jobs in planned for j in jobs]
        settled = self._settled(every, subs)
        self._run([j for j in every if j.run.id not in settled], subs[0])
        failed = [j for j in every if j.run.id not in settled and self._unusable(j.status())]
        retry = {**settled, **self._retry(failed, subs)}
        rows, missing = [], []
        varied = self.study.varied_conditions
        for ci, jobs in enumerate(planned):
            for job in jobs:
                use, again = job, retry.get(job.run.id)
                if again is not None:
                    use = again
                st = use.status()
                why = self._unusable(st)
                if why:
                    missing.append(f"{use.run.id} ({why})")
                    continue
                row: dict[str, Any] = {"point": job.case.point_index, "condition": ci, **job.case.point}
                row.update({k: use.case.conditions[k] for k in varied})
                row.update(replicate=job.case.replicate, seed=use.case.seed, run_id=use.run.id,
                           retry=int(again is not None))
                row.update({name: st.get("responses", {}).get(name) for name in self.responses})
                rows.append(row)
        self.missing = missing
        if missing and strict:
            have = {(row["point"], row["condition"]) for row in rows}
            empty = [(p, c) for p in range(len(points)) for c in range(len(series)) if (p, c) not in have]
            if empty:
                raise DemcalError(self._missing_message(f"{len(empty)} design point(s) have no run left after "
                                                        "a retry with a new seed"))
            self.stream.write(f"{len(missing)} run(s) failed again after a retry with a new seed and are left "
                              f"out of their points' means: {self._listed()}\n")
            self.left_out += [m for m in missing if m not in self.left_out]
        if not rows:
            return pd.DataFrame(columns=["point", "condition", *varied, "replicate", "seed", "run_id", "retry",
                                         *self.responses])
        return pd.DataFrame(rows).sort_values(["point", "condition"], kind="stable").reset_index(drop=True)

    def _listed(self) -> str:
        return f"{'; '.join(self.missing[:5])}{' ...' if len(self.missing) > 5 else ''}"

    def _missing_message(self, what: str) -> str:
        return f"study {self.study.name}: {what}: {self._listed()}; see {runner.study_dir(self.study, self.root)}"

    def _unusable(self, status: Mapping[str, Any]) -> str:
        """Why a run's status cannot go into the table ('' when it can): not done, or done without a
        required response."""
        if status.get("status") != "done":
            return f"{status.get('status', 'pending')}: {status.get('reason', '')}"
        values = status.get("responses", {})
        lacking = [r for r in self.require if not _finite(values.get(r))]
        return f"done without {', '.join(lacking)}" if lacking else ""

    def dry_run(self, points: Sequence[Point] | None = None) -> None:
        """Render the decks of the study's own runs (or of `points`) without running them."""
        sub = self.study.with_points(points) if points else self.study
        jobs = runner.plan(sub, self.engine, self.root)
        runner.run_jobs(sub, jobs, self.engine, self.root, dry_run=True, stream=self.stream, results=self.results)

    def write_results(self) -> Path:
        """The results table (`results`, default the study's results.csv): every run the evaluator has seen."""
        return runner.write_results(self.study, list(self.jobs.values()), self.root, self.results)

    @property
    def run_ids(self) -> list[str]:
        return list(self.jobs)

    def _run(self, jobs: Sequence[runner.Job], sub: Study, retry_failed: bool = False) -> None:
        for job in jobs:
            self.jobs.setdefault(job.run.id, job)
        # As `demcal run`: pending runs, and once more a run stopped from outside (transient).
        pending = [j for j in runner.unique(jobs) if driver.wanted(j.status(), retry_failed)]
        table = self.results or runner.study_dir(self.study, self.root) / "results.csv"
        self.ran += len(pending)
        if pending or not table.exists():
            runner.run_jobs(sub, pending, self.engine, self.root, scheduler=self.backend, stream=self.stream,
                            retry_failed=retry_failed, listed=list(self.jobs.values()), results=self.results)
        else:
            self.write_results()

    def _retry(self, failed: Sequence[runner.Job], subs: Sequence[Study]) -> dict[str, runner.Job]:
        """Rerun each failed run once with a new seed; the retry job of each failed run id."""
        out: dict[str, runner.Job] = {}
        if not failed:
            return out
        same, fresh = [], []
        for job in failed:
            key = job.run.id
            if key in out:
                continue
            earlier = next((r for r in self.retries if r["run_id"] == key), None)
            again = self._retry_job(job, self._sub_of(job, subs))
            out[key] = again
            if earlier:  # retried once already (an earlier step asked for the same point)
                self._run([again], subs[0])
                continue
            (same if again.run.id == job.run.id else fresh).append(again)
            self._record_retry(job, again)
        if fresh:
            self._run(fresh, subs[0])
        if same:  # a deck without randomness: the same run once more
            self._run(same, subs[0], retry_failed=True)
        return out

    def _sub_of(self, job: runner.Job, subs: Sequence[Study]) -> Study:
        """The sub-study of the job's condition set: only the series' conditions tell them apart (a point
        may set a condition itself, e.g. the bond stiffness of the bending stage)."""
        varied = self.study.varied_conditions
        return next(s for s in subs if all(s.conditions.get(k) == job.case.conditions.get(k) for k in varied))

    def _settled(self, jobs: Sequence[runner.Job], subs: Sequence[Study]) -> dict[str, runner.Job]:
        """The runs that ran and are unusable (failed, killed from outside) whose retry is done on disk:
        the retry job of each, kept as the earlier call decided."""
        out: dict[str, runner.Job] = {}
        for job in jobs:
            st = job.status()
            if job.run.id in out or st.get("status", "pending") == "pending" or not self._unusable(st):
                continue
            again = self._retry_job(job, self._sub_of(job, subs))
            if again.run.id != job.run.id and not self._unusable(again.status()):
                out[job.run.id] = again
                self.jobs.setdefault(job.run.id, job)
                self.jobs.setdefault(again.run.id, again)
                if not any(r["run_id"] == job.run.id for r in self.retries):
                    self._record_retry(job, again)
        return out

    def _retry_job(self, job: runner.Job, sub: Study) -> runner.Job:
        """The one retry of a run: its point with the seed + the study's largest + RETRY_SEED_GAP (the same
        whenever asked, and never another replicate's seed)."""
        seed = job.case.seed + max(self.study.seeds) + RETRY_SEED_GAP
        again = runner.plan(sub.with_points([job.case.point], seeds=[seed]), self.engine, self.root)[0]
        # It stands in for the failed run: that run's point index and replicate, not those of a one-point
        # study (neither is part of the run's inputs, so its id stays the same).
        return dataclasses.replace(again, case=dataclasses.replace(
            again.case, point_index=job.case.point_index, replicate=job.case.replicate))

    def _record_retry(self, job: runner.Job, again: runner.Job) -> None:
        st = job.status()
        reason = st.get("reason") or self._unusable(st)
        self.retries.append({"run_id": job.run.id, "seed": job.case.seed, "reason": reason,
                             "retry_run_id": again.run.id, "retry_seed": again.case.seed})
        self.stream.write(f"retry: run {job.run.id} (seed {job.case.seed}) is unusable ({reason}): its point runs "
                          f"again with seed {again.case.seed} as run {again.run.id}\n")


def _finite(value: Any) -> bool:
    return isinstance(value, (int, float)) and math.isfinite(value)


def summarise(runs: pd.DataFrame, responses: Sequence[str]) -> pd.DataFrame:
    """The table of `Evaluator.evaluate` from that of `evaluate_runs`: one row per point x condition,
    with `n` its runs and, per response, the mean, `<response>_se` and `<response>_n` of the values
    its runs measured."""
    keys = ["point", "condition"]
    per_run = {*responses, "seed", "run_id", "replicate", "retry"}
    rows = []
    for _, group in runs.groupby(keys, sort=False):
        row = {k: group.iloc[0][k] for k in group.columns if k not in per_run}
        row["n"] = len(group)
        for name in responses:
            # A value a run could not measure (a heap too flat for an angle) is left out, never averaged.
            row[name], _, row[f"{name}_se"], row[f"{name}_n"] = sample_stats(group[name])
        row["run_ids"] = ";".join(group["run_id"])
        rows.append(row)
    return pd.DataFrame(rows).drop(columns=keys)
