"""The diagnosis loop at the edges: run the simulation designs, search, write the files, add an
effect and confirm it with live engine runs. The maths is in `search`, `candidates`, `fitting` and
`surrogate`; this module reads and writes `runs/<study>/`:

    simulations/<model>/<run id>/   engine runs of every model version's design (cached)
    simulations.csv                 one row per run: model, parameters, conditions, seed, responses
    diagnosis/                      residuals.csv, misfit.json, candidates.csv, verdict.json, bias.csv,
                                    surrogates.csv, reachability.csv, power.csv, summary.md, residuals.png,
                                    model.json
    ladder.csv, ladder.png          the model ladder
"""

from __future__ import annotations

import json
import math
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, TextIO

import numpy as np
import pandas as pd
from scipy import stats

from demcal.calibration.evaluator import Evaluator
from demcal.core.samples import sample_stats
from demcal.core.schema import did_you_mean, parameter_fields, parameter_units
from demcal.core.study import Study
from demcal.diagnosis import ladder as lad
from demcal.diagnosis import misfit, plots, power
from demcal.diagnosis.candidates import (
    Verdict,
    asks_of,
    measure_it,
    measured_series,
    sample_words,
    trend_words,
)
from demcal.diagnosis.compare import (
    load_study_measurements,
    measurement_summary,
    replicate_table,
    same_level,
    z_scores,
)
from demcal.diagnosis.effect_library import Effect, library
from demcal.diagnosis.fitting import EDGE, PROFILE_LEVEL, at_range_ends, measured_chi2, reachability
from demcal.diagnosis.search import Search, detection, observations, range_end_note, search
from demcal.diagnosis.settings import Settings, read_settings
from demcal.diagnosis.simulations import (
    BASE,
    candidate_problem,
    design_problem,
    evaluator_for,
    foreign_runs,
    freedom,
    label,
    model_study,
    own_jobs,
    simulate,
)
from demcal.engine.binary import Engine
from demcal.errors import DemcalError
from demcal.execution.backends import Backend
from demcal.files import atomic_write, json_ready, read_csv_table, read_json_object


def measured(study: Study, path: Path | None = None, quiet: bool = False) -> pd.DataFrame:
    """The study's measurements (or `path`), summarised per condition and response; `quiet`: their
    warnings kept (attrs) but not said again on stderr."""
    return summarised(load_study_measurements(study, path, every_series=True, quiet=quiet))


def summarised(meas: pd.DataFrame) -> pd.DataFrame:
    """`measured`'s summary of a loaded measurements table (`compare.load_study_measurements`)."""
    summary = measurement_summary(meas)
    summary.attrs["source"] = meas.attrs["source"]
    summary.attrs["warnings"] = list(meas.attrs.get("warnings", []))
    return summary


def settings_for(study: Study, summary: pd.DataFrame) -> Settings:
    """The study's [diagnosis] settings for the responses its measurements (`summary`) hold."""
    return read_settings(study, sorted(summary["response"].unique()))


def current_effects(settings: Settings, study: Study, base: Path) -> list[Effect]:
    """The effects of the study's current model version (model.json), each a candidate of its settings."""
    names = lad.read_model(base)
    known = settings.candidates
    missing = [n for n in names if n not in known]
    if missing:
        raise DemcalError(f"{lad.model_file(base)}: effect {missing[0]!r} is not a candidate of {study.path} "
                          f"[diagnosis] (candidates: {', '.join(known)})")
    return [known[n] for n in names]


def simulate_all(settings: Settings, study: Study, current: Sequence[Effect], root: Path, engine: Engine,
                 backend: Backend | None, stream: TextIO | None = None) -> pd.DataFrame:
    """Run (or find) the designs of the current model and of every candidate; write simulations.csv."""
    stream = stream or sys.stderr
    sims_root = root / "simulations"
    evaluate = evaluator_for(engine, sims_root, backend, stream)
    names = {e.name for e in current}
    for depth in range(len(current) + 1):  # every design is checked before anything runs
        problem = design_problem(settings, study, current[:depth])
        if problem:
            raise DemcalError(problem)
    models = [list(current)]
    for name, effect in settings.candidates.items():
        if name in names:
            continue
        problem = candidate_problem(settings, study, current, effect)
        if problem:
            # The other candidates can still be judged; the search reports this one as not judged.
            print(f"diagnose: candidate {name} left out: {problem}", file=stream, flush=True)
        else:
            models.append([*current, effect])
    # The cost before any of it is spent: the designs' runs, and how many are on disk already.
    # A model's design includes its ancestors' runs (the parent's, as the effect's off slice).
    versions = {label(effects[:depth]): effects[:depth] for effects in models for depth in range(len(effects) + 1)}
    jobs = {j.run.id: j for effects in versions.values() for j in own_jobs(settings, study, effects, engine, sims_root)}
    done = sum(j.status().get("status") == "done" for j in jobs.values())
    print(f"diagnose: {len(jobs)} engine runs in the designs of {len(models)} model version(s), {done} done on "
          f"disk: {len(jobs) - done} to run (and a retry of each that fails)", file=stream, flush=True)
    tables = []
    for i, effects in enumerate(models, start=1):
        print(f"diagnose: model {i} of {len(models)}: {label(effects)}", file=stream, flush=True)
        tables.append(simulate(settings, study, effects, evaluate))
    sims = pd.concat(tables, ignore_index=True).drop_duplicates("run_id").reset_index(drop=True)
    atomic_write(root / "simulations.csv", sims.to_csv(index=False))
    return sims


def read_recorded(path: Path, study: Study | None = None, responses: Sequence[str] = ()) -> pd.DataFrame:
    """A recorded simulations table (the simulations.csv of another runs folder); with `study`, one
    that varies the study's condition series, and has a column for each of `responses` (those the
    diagnosis compares)."""
    columns = read_csv_table(Path(path), "simulations table").columns  # checks the file is a CSV table
    missing = [c for c in ("model", "run_id") if c not in columns]
    if missing:
        raise DemcalError(f"{path}: no column {missing[0]!r}; not a simulations table of `demcal diagnose`")
    absent = [c for c in (study.varied_conditions if study is not None else []) if c not in columns]
    if absent:
        raise DemcalError(f"{path}: no column {absent[0]!r}, which {study.path} varies as a condition series: "
                          "the table was recorded for a study of another series")
    unmeasured = [r for r in responses if r not in columns]
    if unmeasured:
        raise DemcalError(f"{path}: no column {unmeasured[0]!r}, a response that the [diagnosis] section of "
                          f"{study.path if study is not None else 'the study'} compares: the table was made "
                          "without it; make it again (`demcal diagnose` without --no-run and --simulations runs "
                          "the designs), or leave it out of [diagnosis] responses")
    return pd.read_csv(path, dtype={"run_id": str, "model": str})


