"""The batch runner: expand a study into runs, skip what is already done, execute the rest with a
scheduler, and keep `runs/<study>/results.csv` in step with the run directories.

The run directories are the source of truth; results.csv is rebuilt from them (atomically) as runs
finish, so an interrupted batch leaves no duplicated or half-written rows and simply resumes on the
next call. Each row's status is judged against the study's limits in force now (`driver.classify`).
"""

from __future__ import annotations

import io
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

import pandas as pd

from demcal.core.study import Case, Study
from demcal.engine.binary import Engine
from demcal.engine.deck import template_files
from demcal.errors import DemcalError
from demcal.execution import driver
from demcal.execution.backends import Backend, LocalBackend
from demcal.execution.rundir import STATES, Held, RunDir, run_id
from demcal.experiments import EXPERIMENTS
from demcal.files import atomic_write

RESULT_META = ["run_id", "status", "point_index", "replicate", "seed"]
# Shortest interval (s) between two rewrites of results.csv while a batch runs: rebuilding it reads
# every run folder, which for thousands of short runs would cost more than the runs.
RESULTS_INTERVAL = 2.0
# Seconds between progress lines within runs when the output is a log, not a terminal.
LOG_TICK = 60.0


@dataclass
class Job:
    """A planned run: its case, its input files and where it lives."""

    case: Case
    inputs: dict[str, str]
    run: RunDir

    def prepare(self, engine: Engine) -> None:
        self.run.prepare(self.inputs, self.case, engine)

    def status(self) -> dict[str, Any]:
        """The run's status judged against the limits the study sets now."""
        return driver.classify(self.run.status(), self.case.numerics, EXPERIMENTS[self.case.experiment])


def study_dir(study: Study, root: Path) -> Path:
    return root / study.name


def default_runs_dir(study_path: Path) -> Path:
    """Where a study's runs go when no --runs-dir is given: `runs/` of the study's project, the
    nearest folder above the study file holding `runs/`, `pyproject.toml` or `.git` (else the study
    file's own folder). The same study thus finds the same runs from any working directory."""
    folder = study_path.resolve().parent
    for candidate in (folder, *folder.parents):
        if any((candidate / marker).exists() for marker in ("runs", "pyproject.toml", ".git")):
            return candidate / "runs"
    return folder / "runs"


def read_results(base: Path, responses: Sequence[str] = (), study: str = "STUDY") -> pd.DataFrame:
    """`base/results.csv` as the runner wrote it; DemcalError naming the file when it is missing,
    truncated or not a results table (rebuild it with `demcal status`), or when a finished run's
    value of one of `responses` is no number (an empty one is a value the run could not measure).
    `study`: the study file, as the hints' commands name it."""
    path = base / "results.csv"
    # The runs folder in the hint: one given by --runs-dir must be given again.
    hint = f"run `demcal status {study} --runs-dir {base.parent}` to rebuild it from the run folders"
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        if not base.parent.exists():
            raise DemcalError(f"{path} not found: the runs folder {base.parent} does not exist (a --runs-dir "
                              "mistyped?)") from None
        raise DemcalError(f"{path} not found: run `demcal run {study} --runs-dir {base.parent}` first") from None
    except OSError as err:
        raise DemcalError(f"{path}: unreadable ({err.strerror})") from None
    if not raw.endswith(b"\n"):
        raise DemcalError(f"{path}: truncated (no final line end); {hint}")
    try:
        # Run ids are folder names, even when all digits (a number would drop leading zeros).
        table = pd.read_csv(io.BytesIO(raw), dtype={"run_id": str, "job_id": str})
    except (ValueError, UnicodeDecodeError) as err:
        raise DemcalError(f"{path}: not a results table ({str(err).splitlines()[0]}); {hint}") from None
    missing = [c for c in RESULT_META if c not in table.columns]
    if missing:
        raise DemcalError(f"{path}: no column {missing[0]!r}; {hint}")
    if table.empty:
        raise DemcalError(f"{path}: lists no runs; {hint}")
    bad = ~table["status"].isin(STATES)
    if bad.any():
        raise DemcalError(f"{path} line {int(bad.to_numpy().argmax()) + 2}: status "
                          f"{table['status'][bad].iloc[0]!r} is not one of {', '.join(STATES)}; {hint}")
    done = (table["status"] == "done").to_numpy()
    for name in (r for r in responses if r in table.columns):
        given = table[name].notna().to_numpy() & done
        bad = given & pd.to_numeric(table[name], errors="coerce").isna().to_numpy()
        if bad.any():
            line = int(bad.argmax())
            raise DemcalError(f"{path} line {line + 2}: {name} {table[name].iloc[line]!r} is not a number; {hint}")
        table[name] = pd.to_numeric(table[name], errors="coerce")
    return table


