"""Hidden-effect scenarios: measurement sets made by the engine with an effect the base model lacks,
and how often the diagnosis finds it (docs/scenarios.md).

A scenarios file names, per scenario, its diagnosis study, the hidden switches and values, the true
base parameters and what the diagnosis should conclude (`fits`, `effect` with its name,
`unexplained`, `tie`). `record` runs the pool: the study's condition series x `POOL_SEEDS` seeds at
the true parameters with the effect on. `realise` draws one noise realisation from a pool (a few
replicates per condition, without replacement); `check` diagnoses many realisations on the study's
recorded simulations and `rates` counts the outcomes against the pass criteria.
"""

from __future__ import annotations

import dataclasses
import math
import multiprocessing
import os
from collections.abc import Iterator, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import numpy as np
import pandas as pd

from demcal.calibration.evaluator import Evaluator
from demcal.core.samples import by_condition, sample_stats
from demcal.core.schema import Field, read_toml
from demcal.core.study import Study
from demcal.diagnosis.misfit import holm
from demcal.diagnosis.search import detection_at, search, simulation_share
from demcal.diagnosis.settings import Settings, with_measured
from demcal.diagnosis.surrogate import Surrogate
from demcal.engine.binary import Engine
from demcal.errors import DemcalError
from demcal.execution.backends import Backend
from demcal.execution.runner import plan

POOL_SEEDS = list(range(101, 107))  # clear of the designs' seeds (below 101); `pool_seeds` sets how many
REPLICATES = 4                       # measured heaps per condition in one realisation
EXPECT = ("fits", "effect", "unexplained", "tie")
# The pass-criteria scenarios; another file of scenarios beside it may draw from their pools.
MAIN = "scenarios.toml"
KEYS = ("study", "hidden", "truth", "expect", "effect", "pool_seeds", "replicates", "criteria", "measured")
# How `check` starts its workers: forked from a server (where the platform has one), else afresh.
START = "forkserver" if "forkserver" in multiprocessing.get_all_start_methods() else "spawn"
# The variables that set the thread count of the BLAS builds numpy and scipy may load.
BLAS_THREADS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
KEYS_ON_POOL = ("pool", "levels", "expect", "effect", "replicates", "criteria", "measured")


@dataclass(frozen=True)
class Scenario:
    name: str
    study: Path
    hidden: dict[str, Any]
    truth: dict[str, float]
    expect: str
    effect: str | None = None
    pool: str | None = None                     # another scenario's pool, measured at `levels` only
    levels: dict[str, list[float]] = field(default_factory=dict)
    pool_seeds: int = len(POOL_SEEDS)           # runs per condition in the pool
    replicates: int = REPLICATES                # measured heaps per condition in one realisation
    criteria: bool = True                       # held to the pass criteria (False: the counts reported only)
    # Parameters the scenario's lab knows apart, beside the study's (`Settings.measured`): path ->
    # [mean, standard error], SI; checked against the study when the scenario is checked.
    measured: dict[str, Any] = field(default_factory=dict)

    @property
    def pool_name(self) -> str:
        return self.pool or self.name


