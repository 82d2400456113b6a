"""Which physical effect is missing: score candidate model versions against the current one, rank
them and say what the measurements allow (docs/diagnosis.md, "Candidates and the verdict").

Each candidate is the current model with one more effect, calibrated on the same measurements. It is
scored by
- AICc (-2 log L + 2k + 2k(k+1)/(n-k-1), L the Student-t likelihood of the residuals) against the
  current model's: the misfit it removes, paid for by its extra parameters;
- held-out error: every whole level of every measured condition variable left out in turn, the
  model calibrated on the rest predicts it; the mean squared held-out z against the current model's,
  with the standard error of that difference;
- the share of the current model's excess misfit (chi2 - dof) it explains.

The current model misfits when the global chi2 rejects it, or when the best candidate's likelihood-
ratio test does, Bonferroni over every test (`misfit.test_levels`: each at alpha / (1 + m) for m
candidates). That test compares the candidate
with its effect switched off and on, on its own surfaces, and draws its null distribution
(`fitting.likelihood_ratio_test`): noisy surfaces make chi2 tables reject a correct model too often.
A winner is named only when it clears both thresholds (delta AICc <= -min_delta_aicc, held-out error
lower by more than one standard error) and is clear of the runner-up (delta AICc of 2 or more between
them); with the winner the model must then fit within noise, or the verdict is an
unexplained discrepancy. Two candidates not told apart are a tie, unless neither fits once added:
that too is an unexplained discrepancy. Pure.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd

from demcal.diagnosis import misfit
from demcal.diagnosis.fitting import Calibration, Priors, calibrate, held_out, likelihood_ratio_test
from demcal.diagnosis.surrogate import Surrogate

# Two models whose AICc differ by less than this are not told apart (Burnham & Anderson's rule of thumb).
TIE_AICC = 2.0


@dataclass(frozen=True)
class Scored:
    """One model version calibrated and scored on the measurements."""

    name: str                    # the effect it adds ("" for the current model)
    calibration: Calibration
    held_out: pd.DataFrame       # variable, level, response, observation, z (`fitting.held_out`)
    one_sided: bool = False      # its one parameter is absent at an end of its range (`Effect.absent_at_bound`)
    # The likelihood-ratio test of the effect switched off against on, both on this model's surrogate
    # (`fitting.likelihood_ratio_test`; the current model's own surrogate is fitted apart, on fewer
    # runs, so against it the drop would carry the two fits' difference as well as the effect): the
    # drop of -2 log likelihood and its p-value (nan: no parameter to switch off, not nested). It is
    # taken without the measurements of the effect's own parameters: a measured parameter makes a
    # candidate less able to explain the data, not the data fit better, so whether the current model
    # misfits is tested along the effect's free direction.
    lr_drop: float = math.nan
    lr_p: float = math.nan

    @property
    def held_out_mse(self) -> float:
        z = self.held_out["z"].to_numpy(dtype=float)
        return float(np.mean(z**2)) if len(z) else math.nan

    @property
    def held_out_rmse(self) -> float:
        return math.sqrt(self.held_out_mse) if math.isfinite(self.held_out_mse) else math.nan


def score(name: str, surrogate: Surrogate, obs: pd.DataFrame, variables: Sequence[str],
          one_sided: bool = False, priors: Priors | None = None, added: Sequence[str] = (),
          off: Mapping[str, float] | None = None) -> Scored:
    """Calibrate a model version on `obs` (with the measured parameters `priors`) and predict each
    held-out level; `added`: the parameters the effect adds to the current model, `off`: their values
    where the effect is absent (SI)."""
    priors = dict(priors or {})
    free_priors = {p: v for p, v in priors.items() if p not in added}
    off = {p: v for p, v in (off or {}).items() if p in added and p in surrogate.parameters}
    drop, p_value = likelihood_ratio_test(surrogate, obs, off, free_priors) if off else (math.nan, math.nan)
    return Scored(name, calibrate(surrogate, obs, priors), held_out(surrogate, obs, variables, priors), one_sided,
                  drop, p_value)


def held_out_gain(current: Scored, other: Scored) -> tuple[float, float]:
    """Mean over held-out observations of z_current^2 - z_other^2 (positive: `other` predicts better)
    and its standard error. Rows are paired by the observation they predict, and an observation held
    out under several varied variables counts once, with the mean of its differences: its folds share
    the measurement, so they are no independent samples. (Paired by variable, level and response
    alone, with two varied variables the observations of one level were crossed, and the error came
    out too small.)"""
    keys = ["variable", "level", "response", "observation"]
    both = current.held_out.merge(other.held_out, on=keys, suffixes=("_a", "_b"))
    d = (both["z_a"] ** 2 - both["z_b"] ** 2).groupby(both["observation"]).mean().to_numpy(dtype=float)
    if len(d) < 2:
        return math.nan, math.nan
    return float(d.mean()), float(d.std(ddof=1) / math.sqrt(len(d)))


def _short_of(delta: float, gain: float, gain_se: float, min_delta_aicc: float) -> str:
    """Which of the two thresholds a candidate misses, in words ("" when it clears both)."""
    missed = []
    if not (math.isfinite(delta) and delta <= -min_delta_aicc):
        missed.append(f"delta AICc {delta:.3g} above -{min_delta_aicc:g}" if math.isfinite(delta)
                      else "no AICc (too few measured values for the model's parameters)")
    if not (math.isfinite(gain) and gain > gain_se):
        missed.append(f"held-out gain {gain:.2g} (mean z^2) not above its standard error {gain_se:.2g}"
                      if math.isfinite(gain) else "no held-out error")
    return "; ".join(missed)


def _short_words(short: Any) -> str:
    return f"; short of them: {short}" if isinstance(short, str) and short else ""


# The columns of `candidate_table` before the calibrated values (`value:<path>`) and after `rank`.
CANDIDATE_COLUMNS = ["effect", "chi2", "dof", "k", "p_value", "aicc", "delta_aicc", "lr_p", "held_out_rmse_z",
                     "held_out_gain", "held_out_gain_se", "excess_explained", "clears", "short_of"]


def candidate_table(current: Scored, scored: Sequence[Scored], min_delta_aicc: float) -> pd.DataFrame:
    """One row per candidate, best first: chi2, dof, p, AICc and its change, held-out RMSE (z units)
    and its gain with standard error, share of the excess misfit explained, whether it clears the
    thresholds, and its calibrated parameters."""
    base = current.calibration
    excess = base.chi2 - base.dof
    rows = []
    for s in scored:
        cal = s.calibration
        gain, gain_se = held_out_gain(current, s)
        delta = cal.aicc - base.aicc if math.isfinite(cal.aicc) and math.isfinite(base.aicc) else math.nan
        share = (base.chi2 - cal.chi2) / excess if excess > 0 else math.nan
        short = _short_of(delta, gain, gain_se, min_delta_aicc)
        clears = not short
        rows.append({"effect": s.name, "chi2": cal.chi2, "dof": cal.dof, "k": cal.k, "p_value": cal.p_value,
                     "aicc": cal.aicc, "delta_aicc": delta, "lr_p": s.lr_p,
                     "held_out_rmse_z": s.held_out_rmse, "held_out_gain": gain,
                     "held_out_gain_se": gain_se,
                     # Capped at all of it (below chi2 = dof the rest is noise), not at none: a candidate
                     # whose chi2 rises (its surfaces are fitted apart) shows a negative share.
                     "excess_explained": min(share, 1.0) if math.isfinite(share) else math.nan,
                     "clears": clears, "short_of": short, **{f"value:{k}": v for k, v in cal.values.items()}})
    table = pd.DataFrame(rows)
    if table.empty:
        # No candidate judged: the table keeps its columns, so that candidates.csv still reads as one.
        return pd.DataFrame(columns=["rank", *CANDIDATE_COLUMNS])
    order = table.assign(_a=table["aicc"].replace(math.inf, np.nan)).sort_values(
        ["clears", "_a", "chi2"], ascending=[False, True, True], na_position="last", kind="stable")
    table = order.drop(columns="_a").reset_index(drop=True)
    table.insert(0, "rank", range(1, len(table) + 1))
    return table


def tested(table: pd.DataFrame) -> list[str]:
    """The candidates of a ranking (`rank_table`) whose likelihood-ratio test the verdict makes: those
    with a p-value and an AICc (a candidate none could score, too few values beside its parameters,
    makes no test)."""
    if "lr_p" not in table:
        return []
    ok = np.isfinite(table["lr_p"].to_numpy(dtype=float))
    if "aicc" in table:
        ok &= np.isfinite(table["aicc"].to_numpy(dtype=float))
    return [str(e) for e in table["effect"][ok]]


def focused_p(table: pd.DataFrame) -> tuple[float, int]:
    """The smallest likelihood-ratio p-value over the `tested` candidates, Bonferroni-corrected for
    their number, and that number: whether any candidate improves the fit beyond chance (nan, 0 when
    none is tested)."""
    names = tested(table)
    if not names:
        return math.nan, 0
    p = table.set_index("effect").loc[names, "lr_p"].to_numpy(dtype=float)
    return float(min(1.0, p.min() * len(p))), len(p)


def trends(cal: Calibration, variables: Sequence[str], alpha: float) -> list[dict[str, Any]]:
    """The residual trends of the calibrated model tested against each measured condition variable
    (`misfit.trends_per_response`: response, variable, slope in the response's unit per the
    condition's, se, p_value, p_holm, significant; or the reason one could not be tested)."""
    return misfit.trends_per_response(cal.residuals.assign(sim_sd=math.nan, sim_n=1), variables, alpha)


def significant(tested: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """The significant ones of `tested` trends (`trends`), as the verdict names them."""
    return [{k: t[k] for k in ("response", "variable", "slope", "p_holm")} for t in tested if t.get("significant")]


def separating_series(a: tuple[str, Surrogate, Calibration], b: tuple[str, Surrogate, Calibration],
                      obs: pd.DataFrame, conditions: Sequence[str]) -> dict[str, Any] | None:
    """Where two calibrated candidates differ most among the simulated conditions not measured: the
    condition, the response, both predictions and their separation in noise units (the measured
    standard error of that response, typical of the measurements, and both predictions' errors)."""
    measured = {tuple(float(r[c]) for c in conditions) for _, r in obs.iterrows()}
    best = None
    for key in a[1].condition_keys():
        if key in measured or key not in b[1].condition_keys():
            continue
        for response in obs["response"].unique():
            if not (a[1].has(key, response) and b[1].has(key, response)):
                continue
            fa, ea = a[1].predict(list(a[2].values.values()), key, response)
            fb, eb = b[1].predict(list(b[2].values.values()), key, response)
            typical = float(np.nanmedian(obs.loc[obs["response"] == response, "meas_se"]))
            sep = abs(fa - fb) / math.sqrt(ea**2 + eb**2 + typical**2)
            if best is None or sep > best["separation"]:
                best = {"conditions": dict(zip(conditions, key, strict=True)), "response": response,
                        "predictions": {a[0]: fa, b[0]: fb}, "separation": sep}
    return best


@dataclass(frozen=True)
class Verdict:
    status: str                  # fits | effect | unexplained | tie
    effect: str | None           # the winner (effect), or the best of a tie
    runner_up: str | None
    suggested_series: list[str]  # condition variables worth measuring as a series
    reason: str                  # one plain sentence
    details: dict[str, Any]


def verdict(current: Scored, table: pd.DataFrame, variables: Sequence[str], alpha: float,
            suggest: Sequence[str], separation: dict[str, Any] | None, best_fit: Calibration | None,
            asks: pd.DataFrame | None = None) -> Verdict:
    """The verdict from the current model's fit and the candidate table (module text). `suggest`: the
    condition variables worth measuring as a series; `separation`: where the two best candidates
    differ most (`separating_series`); `best_fit`: the top candidate's calibration; `asks`: what each
    candidate calibrates to (`search.asks_for`), whose `measurable` rows keep a winner that is only a
    different sample (a thinner segment) from being named as the missing effect."""
    cal = current.calibration
    details: dict[str, Any] = {"chi2": cal.chi2, "dof": cal.dof, "p_value": cal.p_value,
                               "trends_tested": trends(cal, variables, alpha), "separation": separation}
    details["trends"] = significant(details["trends_tested"])
    varied = measured_series(cal.residuals, variables)
    suggest = list(suggest)
    top = table.iloc[0] if len(table) else None
    second = rival(table)
    runner = str(second["effect"]) if second is not None else None
    # Two tests share alpha (Bonferroni): the global chi2, which sees any misfit but with little power
    # against one missing effect, and the focused test of the candidates, which sees an effect that
    # the base parameters absorbed in part.
    focused, tested = focused_p(table)
    details["focused_p"] = focused
    at_global, at_focused = misfit.test_levels(alpha, tested)
    details["levels"] = {"global": at_global, "focused": at_focused}
    global_fits = math.isfinite(cal.p_value) and cal.p_value >= at_global
    fits = global_fits and not (math.isfinite(focused) and focused < at_focused)
    details["fits"] = fits
    # Which of the two tests saw the misfit, in words, so that a verdict beside a chi2 within noise says why.
    details["misfit_by"] = "" if fits else (
        f"chi2 {cal.chi2:.3g} on {cal.dof} dof, p = {cal.p_value:.2g} < {at_global:.3g}" if not global_fits else
        f"the candidates' focused test, one improving the fit beyond chance: likelihood ratio p = {focused:.2g} "
        f"(corrected for {tested} candidates) < {at_focused:.3g}, where chi2 {cal.chi2:.3g} on {cal.dof} dof alone "
        f"is within noise (p = {cal.p_value:.2g})")
    if not varied and top is not None:
        # One level of every condition: any candidate fits as well as the base model does, so whether an
        # effect is missing cannot be told from a parameter still to tune.
        state = (f"fits within noise (chi2 {cal.chi2:.3g} on {cal.dof} dof)" if fits else
                 f"misfit (chi2 {cal.chi2:.3g} on {cal.dof} dof)")
        return Verdict("tie", str(top["effect"]), runner, suggest,
                       f"{state} at one level of every condition, where the candidates fit as well: cannot tell "
                       f"{top['effect']} from {runner or 'the base model'}: {_where(separation, suggest)}"
                       f"{_samples_settle(asks, [str(top['effect']), runner])}", details)
    if fits:
        also = (f"; no candidate improves it beyond chance (likelihood ratio p = {focused:.2g}, corrected for "
                f"{tested} candidates)"
                if math.isfinite(focused) else "")
        return Verdict("fits", None, None, suggest if not varied else [],
                       f"fits within noise: chi2 {cal.chi2:.3g} on {cal.dof} dof (p = {cal.p_value:.2g}, judged at "
                       f"{at_global:.3g}){also}",
                       details)
    if top is None:
        return Verdict("unexplained", None, None, suggest,
                       f"misfit by {details['misfit_by']}, and no candidate effect could be judged", details)
    words = "; ".join(w for w in (trend_words(details["trends"]), f"misfit by {details['misfit_by']}") if w)
    # Clear of the runner-up whether or not that one clears the thresholds itself: a candidate within 2
    # in AICc explains the data as well, and naming either would be a coin toss.
    clear_of_runner = second is None or not math.isfinite(second["aicc"]) or second["aicc"] - top["aicc"] >= TIE_AICC
    if bool(top["clears"]) and clear_of_runner:
        if best_fit is not None and math.isfinite(best_fit.p_value) and best_fit.p_value >= alpha:
            sample = _measurable(asks, str(top["effect"]))
            if sample:
                # It fits only with samples other than the study states: a measurement settles that,
                # the data cannot; were the samples as stated, what is missing lies outside the library.
                details["explained_if"] = sample
                values = "; ".join(sample_words(r) for r in sample)
                # Were the samples as stated, another candidate that clears the thresholds is next in line;
                # only where none does is the missing effect outside the library.
                others = table[(table["effect"] != top["effect"]) & table["clears"].astype(bool)]
                # A boolean array, not a list: an empty list would select no columns instead of no rows.
                others = others[np.array([not _measurable(asks, str(e)) for e in others["effect"]], dtype=bool)]
                # Next in line only if it fits within noise itself: one that still misfits explains nothing.
                fitting = others[others["p_value"].astype(float) >= alpha]
                if len(fitting):
                    then = (f"the best of the other candidates is {fitting.iloc[0]['effect']} (delta AICc "
                            f"{fitting.iloc[0]['delta_aicc']:.3g}, clearing the thresholds and fitting within noise)")
                elif len(others):
                    o = others.iloc[0]
                    then = (f"no other candidate fits within noise (the best, {o['effect']}, leaves chi2 "
                            f"{float(o['chi2']):.3g} on {int(o['dof'])} dof): the missing effect is not in the library")
                else:
                    then = "the missing effect is not in the library"
                return Verdict("unexplained", None, str(top["effect"]), suggest,
                               f"unexplained discrepancy unless the samples differ from the study: "
                               f"{top['effect']} removes it (delta AICc {top['delta_aicc']:.3g}, chi2 "
                               f"{best_fit.chi2:.3g} on {best_fit.dof} dof with it) only with {values}; "
                               f"{measure_it(sample)} on the samples: if they are as the study states, {then}",
                               details)
            # A look-alike can lead by a few in AICc by chance (docs/scenarios.md): say where the
            # runner-up would part from the winner, so that one more series can confirm the naming.
            confirm = (f"; to confirm it against the runner-up, {runner} ({second['aicc'] - top['aicc']:.3g} "
                       f"behind in AICc): {_where(separation, suggest)}" if runner and (separation or suggest) else "")
            # Which test rejected the current model goes first: beside a chi2 within noise, the focused one.
            return Verdict("effect", str(top["effect"]), runner, suggest if confirm else [],
                           f"misfit by {details['misfit_by']}; "
                           f"the missing effect is {top['effect']}: delta AICc {top['delta_aicc']:.3g}, held-out "
                           f"error {top['held_out_rmse_z']:.3g} (z units), chi2 {best_fit.chi2:.3g} on "
                           f"{best_fit.dof} dof with it{confirm}", details)
        # With chi2 below its dof (the focused test saw the misfit) there is no excess to share out.
        share = top["excess_explained"]
        lowers = float(top["chi2"]) < cal.chi2
        explains = (f"explains {100 * share:.0f}% of the excess misfit" if math.isfinite(share) and share > 0
                    else f"{'lowers' if lowers else 'does not lower'} chi2 "
                         f"(from {cal.chi2:.3g} to {float(top['chi2']):.3g})")
        return Verdict("unexplained", None, str(top["effect"]), suggest,
                       f"unexplained discrepancy{': ' + words if words else ''}; the best candidate, "
                       f"{top['effect']}, {explains} {'but' if lowers else 'and'} leaves a misfit", details)
    top_k = int(top["k"]) if not math.isfinite(top["aicc"]) else 0
    if top_k and cal.n - top_k - 1 <= 0:
        # AICc's small-sample term needs n > k + 1: with fewer measured values no candidate can be scored,
        # whatever the series, so the advice is more values (levels or responses), not a new series alone.
        more = f"more levels of {', '.join(varied)}" if varied else "more conditions"
        also = f", or a series in {', '.join(suggest)}" if suggest else ""
        return Verdict("tie", str(top["effect"]), runner, suggest,
                       f"too few measured values to judge a candidate: {cal.n} measured condition(s) x response(s), "
                       f"and the model with {top['effect']} calibrates {top_k} parameter(s) (AICc needs at least "
                       f"{top_k + 2} values): measure {more} or more responses per test{also}", details)
    if bool(top["clears"]) and _misfits(top, alpha) and (second is None or _misfits(second, alpha)):
        # Not clear of the runner-up, and neither of the two fits once added: telling them apart would
        # name an effect that leaves the misfit, so what is missing lies beyond both.
        leaves = " and ".join(f"{r['effect']} (chi2 {float(r['chi2']):.3g} on {int(r['dof'])} dof, p = "
                              f"{float(r['p_value']):.2g})" for r in (top, second) if r is not None)
        return Verdict("unexplained", None, str(top["effect"]), suggest,
                       f"unexplained discrepancy{': ' + words if words else ''}; the best candidates leave a misfit "
                       f"once added: {leaves}", details)
    if bool(top["clears"]) or not varied or not math.isfinite(top["aicc"]):
        first, other = str(top["effect"]), runner
        fits_alone = ""
        if second is not None and _misfits(top, alpha) and _fits(second, alpha):
            # Only the runner-up fits once added: the tie's effect (and its next command) is that one.
            first, other = runner, first
            fits_alone = (f"; only {first} fits within noise once added (chi2 {float(second['chi2']):.3g} on "
                          f"{int(second['dof'])} dof; {other}: {float(top['chi2']):.3g})")
        return Verdict("tie", first, other, suggest,
                       f"cannot tell {first} from {other or 'the base model'} with these conditions: "
                       f"{_where(separation, suggest)}{fits_alone}{_samples_settle(asks, [first, other])}", details)
    if top.get("short_of") == "no held-out error":
        # It clears AICc, and no level can be left out (two levels of a series, say: each left out leaves
        # too few values to calibrate on): the measurements cannot judge it, which is not the same as its failing.
        also = f", or a series in {', '.join(s for s in suggest if s not in varied)}" if set(suggest) - set(varied) \
            else ""
        return Verdict("tie", str(top["effect"]), runner, suggest,
                       f"{words}; {top['effect']} lowers AICc by {-float(top['delta_aicc']):.3g}, but no held-out "
                       f"error can be had: each level of {', '.join(varied)} left out leaves too few measured values "
                       f"to calibrate on; measure more levels of it{also} to judge it", details)
    return Verdict("unexplained", None, str(top["effect"]), suggest,
                   f"unexplained discrepancy{': ' + words if words else ''}; no candidate effect clears the "
                   f"thresholds (best: {top['effect']}, delta AICc {top['delta_aicc']:.3g}"
                   f"{_short_words(top.get('short_of'))})", details)


def rival(table: pd.DataFrame) -> pd.Series | None:
    """The runner-up of the table's first candidate: of the others, the one nearest in AICc (the lowest),
    whether or not it clears the thresholds, so that a candidate which explains the data as well is
    never hidden behind those that clear them; the second row where no other has a finite AICc."""
    if len(table) < 2:
        return None
    rest = table.iloc[1:]
    aicc = rest["aicc"].to_numpy(dtype=float)
    return rest.iloc[int(np.nanargmin(np.where(np.isfinite(aicc), aicc, np.nan)))] if np.isfinite(aicc).any() \
        else rest.iloc[0]


def measured_series(frame: pd.DataFrame, variables: Sequence[str]) -> list[str]:
    """The condition variables among `variables` that `frame` (measurements or residuals) holds at two
    levels or more: those a level can be left out of, and a trend seen along."""
    return [v for v in variables if v in frame and frame[v].nunique() >= 2]


def _misfits(row: pd.Series, alpha: float) -> bool:
    """Whether a candidate's row leaves a misfit once added (its chi2's p below `alpha`)."""
    return float(row.get("p_value", math.nan)) < alpha


def _fits(row: pd.Series, alpha: float) -> bool:
    """Whether a candidate's row fits within noise once added (its chi2's p at least `alpha`); neither
    this nor `_misfits` where the row has no p-value."""
    return float(row.get("p_value", math.nan)) >= alpha


def asks_of(asks: pd.DataFrame | None, effect: str | None) -> pd.DataFrame:
    """The rows of `asks` (`search.asks_for`) of one candidate; none for no table or no name."""
    if asks is None or not effect or not len(asks):
        return pd.DataFrame(columns=asks.columns if asks is not None else [])
    return asks[asks["effect"] == effect]


def _measurable(asks: pd.DataFrame | None, effect: str) -> list[dict[str, Any]]:
    """The rows of `asks` of `effect` whose parameter is a measurable property of the samples, calibrated
    away from its stated value: one at it (`unchanged`) asks nothing a measurement could settle."""
    rows = asks_of(asks, effect)
    if not len(rows):
        return []
    moved = ~rows["unchanged"].astype(bool) if "unchanged" in rows else True
    return rows[rows["measurable"].astype(bool) & moved].to_dict("records")


def sample_words(row: Mapping[str, Any], digits: int = 1, study: str = "the study") -> str:
    """What a measurable candidate asks of the samples (a row of `search.asks_for`): "sphere_radius =
    0.00211 where the study states 0.00215 (-1.7%)", and where the study gives its measurement, how far
    the calibrated value lies from it in its standard errors."""
    words = (f"{row['parameter']} = {row['calibrated']:.4g} where {study} states {row['absent_at']:.4g}"
             f"{percent_change(row['change'], digits)}")
    se = float(row.get("measured_se", math.nan))
    if math.isfinite(se):
        z = (row["calibrated"] - row["measured_mean"]) / se
        words += f", {abs(z):.1f} standard errors from its measurement {row['measured_mean']:.4g} +- {se:.2g}"
    return words


def measure_it(rows: Sequence[Mapping[str, Any]]) -> str:
    """What to ask of the samples for `rows` of `search.asks_for`: "measure it", or "measure it more
    precisely" where the study already gives every one's measurement."""
    measured = all(math.isfinite(float(r.get("measured_se", math.nan))) for r in rows)
    return "measure it more precisely" if measured else "measure it"


def percent_change(change: float, digits: int = 1) -> str:
    """A relative change as " (+3.2%)", or "" where it has no ratio (a change from 0)."""
    return f" ({100 * change:+.{digits}f}%)" if math.isfinite(change) else ""


def trend_words(found: Sequence[Mapping[str, Any]]) -> str:
    """The significant residual trends (`trends`, as the verdict's details hold them) in words."""
    return "; ".join(f"the {t['response']} residual {'grows' if t['slope'] > 0 else 'falls'} with {t['variable']}"
                     for t in found)


def _samples_settle(asks: pd.DataFrame | None, tied: Sequence[str | None]) -> str:
    """Where one of two tied candidates changes the samples (a thinner segment), a measurement of them
    tells the two apart without a new series: the clause that says so, or ""."""
    for name in (t for t in tied if t):
        # A value within the study's own measurement error of it: measuring the samples as the study
        # did cannot tell the two apart.
        sample = [r for r in _measurable(asks, name)
                  if not abs(r["calibrated"] - r.get("measured_mean", math.nan)) <= r.get("measured_se", math.nan)]
        if sample:
            values = "; ".join(sample_words(r) for r in sample)
            other = next((t for t in tied if t and t != name), None)
            # The other one at the samples' stated values is the base model under another name.
            left = (f"the base model ({other} at the study's values)" if _at_stated(asks, other) else other)
            then = f"; if they are as stated, that leaves {left}" if other and not _measurable(asks, other) \
                else ""
            return f"; or measure the samples: {name} needs {values}{then}"
    return ""


def _at_stated(asks: pd.DataFrame | None, effect: str | None) -> bool:
    """Whether `effect` is measurable and calibrates every parameter to the samples' stated values."""
    rows = asks_of(asks, effect)
    return bool(len(rows)) and "unchanged" in rows and bool((rows["measurable"].astype(bool)
                                                             & rows["unchanged"].astype(bool)).all())


def _where(separation: dict[str, Any] | None, suggest: Sequence[str]) -> str:
    if separation:
        cond = separation["at"]
        preds = ", ".join(f"{k} predicts {v:.4g}" for k, v in separation["predictions"].items())
        # The condition is one the simulations hold (`separating_series`): measuring there needs no new run.
        return (f"add a series in {', '.join(suggest)} (at {cond}, which the simulations hold already, the "
                f"{separation['response']}: {preds}, {separation['separation']:.2g} noise units apart)")
    return f"add a series in one of {', '.join(suggest)}" if suggest else "add measurements at other conditions"