def current_results(study: Study, base: Path, responses: Sequence[str] = (),
                    warn: Callable[[str], None] | None = None) -> pd.DataFrame:
    """The results table of the study as it now stands, read from its run folders (nothing written):
    a study edited under the same name, or rendered differently by another demcal, keeps its runs
    folder, whose results.csv lists the runs of before until the next `demcal run` or `demcal status`.
    Its runs are planned with the build the listed folders record (`warn` names the rows that are not
    runs of that plan), and DemcalError when none of the plan's runs has finished but the listed ones had.
    Where the folders record no build, or several, results.csv is taken as it is."""
    listed = read_results(base, responses, str(study.path))
    found = _builds(base / str(rid) for rid in listed["run_id"])
    builds = {(version, mpi) for _, version, mpi in found}
    if len(builds) != 1:
        if len(builds) > 1 and warn is not None:
            warn(f"the runs of {base / 'results.csv'} were made with {len(builds)} LIGGGHTS builds or MPI counts: "
                 "they are taken as listed, not checked against the study's plan")
        return listed
    (version, mpi), binary = builds.pop(), min(b for b, _, _ in found)
    table = results_table(study, plan(study, Engine(binary=binary, version=version, mpi=mpi), base.parent))
    for name in (r for r in responses if r in table.columns):
        table[name] = pd.to_numeric(table[name], errors="coerce")
    stale = listed[~listed["run_id"].isin(set(table["run_id"])) & (listed["status"] == "done")]
    if len(stale) and not (table["status"] == "done").any():
        raise DemcalError(f"{base / 'results.csv'} lists only runs that {study.path.name} no longer plans (none of "
                          f"its {len(table)} planned runs has finished; its file or demcal's decks changed): run "
                          f"`demcal run {study.path}`")
    if len(stale) and warn is not None:
        warn(f"{len(stale)} finished run(s) of {base / 'results.csv'} are not runs {study.path.name} now plans "
             "(its file or demcal's decks changed) and are left out")
    return table


def plan(study: Study, engine: Engine, root: Path) -> list[Job]:
    """Render every run of the study (pure apart from reading templates); nothing is written."""
    folder = study_dir(study, root)
    return [Job(case, inputs, RunDir(folder / run_id(inputs, engine.version, engine.mpi)))
            for case, inputs in render(study)]


class IdenticalRuns(DemcalError):
    """Two runs of a study render the same engine inputs: the experiment does not resolve what they
    differ in (`differences`, in words)."""

    def __init__(self, study: Study, differences: str) -> None:
        self.differences = differences
        super().__init__(f"{study.path}: two runs of the study have identical inputs ({differences}): the "
                         f"{study.experiment} experiment does not resolve that difference; give distinct seeds, "
                         "design points or conditions")