def load_scenarios(path: Path) -> list[Scenario]:
    """The scenarios of a file (docs/scenarios.md). A scenario with `pool` draws from the pool of one
    defined above it, or of one in the `MAIN` file beside it, at `levels` and `replicates` of its own."""
    raw = read_toml(Path(path), "scenarios file")
    if not raw:
        raise DemcalError(f"{path}: no scenarios (one [NAME] table per scenario; docs/scenarios.md)")
    if isinstance(raw.get("study"), dict) and "expect" not in raw["study"]:
        raise DemcalError(f"{path}: a study file, not a scenarios file: `demcal scenarios` takes a file of "
                          "[NAME] tables, each with study, expect and hidden (e.g. studies/scenarios/scenarios.toml; "
                          "docs/scenarios.md)")
    out: dict[str, Scenario] = {}
    shipped: dict[str, Scenario] | None = None  # the MAIN file's, read once when a pool names one of them
    for name, spec in raw.items():
        where = f"{path} [{name}]"
        if not isinstance(spec, dict):
            raise DemcalError(f"{where}: must be a table")
        expect = spec.get("expect")
        if expect not in EXPECT:
            raise DemcalError(f"{where} expect: one of {', '.join(EXPECT)} (got {expect!r})")
        if expect == "effect" and not spec.get("effect"):
            raise DemcalError(f"{where}: expect = 'effect' needs effect = NAME")
        keys = KEYS_ON_POOL if "pool" in spec else KEYS
        unknown = sorted(set(spec) - set(keys))
        if unknown:
            raise DemcalError(f"{where} {unknown[0]}: unknown key (known: {', '.join(keys)})")
        criteria = spec.get("criteria", True)
        if not isinstance(criteria, bool):
            raise DemcalError(f"{where} criteria: must be true or false (got {criteria!r})")
        measured = spec.get("measured", {})  # checked against the study by `scenario_settings`
        if "pool" in spec:
            if spec["pool"] not in out and shipped is None:
                shipped = _shipped(Path(path))
            base = out.get(spec["pool"]) or (shipped or {}).get(spec["pool"])
            if base is None:
                raise DemcalError(f"{where} pool: {spec['pool']!r} is not a scenario defined above (or in "
                                  f"{MAIN} beside this file)")
            replicates = Field(int, low=2, high=base.pool_seeds).check(spec.get("replicates", base.replicates),
                                                                      f"{where} replicates (of {spec['pool']}'s pool)")
            out[name] = Scenario(name, base.study, base.hidden, base.truth, expect, spec.get("effect"),
                                 spec["pool"], _levels(spec.get("levels", {}), where),
                                 pool_seeds=base.pool_seeds, replicates=replicates, criteria=criteria,
                                 measured=measured)
            continue
        replicates = Field(int, low=2, high=50).check(spec.get("replicates", REPLICATES), f"{where} replicates")
        seeds = Field(int, low=replicates, high=200).check(spec.get("pool_seeds", len(POOL_SEEDS)),
                                                          f"{where} pool_seeds")
        out[name] = Scenario(name, Path(path).parent / spec["study"], dict(spec.get("hidden", {})),
                             {k: float(v) for k, v in spec.get("truth", {}).items()}, expect, spec.get("effect"),
                             pool_seeds=seeds, replicates=replicates, criteria=criteria, measured=measured)
    return list(out.values())


def _levels(raw: Any, where: str) -> dict[str, list[float]]:
    """A scenario's `levels`: condition -> the list of its levels measured (checked against the study and
    the pool by `check`)."""
    if not isinstance(raw, dict):
        raise DemcalError(f"{where} levels: a table of condition = [levels] (got {raw!r})")
    out = {}
    for name, values in raw.items():
        if not isinstance(values, list) or not values or not all(
                isinstance(v, int | float) and not isinstance(v, bool) for v in values):
            raise DemcalError(f"{where} levels {name}: a list of numbers, e.g. {name} = [80, 160] (got {values!r})")
        out[name] = [float(v) for v in values]
    return out


def _shipped(path: Path) -> dict[str, Scenario]:
    """The scenarios of the `MAIN` file beside `path` (whose pools another file's scenarios may draw from)."""
    main = path.parent / MAIN
    return {s.name: s for s in load_scenarios(main)} if path.name != MAIN and main.exists() else {}


def hidden_study(study: Study, scenario: Scenario) -> tuple[Study, dict[str, float]]:
    """The study with the scenario's hidden effect switched on, and the point (true parameters and
    numeric hidden values) the pool runs at."""
    physics = dict(study.physics)
    point = dict(scenario.truth)
    for path, value in scenario.hidden.items():
        if path.startswith("physics.") and isinstance(value, str):
            physics[path[8:]] = value
        else:
            point[path] = float(value)
    sub = study.with_physics(physics) if physics != study.physics else study
    return dataclasses.replace(sub, name=f"scenario-{scenario.name}"), point


