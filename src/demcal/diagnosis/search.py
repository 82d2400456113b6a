"""The search for the missing effect: measurements + simulation designs -> surrogates -> calibrated
model versions -> candidates ranked -> verdict. Pure given the run table (`simulations.simulate`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from demcal.core.study import Study
from demcal.diagnosis import candidates as cand
from demcal.diagnosis import power
from demcal.diagnosis.compare import lend_scatter, same_level, without_scatter
from demcal.diagnosis.effect_library import Effect
from demcal.diagnosis.fitting import EDGE, Calibration, at_range_ends, check_covered, profile_intervals, row_keys
from demcal.diagnosis.settings import Settings
from demcal.diagnosis.simulations import BASE, candidate_problem, data_points, freedom, label, model_parameters
from demcal.diagnosis.surrogate import SeedNoise, Surrogate, pooled_noise
from demcal.errors import DemcalError
from demcal.experiments import Experiment


def observations(summary: pd.DataFrame, study: Study, responses: Sequence[str]) -> pd.DataFrame:
    """The measured conditions and responses the diagnosis compares: the study's varied condition
    columns, response, meas_mean, meas_se, meas_sd, meas_n. A measured condition the study holds
    fixed must have the study's value, and a deterministic experiment's measurements must state their
    scatter. Errors name the file (`attrs["source"]`) and its line; all of it is said before any
    design runs."""
    source = summary.attrs.get("source", study.measurements)
    varied = study.varied_conditions
    rows = summary[summary["response"].isin(list(responses))].copy()
    for c in varied:
        if c not in rows.columns:
            raise DemcalError(f"{source}: no column {c!r}; the study varies it as a condition series")
    inert = study.spec.inert_series(study.conditions)
    for c in [c for c in rows.columns if c in study.conditions and c not in varied]:
        held = float(study.conditions[c])
        values = rows[c].to_numpy(dtype=float)
        wrong = ~same_level(values, held)
        if wrong.any():
            _check_scale(values, [held], c, study.spec.conditions[c].unit, source)
            why = (f"the model's responses do not depend on it ({inert[c]}): set the study's {c} to the measured "
                   "one, or leave the column out" if c in inert else "make it a condition series")
            raise DemcalError(f"{source}{_lines(rows[wrong])}: {c} = {values[wrong][0]:.10g} is not simulated (the "
                              f"study holds {c} = {held:.10g}); {_rounding([values[wrong][0]], [held]) or why}")
    if rows.empty:
        raise DemcalError(f"{source}: no measurement of {', '.join(responses)}")
    for c in varied:
        levels = [float(v) for v in study.conditions[c]]
        rows[c] = _snapped(rows[c].to_numpy(dtype=float), levels)
        _check_scale(rows[c].to_numpy(dtype=float), levels, c, study.spec.conditions[c].unit, source)
        outside = ~rows[c].isin(levels).to_numpy()
        if outside.any():
            values = sorted({float(v) for v in rows[c][outside]})
            raise DemcalError(f"{source}{_lines(rows[outside])}: {c} = {', '.join(f'{v:.10g}' for v in values)} is "
                              f"not a level of the study's series (it simulates {c} = "
                              f"{', '.join(f'{v:.10g}' for v in levels)}): "
                              f"{_rounding(values, levels) or 'add the level to the study, or leave those rows out'}")
    if study.spec.deterministic:
        se = rows["meas_se"].to_numpy(dtype=float)
        blank = ~np.isfinite(se) | (se <= 0)
        if blank.any():
            raise DemcalError(no_scatter(source, rows[blank], varied, study.spec))
    out = rows[[*varied, "response", "meas_mean", "meas_se", "meas_sd", "meas_n"]].reset_index(drop=True)
    out.attrs["source"] = source
    out.attrs["not_compared"] = sorted(set(summary["response"]) - set(responses))
    out.attrs["warnings"] = list(summary.attrs.get("warnings", []))
    return out


def _lines(rows: pd.DataFrame) -> str:
    """' line 7' or ' lines 7, 9' of the file behind measurement rows (the summary's `lines`), '' without."""
    if "lines" not in rows.columns:
        return ""
    found = sorted({int(n) for lines in rows["lines"] for n in lines})
    shown = ", ".join(map(str, found[:5])) + (", ..." if len(found) > 5 else "")
    return f" line{'s' if len(found) > 1 else ''} {shown}" if found else ""


def _which(rows: pd.DataFrame, spec: Experiment, conditions: Sequence[str], shown: int = 3) -> str:
    """"heap_height_m at segments = 40; ...": the measurements `rows` in words."""
    named = "; ".join(f"{r['response']}" + (" at " + spec.condition_words({c: r[c] for c in conditions})
                                            if conditions else "") for _, r in rows.head(shown).iterrows())
    return named + ("; ..." if len(rows) > shown else "")


def no_scatter(source: object, rows: pd.DataFrame, conditions: Sequence[str], spec: Experiment) -> str:
    """Why measurements without a scatter cannot be judged on an experiment whose runs have no seed
    noise to lend them (`rows`: those measurements)."""
    what = "sd 0" if np.isfinite(rows["meas_se"].iloc[0]) else "no sd"
    first = _which(rows.iloc[:1], spec, conditions)
    return (f"{source}{_lines(rows)}: {len(rows)} measurement(s) give no scatter ({first}: {what}), and the "
            f"{spec.name} runs have no seed noise to stand in for "
            "it; give the tests' standard deviation and number (mean, sd, n), or two or more replicates per "
            "condition (one row each)")


def _check_scale(values: np.ndarray, levels: Sequence[float], name: str, unit: str, source: object) -> None:
    """A condition measured in other units than the study's (mm for m): every value off the levels and
    each one a power of ten times a level. Named, since it would read as conditions not simulated."""
    off = values[~np.isin(values, levels)]
    if not len(off) or len(off) < len(values):
        return
    for factor in (1e3, 1e2, 1e-2, 1e-3, 1e6, 1e-6):
        if all(np.isclose(v / factor, levels, rtol=1e-6).any() for v in off):
            raise DemcalError(f"{source}: {name} = {off[0]:g} and the rest are each {factor:g} x a level the study "
                              f"simulates ({', '.join(f'{v:g}' for v in levels)}{' ' + unit if unit else ''}): "
                              f"give {name} in {unit or 'SI units'}")


def _snapped(values: np.ndarray, levels: Sequence[float]) -> np.ndarray:
    """Measured condition values as the study's levels where they are one to float rounding
    (0.37000000001 is the level 0.37, as `compare.same_level` matches them); any other value stays, to
    be reported as not simulated."""
    out = values.copy()
    for level in levels:
        out[same_level(values, level)] = level
    return out


def _rounding(values: Sequence[float], levels: Sequence[float]) -> str:
    """"round 0.03500001 to the level 0.035 ..." where a value lies within 1e-4 of a level without being
    it (a spreadsheet's export), else empty."""
    for v in values:
        near = [lv for lv in levels if math.isclose(v, lv, rel_tol=1e-4)]
        if near:
            return (f"round {v:.10g} to the level {near[0]:.10g} in the file (it lies within 1e-4 of it, a "
                    "spreadsheet's export?)")
    return ""


def model_runs(sims: pd.DataFrame, settings: Settings, study: Study, effects: Sequence[Effect]) -> pd.DataFrame:
    """The runs a model version's surrogate is fitted on (its own and the off slices it reuses),
    every parameter of the model a column (absent effects at their off values)."""
    names = list(model_parameters(settings, effects))
    parts, missing = [], []
    points = data_points(settings, study, effects)
    matched = {lbl: np.zeros(int((sims["model"] == lbl).sum()), dtype=bool) for lbl, _ in points}
    for lbl, point in points:
        rows = sims[sims["model"] == lbl]
        known = [k for k in point if k in rows.columns and rows[k].notna().any()]
        match = np.ones(len(rows), dtype=bool)
        for k in known:
            match &= np.isclose(rows[k].to_numpy(dtype=float), point[k], rtol=1e-9, atol=0.0)
        matched[lbl] |= match
        part = rows[match].copy()
        if part.empty:
            missing.append(point)
        for k in names:
            part[k] = point[k]
        parts.append(part)
    # Runs of the model's versions at points off its design: a table recorded with other levels or ranges.
    foreign = sum(int((~m).sum()) for m in matched.values())
    out = pd.concat(parts, ignore_index=True).drop_duplicates("run_id")
    if out.empty:
        raise DemcalError(f"model {label(effects)}: no simulations on disk; run `demcal diagnose` to run them")
    if not (sims["model"] == label(effects)).any():
        # Only the runs it shares with the models below it (the effect at its off value): its own
        # parameters would never vary, and calibrate to anything.
        raise DemcalError(f"model {label(effects)}: none of its own design runs are in the simulations (a recorded "
                          "table holds the designs it was recorded with); run its design with `demcal diagnose` "
                          "without --simulations or --no-run")
    if missing and foreign:
        # A surface fitted on the points the table happens to share with the design can be flat, and
        # calibrate to anything with a confident verdict. (A point whose every run failed, and no run
        # elsewhere, is a hole in the design, fitted around as before.)
        first = ", ".join(f"{k} = {v:.6g}" for k, v in missing[0].items())
        raise DemcalError(f"model {label(effects)}: {len(missing)} of its {len(parts)} design points "
                          f"{'has' if len(missing) == 1 else 'have'} no run in the simulations, which hold "
                          f"{foreign} run(s) at other points (first missing: {first}): the table was recorded "
                          "with another design, so set the [diagnosis] parameters, levels and effect ranges it was "
                          "recorded with, or run this design with `demcal diagnose` without --simulations")
    out.attrs["holes"] = missing
    return out


def surrogate(sims: pd.DataFrame, settings: Settings, study: Study, effects: Sequence[Effect],
              noise: SeedNoise | None) -> Surrogate:
    """The quadratic surrogate of a model version (the study's parameters and `effects`') fitted on its
    runs in `sims`, with the seed noise `noise` (None: pooled from these runs)."""
    runs = model_runs(sims, settings, study, effects)
    sur = Surrogate().fit(runs, model_parameters(settings, effects), study.varied_conditions, settings.responses,
                          noise=noise, deterministic=study.spec.deterministic)
    sur.holes = list(runs.attrs.get("holes", []))
    return sur


def holes_note(surrogates: Mapping[str, Surrogate]) -> str:
    """Which model versions' surfaces were fitted around design points without a run, in words ("" when
    none was): a point whose every run failed, or a recorded table made with fewer levels."""
    words = [f"model {name}: {len(sur.holes)} design point(s) without a run (first: "
             + ", ".join(f"{k} = {v:.6g}" for k, v in sur.holes[0].items()) + ")"
             for name, sur in surrogates.items() if sur.holes]
    return ("the surfaces are fitted around design points the simulations hold no run at, "
            "which can lower the degree they take (" + "; ".join(words) + "): rerun the design "
            "(`demcal diagnose` without --no-run), or set the [diagnosis] levels a recorded table was made with"
            if words else "")


@dataclass
class Search:
    """What the search found (see `search`)."""

    observations: pd.DataFrame
    current: cand.Scored
    current_label: str
    candidates: pd.DataFrame
    scored: dict[str, cand.Scored]
    surrogates: dict[str, Surrogate]
    verdict: cand.Verdict
    bias: pd.DataFrame
    noise_note: str
    skipped: dict[str, str] = field(default_factory=dict)  # candidates not judged, and why
    asks: pd.DataFrame = field(default_factory=pd.DataFrame)  # what each candidate calibrates to (`asks_for`)
    priors: dict[str, tuple[float, float]] = field(default_factory=dict)  # parameters measured apart
    # intervals already profiled, by model (None: the current one): each costs a calibration per end
    profiled: dict[str | None, dict[str, tuple[float, float]]] = field(default_factory=dict, repr=False)

    def intervals(self, name: str | None = None) -> dict[str, tuple[float, float]]:
        """The 68 % profile-likelihood intervals (`fitting.profile_intervals`) of the current model's
        parameters, or (`name`) of a candidate's: path -> (low, high), SI."""
        if name not in self.profiled:
            cal = self.current.calibration if name is None else self.scored[name].calibration
            sur = self.surrogates[self.current_label if name is None else name]
            self.profiled[name] = profile_intervals(sur, self.observations, cal.values, self.priors)
        return self.profiled[name]

    @property
    def focus(self) -> str | None:
        """The effect the verdict names, else the best-ranked candidate (None without candidates): the one
        the diagnosis files show beside the current model."""
        if self.verdict.effect:
            return self.verdict.effect
        return str(self.candidates.iloc[0]["effect"]) if len(self.candidates) else None


def drop_unsimulated(obs: pd.DataFrame, sur: Surrogate) -> tuple[pd.DataFrame, str]:
    """Measurements of a response at a simulated condition where too few of the model's runs carried
    that response (a heap of 40 segments that rarely holds an angle) are left out, and the note says
    which; a condition the simulations never ran stays an error (`check_covered`)."""
    keys = row_keys(obs, sur)
    simulated = set(sur.condition_keys())
    drop = np.array([k in simulated and not sur.has(k, r) for k, r in zip(keys, obs["response"], strict=True)],
                    dtype=bool)
    if not drop.any():
        return obs, ""
    where = sorted({f"{r} at " + (", ".join(f"{c} = {v:g}" for c, v in zip(sur.conditions, k, strict=True))
                                  or "the study") for k, r, d in zip(keys, obs["response"], drop, strict=True) if d})
    return obs[~drop].reset_index(drop=True), (f"{int(drop.sum())} measurement(s) left out, the simulations carry "
                                              f"too few values there to compare with: {'; '.join(where)}")


# Above this share of the residuals' variance the simulations' own noise hides effects the measurements
# would show: the diagnosis says so and points at more seeds (more levels on a deterministic deck).
SIMULATION_SHARE_NOTE = 1.0 / 3.0


def simulation_share(residuals: pd.DataFrame) -> float:
    """The mean share of the simulations' seed noise (sim_se^2) in each residual's variance (sim_se^2 +
    meas_se^2): 0 when the surrogates are exact, 1/2 when they are as noisy as the measurements."""
    sim = residuals["sim_se"].to_numpy(dtype=float) ** 2
    total = sim + residuals["meas_se"].to_numpy(dtype=float) ** 2
    ok = np.isfinite(total) & (total > 0)
    return float(np.mean(sim[ok] / total[ok])) if ok.any() else math.nan


def fill_measurement_noise(obs: pd.DataFrame, sur: Surrogate, study: Study) -> tuple[pd.DataFrame, str]:
    """Measurements without a scatter (one replicate and no sd, or an sd of 0, which no repeated
    physical test gives) take the simulation's seed scatter of one run as theirs, divided by sqrt(n);
    the note says where. A deterministic deck has no seed scatter to lend, so there the measured one
    is required: without it every residual would be infinitely many standard errors."""
    se = obs["meas_se"].to_numpy(dtype=float)
    missing = without_scatter(obs)
    if not missing.any():
        return obs.copy(), ""
    keys = row_keys(obs, sur)
    sd = np.full(len(obs), np.nan)
    for i in np.flatnonzero(missing):
        sd[i] = sur.noise_sd(keys[i], obs["response"].iloc[i])
    none = np.flatnonzero(missing & ~(np.isfinite(sd) & (sd > 0)))
    if len(none):
        raise DemcalError(no_scatter(obs.attrs.get("source", study.measurements), obs.iloc[none],
                                     sur.conditions, study.spec))
    # The seeds' scatter is estimated on many runs: known, for the degrees of freedom (`fitting.noise_df`),
    # and no measured scatter to pool with the others (`misfit.pooled_variance_of_mean`).
    obs = lend_scatter(obs, missing, sd)
    zero_rows = missing & np.isfinite(se)
    zero, blank = int(zero_rows.sum()), int((missing & ~zero_rows).sum())
    said = [f"{blank} measurement(s) give no scatter (no sd; "
            f"{_which(obs[missing & ~zero_rows], study.spec, sur.conditions)})" if blank else "",
            f"{zero} measurement(s) give a standard deviation of 0, which no repeated test gives "
            f"({_which(obs[zero_rows], study.spec, sur.conditions)})" if zero else ""]
    # What to mend differs: a missing sd is given; replicates that agree to every digit are checked (one
    # value copied down a column, more often than a scatter of none).
    advice = [("give the tests' sd (or one row per replicate, and two or more replicates)" if blank else ""),
              ("check that those replicates are the tests' own values, not one value copied" if zero else "")]
    return obs, (" and ".join(w for w in said if w) + ": their noise is taken as the simulation's seed scatter; "
                 "to judge the fit properly, " + " and ".join(a for a in advice if a))


def all_noise(sims: pd.DataFrame, study: Study, settings: Settings, effects: Sequence[Effect]) -> SeedNoise:
    params = list(model_parameters(settings, effects))
    cols = [c for c in ["model", *params] if c in sims.columns]
    return pooled_noise(sims.fillna({c: -1.0 for c in params if c in sims.columns}), cols,
                        study.varied_conditions, settings.responses)


def search(settings: Settings, study: Study, obs: pd.DataFrame, sims: pd.DataFrame,
           current: Sequence[Effect], only: Sequence[str] | None = None) -> Search:
    """Calibrate the current model version and every candidate (current + one effect; of `only`, if
    given) on the measurements, score and rank the candidates, and give the verdict. The seed noise is
    pooled over the runs of every candidate in `settings` whichever are scored, so one model version
    gets one chi2 however it is asked for."""
    every = [*current, *(e for n, e in settings.candidates.items() if n not in {c.name for c in current})]
    noise = all_noise(sims, study, settings, every)
    cur_label = label(current)
    skipped_responses = obs.attrs.get("not_compared", [])
    ignored = (f"the measurements of {', '.join(skipped_responses)} are not compared: the study's [diagnosis] "
               f"responses are {', '.join(settings.responses)}" if skipped_responses else "")
    # What reading the measurements warned of, said again beside the verdict it may undermine.
    # (Its file by name, as the page and summary name the measurements.)
    source = str(obs.attrs.get("source", ""))
    warned = "; ".join(f"the measurements warned: {w.replace(source, Path(source).name) if source else w}"
                       for w in obs.attrs.get("warnings", []))
    base_sur = surrogate(sims, settings, study, current, noise)
    obs, left_out = drop_unsimulated(obs, base_sur)
    if current and (sims["model"] == BASE).any():
        # Each rung of the ladder is judged on the measurements the rungs below it were: one that only
        # the added effect's runs carry (a 40-segment angle that cohesion lets a few heaps hold) is left
        # out here too, so that chi2 and dof compare rung by rung. (A model on a switch reuses none of
        # the base runs, and its simulations may hold none.)
        obs, below = drop_unsimulated(obs, surrogate(sims, settings, study, [], noise))
        left_out = "; ".join(n for n in (left_out, below) if n)
    if obs.empty:
        raise DemcalError(f"model {cur_label}: no measurement can be compared: the simulations' seed noise is "
                          "unknown at every measured condition (one seed per design point and no more levels "
                          "than the surface has terms); give the study two or more seeds, or more levels")
    n_values, k = freedom(len(obs), settings, current)
    if left_out and n_values - k < 1:
        # Counted before any was left out, the measurements had passed `loop.check_freedom`.
        raise DemcalError(f"model {cur_label}: {n_values} measured value(s) left to compare and {k} calibrated "
                          f"parameter(s) leave no degree of freedom to test the fit ({left_out}): measure more "
                          "conditions or responses")
    check_covered(obs, base_sur, cur_label)
    obs, filled = fill_measurement_noise(obs, base_sur, study)
    variables = cand.measured_series(obs, study.varied_conditions)
    current_scored = cand.score("", base_sur, obs, variables, priors=settings.measured)
    share = simulation_share(current_scored.calibration.residuals)
    # A deterministic deck's surfaces carry no seed noise: what stands in for it is their error between
    # their points, which more levels shrink and more seeds do not.
    noisy = ((f"the surfaces' error between their design points is {100 * share:.0f}% of the residuals' variance: "
              "more levels per parameter (`levels` in [diagnosis]) would let the tests see smaller effects")
             if study.spec.deterministic else
             (f"the simulations' own seed noise is {100 * share:.0f}% of the residuals' variance: more seeds per "
              "design point would let the tests see smaller effects")) if share > SIMULATION_SHARE_NOTE else ""
    values = current_scored.calibration.values
    # A parameter at an end is asked whether the measurements bound it at all (its profile interval).
    bounds = (profile_intervals(base_sur, obs, values, settings.measured)
              if at_range_ends(values, base_sur.parameters) else {})
    at_ends = range_end_note(values, base_sur.parameters, intervals=bounds)
    note = "; ".join(n for n in (warned, ignored, left_out, filled, noisy, at_ends) if n)
    surrogates = {cur_label: base_sur}
    scored, skipped = {}, {}
    for name, effect in settings.candidates.items():
        if name in {c.name for c in current} or (only is not None and name not in only):
            continue
        model = [*current, effect]
        if not (sims["model"] == label(model)).any():
            # Left out of the simulations (`loop.simulate_all`), most often an effect the deck does not
            # resolve over its range: say why, from the design itself.
            skipped[name] = (candidate_problem(settings, study, current, effect)
                             or f"no runs of model {label(model)} in the simulations: a recorded table holds "
                                "the designs it was recorded with, and `demcal diagnose` without --simulations "
                                "runs this one")
            continue
        try:
            sur = surrogate(sims, settings, study, model, noise)
        except DemcalError as err:
            # A recorded table of other levels or ranges: the study's own section is the user's to mend.
            if effect.source == "study":
                raise DemcalError(f"{study.path} [effects.{name}]: {err}") from None
            skipped[name] = str(err)
            continue
        try:
            check_covered(obs, sur, label(model))
        except DemcalError as err:
            # Its runs never measured a response somewhere (e.g. every heap too flat for an angle): it
            # cannot be judged on the same measurements as the others, so it is left out, with why.
            skipped[name] = str(err)
            continue
        surrogates[name] = sur
        scored[name] = cand.score(name, sur, obs, variables, effect.absent_at_bound(study), settings.measured,
                                  list(effect.parameters), effect.off_values(study))
    table = cand.candidate_table(current_scored, list(scored.values()), settings.min_delta_aicc)
    top = scored[table.iloc[0]["effect"]] if len(table) else None
    separation = None
    if len(table) > 1:
        a, b = str(table.iloc[0]["effect"]), str(cand.rival(table)["effect"])
        separation = cand.separating_series((a, surrogates[a], scored[a].calibration),
                                            (b, surrogates[b], scored[b].calibration), obs, study.varied_conditions)
        if separation:
            separation["at"] = study.spec.condition_words(separation["conditions"])
    suggest = _suggest(obs, study, separation)
    asks = asks_for(scored, settings.candidates, study, settings.measured)
    verdict = cand.verdict(current_scored, table, study.varied_conditions, settings.alpha, suggest, separation,
                           top.calibration if top else None, asks)
    note = "; ".join(n for n in (note, holes_note(surrogates)) if n)
    return Search(observations=obs, current=current_scored, current_label=cur_label, candidates=table,
                  scored=scored, surrogates=surrogates, verdict=verdict,
                  bias=bias_table(current_scored.calibration, scored, asks), noise_note=note, skipped=skipped,
                  asks=asks, priors=dict(settings.measured or {}), profiled={None: bounds} if bounds else {})


def range_end_note(values: Mapping[str, float], ranges: Mapping[str, tuple[float, float]],
                   stands_in: str = "the model lacks an effect that this parameter stands in for",
                   intervals: Mapping[str, tuple[float, float]] | None = None) -> str:
    """In words, the calibrated parameters at an end of their range (`fitting.at_range_ends`); empty
    when none is. `stands_in`: what else the pull may mean; `intervals`: their profile intervals, where
    one that spans the whole range says the measurements do not bound the parameter, so its end is no pull."""
    words = []
    for e in at_range_ends(values, ranges):
        where = f"{e['parameter']} calibrates to the {e['end']} end of its range ({e['value']:.4g} in " \
                f"[{e['low']:.4g}, {e['high']:.4g}])"
        lo, hi = (intervals or {}).get(e["parameter"], (math.nan, math.nan))
        slack = EDGE * (e["high"] - e["low"])
        if lo <= e["low"] + slack and hi >= e["high"] - slack:
            words.append(f"{where}, but its 68 % interval spans the whole range: the measurements do not bound it, "
                         "and where it ends says nothing")
        else:
            words.append(f"{where}: the measurements pull it further, so the range is too narrow or {stands_in}")
    return "; ".join(words)


def _suggest(obs: pd.DataFrame, study: Study, separation: dict | None) -> list[str]:
    """Condition variables to measure as a series: those where the best two candidates part most (a
    value not measured yet), else the experiment's series not yet measured at three or more levels;
    never one the deck does not respond to (`Experiment.inert_series`), nor one the study could vary
    only by rewriting another key (`Experiment.series_for`)."""
    inert = study.spec.inert_series(study.conditions)
    if separation:
        new = [k for k, v in separation["conditions"].items()
               if k not in inert and not np.isclose(obs[k].to_numpy(dtype=float), v).any()]
        if new:
            return new
    return [name for name in study.spec.series_for(study.conditions)
            if name not in obs.columns or obs[name].nunique() < 3]


def bias_table(current: Calibration, scored: dict[str, cand.Scored], asks: pd.DataFrame | None = None) -> pd.DataFrame:
    """How each calibrated parameter of the current model moves when an effect is added: the bias of
    calibrating without the effect, if the effect is real. `effect_absent`: the effect's own parameters
    calibrate to their absent values (`asks_for` `unchanged`), so the shift is the two models' surfaces
    differing (each fitted on its own runs), not a bias."""
    absent = ({} if asks is None or asks.empty else
              {name: bool(part["unchanged"].astype(bool).all()) for name, part in asks.groupby("effect")})
    rows = []
    for name, s in scored.items():
        for path, value in current.values.items():
            other = s.calibration.values.get(path, math.nan)
            rows.append({"effect": name, "parameter": path, "without_effect": value, "with_effect": other,
                         "shift": other - value, "effect_absent": absent.get(name, False)})
    return pd.DataFrame(rows, columns=["effect", "parameter", "without_effect", "with_effect", "shift",
                                       "effect_absent"])


def asks_for(scored: dict[str, cand.Scored], effects: dict[str, Effect], study: Study,
             measured: Mapping[str, tuple[float, float]] | None = None) -> pd.DataFrame:
    """The value each candidate's own parameters calibrate to, against the value at which the effect is
    absent. Where the effect is `measurable` (a segment's thickness, a seed's length) the user can
    measure it: a candidate that explains the misfit only with a shape the samples do not have is not
    the missing effect. `change` is calibrated / absent - 1; `unchanged`: calibrated at its absent value
    (within `fitting.EDGE` of its range), so that it asks nothing of the samples; `measured_mean` and
    `measured_se` give the parameter's measurement where the study states one (`Settings.measured`; nan
    otherwise)."""
    measured = measured or {}
    rows = []
    for name, s in scored.items():
        effect = effects[name]
        off = effect.off_values(study)
        for path, (low, high) in effect.parameters.items():
            value, absent = s.calibration.values.get(path, math.nan), off.get(path, math.nan)
            mean, se = measured.get(path, (math.nan, math.nan))
            rows.append({"effect": name, "parameter": path, "calibrated": value, "absent_at": absent,
                         "measurable": effect.measurable,
                         "change": value / absent - 1.0 if absent else math.nan,
                         "unchanged": bool(abs(value - absent) <= EDGE * (high - low)),
                         "measured_mean": mean, "measured_se": se})
    return pd.DataFrame(rows, columns=["effect", "parameter", "calibrated", "absent_at", "measurable", "change",
                                       "unchanged", "measured_mean", "measured_se"])


def detection_at(found: Search, settings: Settings, study: Study, effect: str, values: Mapping[str, float],
                 theta: Mapping[str, float], replicates: float = 1.0) -> dict[str, float]:
    """How likely these measurements (`replicates` times as many: `more_replicates`) were to show `effect`
    with its parameters at `values` and the base parameters at `theta` (a scenario's truth): `power`,
    that the verdict's tests see a misfit (at least: other candidates may see it too), its bounds as in
    `power.powers`, and `own_test`, that the effect's own likelihood-ratio test rejects the base model at
    alpha uncorrected (the scenarios' oracle)."""
    sur, base = found.surrogates[effect], found.surrogates[found.current_label]
    # The verdict's tests (`candidates.tested`): a candidate it could not score makes no focused test,
    # and the others' Bonferroni count leaves it out; its own test (the oracle) can still be asked for.
    focus = cand.tested(found.candidates)
    added = len(sur.parameters) - len(base.parameters)
    nested = added > 0
    size = power.noncentrality(base, sur, more_replicates(found.observations, replicates), theta, values,
                               settings.candidates[effect].off_values(study))
    one_sided, dof = found.scored[effect].one_sided, found.current.calibration.dof
    verdict = power.powers(size, settings.alpha, len(focus), dof, one_sided, nested and effect in focus, added)
    # detection_power splits alpha between two tests and over `tests`: alpha x 2 on one test is alpha.
    own = power.powers(size, 2 * settings.alpha, 1, dof, one_sided, nested, added)["focused_power"]
    return {**verdict, "own_test": own}


def detection(found: Search, settings: Settings, study: Study, theta: Mapping[str, float] | None = None,
              factors: Sequence[float] = (1.0,)) -> pd.DataFrame:
    """How likely these measurements were to show each judged candidate, over its range
    (`power.power_table`), with the truth's base parameters at `theta` where it is known (a scenario),
    else, at each effect size, where the candidate calibrated to these measurements with that effect puts
    them; once per factor of `factors`, as if each condition had been measured that many times as often
    (`more_replicates`), in the column `replicates_factor`."""
    cands = {name: (found.surrogates[name], settings.candidates[name].off_values(study), s.one_sided)
             for name, s in found.scored.items()}
    cal = found.current.calibration
    refit = None if theta is not None else power.Refit(found.observations, found.priors or None)
    return pd.concat([power.power_table(found.surrogates[found.current_label], cands,
                                        more_replicates(found.observations, k), dict(theta or cal.values),
                                        settings.alpha, cal.dof, tested=cand.tested(found.candidates), refit=refit)
                      .assign(replicates_factor=float(k))
                      for k in factors], ignore_index=True)


def more_replicates(obs: pd.DataFrame, factor: float) -> pd.DataFrame:
    """The observations as if each condition had been measured `factor` times as often: the same means,
    standard errors over sqrt(factor), `factor` times the replicates (the simulations unchanged)."""
    if factor <= 0:
        raise DemcalError(f"a replicates factor must be > 0 (got {factor:g})")
    if factor == 1:
        return obs
    out = obs.copy()
    out["meas_se"] = out["meas_se"] / math.sqrt(factor)
    if "meas_n" in out:
        out["meas_n"] = out["meas_n"] * factor
    return out
