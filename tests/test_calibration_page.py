"""The calibration page (`demcal calibration-report`): it renders, its numbers are the stage tables'
numbers, and a stage not yet run is named with its command. The stage comes from the stage engine on
an evaluator double whose angle follows a known polynomial (tests/test_stage.py)."""

from __future__ import annotations

import dataclasses
import html
import json
import re
from pathlib import Path

import pandas as pd
import pytest
from tests.test_stage import STAGE, run, write

from demcal.cli import main
from demcal.errors import DemcalError
from demcal.report.calibration_page import parameter_rows, read_stage, write_calibration_report
from demcal.report.data import fmt


def _stage(tmp_path: Path) -> Path:
    path = write(tmp_path, 30.0)
    run(path, tmp_path)
    return path


def test_the_page_shows_the_stage_tables_numbers_and_its_figures(tmp_path: Path) -> None:
    path = _stage(tmp_path)
    paths = write_calibration_report([path], tmp_path / "runs", tmp_path / "page")
    page = html.unescape(paths["html"].read_text())
    folder = tmp_path / "runs" / "st" / "stage"
    calibration = pd.read_csv(folder / "calibration.csv")
    for row in calibration.itertuples():
        assert row.name in page and fmt(float(row.value)) in page
    anova = pd.read_csv(folder / "surface_anova.csv")
    assert fmt(float(anova["F"].dropna().iloc[0])) in page
    steep = pd.read_csv(folder / "steepest_path.csv")
    assert all(fmt(float(v)) in page for v in steep["repose_angle_deg"])
    # the effects chart, the steepest path and three contour plots (three factors went on), inlined
    assert len(re.findall(r'<img src="data:image/png;base64,', page)) == 5
    assert "Lenth" in page and "Coefficient of restitution" in page
    noise = json.loads((folder / "summary.json").read_text())["screen"]["seed_noise"]
    assert f"the seed-to-seed sd of repose_angle_deg is {fmt(noise['sd'])} ({noise['dof']} dof)" in page
    assert "two standard errors of the effect from the seed replicates" in page  # the effects chart's bars
    text = re.sub(r'src="data:[^"]*"', "", page)
    assert not re.search(r"\bnan\b", text, re.IGNORECASE)
    assert (tmp_path / "page" / "report.md").read_text().startswith("# Calibration")


def test_the_final_table_is_every_stage_calibration_in_the_papers_form(tmp_path: Path) -> None:
    path = _stage(tmp_path)
    view = read_stage(path, tmp_path / "runs")
    table = parameter_rows([view])
    calibration = pd.read_csv(view.folder / "calibration.csv")
    assert list(table["path"]) == list(calibration["name"])
    assert table["value"].tolist() == pytest.approx(calibration["value"].tolist())
    assert set(table["between"]) == {"stalk-stalk", "stalk-steel"}
    assert table["parameter"].str.match(r"Coefficient of (restitution|static|rolling)").all()
    assert (table["final"] == "yes").all()
    # A parameter two stages set: the earlier row says which later stage sets it again.
    again = dataclasses.replace(view, folder=view.folder.with_name("again"))
    twice = parameter_rows([view, again])
    assert set(twice["final"].iloc[:len(table)]) == {f"no: {again.title} sets it again"}
    assert (twice["final"].iloc[len(table):] == "yes").all()


def test_a_stage_not_run_is_named_with_its_command_and_none_run_is_an_error(tmp_path: Path) -> None:
    first = _stage(tmp_path)
    later = tmp_path / "later.toml"
    later.write_text(STAGE.replace('seeds = [1, 2]', 'seeds = [1, 2]\nname = "later"'))
    paths = write_calibration_report([first, later], tmp_path / "runs", tmp_path / "page")
    page = paths["html"].read_text()
    assert "Not run yet: <code>" in page and f"demcal stage {later}" in page
    with pytest.raises(DemcalError, match=r"no stage has finished: .*later/summary.json: not run yet"):
        write_calibration_report([later], tmp_path / "runs", tmp_path / "page2")
    # A summary.json that is no stage's (an older demcal's, or emptied) is said to be that, not absent.
    summary = read_stage(later, tmp_path / "runs").folder / "summary.json"
    summary.parent.mkdir(parents=True, exist_ok=True)
    summary.write_text("{}\n")
    with pytest.raises(DemcalError, match=r"later/summary.json: summary written by an older demcal"):
        write_calibration_report([later], tmp_path / "runs", tmp_path / "page2")


def test_the_command_writes_the_page_beside_the_runs(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = _stage(tmp_path)
    assert main(["calibration-report", str(path), "--runs-dir", str(tmp_path / "runs")]) == 0
    assert (tmp_path / "runs" / "calibration" / "report.html").is_file()
    assert main(["calibration-report", str(tmp_path / "none.toml")]) == 2
    assert "stage file" in capsys.readouterr().err