def record(study: Study, scenario: Scenario, root: Path, engine: Engine, backend: Backend | None,
           stream: TextIO | None = None) -> tuple[pd.DataFrame, list[str]]:
    """Run the scenario's pool: every condition of the study x `pool_seeds` seeds (101 and up) at the
    true parameters with the hidden effect on. One row per run: the varied conditions, seed, run_id
    and the responses; and the runs that failed again after their retry (id and why). Those are left
    out of the pool, as a lab repeats a test whose bulk stayed in the tube, as long as every condition
    keeps at least `replicates` runs."""
    seeds = range(POOL_SEEDS[0], POOL_SEEDS[0] + scenario.pool_seeds)
    shared = sorted(set(study.seeds) & set(seeds))
    if shared:
        raise DemcalError(f"{study.path}: seed {shared[0]} is both a design seed and a pool seed of scenario "
                          f"{scenario.name} ({seeds[0]}-{seeds[-1]}): the measurements would share the "
                          "simulations' random numbers; keep the study's seeds below 101")
    sub, point = hidden_study(study, scenario)
    sub = sub.with_points([point], seeds=list(seeds))
    ev = Evaluator(sub, engine, root, backend=backend, stream=stream)
    runs = ev.evaluate_runs([point], strict=False)
    conditions = study.varied_conditions
    for cond in study.condition_series:
        here = np.ones(len(runs), dtype=bool)
        for c in conditions:
            here &= np.isclose(runs[c].to_numpy(dtype=float), float(cond[c]))
        have = int(here.sum())
        if have < scenario.replicates:
            at = study.spec.condition_words({c: cond[c] for c in conditions}) or "the study's condition"
            raise DemcalError(f"scenario {scenario.name}: {have} of {scenario.pool_seeds} pool runs at {at} ran, "
                              f"fewer than the {scenario.replicates} replicates a realisation draws; failed "
                              f"after a retry: {'; '.join(ev.missing[:5])}")
    keep = [*conditions, "seed", "run_id", *study.spec.responses]
    return runs[[c for c in keep if c in runs.columns]], list(ev.missing)


def realise(pool: pd.DataFrame, conditions: Sequence[str], responses: Sequence[str], rng: np.random.Generator,
            replicates: int = REPLICATES, levels: Mapping[str, Sequence[float]] | None = None) -> pd.DataFrame:
    """One noise realisation: at every condition (of `levels`, if given) `replicates` runs drawn
    without replacement from the pool, summarised as a lab would (mean, sd, se and n of each response,
    left-out values such as unmeasurable angles not counted)."""
    rows = []
    for cond, pick in _draws(pool, conditions, rng, replicates, levels):
        for response in responses:
            mean, sd, se, n = sample_stats(pick[response])
            if n < 2:
                continue  # too few heaps carried this measurement: not measured here
            rows.append({**cond, "response": response, "meas_mean": mean, "meas_sd": sd, "meas_se": se,
                         "meas_n": n})
    return pd.DataFrame(rows)


def measurements_table(pool: pd.DataFrame, experiment: str, conditions: Sequence[str], responses: Sequence[str],
                       rng: np.random.Generator, replicates: int = REPLICATES) -> pd.DataFrame:
    """One realisation as a measurements CSV in the replicate form (`experiment, <conditions>,
    replicate, response, value`): what a lab would hand over. Unmeasured values are left out."""
    rows = []
    for _, pick in _draws(pool, conditions, rng, replicates):
        cond = {c: pick[c].iloc[0] for c in conditions}  # as the pool holds them: 40 segments, not 40.0
        for i, (_, run) in enumerate(pick.iterrows(), start=1):
            for response in responses:
                if pd.notna(run[response]):
                    rows.append({"experiment": experiment, **cond, "replicate": i, "response": response,
                                 "value": float(run[response])})
    return pd.DataFrame(rows)


def _draws(pool: pd.DataFrame, conditions: Sequence[str], rng: np.random.Generator, replicates: int,
           levels: Mapping[str, Sequence[float]] | None = None) -> Iterator[tuple[dict[str, float], pd.DataFrame]]:
    """At every condition of the pool (of `levels`, if given), in sorted order: the condition and
    `replicates` of its runs drawn without replacement."""
    for key, part in by_condition(pool, conditions):
        cond = dict(zip(conditions, key, strict=True))
        if levels and not all(any(math.isclose(cond[k], v) for v in vals) for k, vals in levels.items()):
            continue
        if len(part) < replicates:
            raise DemcalError(f"pool has {len(part)} runs at {cond}, fewer than {replicates} replicates")
        yield cond, part.iloc[rng.choice(len(part), size=replicates, replace=False)]