def recorded_for(path: Path, settings: Settings, study: Study, engine: Engine | None, base: Path,
                 stream: TextIO | None = None) -> pd.DataFrame:
    """A recorded simulations table for the study, with a warning where none of the study's own base
    design runs is in it (`simulations.foreign_runs`). Without an engine the run ids cannot be rendered,
    and the table is taken on trust."""
    sims = read_recorded(path, study, settings.responses)
    if engine is None:
        # Said on the summary and the page too (`write_search`, notes "recorded").
        sims.attrs["recorded_note"] = (f"the recorded simulations table {path} was not checked against this study "
                                       "(no LIGGGHTS here to render its run ids): its surrogates are taken to be "
                                       "this rig's")
        return sims
    foreign = foreign_runs(settings, study, sims, engine, base.parent)
    if foreign:
        print(f"diagnose: warning: {path}: {foreign}", file=stream or sys.stderr)
        sims.attrs["recorded_note"] = f"warning: the recorded simulations table {path}: {foreign}"
    return sims


def read_simulations(root: Path, study: Study, responses: Sequence[str] = ()) -> pd.DataFrame:
    """The simulations.csv of `study`'s runs folder `root`: every design run, one row each, with a
    column for each of `responses`."""
    path = root / "simulations.csv"
    if not path.exists():
        raise DemcalError(f"{path} not found: run `demcal diagnose {study.path} --runs-dir {root.parent}` (without "
                          "--no-run) first, which runs the designs, or give a recorded table with --simulations FILE")
    return read_recorded(path, study, responses)


def write_search(found: Search, study: Study, sims: pd.DataFrame, folder: Path, min_delta_aicc: float,
                 detect: pd.DataFrame, options: Sequence[str] = (), alpha: float = 0.05,
                 measurements: str = "", inherited: str = "") -> dict[str, Path]:
    """The diagnosis folder's files (module text) and its plot; `detect` is `search.detection`, `options`
    those of `summary_text`, `alpha` the misfit tests' level, `measurements` the fingerprint of the
    measurements judged (`ladder.fingerprint`), `inherited` a note that the model version's effects
    were added on other measurements (`inherited_words`)."""
    folder.mkdir(parents=True, exist_ok=True)
    limits = power.thresholds(detect)
    words = power.describe(limits, deterministic=study.spec.deterministic) if len(limits) else []
    cur = found.current.calibration
    v = found.verdict
    reach = reachability(found.surrogates[found.current_label], found.observations, alpha=alpha)
    focus = found.focus
    intervals = found.intervals()
    paths = {name: folder / name for name in ("residuals.csv", "candidates.csv", "verdict.json", "bias.csv", "asks.csv",
                                             "surrogates.csv", "reachability.csv", "power.csv", "misfit.json",
                                             "summary.md", "residuals.png", "power.png")}
    atomic_write(paths["residuals.csv"], cur.residuals.to_csv(index=False))
    atomic_write(paths["candidates.csv"], found.candidates.to_csv(index=False))
    atomic_write(paths["bias.csv"], found.bias.to_csv(index=False))
    atomic_write(paths["asks.csv"], found.asks.to_csv(index=False))
    atomic_write(paths["reachability.csv"], reach.to_csv(index=False))
    atomic_write(paths["power.csv"], detect.to_csv(index=False))
    surfaces = pd.concat([s.table().assign(model=name) for name, s in found.surrogates.items()], ignore_index=True)
    atomic_write(paths["surrogates.csv"], surfaces.to_csv(index=False))
    # The figures before verdict.json and misfit.json: those mark the folder complete for the page.
    after = found.scored[focus].calibration.residuals if focus else None
    plots.plot_residuals(cur.residuals, after, found.current_label, focus, study.varied_conditions,
                         paths["residuals.png"])
    plots.plot_power(detect, paths["power.png"], parameter_units(study.spec))
    units = _unit_suspects(reach, study)
    notes = summary_notes(found, study, reach)
    notes["recorded"] = sims.attrs.get("recorded_note", "")
    notes["inherited"] = inherited
    notes["rules"] = rules_words(min_delta_aicc)  # for the page, as summary.md words them
    # The command to run next, on the page as in summary.md; none on measurements in the wrong units.
    notes["next"] = "" if units else " ".join(next_step(v, study, options)).strip()
    # A unit slip first: no series is worth measuring on measurements in the wrong units.
    verdict = {"status": v.status, "effect": v.effect, "runner_up": v.runner_up,
               "suggested_series": [] if units else v.suggested_series,
               "reason": v.reason, "model": found.current_label, "noise_note": found.noise_note,
               # which measurements were judged (`ladder.fingerprint`): add-effect best/top acts on them only
               "measurements": measurements,
               # and the file they were read from, by name, for a page rendered without --measurements
               "measurements_file": Path(str(found.observations.attrs.get("source", ""))).name,
               # responses whose every measurement is 10x or a sign off the simulated ones (`_unit_suspects`)
               "check_units": units,
               # candidates left out, and why (`Search.skipped`)
               "not_judged": found.skipped,
               # measured series the deck does not respond to, with why (`Experiment.inert_series`)
               "inert_series": study.inert_varied,
               "min_delta_aicc": min_delta_aicc,
               # the two misfit tests, which share alpha: the global chi2 and the candidates' focused test
               "global_p": cur.p_value, "focused_p": v.details.get("focused_p"),
               "misfit_by": v.details.get("misfit_by", ""),
               "asks_for": asks_of(found.asks, focus).to_dict("records"),
               # the sample properties under which the winner explains the misfit (`candidates.verdict`)
               "explained_if": v.details.get("explained_if", []),
               # how large each candidate must be to be found (`power.thresholds`)
               "detectable": limits.to_dict("records"),
               # the same in words, as summary.md says it (`power.describe`)
               "detectable_words": [line.removeprefix("- ") for line in words],
               # what summary.md says beyond the verdict, for the page (`summary_notes`)
               "notes": notes}
    atomic_write(paths["verdict.json"], json.dumps(json_ready(verdict), indent=2, allow_nan=False) + "\n")
    misfit = {"model": found.current_label, "parameters": cur.values,
              # 68 % profile-likelihood intervals (`fitting.profile_intervals`)
              "intervals": {k: list(b) for k, b in intervals.items()}, "interval_level": PROFILE_LEVEL,
              "chi2": cur.chi2, "dof": cur.dof,
              "p_value": cur.p_value, "aicc": cur.aicc, "held_out_rmse_z": found.current.held_out_rmse,
              # the significant trends, and every one tested with its slope, se and p
              "trends": v.details["trends"], "trends_tested": v.details.get("trends_tested", []),
              "reachability": reach.to_dict("records"),
              "at_range_ends": at_range_ends(cur.values, found.surrogates[found.current_label].parameters),
              "engine_runs": int(sims["run_id"].nunique())}
    atomic_write(paths["misfit.json"], json.dumps(json_ready(misfit), indent=2, allow_nan=False) + "\n")
    atomic_write(paths["summary.md"], summary_text(found, study, reach, int(sims["run_id"].nunique()), words, notes,
                                                   intervals, units, min_delta_aicc))
    return paths