def render(study: Study) -> list[tuple[Case, dict[str, str]]]:
    """Every case of the study with its input files (pure apart from reading templates).

    A repeated design point runs with seeds of its own (`Study.point_seeds`); when the experiment's
    deck has no random element the repetition renders the same inputs as the first, and the two
    cases share that one run (it is listed once per case in the results). Any other pair of cases
    with identical inputs is an error naming what they differ in: the experiment does not resolve it."""
    experiment = study.spec
    out = []
    first: dict[str, Case] = {}
    for case in study.cases():
        inputs = experiment.inputs(case)
        key = run_id(inputs, "")  # the engine is the same for every run: the inputs alone decide
        other = first.get(key)
        if other is not None and not (other.point_index != case.point_index and other.point == case.point
                                      and other.conditions == case.conditions):
            raise IdenticalRuns(study, differences(other, case))
        first.setdefault(key, case)
        out.append((case, inputs))
    return out


def differences(a: Case, b: Case) -> str:
    """What two cases differ in, as "name a vs b" items (parameters, conditions, seed)."""
    items = [(k, a.point.get(k), b.point.get(k)) for k in sorted({*a.point, *b.point})]
    # A point's `conditions.X` is also in the case's conditions: name it once.
    items += [(f"conditions.{k}", a.conditions.get(k), b.conditions.get(k))
              for k in sorted({*a.conditions, *b.conditions}) if f"conditions.{k}" not in {*a.point, *b.point}]
    items.append(("seed", a.seed, b.seed))
    diff = [f"{k} {x:g} vs {y:g}" if isinstance(x, float) and isinstance(y, float) else f"{k} {x} vs {y}"
            for k, x, y in items if x != y]
    return "; ".join(diff) or "no difference in parameters, conditions or seed"


def unique(jobs: Sequence[Job]) -> list[Job]:
    """The jobs with distinct runs, first occurrence kept (cases of a repeated point may share one)."""
    out: dict[str, Job] = {}
    for job in jobs:
        out.setdefault(job.run.id, job)
    return list(out.values())


def results_table(study: Study, jobs: Sequence[Job]) -> pd.DataFrame:
    """One row per planned run: id, status, design point, conditions, factors, responses, wall time."""
    experiment = study.spec
    rows = []
    for job in jobs:
        st = job.status()
        done = st.get("status") == "done"
        row: dict[str, Any] = {"run_id": job.run.id, "status": st.get("status", "pending"),
                               "point_index": job.case.point_index, "replicate": job.case.replicate,
                               "seed": job.case.seed}
        row.update(job.case.conditions)
        row.update(job.case.point)
        for name in experiment.responses:
            row[name] = st.get("responses", {}).get(name) if done else None
        row["wall_time_s"] = st.get("wall_time_s")
        row["reason"] = st.get("reason", "")
        row["job_id"] = st.get("job_id") or ""
        rows.append(row)
    return pd.DataFrame(rows)


def write_results(study: Study, jobs: Sequence[Job], root: Path, path: Path | None = None) -> Path:
    """The results table of `jobs` at `path` (default: the study's results.csv)."""
    path = path or study_dir(study, root) / "results.csv"
    atomic_write(path, results_table(study, jobs).to_csv(index=False))
    return path


class Progress:
    """A one-line progress bar with done/failed/remaining and an ETA from this batch's pace."""

    def __init__(self, total: int, done: int, failed: int, stream: TextIO | None = None):
        self.total, self.done, self.failed = total, done, failed
        self.start, self.finished_here = time.time(), 0
        self.deadline: float | None = None  # when the batch should end, at the pace of its finished runs
        self.stream = stream or sys.stderr
        self.tty = self.stream.isatty()
        self.last_tick = time.time()

    def tick(self, running: str) -> None:
        """Show how far the running runs have got, on the same line (a line a minute in a log)."""
        if self.tty or time.time() - self.last_tick > LOG_TICK:
            self.last_tick = time.time()
            self.update(label=running)

    def update(self, status: str | None = None, label: str = "") -> None:
        if status == "done":
            self.done += 1
        elif status == "failed":
            self.failed += 1
        left = self.total - self.done - self.failed
        now = time.time()
        if status:
            self.finished_here += 1
            # Set when a run finishes and counted down between: a pace recomputed at every tick would
            # make the ETA grow while the running runs go on.
            self.deadline = now + (now - self.start) / self.finished_here * left
        eta = f"{max(0.0, self.deadline - now):.0f} s" if self.deadline is not None else "?"
        width = 30
        filled = round(width * (self.done + self.failed) / max(1, self.total))
        text = (f"[{'#' * filled}{'.' * (width - filled)}] {self.done} done, {self.failed} failed, "
                f"{left} left, ETA {eta}{'  ' + label if label else ''}")
        if self.tty:
            self.stream.write("\r" + text[:160].ljust(100))
        else:
            self.stream.write(text + "\n")
        self.stream.flush()

    def close(self) -> None:
        if self.tty:
            self.stream.write("\n")