def measured_draw(measured: Mapping[str, tuple[float, float]], made: Mapping[str, Any],
                  rng: np.random.Generator) -> dict[str, tuple[float, float]]:
    """One realisation of the parameters measured apart (`Settings.measured`): they are measurements
    too, so each mean is drawn around the value the pool was made with (`made`: the scenario's hidden
    and true values; else the study's mean) with its standard error, which is kept."""
    return {p: (float(rng.normal(float(made.get(p, mean)), se)), se) for p, (mean, se) in measured.items()}


def hidden_values(scenario: Scenario, settings: Settings) -> dict[str, float]:
    """The hidden values of the expected effect's own parameters (a switch has none)."""
    effect = settings.candidates[scenario.effect]
    return {p: float(v) for p, v in scenario.hidden.items() if p in effect.parameters}


def scenario_settings(scenario: Scenario, settings: Settings) -> Settings:
    """The study's diagnosis settings as the scenario diagnoses them (with its `measured`), checked
    before a recording, not after it. A scenario whose expected effect the diagnosis would never try
    is refused: its rates would count a miss the diagnosis could not avoid."""
    if scenario.effect and scenario.effect not in settings.candidates:
        raise DemcalError(f"scenario {scenario.name}: effect {scenario.effect!r} is not a candidate of "
                          f"{scenario.study.name} (its candidates: {', '.join(settings.candidates)}); add it to "
                          "[diagnosis] candidates of the study, or expect 'unexplained' for an effect the "
                          "diagnosis is not to know")
    return with_measured(settings, scenario.measured, f"scenario {scenario.name} measured")


def check(scenario: Scenario, study: Study, settings: Settings, sims: pd.DataFrame, pool: pd.DataFrame,
          realisations: int = 20, replicates: int | None = None, first_seed: int = 0, workers: int = 1) -> pd.DataFrame:
    """Diagnose `realisations` noise realisations of the scenario. One row per realisation: base chi2,
    dof and p, the current model's calibrated parameters (`calibrated:<path>`), misfit found, status,
    their 68 % intervals (`low:<path>`, `high:<path>`; `Search.intervals`),
    the effect named (or the top candidate), whether the expected
    effect ranks first, and with it added: chi2/dof and held-out RMSE (z units). `sim_share` is the
    share of the simulations' own seed noise in the base model's residual variance
    (`search.simulation_share`): the larger it is, the less of a hidden effect the design can see.
    `oracle` says whether the true effect's own likelihood-ratio test, uncorrected, rejects the base
    model at the settings' alpha: what a diagnosis told which effect to test could detect, so a
    shortfall of the misfit rate below it is the method's and the rest is the data's. `predicted_misfit`
    and `predicted_oracle` are the probabilities of the two that the power analysis gives for this
    realisation's measurements at the truth (`search.detection_at`): summed over the realisations they
    predict the two counts, which checks the analysis that sizes what a fit within noise rules out.

    Realisation r is drawn with seed `first_seed` + r whatever the number of `workers` (processes
    diagnosing realisations side by side), so the rows do not depend on it. `replicates`: measured heaps
    per condition (None: the scenario's own)."""
    replicates = scenario.replicates if replicates is None else replicates
    settings = scenario_settings(scenario, settings)
    check_against(scenario, study, pool)
    inputs = (scenario, study, settings, sims, pool, replicates, first_seed)
    if workers <= 1 or realisations <= 1:
        return pd.DataFrame([_realisation(inputs, r) for r in range(realisations)])
    # Each worker unpickles the inputs once (`_hold`), not once per realisation. The workers are forked
    # from a server started once with this module loaded and one BLAS thread: forked from this process
    # they kept its BLAS threads, and two workers of two threads each on two cores ran at 1.08x of one
    # (docs/performance.md).
    with _one_blas_thread():
        context = multiprocessing.get_context(START)
        if START == "forkserver":
            context.set_forkserver_preload([__name__])
        ex = ProcessPoolExecutor(min(workers, realisations), mp_context=context, initializer=_hold,
                                 initargs=(inputs,))
        try:
            return pd.DataFrame(list(ex.map(_held_realisation, range(realisations))))
        finally:
            # On an interrupt the realisations not yet started are dropped, not diagnosed first.
            ex.shutdown(cancel_futures=True)