# Lower-tail probability of chi2 below which a fit is closer than the noise allows.
TOO_GOOD_P = 1e-3


def _too_good_words(chi2: float, dof: int) -> str:
    """A fit closer than its noise allows, in words ("" otherwise): chi2 in the lower TOO_GOOD_P tail of
    its law, as measurements copied from the simulations, or standard deviations overstated, give."""
    if not (dof > 0 and math.isfinite(chi2)) or stats.chi2.cdf(chi2, dof) >= TOO_GOOD_P:
        return ""
    return (f"The fit is closer than the noise allows: chi2 {chi2:.3g} on {dof} dof would come by chance in "
            f"{100 * stats.chi2.cdf(chi2, dof):.2g} % of measurement sets. Are the measurements simulated values, "
            "or their standard deviations overstated (a relative sd read as absolute)?")


def rules_words(min_delta_aicc: float) -> str:
    """How the candidates are ranked and when a winner is named, in words (summary.md and the page)."""
    return (f"A winner is named only where a misfit test rejects the current model; it lowers AICc by at least "
            f"{min_delta_aicc:g} and the held-out error (each level of a condition left out in turn) by more than "
            "its standard error, is clear of the runner-up by 2 in AICc, and fits within noise once added. "
            "Candidates that clear both thresholds rank first, then by AICc. AICc is of the likelihood the "
            "calibration maximises (a Student t for the replicates behind each noise, the surfaces' own error "
            "counted), the chi2 of the normal scores the misfit tests sum: the two can rank candidates apart, "
            "most where the measurements lie outside what the simulations span, and a candidate's surfaces, "
            "fitted apart, can leave its chi2 above the current model's.")


def summary_notes(found: Search, study: Study, reach: pd.DataFrame | None = None) -> dict[str, Any]:
    """What `summary.md` and the page both say beyond the verdict (verdict.json `notes`): `held_out`,
    the current model's held-out error in words; `units`, the SI units of the parameters that have
    one; `not_named`, why a candidate that clears the thresholds beside a fit is not named; `asks`,
    what the named (or best) candidate calibrates to (`_asks_lines`); beside a fit within noise,
    `trend`, the residual trends the Holm-corrected trend test still sees, and `unreachable_beside_fit`,
    when `reach` (`fitting.reachability`) flags measurements; `none_scored`, when no candidate has an
    AICc (too few measured values beside its parameters): beside a fit `asks` is then empty, as no
    candidate stands out to ask for (a tie still says what measuring the samples would settle)."""
    cur = found.current.calibration
    varied = bool(measured_series(cur.residuals, study.varied_conditions))
    si = _parameter_units(study, [*cur.values, *found.asks.get("parameter", [])])
    clears = len(found.candidates) and found.candidates["clears"].astype(bool).any()
    trend = trend_words(found.verdict.details.get("trends", []))
    none_scored = bool(len(found.candidates)) and not np.isfinite(found.candidates["aicc"].to_numpy(dtype=float)).any()
    return {"held_out": _held_out_words(found.current.held_out_rmse, varied),
            "units": f"Parameter values are in SI units: {si}; the others are dimensionless." if si else "",
            "not_named": ("The current model already fits within noise (neither misfit test rejects it), so no "
                          "candidate is named, whatever it scores: with several candidates tried, one that clears "
                          "the thresholds is within what chance gives." if found.verdict.status == "fits" and clears
                          else ""),
            "asks": (_asks_lines(found, study, str(found.focus))
                     if len(found.candidates) and not (none_scored and found.verdict.status == "fits") else []),
            "none_scored": ("No candidate can be scored: each adds parameters that leave too few measured values "
                            "for AICc (it needs more than the parameters + 1), so the ranking is by chi2 alone and "
                            "says little; measure more levels of a series or more responses per test."
                            if none_scored else ""),
            "trend": (f"The residuals trend, though the misfit tests see no misfit at their level: {trend}."
                      if found.verdict.status == "fits" and trend else ""),
            "too_good": _too_good_words(cur.chi2, cur.dof),
            "unreachable_beside_fit": (
                "The misfit tests judge all the measurements together and see none at their level; reachability "
                "judges each alone and flags some: look at those measurements before trusting the fit."
                if found.verdict.status == "fits" and reach is not None and bool(reach["unreachable"].any()) else "")}