def _copy_study_files(study: Study, base: Path) -> None:
    """The study file into its runs folder, and its own deck template with the files that includes
    into `template/` there, so the folder says what made its runs (the decks themselves are in every
    run folder)."""
    atomic_write(base / "study.toml", study.path.read_bytes())
    folder, kept = study.spec.template_folder, base / "template"
    names = set(template_files(study.spec.template, folder)) if folder is not None else set()
    if kept.is_dir():  # a file the template no longer includes is no longer what made the runs
        for old in kept.rglob("*"):
            if old.is_file() and old.relative_to(kept).as_posix() not in names:
                old.unlink()
    for name in names:
        atomic_write(kept / name, (folder / name).read_bytes())


def run_study(study: Study, engine: Engine, root: Path, scheduler: Backend | None = None,
              dry_run: bool = False, stream: TextIO | None = None,
              retry_failed: bool = False) -> pd.DataFrame:
    """Run every pending run of the study (and the failed ones with `retry_failed`); return the results
    table (also written to disk). `scheduler` is the backend (default: one local worker)."""
    return run_jobs(study, plan(study, engine, root), engine, root, scheduler, dry_run, stream, retry_failed)


def run_jobs(study: Study, jobs: Sequence[Job], engine: Engine, root: Path, scheduler: Backend | None = None,
             dry_run: bool = False, stream: TextIO | None = None, retry_failed: bool = False,
             listed: Sequence[Job] | None = None, results: Path | None = None) -> pd.DataFrame:
    """`run_study` of planned jobs (`plan`), so a caller that plans its own runs renders each once.
    The results table (`results`, default the study's results.csv) lists `listed` (default: the jobs),
    e.g. every run a calibration stage has seen so far; the table returned is that of the jobs."""
    stream = stream or sys.stderr
    listed = jobs if listed is None else listed
    base = study_dir(study, root)
    try:
        base.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise DemcalError(f"cannot create the runs folder {base}: {err.strerror}") from None
    _copy_study_files(study, base)
    distinct = unique(jobs)
    # Each status read once: a run another batch moves on meanwhile is that batch's to count.
    found = {job.run.id: job.status() for job in distinct}
    todo = [j for j in distinct if driver.wanted(found[j.run.id], retry_failed)]
    if dry_run:
        prepared = _render_only(todo, engine, stream)
        write_results(study, listed, root, results)
        stream.write(f"{study.name}: {len(jobs)} run{'' if len(jobs) == 1 else 's'}, {prepared} "
                     f"deck{'' if prepared == 1 else 's'} rendered in {base} (dry run)\n")
        return results_table(study, jobs)
    write_results(study, listed, root, results)
    wanted = {job.run.id for job in todo}  # by id: comparing jobs compares their decks, for every pair
    finished = {"done": 0, "failed": 0}
    for rid, status in found.items():
        if rid not in wanted:
            finished[status["status"]] = finished.get(status["status"], 0) + 1
    progress = Progress(len(distinct), finished["done"], finished["failed"], stream)
    progress.update()
    last_write = time.time()

    def on_done(run: RunDir, status: dict[str, Any]) -> None:
        nonlocal last_write
        if time.time() - last_write > RESULTS_INTERVAL:
            write_results(study, listed, root, results)
            last_write = time.time()
        label = f"{run.id} {status['status']}"
        if status["status"] == "failed":
            label += f": {status['reason']}"
        progress.update(status["status"], label)

    cases = {j.run.id: j.case for j in todo}

    def on_tick(running: Sequence[RunDir]) -> None:
        experiment = study.spec
        progress.tick("; ".join(f"{r.id[:8]}: {experiment.progress(r.path, cases[r.id])}"
                                for r in running if r.id in cases))

    try:
        (scheduler or LocalBackend(1)).run(todo, engine, on_done, retry_failed=retry_failed, stream=stream,
                                           on_tick=on_tick)
    finally:
        progress.close()
        write_results(study, listed, root, results)
    return results_table(study, jobs)