@contextmanager
def _one_blas_thread() -> Iterator[None]:
    """The environment of processes started inside it asks their BLAS for one thread."""
    before = {k: os.environ.get(k) for k in BLAS_THREADS}
    os.environ.update(dict.fromkeys(BLAS_THREADS, "1"))
    try:
        yield
    finally:
        for k, v in before.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


_HELD: tuple = ()


def _hold(inputs: tuple) -> None:
    global _HELD
    _HELD = inputs


def _held_realisation(r: int) -> dict[str, Any]:
    return _realisation(_HELD, r)


def _realisation(inputs: tuple, r: int) -> dict[str, Any]:
    """The row of `check` for realisation r."""
    scenario, study, settings, sims, pool, replicates, first_seed = inputs
    made = {**scenario.truth, **scenario.hidden}
    rng = np.random.default_rng(first_seed + r)
    obs = realise(pool, study.varied_conditions, settings.responses, rng, replicates, scenario.levels)
    found = search(dataclasses.replace(settings, measured=measured_draw(settings.measured, made, rng)),
                   study, obs, sims, [])
    cal = found.current.calibration
    table = found.candidates
    top = str(table.iloc[0]["effect"]) if len(table) else None
    row = {"scenario": scenario.name, "realisation": r, "chi2": cal.chi2, "dof": cal.dof, "p_value": cal.p_value,
           "sim_share": simulation_share(cal.residuals),
           # A tie at one level of every condition may fit within noise: it is a misfit only if the
           # tests say so (`candidates.verdict` details).
           "misfit": not found.verdict.details.get("fits", found.verdict.status == "fits"),
           "status": found.verdict.status, "named": found.verdict.effect, "top": top,
           "runner_up": found.verdict.runner_up, "suggested": ";".join(found.verdict.suggested_series),
           # The two tests' own p-values, so that their share of alpha can be weighed on the rows.
           "focused_p": found.verdict.details.get("focused_p", math.nan),
           **{f"lr_p:{e}": p for e, p in zip(table.get("effect", []), table.get("lr_p", []), strict=True)},
           **{f"calibrated:{p}": v for p, v in cal.values.items()},
           **{f"{end}:{p}": b[i] for p, b in found.intervals().items() for i, end in enumerate(("low", "high"))}}
    if scenario.effect and scenario.effect in found.scored:
        s = found.scored[scenario.effect]
        row["true_first"] = top == scenario.effect
        lr = table.loc[table["effect"] == scenario.effect, "lr_p"].to_numpy(dtype=float)
        row["oracle"] = bool(len(lr) and lr[0] < settings.alpha)
        row["after_chi2_per_dof"] = s.calibration.chi2 / s.calibration.dof if s.calibration.dof > 0 else math.nan
        row["after_held_out_rmse_z"] = s.held_out_rmse
        predicted = detection_at(found, settings, study, scenario.effect, hidden_values(scenario, settings),
                                 {**found.current.calibration.values, **scenario.truth})
        row["predicted_misfit"], row["predicted_oracle"] = predicted["power"], predicted["own_test"]
    return row


def check_against(scenario: Scenario, study: Study, pool: pd.DataFrame) -> None:
    """Refuse a scenario whose hidden and true values are no parameters of its study (a misspelt path
    would be ignored by the check and make its power prediction wrong), or whose `levels` the study does
    not vary or its pool does not hold."""
    try:
        sub, point = hidden_study(study, scenario)
        sub.with_points([point])
    except DemcalError as err:
        raise DemcalError(f"scenario {scenario.name} (hidden / truth): {err}") from None
    for name, values in scenario.levels.items():
        if name not in study.varied_conditions:
            raise DemcalError(f"scenario {scenario.name} levels: {name} is not a condition series of {study.path.name} "
                              f"(its series: {', '.join(study.varied_conditions) or 'none'})")
        have = sorted({float(v) for v in pool[name]})
        missing = [v for v in values if not any(math.isclose(v, h) for h in have)]
        if missing:
            raise DemcalError(f"scenario {scenario.name} levels {name}: {missing[0]:g} is not in the pool of "
                              f"{scenario.pool_name} (its levels: {', '.join(f'{h:g}' for h in have)})")