def summary_text(found: Search, study: Study, reach: pd.DataFrame, runs: int, detectable: list[str],
                 notes: Mapping[str, Any], intervals: Mapping[str, tuple[float, float]] | None = None,
                 units: str = "", min_delta_aicc: float = 4.0) -> str:
    """`summary.md`; `detectable`: how large each candidate must be to be found, in words
    (`power.describe`); `notes`: what it says beyond the verdict (`summary_notes`, with `next`, the
    command to run next); `intervals`: the current model's parameter intervals (`Search.intervals`);
    `units`: the responses that look like a unit slip, in words (`_unit_suspects`);
    `min_delta_aicc`: the AICc a winner must gain."""
    cur = found.current.calibration
    v = found.verdict
    params = ", ".join(f"{k} = {val:.4g}" + (f" ({interval_words(intervals, k)})" if intervals else "")
                       for k, val in cur.values.items())
    fit = (f"chi2 {cur.chi2:.3g} on {cur.dof} dof (p = {cur.p_value:.2g})" if cur.dof > 0
           else f"chi2 {cur.chi2:.3g} with no degrees of freedom left")
    lines = [f"# Diagnosis of {study.name}", "",
             f"Model version **{found.current_label}**, calibrated jointly over {cur.n} measured condition(s) x "
             f"response(s): {params}; {fit}; {notes['held_out']}. "
             f"{runs} engine runs behind the surrogates.", ""]
    if notes.get("recorded"):
        lines += [f"{'**Simulations:** ' if notes['recorded'].startswith('warning') else 'Note: '}"
                  f"{notes['recorded']}.", ""]
    if notes.get("inherited"):
        lines += [f"**Model version:** {notes['inherited']}.", ""]
    if units:
        lines += [f"**Check the units first:** {units}. The verdict below reads the measurements as given: until "
                  "their units are right it is no verdict on the model, and no series or effect is worth adding "
                  "on it.", ""]
    lines += [f"**Verdict: {v.status}.** {v.reason}.", ""]
    if notes["units"]:
        lines += [notes["units"], ""]
    for key in ("trend", "too_good"):
        if notes.get(key):
            lines += [notes[key], ""]
    if intervals:
        lines += [coverage_words(), ""]
    if found.noise_note:
        lines += [f"Note: {found.noise_note}.", ""]
    for name, why in study.inert_varied.items():
        lines += [f"Note: the measurements vary `{name}`, which this model does not respond to: {why}.", ""]
    out = reach[reach["unreachable"]]
    if len(out):
        lines += [f"Reachability: {len(out)} of {len(reach)} measurement(s) lie outside what any parameter set inside "
                  f"the ranges reaches within their noise (a structural failure, not a tuning one): "
                  f"{_unreachable_words(out, study)}.", ""]
        if notes["unreachable_beside_fit"]:
            lines += [notes["unreachable_beside_fit"], ""]
    if len(found.candidates):
        lines += ["## Candidate effects", "", "| rank | effect | delta AICc | held-out RMSE (z) | held-out gain | "
                  "excess misfit explained | chi2 / dof | clears both thresholds |",
                  "|---|---|---|---|---|---|---|---|"]
        for _, r in found.candidates.iterrows():
            gain = (f"{r['held_out_gain']:.3g} ± {r['held_out_gain_se']:.2g}" if math.isfinite(r["held_out_gain"])
                    else "none")
            lines.append(f"| {r['rank']} | {r['effect']} | {_g(r['delta_aicc'])} | {_g(r['held_out_rmse_z'])} | "
                         f"{gain} | "
                         f"{_pct(r['excess_explained'])} | {r['chi2']:.3g} / {r['dof']} | "
                         f"{'yes' if r['clears'] else 'no: ' + str(r['short_of'])} |")
        lines += ["", rules_words(min_delta_aicc), ""]
        for key in ("not_named", "none_scored"):
            if notes[key]:
                lines += [notes[key], ""]
    if found.skipped:
        lines += [f"- not judged: {name} ({why})" for name, why in found.skipped.items()] + [""]
    if notes["asks"]:
        lines += [f"## What {found.focus} asks for", "", *[f"- {line}" for line in notes["asks"]], ""]
    if len(found.candidates) and v.effect:
        shift = found.bias[found.bias["effect"] == v.effect]
        if len(shift):
            lines += [f"## Bias of calibrating without {v.effect}", ""]
            lines += [f"- {r['parameter']}: {r['without_effect']:.4g} without it, {r['with_effect']:.4g} with it "
                      f"({r['shift']:+.3g})" for _, r in shift.iterrows()]
            if bool(shift["effect_absent"].any()):
                lines.append(f"- {v.effect} calibrates to its absent value here: these shifts are its model's "
                             "surfaces differing from the current model's (each fitted on its own runs), not a bias")
            lines.append("")
    if detectable:
        lines += ["## What these measurements could detect", "",
                  f"How large each candidate must be for this diagnosis's tests to see the misfit it makes (in "
                  f"{power.LEVEL:.0%} of measurement sets like these; docs/diagnosis.md). Seeing the misfit is not yet "
                  "naming the effect, which also needs the AICc and held-out rules and a lead over the runner-up, so "
                  "an effect is named less often than this. An effect below it is not ruled out by a fit within noise.",
                  "", *detectable, ""]
    if v.suggested_series and not units:  # measurements in the wrong units ask for no series (nor `next`)
        names = ", ".join(f"`{s}` ({study.spec.series.get(s, s)})" for s in v.suggested_series)
        why = ("to tell the candidates apart" if v.status in ("tie", "effect") else
               "to see more of the misfit: there the best candidates predict most differently, or the series "
               "is not yet measured at 3 levels" if len(found.candidates) else
               "to see more of the misfit: the series is not yet measured at 3 levels")
        apart = (v.details.get("separation") or {}).get("separation", math.inf)
        if v.status in ("tie", "effect") and apart < SEPARATES:
            # One measurement's noise between the two predictions does not tell them apart.
            why += (f"; where they part most they are only {apart:.2g} noise units apart, so that series needs "
                    "more replicates per condition than these")
        lines += [f"Measure a series of at least 3 levels in {names} {why}.", ""]
    if notes.get("next"):
        lines += [notes["next"], ""]
    return "\n".join(lines)


def next_step(v: Verdict, study: Study, options: Sequence[str] = ()) -> list[str]:
    """The summary's suggested `add-effect` command, with the `options` that show it the same data: for
    a named effect, and for a tie that misfits (a tie that fits within noise singles out no effect)."""
    if not v.effect or not (v.status == "effect" or (v.status == "tie" and not v.details.get("fits", False))):
        return []
    def command(effect: str) -> str:
        return " ".join(["demcal add-effect", str(study.path), *options, effect])

    does = ("records the new model version and recalibrates (reusing every run on disk); without `--no-confirm` "
            "it would also confirm it with live engine runs" if "--no-confirm" in options else
            "records the new model version, recalibrates (reusing every run on disk) and confirms it with "
            "live engine runs (`--no-confirm` leaves them out)")
    if v.status == "tie" and v.runner_up:
        # Neither is singled out: both are offered, the one scored first by AICc first.
        series = (f"; measuring a series in {' or '.join(v.suggested_series)} would tell them apart"
                  if v.suggested_series else "")
        return [f"Next: the measurements do not single out one effect; `{command(v.effect)}` or "
                f"`{command(v.runner_up)}` {does}{series}.", ""]
    caveat = "; the measurements do not single it out" if v.status == "tie" else ""
    return [f"Next: `{command(v.effect)}` {does}{caveat}.", ""]