def _render_only(jobs: Sequence[Job], engine: Engine, stream: TextIO) -> int:
    """A dry run's work: the input files of the runs that have never started, written under their
    claims; how many. A folder with a record (a failure's reason, a queued task's id, the status of a
    run whose demcal was killed, the output of an attempt) is left as it is: preparing clears it."""
    prepared = 0
    for job in jobs:
        try:
            with job.run.claim(driver.owner_record()):
                if (job.run.path / "status.json").exists() or (job.run.path / "stdout.txt").exists():
                    state = job.run.status().get("status", "pending")
                    stream.write(f"run {job.run.id} ({state}, with a record of an earlier attempt): left as it is\n")
                    continue
                job.prepare(engine)
                prepared += 1
        except Held as held:
            stream.write(f"{held}: left as it is\n")
    return prepared


def recorded_engine(study: Study, root: Path, mpi: int = 1) -> Engine | None:
    """The engine build the study's run folders were prepared with (their engine.txt), for planning run
    ids where LIGGGHTS is not installed (a cluster's login node): None when no folder records one with
    `mpi` ranks, or when they record several builds (which of them the study means is not known)."""
    found = {(b, v) for b, v, m in _builds(p.parent for p in study_dir(study, root).glob("*/engine.txt")) if m == mpi}
    versions = {version for _, version in found}
    if len(versions) != 1:
        return None
    binary = sorted(b for b, v in found)[0]
    return Engine(binary=binary, version=versions.pop(), mpi=mpi)


def _builds(folders: Iterable[Path]) -> set[tuple[str, str, int]]:
    """The (binary, version line, MPI ranks) the run `folders` record in their engine.txt; a folder
    without one, or with a damaged one (the folder's own problem, named when it is run), records none."""
    out = set()
    for folder in folders:
        try:
            data = RunDir(folder).engine()
        except DemcalError:
            continue
        out.add((data.get("binary") or "liggghts", data["version"], data["mpi"]))
    return out


def study_status(study: Study, engine: Engine, root: Path) -> pd.DataFrame:
    """Status of every planned run (done/failed/pending/running) with reasons, without running
    anything; results.csv is rebuilt from the run folders when it exists or any of the planned runs
    has a folder (a runs folder holding only a diagnosis's or a stage's runs gets none; one of an
    edited study, the table of its new plan)."""
    jobs = plan(study, engine, root)
    table = results_table(study, jobs)
    folder = study_dir(study, root)
    if (folder / "results.csv").exists() or any(job.run.path.is_dir() for job in jobs):
        try:
            atomic_write(study_dir(study, root) / "results.csv", table.to_csv(index=False))
        except OSError as err:
            # A folder one may read but not write (another user's, a read-only mount) still has a status.
            print(f"demcal: note: results.csv not rebuilt ({err.strerror}: {study_dir(study, root)})",
                  file=sys.stderr)
    return table[["run_id", "status", "point_index", "replicate", "seed", *study.varied_conditions,
                  "wall_time_s", "reason", "job_id"]]