def pool_build_path(recorded: Path, pool_name: str) -> Path:
    """Where `scenarios record` keeps the build a pool was made with (`<pool>-pool.json`: the engine's
    version line and MPI ranks, both part of every run id)."""
    return recorded / f"{pool_name}-pool.json"


def check_pool_runs(scenario: Scenario, study: Study, pool: pd.DataFrame, build: Mapping[str, Any]) -> None:
    """Refuse a pool that is not the scenario's as its file now defines it: its runs' ids, planned with
    the `build` the pool was recorded with (`pool_build_path`), must be runs of `record` at the scenario's
    hidden and true values. A `hidden` or `truth` edited after recording had been checked on the old pool,
    its power predicted for the new values. Rows of retry seeds (a run that failed once) are not judged."""
    sub, point = hidden_study(study, scenario)
    seeds = list(range(POOL_SEEDS[0], POOL_SEEDS[0] + scenario.pool_seeds))
    engine = Engine(binary="liggghts", version=str(build["engine_version"]), mpi=int(build["mpi"]))
    planned = {job.run.id for job in plan(sub.with_points([point], seeds=seeds), engine, Path("."))}
    ours = pool[pool["seed"].isin(seeds)]
    stray = ~ours["run_id"].astype(str).isin(planned)
    if stray.any():
        raise DemcalError(f"scenario {scenario.name}: {int(stray.sum())} of the {len(ours)} runs of the pool of "
                          f"{scenario.pool_name} are not runs of the scenario as its file now gives hidden and truth "
                          "(or of the decks of this demcal): record the pool again (`make scenarios`), or restore "
                          "the values it was recorded with")


# The pass criteria of each expected outcome: (what is counted, the count needed out of 20, scaled).
CRITERIA = {
    "effect": [("misfit detected", "misfit", 18),
               ("detectable: its own LR test, uncorrected", "oracle", None),
               ("true effect ranked first", "true_first", 16),
               ("named as the effect", "named_true", None),
               # The fit with the true effect added: held to the other outcomes' 16/20, since the
               # issue gives these two no count.
               ("chi2/dof <= 1.5 with it", "after_chi2_ok", 16),
               ("held-out RMSE <= 1.3 x noise with it", "after_rmse_ok", 16)],
    "fits": [("misfit flagged (at most 2/20)", "misfit", -2)],
    "unexplained": [("misfit detected", "misfit", None), ("ends unexplained", "unexplained", 16)],
    # The single-level design: held to the other outcomes' 16/20 too.
    "tie": [("reports a tie", "tie", 16), ("names a series to add", "suggests", 16)],
}


def rates(rows: pd.DataFrame, scenario: Scenario) -> list[dict[str, Any]]:
    """Counts of each criterion of the scenario's expected outcome over its realisations, with the
    needed count scaled to the number of realisations (None: reported, no threshold; always None for a
    scenario held to no criteria)."""
    n = len(rows)
    flags = {
        "misfit": rows["misfit"],
        "true_first": rows.get("true_first", pd.Series(False, index=rows.index)).fillna(False).astype(bool),
        "oracle": rows.get("oracle", pd.Series(False, index=rows.index)).fillna(False).astype(bool),
        "named_true": (rows["status"] == "effect") & (rows["named"] == scenario.effect),
        "after_chi2_ok": rows.get("after_chi2_per_dof", pd.Series(np.nan, index=rows.index)) <= 1.5,
        "after_rmse_ok": rows.get("after_held_out_rmse_z", pd.Series(np.nan, index=rows.index)) <= 1.3,
        "unexplained": rows["status"] == "unexplained",
        "tie": rows["status"] == "tie",
        "suggests": rows["suggested"].fillna("").astype(str) != "",
    }
    out = []
    for what, key, need in CRITERIA[scenario.expect]:
        count = int(flags[key].sum())
        if need is None or not scenario.criteria:
            ok = None
        elif need < 0:
            ok = count <= math.floor(-need * n / 20)
        else:
            ok = count >= math.ceil(need * n / 20)
        out.append({"scenario": scenario.name, "criterion": what, "count": count, "of": n, "passes": ok})
    return out