def _g(value: float) -> str:
    """A table cell: the number, or "none" where there is none (nan)."""
    return f"{value:.3g}" if math.isfinite(value) else "none"


def _held_out_words(rmse: float, varied: bool) -> str:
    """The held-out error in words; `varied`: whether any condition was measured at two levels or more."""
    if not math.isfinite(rmse):
        why = ("each level left out leaves too few measured values to calibrate the parameters on" if varied
               else "one level of every condition: none to leave out")
        return f"no held-out error ({why})"
    return f"held-out RMSE {rmse:.3g} (z units, 1 = noise)"


# Two predictions this many noise units apart (`candidates.separating_series`) or more tell candidates apart.
SEPARATES = 2.0
# Only a measurement this many times off what any parameter set gives (or of the other sign) is taken
# for a unit slip: a model that misses by less is a model question.
UNIT_FACTOR = 10.0


def _unit_suspects(reach: pd.DataFrame, study: Study) -> str:
    """The responses whose measurements lie an order of magnitude (`UNIT_FACTOR`) or a sign away from every
    simulated value (`reachability`'s sim_min..sim_max), in words with the response's unit; empty if none."""
    out = []
    for response, part in reach.groupby("response", sort=True):
        meas = part["meas_mean"].to_numpy(dtype=float)
        low, high = part["sim_min"].to_numpy(dtype=float), part["sim_max"].to_numpy(dtype=float)
        big = np.maximum(np.abs(low), np.abs(high))
        flipped = (meas * low < 0) & (meas * high < 0)
        off = flipped | (np.abs(meas) > UNIT_FACTOR * big) | (
            np.abs(meas) * UNIT_FACTOR < np.minimum(np.abs(low), np.abs(high)))
        if off.all():
            unit = study.spec.responses.get(response, "")
            ratio = float(np.median(np.abs(meas) / np.maximum(big, 1e-300)))
            how = ("has the other sign" if flipped.all()
                   else f"is about {ratio:.2g} times the largest simulated value")
            out.append(f"every measured {response} {how} (measured {meas.min():.3g} to {meas.max():.3g}, "
                       f"simulated {low.min():.3g} to {high.max():.3g}; the response is {unit or 'in SI units'})")
    return "; ".join(out)


def _unreachable_words(out: pd.DataFrame, study: Study, most: int = 4) -> str:
    """The unreachable measurements (`reachability` rows) in words, the first `most` of them."""
    words = []
    for _, r in out.head(most).iterrows():
        at = study.spec.condition_words({c: r[c] for c in study.varied_conditions if c in r})
        words.append(f"{r['response']}{' at ' + at if at else ''} (measured {r['meas_mean']:.3g}, reached "
                     f"{r['sim_min']:.3g} to {r['sim_max']:.3g})")
    return "; ".join(words) + (f"; and {len(out) - most} more (reachability.csv)" if len(out) > most else "")


def coverage_words() -> str:
    """What the parameters' intervals deliver, for summary.md and the page. Measured, not assumed: the
    label is the likelihood's level, the coverage what it gave on recorded data."""
    return (f"The intervals are {100 * PROFILE_LEVEL:.0f} % profile-likelihood intervals. They cover the truth as "
            f"often as labelled on synthetic data, but on the recorded negative controls they covered it in "
            f"{RECORDED_COVERAGE}: the surrogates' errors shared by every calibration of one design are in them "
            "only in part (docs/scenarios.md). Read them as a lower bound on the uncertainty.")


# The coverage of the 68 % intervals measured on the recorded negative controls (docs/scenarios.md,
# "Parameter intervals on recorded data": the truth of rolling friction inside in 64 of 120 calibrations).
RECORDED_COVERAGE = "64 of 120 calibrations (53 %)"


def interval_words(intervals: Mapping[str, tuple[float, float]] | None, path: str) -> str:
    """"68 %: 0.17 to 0.23", a parameter's profile-likelihood interval; empty without one."""
    if not intervals or path not in intervals:
        return ""
    low, high = intervals[path]
    return f"{100 * PROFILE_LEVEL:.0f} %: {low:.3g} to {high:.3g}"


def _asks_lines(found: Search, study: Study, name: str) -> list[str]:
    """What candidate `name` calibrates to, against its absence, one line per parameter; a value the
    study states is one the user can check on the samples."""
    rows = asks_of(found.asks, name)
    out = []
    bounds = found.intervals(name) if name in found.scored else {}
    ranges = found.surrogates[name].parameters if name in found.surrogates else {}
    for _, r in rows.iterrows():
        if r["measurable"] and bool(r.get("unchanged", False)):
            measured = (f", measured {r['measured_mean']:.4g} ± {r['measured_se']:.2g}"
                        if math.isfinite(r.get("measured_se", math.nan)) else "")
            out.append(f"{r['parameter']} = {r['calibrated']:.4g}, where {study.path.name} states {r['absent_at']:.4g}"
                       f"{measured}: {name} asks nothing of the samples that a measurement could settle here.")
        elif r["measurable"]:
            out.append(f"{sample_words(r, 0, study.path.name)}: {measure_it([r])} on the samples; if they "
                       f"have the study's value, {name} is not the missing effect{_pulled(r, ranges)}.")
        else:
            within = interval_words(bounds, r["parameter"])
            out.append(f"{r['parameter']} = {r['calibrated']:.4g} ({within + '; ' if within else ''}absent at "
                       f"{r['absent_at']:.4g}){_pulled(r, ranges)}.")
    return out


def _pulled(row: pd.Series, ranges: Mapping[str, tuple[float, float]]) -> str:
    """"; ... at the upper end of its range ..." when a candidate's parameter (a row of `asks.csv`) sits at
    an end of its range other than the absent value (cohesion at its largest, not at 0): the measurements
    pull the effect further than the range lets it go. Empty otherwise."""
    name = row["parameter"]
    span = {name: ranges[name]} if name in ranges else {}
    far = [e for e in at_range_ends({name: row["calibrated"]}, span)
           if not math.isclose(e["low"] if e["end"] == "lower" else e["high"], row["absent_at"])]
    return f"; {range_end_note({name: row['calibrated']}, span, 'this effect stands in for another')}" if far else ""


