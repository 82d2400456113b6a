"""The diagnosis loop on the shipped heap-size recordings (no engine): what each candidate asks for, and
the base rung that `diagnose` writes and the "was" that `add-effect` prints being one chi2, however
many candidates are scored."""

from __future__ import annotations

import html
import json
from pathlib import Path

import pandas as pd
import pytest
from tests.test_report_html import Tables

from demcal.diagnosis.loop import add_effect, run_diagnosis
from demcal.errors import DemcalError
from demcal.experiments import load_study
from demcal.report.data import fmt
from demcal.report.diagnosis_page import CANDIDATE_SCORES, write_page

REC = Path(__file__).resolve().parents[1] / "studies" / "scenarios" / "recorded"


def test_the_base_rung_has_one_chi2_in_diagnose_and_add_effect(tmp_path: Path) -> None:
    study = load_study(Path(__file__).resolve().parents[1] / "studies" / "scenarios" / "heap-size.toml")
    meas, sims = REC / "cohesion-heap-size-measurements.csv", REC / "heap-size-simulations.csv"
    base = tmp_path / "heap-size"
    found, _ = run_diagnosis(study, base, None, None, measurements=meas, run=False, recorded=sims)
    chi2 = found.current.calibration.chi2
    asks = found.asks.set_index("effect")
    assert asks.loc["segment_thickness", "measurable"] and asks.loc["segment_thickness", "absent_at"] == 0.00215
    assert not asks.loc["cohesion", "measurable"] and asks.loc["cohesion", "absent_at"] == 0.0
    thickness = found.scored["segment_thickness"].calibration.values["conditions.sphere_radius"]
    assert asks.loc["segment_thickness", "calibrated"] == thickness
    top = str(found.candidates.iloc[0]["effect"])
    summary = (base / "diagnosis" / "summary.md").read_text()
    assert f"## What {top} asks for" in summary
    # Each calibrated value with its 68 % interval, in misfit.json and the summary.
    rf = "contacts.stalk-stalk.rolling_friction"
    low, high = json.loads((base / "diagnosis" / "misfit.json").read_text())["intervals"][rf]
    value = found.current.calibration.values[rf]
    assert low < value < high
    assert f"{rf} = {value:.4g} (68 %: {low:.3g} to {high:.3g})" in summary
    # With the coverage measured on recorded data, which is below the label (docs/scenarios.md).
    assert "on the recorded negative controls they covered it in 64 of 120 calibrations (53 %)" in summary
    # What the fit rules out: every candidate judged is sized on both sides of its absent value that its
    # range reaches, and the lower bound of the power never exceeds its estimate.
    detect = pd.read_csv(base / "diagnosis" / "power.csv")
    assert set(detect["effect"]) == set(found.scored)
    assert (detect["power_at_least"] <= detect["power"] + 1e-12).all()
    assert "## What these measurements could detect" in summary and "- cohesion: " in summary
    _check_page(study, base)
    ladder, text = add_effect(study, base, "cohesion", None, None, measurements=meas, live=False, recorded=sims)
    assert list(ladder["model"]) == ["base", "cohesion"]
    # Both rungs on the same measurements: the new one has one parameter more, so one dof less.
    assert list(ladder["dof"]) == [found.current.calibration.dof, found.current.calibration.dof - 1]
    assert ladder["chi2"].iloc[0] == pytest.approx(chi2, rel=1e-9)
    assert f"(was {chi2:.3g} on {found.current.calibration.dof})" in text
    assert pd.read_csv(base / "ladder.csv")["chi2"].iloc[0] == pytest.approx(chi2, rel=1e-6)
    # Diagnosed again with cohesion in the model: the recorded table holds no design that crosses it with
    # another effect, so those are not judged, and said so; the rung is judged on the measurements the
    # base was (the 40-segment angle that a few cohesive heaps hold stays out), so it keeps its row.
    # Its live confirmation survives, though fewer runs on disk (only the models of the ladder) move the
    # pooled seed noise and so its chi2 a little.
    rungs = pd.read_csv(base / "ladder.csv")
    rungs.loc[1, "confirmed_chi2"] = 9.0
    rungs.to_csv(base / "ladder.csv", index=False)
    fewer = tmp_path / "fewer.csv"
    table = pd.read_csv(sims, dtype={"run_id": str})
    table[table["model"].isin(["base", "cohesion"])].to_csv(fewer, index=False)
    again, _ = run_diagnosis(study, base, None, None, measurements=meas, run=False, recorded=fewer)
    assert pd.read_csv(base / "ladder.csv")["confirmed_chi2"].iloc[1] == 9.0
    assert again.candidates.empty and set(again.skipped) == {"plate_friction", "segment_thickness", "length_spread"}
    assert "- not judged: plate_friction (no runs of model cohesion.plate_friction" in (
        base / "diagnosis" / "summary.md").read_text()
    assert list(pd.read_csv(base / "diagnosis" / "candidates.csv").columns)[:2] == ["rank", "effect"]
    rungs = pd.read_csv(base / "ladder.csv")
    assert list(rungs["dof"]) == list(ladder["dof"]) and rungs["chi2"].iloc[1] == pytest.approx(ladder["chi2"].iloc[1])
    page = html.unescape(write_page(study, base, meas).read_text())
    assert "<li><strong>plate_friction</strong>: no runs of model cohesion.plate_friction" in page
    # No candidate left to judge: said in words, not as tables of headers without rows.
    assert "No candidate is left to judge: every candidate of\nthe study is in the model or could not be judged" in page
    assert "No candidate is left to add." in page and 'id="asks"' not in page
    # Nor can an effect be added on top whose design was never run: its parameter would never vary.
    with pytest.raises(DemcalError, match="none of its own design runs are in the simulations"):
        add_effect(study, base, "plate_friction", None, None, measurements=meas, live=False, recorded=sims)