def chance_of_at_most(probabilities: Sequence[float], count: int) -> float:
    """P(at most `count` of independent events of these `probabilities` happen): how likely a count that
    low is if the probabilities are right. The exact law of a sum of unequal Bernoulli draws, since a
    normal approximation fails a single miss wherever every probability is near 1."""
    law = np.array([1.0])
    for q in probabilities:
        law = np.append(law * (1 - q), 0.0) + np.append(0.0, law * q)
    return float(min(1.0, law[: count + 1].sum()))


def predictions(rows: pd.DataFrame) -> list[dict[str, Any]]:
    """The power analysis's predictions against the counts of `check`'s rows: per count (`misfit`,
    `oracle`) the count, its prediction (the sum of the realisations' probabilities) and the chance of a
    count that low under them (`chance_of_at_most`). Empty where the scenario hides no library effect."""
    out = []
    for measured in ("misfit", "oracle"):
        if f"predicted_{measured}" not in rows:
            continue
        # A realisation whose search left the effect out predicts nothing of it.
        p = rows[f"predicted_{measured}"].fillna(0.0).to_numpy(dtype=float)
        count = int(rows[measured].fillna(False).astype(bool).sum())
        out.append({"count_of": measured, "count": count, "predicted": float(p.sum()),
                    "chance_of_at_most": chance_of_at_most(p, count)})
    return out


def family_chances(said: Mapping[str, Sequence[Mapping[str, Any]]]) -> dict[str, list[dict[str, Any]]]:
    """`predictions` of several scenarios (name -> its list) with `chance_holm` added to each count: its
    `chance_of_at_most` Holm-adjusted over every count of every scenario given. Each chance is a
    one-sided p-value of "the power analysis promised too much" for one count; a check of 20 scenarios
    judges 40 counts, and at 2.5 % each a right analysis would fail one of them in up to two checks of
    three (1 - 0.975^40 = 64 % for independent continuous tests; the counts' discreteness makes it
    less). Adjusted, the chance that any of them falls below a level is at most that level."""
    flat = [(name, p) for name, ps in said.items() for p in ps]
    adjusted = holm([p["chance_of_at_most"] for _, p in flat])
    out: dict[str, list[dict[str, Any]]] = {name: [] for name in said}
    for (name, p), a in zip(flat, adjusted, strict=True):
        out[name].append({**p, "chance_holm": float(a)})
    return out


def signal_to_noise(pool: pd.DataFrame, base: Surrogate, truth: Mapping[str, float], responses: Sequence[str],
                    replicates: int = REPLICATES) -> pd.DataFrame:
    """Per condition and response: the shift of the pool's mean from the base model at the true
    parameters (its surrogate), over the measurement noise of one realisation (pool sd / sqrt(replicates)).
    `shift_se` is the shift's own standard error, from the surrogate's prediction and the pool's mean: a
    base design of few seeds can make a shift look larger (or smaller) than the hidden effect's."""
    rows = []
    conditions = base.conditions
    values = [truth[name] for name in base.parameters]
    for key, part in by_condition(pool, conditions):
        for response in responses:
            a = pd.to_numeric(part[response], errors="coerce").dropna()
            if len(a) < 2 or not base.has(key, response):
                continue
            ref, ref_se = base.predict(values, key, response)
            sd = float(a.std(ddof=1))
            noise = sd / math.sqrt(replicates)
            rows.append({**dict(zip(conditions, key, strict=True)), "response": response,
                         "shift": float(a.mean() - ref), "shift_se": math.hypot(ref_se, sd / math.sqrt(len(a))),
                         "noise": noise,
                         "snr": abs(float(a.mean() - ref)) / noise if noise > 0 else math.nan})
    return pd.DataFrame(rows)