def _parameter_units(study: Study, paths: Sequence[str]) -> str:
    """"physics.cohesion_energy_density in J/m3, ...": the units of the parameters among `paths` that
    have one (the schema's fields), in words; empty when all are dimensionless."""
    fields = parameter_fields(study.spec)
    units = {p: fields[p].unit for p in dict.fromkeys(paths) if p in fields and fields[p].unit not in ("", "-")}
    return ", ".join(f"{p} in {u}" for p, u in units.items())


def _pct(value: float) -> str:
    return f"{100 * value:.0f}%" if math.isfinite(value) else "-"


def confirm(study: Study, effects: Sequence[Effect], values: dict[str, float], obs: pd.DataFrame, root: Path,
            engine: Engine, backend: Backend | None, stream: TextIO | None = None,
            measured: Mapping[str, tuple[float, float]] | None = None,
            lab: pd.DataFrame | None = None) -> dict[str, Any]:
    """Live engine runs of the model version at its calibrated parameters, every condition x the
    study's seeds, judged against the measurements by `confirmed_misfit` (`lab`: their replicates)."""
    sub = model_study(study, effects)
    ev = Evaluator(sub.with_points([values]), engine, root / "simulations", backend=backend, stream=stream)
    runs = ev.evaluate_runs([values])
    return {**confirmed_misfit(runs, obs, study.varied_conditions, values, measured, lab),
            "confirmed_runs": len(ev.run_ids)}


def confirmed_misfit(runs: pd.DataFrame, obs: pd.DataFrame, conditions: Sequence[str], values: Mapping[str, float],
                     measured: Mapping[str, tuple[float, float]] | None = None,
                     lab: pd.DataFrame | None = None) -> dict[str, float]:
    """chi2, its degrees of freedom and p-value of live runs (`runs`: one row per run, the varied
    conditions and the responses) against the measurements `obs`, judged as the misfit tests judge
    residuals: each measured condition and response's z with the measurement's noise and these runs'
    seed noise, mapped to the normal score of its Student t for the few replicates and seeds behind
    it (`misfit.chi_square`), the responses of one condition weighed together by their noise's
    correlation (`misfit.response_blocks`; the lab's as its replicates `lab` show, where given), plus the
    terms of the parameters measured apart (`Settings.measured`); `values` are the calibrated parameters."""
    rows = []
    for _, row in obs.iterrows():
        match = np.ones(len(runs), dtype=bool)
        for c in conditions:
            match &= same_level(runs[c].to_numpy(dtype=float), float(row[c]))
        sim = pd.to_numeric(runs.loc[match, row["response"]], errors="coerce").dropna()
        if sim.empty:
            continue
        mean, sd, se, n = sample_stats(sim)
        rows.append({**{c: float(row[c]) for c in conditions}, "response": row["response"], "sim_mean": mean,
                     "sim_sd": sd, "sim_se": se, "sim_n": n,
                     **{k: row.get(k, math.nan) for k in ("meas_mean", "meas_sd", "meas_se", "meas_n")},
                     "noise_lent": bool(row.get("noise_lent", False))})
    prior_chi2, known = measured_chi2(values, measured)
    if not rows:
        return {"confirmed_chi2": math.nan, "confirmed_dof": known - len(values), "confirmed_p": math.nan}
    table = pd.DataFrame(rows)
    table["z_score"] = z_scores(table["sim_mean"] - table["meas_mean"], table["sim_se"], table["meas_se"])
    # A row whose two noises are both unknown has no z: chi2 leaves it out, and so does its dof.
    dof = int(np.isfinite(table["z_score"]).sum()) + known - len(values)
    chi2 = misfit.chi_square(table, blocks=misfit.response_blocks(runs, table, conditions, lab)).statistic + prior_chi2
    p = float(stats.chi2.sf(chi2, dof)) if dof > 0 else math.nan
    return {"confirmed_chi2": chi2, "confirmed_dof": dof, "confirmed_p": p}


def confirmation_words(confirmed: Mapping[str, Any], alpha: float) -> str:
    """"chi2 4.3 on 6 dof, p = 0.63: within noise (90 runs)", or "... p = 0.004: a misfit the
    surrogate did not show (...)"."""
    p = confirmed.get("confirmed_p", math.nan)
    verdict = ("" if not math.isfinite(p) else
               f", p = {p:.2g}: " + ("within noise" if p >= alpha else "a misfit the surrogate did not show"))
    return (f"chi2 {confirmed['confirmed_chi2']:.3g} on {confirmed['confirmed_dof']} dof{verdict} "
            f"({confirmed['confirmed_runs']} runs)")


def _rung_file(base: Path, model: str) -> Path:
    return base / "diagnosis" / "rungs" / f"{model}-residuals.csv"


def run_diagnosis(study: Study, base: Path, engine: Engine | None, backend: Backend | None,
                  measurements: Path | None = None, run: bool = True, stream: TextIO | None = None,
                  recorded: Path | None = None, options: Sequence[str] = ()) -> tuple[Search, dict[str, Path]]:
    """Diagnose the study's current model version: run (or, with run False, read) the simulation
    designs, search the candidates, write the diagnosis folder and the current rung of the ladder.
    `recorded`: a simulations table recorded earlier (e.g. committed with a scenario) to use instead;
    `options`: the command-line options that the summary's suggested next command carries."""
    summary = measured(study, measurements)
    settings = settings_for(study, summary)
    current = current_effects(settings, study, base)
    # The measurements are checked against the study before any engine time is spent on its designs.
    obs = observations(summary, study, settings.responses)
    check_freedom(obs, settings, current)
    if recorded is not None:
        sims = recorded_for(recorded, settings, study, engine, base, stream)
    elif run:
        if engine is None:
            raise DemcalError("diagnose: running the simulation designs needs the engine")
        sims = simulate_all(settings, study, current, base, engine, backend, stream)
    else:
        sims = read_simulations(base, study, settings.responses)
    found = search(settings, study, obs, sims, current)
    paths = write_search(found, study, sims, base / "diagnosis", settings.min_delta_aicc,
                         detection(found, settings, study, factors=power.REPLICATES_FACTORS), options,
                         settings.alpha, lad.fingerprint(summary),
                         inherited_words(lad.read_ladder(base), found.current_label, lad.fingerprint(summary)))
    cur = found.current.calibration
    atomic_write(_rung_file(base, found.current_label), cur.residuals.to_csv(index=False))
    row = lad.rung_row(len(current), found.current_label, [e.name for e in current], cur,
                       found.current.held_out_rmse, _chain_runs(sims, found.current_label),
                       measurements=lad.fingerprint(summary))
    # A rung already on the ladder from these measurements keeps its row, and so the live runs that
    # confirmed it; other measurements calibrate it anew, and it is replaced.
    if not lad.same_measurements(lad.read_ladder(base), row):
        _draw_ladder(base, lad.write_rung(base, row), cur.residuals, study)
    return found, paths