def _check_page(study, base: Path) -> None:
    """The diagnosis page holds the files' numbers: the candidates' scores cell by cell as candidates.csv has
    them, why each falls short and what the measurements could detect in the words of verdict.json."""
    page = html.unescape(write_page(study, base, None).read_text())
    tables = Tables()
    tables.feed(page)
    candidates = pd.read_csv(base / "diagnosis" / "candidates.csv")
    expected = [[fmt(v) for v in row] for row in candidates[CANDIDATE_SCORES].itertuples(index=False)]
    assert expected in [t["rows"] for t in tables.tables]
    verdict = json.loads((base / "diagnosis" / "verdict.json").read_text())
    words = verdict["detectable_words"]
    assert len(words) == len(candidates) and all(f"<li>{line}</li>" in page for line in words)
    for _, row in candidates[candidates["short_of"].notna()].iterrows():
        assert f"<li><strong>{row['effect']}</strong>: {row['short_of']}</li>" in page


def test_a_parameter_at_its_range_end_is_said_so_on_a_mixture_series(tmp_path: Path) -> None:
    # The shipped mixture-fraction measurements with longer seeds (docs/scenarios.md, "A mixture series")
    # pull the stalk-seed friction to the top of its range [0.5, 1]: the summary and the page say so.
    study = load_study(Path(__file__).resolve().parents[1] / "studies" / "scenarios" / "mixture-series.toml")
    meas, sims = REC / "seed-shape-fraction-measurements.csv", REC / "mixture-series-simulations.csv"
    base = tmp_path / "mixture-series"
    found, _ = run_diagnosis(study, base, None, None, measurements=meas, run=False, recorded=sims)
    path = "contacts.stalk-seed.static_friction"
    assert found.current.calibration.values[path] == pytest.approx(1.0, abs=0.005)
    note = json.loads((base / "diagnosis" / "verdict.json").read_text())["noise_note"]
    assert f"{path} calibrates to the upper end of its range (1 in [0.5, 1])" in note
    assert note in (base / "diagnosis" / "summary.md").read_text()
    assert note in html.unescape(write_page(study, base, None).read_text())


def test_diagnosing_other_measurements_rewrites_the_rung(tmp_path: Path) -> None:
    study = load_study(Path(__file__).resolve().parents[1] / "studies" / "scenarios" / "heap-size.toml")
    sims, base = REC / "heap-size-simulations.csv", tmp_path / "heap-size"
    first, _ = run_diagnosis(study, base, None, None, measurements=REC / "cohesion-heap-size-measurements.csv",
                             run=False, recorded=sims)
    second, _ = run_diagnosis(study, base, None, None, measurements=REC / "negative-control-measurements.csv",
                              run=False, recorded=sims)
    assert first.current.calibration.chi2 != pytest.approx(second.current.calibration.chi2, rel=1e-3)
    ladder = pd.read_csv(base / "ladder.csv")
    assert list(ladder["model"]) == ["base"]
    assert ladder["chi2"].iloc[0] == pytest.approx(second.current.calibration.chi2, rel=1e-6)


def test_a_model_on_a_switch_is_diagnosed_without_base_runs_on_disk() -> None:
    # rolling_model reuses none of the base runs, and a diagnosis of a model built on it runs (and keeps on
    # disk) only its own and its candidates' designs: the measurements are then judged without the base's
    # surfaces, not refused for their lack. Its runs here are the base's relabelled, as a switch that moved
    # nothing would give, so it must calibrate as the base does.
    from demcal.diagnosis.effect_library import library
    from demcal.diagnosis.loop import measured, settings_for
    from demcal.diagnosis.search import observations, search

    study = load_study(Path(__file__).resolve().parents[1] / "studies" / "scenarios" / "heap-size.toml")
    summary = measured(study, REC / "cohesion-heap-size-measurements.csv")
    settings = settings_for(study, summary)
    obs = observations(summary, study, settings.responses)
    sims = pd.read_csv(REC / "heap-size-simulations.csv", dtype={"run_id": str, "model": str})
    base = sims[sims["model"] == "base"]
    own = base.assign(model="rolling_model", run_id="rm-" + base["run_id"])
    found = search(settings, study, obs, own, [library("repose")["rolling_model"]], only=[])
    plain = search(settings, study, obs, base, [], only=[])
    assert found.current_label == "rolling_model"
    assert found.current.calibration.chi2 == pytest.approx(plain.current.calibration.chi2, rel=1e-9)