def inherited_words(ladder: pd.DataFrame, model: str, measurements: str) -> str:
    """Where the model version's effects were added on other measurements (the fingerprints of its rungs
    below it in `ladder`), the note that says so; else ''."""
    if model == BASE or not len(ladder) or "measurements" not in ladder:
        return ""
    below = ladder[(ladder["model"] != model) & ladder["measurements"].notna()]
    other = below[below["measurements"].astype(str) != measurements]
    if not len(other):
        return ""
    return (f"{model} was added on other measurements (the ladder's rung(s) {', '.join(map(str, other['model']))} "
            "have another fingerprint): its effects were chosen on those, and these are judged with them in the "
            "model; to judge these from the base model, remove diagnosis/model.json from the runs folder")


def _draw_ladder(base: Path, ladder: pd.DataFrame, last: pd.DataFrame, study: Study) -> None:
    """ladder.png anew from the ladder and the last rung's residuals (`last`), beside the first rung's."""
    first = _rung_file(base, ladder.iloc[0]["model"])
    plots.plot_ladder(ladder, pd.read_csv(first) if first.exists() else None, last, study.varied_conditions,
                      base / "ladder.png")


def check_freedom(obs: pd.DataFrame, settings: Settings, effects: Sequence[Effect]) -> None:
    """Refuse a model that calibrates as many parameters as there are measured values (plus those
    measured apart): its chi2 would have no degree of freedom, and no test could tell a fit from a
    misfit."""
    values, k = freedom(len(obs), settings, effects)
    if values - k < 1:
        model = " + ".join(e.name for e in effects)
        raise DemcalError(f"diagnose: {values} measured value(s) and {k} calibrated parameter(s)"
                          f"{' (with ' + model + ')' if model else ''} leave no degree of freedom to test the fit: "
                          "measure more conditions or responses, or calibrate fewer [diagnosis] parameters")


def _chain_runs(sims: pd.DataFrame, model: str) -> int:
    """The runs of model version `model` and of the versions below it (its labels' prefixes)."""
    parts = model.split(".") if model != BASE else []
    labels = {BASE} | {".".join(parts[:i]) for i in range(1, len(parts) + 1)}
    return int(sims[sims["model"].isin(labels)]["run_id"].nunique())


BEST = "best"  # add-effect's name for the effect the last diagnosis named
TOP = "top"    # add-effect's name for the candidate the last diagnosis ranked first, winner or not


def _last_verdict(study: Study, base: Path, summary: pd.DataFrame, which: str) -> dict[str, Any]:
    """verdict.json of the last diagnosis, for add-effect's `which` (best or top) to act on: refused where
    it judged other measurements than `summary` (its fingerprint; a verdict written before it had one is
    taken as it is) or found them in the wrong units."""
    path = base / "diagnosis" / "verdict.json"
    if not path.exists():
        raise DemcalError(f"add-effect {which}: {path} not found; run `demcal diagnose {study.path} --runs-dir "
                          f"{base.parent}` first")
    verdict = read_json_object(path, "verdict")
    judged = verdict.get("measurements")
    if judged and judged != lad.fingerprint(summary):
        raise DemcalError(f"add-effect {which}: the last diagnosis ({path}) judged other measurements than "
                          f"{summary.attrs.get('source', 'these')}: diagnose these first (`demcal diagnose` with the "
                          "same --measurements), or name the effect to add")
    if verdict.get("check_units"):
        raise DemcalError(f"add-effect {which}: the last diagnosis found the measurements' units suspect "
                          f"({verdict['check_units']}): check the units first")
    return verdict


def _ranked_first(study: Study, base: Path, summary: pd.DataFrame) -> tuple[str, dict[str, Any]]:
    """The candidate the last diagnosis ranked first, and that diagnosis's verdict."""
    verdict = _last_verdict(study, base, summary, TOP)
    path = base / "diagnosis" / "candidates.csv"
    if not path.exists():
        raise DemcalError(f"add-effect top: {path} not found; run `demcal diagnose {study.path} --runs-dir "
                          f"{base.parent}` first")
    table = pd.read_csv(path)
    if table.empty:
        raise DemcalError(f"add-effect top: {path} ranks no candidate (none could be judged: summary.md says "
                          "why); name an effect")
    return str(table.iloc[0]["effect"]), verdict


def _named_winner(study: Study, base: Path, summary: pd.DataFrame) -> str:
    verdict = _last_verdict(study, base, summary, BEST)
    if verdict.get("status") != "effect" or not verdict.get("effect"):
        raise DemcalError(f"add-effect best: the last diagnosis named no effect ({verdict.get('status')}: "
                          f"{verdict.get('reason')}); name one, or `top` for the candidate it ranked first")
    return str(verdict["effect"])


def add_effect(study: Study, base: Path, name: str, engine: Engine | None, backend: Backend | None,
               measurements: Path | None = None, live: bool = True, stream: TextIO | None = None,
               recorded: Path | None = None) -> tuple[pd.DataFrame, str]:
    """Add an effect to the study's model: record the new version (model.json), recalibrate it on its
    surrogate (its design runs, reusing every run on disk), confirm it with live engine runs at the
    calibrated parameters, and put the rung into ladder.csv and ladder.png. Returns the ladder and a
    short text. `engine` may be None only on a `recorded` table without the live confirmation."""
    if engine is None and (live or recorded is None):
        raise DemcalError("add-effect: without the engine, give a recorded simulations table and no live "
                          "confirmation (--simulations FILE --no-confirm)")
    meas = load_study_measurements(study, measurements, every_series=True)
    summary = summarised(meas)
    settings = settings_for(study, summary)
    current = current_effects(settings, study, base)
    # Adding the first-ranked candidate beside a fit within noise is the user's call, said as such.
    unasked = ""
    if name == BEST:
        name = _named_winner(study, base, summary)
    elif name == TOP:
        name, verdict = _ranked_first(study, base, summary)
        if verdict.get("status") == "fits":
            unasked = (f"the last diagnosis found no misfit (fits within noise): {name}, ranked first, is added all "
                       "the same, and what it buys is within what chance gives")
    if name in {e.name for e in current}:
        raise DemcalError(f"add-effect: {name} is already in the model ({label(current)})")
    if name not in settings.candidates:
        known = library(study.experiment, study.extra.get("effects"), str(study.path))
        why = (f"an effect of the library, not among the candidates of {study.path}: add it to [diagnosis] "
               "candidates" if name in known else
               f"no effect of the library or the study{did_you_mean(name, known)}; add your own in [effects.NAME]")
        raise DemcalError(f"add-effect: {name!r} is {why} (its candidates: {', '.join(settings.candidates)})")
    new = [*current, settings.candidates[name]]
    obs = observations(summary, study, settings.responses)
    check_freedom(obs, settings, new)
    # A design that cannot run (a segment that cannot turn in the tube) is said as such, before any
    # search for its runs reports them missing.
    problem = candidate_problem(settings, study, current, settings.candidates[name])
    if problem:
        raise DemcalError(f"add-effect: {problem}")
    if recorded is not None:
        sims = recorded_for(recorded, settings, study, engine, base, stream)
    else:
        evaluate = evaluator_for(engine, base / "simulations", backend, stream)
        sims = pd.concat([simulate(settings, study, effects, evaluate) for effects in (current, new)],
                         ignore_index=True).drop_duplicates("run_id")
        if (base / "simulations.csv").exists():
            sims = pd.concat([read_simulations(base, study), sims], ignore_index=True).drop_duplicates("run_id")
        atomic_write(base / "simulations.csv", sims.to_csv(index=False))
    before = search(settings, study, obs, sims, current, only=[name])
    # The new rung on the measurements the old one was judged on: rungs compare like with like.
    after = search(settings, study, before.observations, sims, new, only=[])
    cal = after.current.calibration
    # The tests side by side, for the joint weighing of one heap's responses.
    confirmed = (confirm(study, new, cal.values, after.observations, base, engine, backend, stream, settings.measured,
                         replicate_table(meas))
                 if live else None)
    lad.write_model(base, [e.name for e in new])
    measurements = lad.fingerprint(summary)
    below = lad.rung_row(len(current), before.current_label, [e.name for e in current], before.current.calibration,
                         before.current.held_out_rmse, _chain_runs(sims, before.current_label),
                         measurements=measurements)
    if not lad.same_measurements(lad.read_ladder(base), below):
        lad.write_rung(base, below)
    atomic_write(_rung_file(base, before.current_label), before.current.calibration.residuals.to_csv(index=False))
    atomic_write(_rung_file(base, after.current_label), cal.residuals.to_csv(index=False))
    row = lad.rung_row(len(new), after.current_label, [e.name for e in new], cal, after.current.held_out_rmse,
                       _chain_runs(sims, after.current_label) + (confirmed or {}).get("confirmed_runs", 0), confirmed,
                       measurements)
    ladder = lad.write_rung(base, row)
    _draw_ladder(base, ladder, cal.residuals, study)
    varied = bool(measured_series(cal.residuals, study.varied_conditions))
    held_out = _held_out_words(after.current.held_out_rmse, varied) + (
        f"; was {before.current.held_out_rmse:.3g}" if math.isfinite(before.current.held_out_rmse) else "")
    text = (f"model {after.current_label}: " + ", ".join(f"{k} = {v:.4g}" for k, v in cal.values.items())
            + f"; chi2 {cal.chi2:.3g} on {cal.dof} dof (was {before.current.calibration.chi2:.3g} on "
            f"{before.current.calibration.dof}), {held_out}")
    if confirmed:
        text += f"; live engine runs at these values: {confirmation_words(confirmed, settings.alpha)}"
    if unasked:
        text += f"\nnote: {unasked}"
    effect = settings.candidates[name]
    off = effect.off_values(study)
    absent = absent_words(effect, off, cal.values, cal.chi2, before.current.calibration.chi2)
    if absent:
        text += f"\nnote: {absent}"
    # A parameter pinned at an end of its range, other than the added effect's at its absent value.
    ranges = after.surrogates[after.current_label].parameters
    pinned = {k: v for k, v in cal.values.items()
              if not (k in off and k in ranges and abs(v - off[k]) <= EDGE * (ranges[k][1] - ranges[k][0]))}
    ends = range_end_note(pinned, ranges, intervals=after.intervals() if at_range_ends(pinned, ranges) else None)
    if ends:
        text += (f"\nnote: {ends} (a range is set in [diagnosis] parameters, an effect's in "
                 f"[effects.{name}] parameters of {study.path.name})")
    return ladder, text


def absent_words(effect: Effect, off: Mapping[str, float], values: Mapping[str, float], chi2: float,
                 chi2_without: float) -> str:
    """A note where an added effect fits worse than the model without it (a larger chi2), saying so where
    it calibrates to where it is absent (within `fitting.EDGE` of its range): at its off value the model
    is the one below, so the worse fit is its surrogate's (fitted where its own runs measured less), not
    the physics'; '' otherwise."""
    if not chi2 > chi2_without:
        return ""
    at_off = [p for p, (low, high) in effect.parameters.items()
              if p in off and p in values and abs(values[p] - off[p]) <= EDGE * (high - low)]
    where = (f"calibrates to where it is absent ({', '.join(f'{p} = {values[p]:.4g}' for p in at_off)}) and "
             if at_off else "")
    # The likelihood weighs each residual's variance too, so an added effect can buy a likelier fit with
    # a larger chi2: its surfaces are its own runs' fits, noisier where they measured less.
    return (f"{effect.name} {where}fits worse than the model without it (chi2 {chi2:.3g} against "
            f"{chi2_without:.3g}): the difference is its surrogate's, which rests on its own runs where they "
            "measured less (see surrogates.csv), not the physics'; the effect adds nothing these measurements "
            "can see")
