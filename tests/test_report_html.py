"""The study report: its tables are the CSV tables' numbers, the comparison is recomputed when the
report is written, and the HTML page stands alone (no external assets)."""

from __future__ import annotations

import math
import re
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from tests.conftest import small_study_text

from demcal.cli import main
from demcal.diagnosis.compare import comparison_table, load_measurements
from demcal.errors import DemcalError
from demcal.execution.runner import read_results
from demcal.experiments import EXPERIMENTS, load_study
from demcal.report.data import MISSING, MISSING_NOTE, fmt, gather
from demcal.report.study_page import write_report

MEASURED = "experiment,replicate,response,value\nrepose,1,repose_angle_deg,39.08\nrepose,2,repose_angle_deg,38.2\n" \
           "repose,3,repose_angle_deg,40.1\n"


class Tables(HTMLParser):
    """Every <table> of a page: its class, header cells and body rows (cell text, footnote marks off)."""

    def __init__(self):
        super().__init__()
        self.tables: list[dict] = []
        self.cell: list[str] | None = None
        self.row: list[str] | None = None
        self.in_sup = False
        self.external: list[str] = []

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        for key in ("src", "href"):
            if key in a and not (a[key].startswith("data:image/png;base64,") or a[key].startswith("#")):
                self.external.append(a[key])
        if tag in ("link", "script"):
            self.external.append(tag)
        if tag == "table":
            self.tables.append({"class": a.get("class", ""), "headers": [], "rows": []})
        elif tag == "tr":
            self.row = []
        elif tag in ("td", "th"):
            self.cell = []
        elif tag == "sup":
            self.in_sup = True

    def handle_endtag(self, tag):
        if tag == "sup":
            self.in_sup = False
        elif tag in ("td", "th") and self.cell is not None:
            self.row.append(("th:" if tag == "th" else "") + "".join(self.cell).strip())
            self.cell = None
        elif tag == "tr" and self.row is not None:
            table = self.tables[-1]
            if self.row and all(c.startswith("th:") for c in self.row) and not table["headers"]:
                table["headers"] = [c[3:] for c in self.row]
            else:
                table["rows"].append([c.removeprefix("th:") for c in self.row])
            self.row = None

    def handle_data(self, data):
        if self.cell is not None and not self.in_sup:
            self.cell.append(data)


def parse(html: str) -> Tables:
    p = Tables()
    p.feed(html)
    return p


def frame(table: dict) -> pd.DataFrame:
    return pd.DataFrame(table["rows"], columns=table["headers"])


def number(cell: str) -> float:
    return math.nan if cell == MISSING else float(cell)


def close(cell: str, value: float) -> bool:
    """A cell printed with 4 significant digits shows `value` (or both are missing)."""
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return cell == MISSING
    return number(cell) == pytest.approx(float(value), rel=6e-4, abs=1e-12)


def check_page(html: str, results: pd.DataFrame, comparison: pd.DataFrame | None, physical: list[str]):
    """The page's tables against results.csv and the recomputed comparison."""
    page = parse(html)
    assert page.external == []
    by_class: dict[str, list[dict]] = {}
    for t in page.tables:
        by_class.setdefault(t["class"], []).append(t)
    done = results[results["status"] == "done"]
    # Responses over seeds: mean, sd, standard error, n of each physical response.
    for summary, seeds in zip(by_class["summary"], by_class["seeds"], strict=True):
        seed_rows = frame(seeds)
        ids = list(seed_rows["run_id"])
        group = done[done["run_id"].isin(ids)]
        assert len(group) == len(ids)
        for _, row in frame(summary).iterrows():
            name = row["response"].split(" (")[0]
            assert name in physical
            v = group[name].astype(float)
            assert close(row["mean over seeds"], v.mean())
            sd = v.std(ddof=1) if len(v) > 1 else math.nan
            assert close(row["sd over seeds"], sd)
            assert close(row["standard error of the mean"], sd / math.sqrt(len(v)) if len(v) > 1 else math.nan)
            assert int(row["seeds"]) == len(v)
        for _, row in seed_rows.iterrows():
            csv = results[results["run_id"] == row["run_id"]].iloc[0]
            assert int(row["seed"]) == csv["seed"]
            for col in seed_rows.columns[2:]:
                assert close(row[col], csv[col.split(" (")[0]]), col
    # Run quality: every run, its bookkeeping responses and wall time.
    quality = frame(by_class["quality"][0])
    assert sorted(quality["run_id"]) == sorted(results["run_id"])
    for _, row in quality.iterrows():
        csv = results[results["run_id"] == row["run_id"]].iloc[0]
        assert row["status"] == csv["status"]
        for col in quality.columns:
            name = col.split(" (")[0]
            if name in ("run_id", "status", "reason"):
                continue
            assert close(row[col], csv[name]), col
    assert not any(h.split(" (")[0] in physical for h in quality.columns)
    # The comparison, recomputed.
    if comparison is None:
        assert "comparison" not in by_class
        return page
    shown = frame(by_class["comparison"][0])
    assert len(shown) == len(comparison)
    # A study of one design point shows no column of its index 0.
    assert ("design point" in shown.columns) == (comparison["point_index"].nunique() > 1)
    for (_, row), (_, expect) in zip(shown.iterrows(), comparison.iterrows(), strict=True):
        assert row["response"].split(" (")[0] == expect["response"]
        for col, name in [("simulated mean", "sim_mean"), ("simulated standard error (seeds)", "sim_se"),
                          ("seeds", "sim_n"), ("measured mean", "meas_mean"), ("measured standard error", "meas_se"),
                          ("replicates", "meas_n"), ("difference", "difference"), ("z-score", "z_score")]:
            assert close(row[col], expect[name]), col
    return page


# --- without the engine: a synthetic results table ---------------------------------------------------

def synthetic(tmp_path: Path, write_study, measured: bool = True) -> tuple[Path, Path]:
    """A study with two lift speeds x three seeds and a results.csv of made-up responses: one run
    failed, one condition with a single finished seed (no sd)."""
    (tmp_path / "meas.csv").write_text(MEASURED)
    text = small_study_text(name="syn", seeds="[1, 2, 3]").replace("lift_speed = 0.1", "lift_speed = [0.1, 0.2]")
    if measured:
        text = text.replace('seeds = [1, 2, 3]', 'seeds = [1, 2, 3]\nmeasurements = "meas.csv"')
    study = write_study(text)
    loaded = load_study(study)
    rng = np.random.default_rng(4)
    rows = []
    for i, case in enumerate(loaded.cases()):
        row = {"run_id": f"a{i:015x}", "status": "done", "point_index": 0, "replicate": case.replicate,
               "seed": case.seed, **case.conditions}
        for name in EXPERIMENTS["repose"].responses:
            row[name] = float(rng.uniform(0.1, 1.0))
        row["repose_angle_deg"] = float(rng.uniform(20, 30))
        row["timestep_rayleigh_fraction"] = 0.2 + 3.4e-17 * i
        row["wall_time_s"] = 100.0 + i
        row["reason"] = ""
        row["job_id"] = ""
        rows.append(row)
    table = pd.DataFrame(rows)
    failed = table.index[(table["lift_speed"] == 0.2)][1:]
    table.loc[failed, "status"] = "failed"
    table.loc[failed, "reason"] = "only 10 of 100 segments were poured within max_fill_time"
    table.loc[failed, list(EXPERIMENTS["repose"].responses)] = np.nan
    base = tmp_path / "runs" / "syn"
    base.mkdir(parents=True)
    table.to_csv(base / "results.csv", index=False)
    # A stale comparison that the report must not read.
    (base / "comparison.csv").write_text("response,sim_mean\nrepose_angle_deg,99.0\n")
    return study, base


def test_data_titles_by_condition_and_splits_physical_from_bookkeeping(tmp_path, write_study):
    study, base = synthetic(tmp_path, write_study)
    data = gather(load_study(study), base)
    assert [g.title for g in data.groups] == ["lift_speed = 0.1 m/s", "lift_speed = 0.2 m/s"]
    assert data.physical == ["repose_angle_deg", "heap_height_m", "base_radius_m"]
    assert "timestep_rayleigh_fraction" in data.quality and "fit_r2" in data.quality
    assert "repose_angle_sd_deg" not in data.quality + data.physical  # the spread goes with the seeds
    summary = data.summary()
    results = read_results(base)
    for g in data.groups:
        mine = results[(results["lift_speed"] == g.key["lift_speed"]) & (results["status"] == "done")]
        for r in data.physical:
            row = summary[(summary["condition"] == g.title) & (summary["response"] == r)].iloc[0]
            assert row["mean"] == pytest.approx(mine[r].mean())
            assert row["seeds"] == len(mine)
            if len(mine) > 1:
                assert row["se_of_mean"] == pytest.approx(mine[r].std(ddof=1) / np.sqrt(len(mine)))
            else:
                assert math.isnan(row["sd_over_seeds"]) and math.isnan(row["se_of_mean"])
    # The single-seed condition prints its missing sd as a dash, with the footnote.
    one = data.summary_table(data.groups[1])
    assert MISSING in one.rows[0] and MISSING_NOTE in one.notes and "nan" not in str(one.rows)
    seeds = data.seeds_table(data.groups[0])
    assert any("spread over sectors" in h for h in seeds.headers)
    assert data.groups[0].target["repose_angle_deg"] == pytest.approx((39.08 + 38.2 + 40.1) / 3)
    # No run folders: the parameters are the study's, the condition series as a range.
    params = {(r.section, r.name): (r.value, r.unit) for r in data.parameters.itertuples()}
    assert params[("repose", "lift_speed")] == ("0.1 to 0.2 (varies by run)", "m/s")
    assert params[("materials.stalk", "density")] == ("1642", "kg/m3")


def test_comparison_is_recomputed_not_read(tmp_path, write_study):
    study, base = synthetic(tmp_path, write_study)
    loaded = load_study(study)
    data = gather(loaded, base)
    meas = load_measurements(loaded.measurements, "repose", list(EXPERIMENTS["repose"].conditions),
                             list(EXPERIMENTS["repose"].responses))
    expect = comparison_table(read_results(base), meas, warn=lambda m: None)
    pd.testing.assert_frame_equal(data.comparison, expect)
    assert data.comparison["sim_mean"].iloc[0] != 99.0


def test_measurements_given_on_the_command_line_are_compared_afresh(tmp_path, write_study):
    """`demcal report --measurements X` on a study that names none: the comparison is recomputed from
    results.csv and X; a stale comparison.csv (sim_mean 99) is never read."""
    study, base = synthetic(tmp_path, write_study, measured=False)
    meas = load_measurements(tmp_path / "meas.csv", "repose", list(EXPERIMENTS["repose"].conditions),
                             list(EXPERIMENTS["repose"].responses))
    fresh = comparison_table(read_results(base), meas, warn=lambda m: None)
    fresh.assign(sim_mean=99.0, sim_n=1, difference=1.0, z_score=1.0).to_csv(base / "comparison.csv", index=False)
    data = gather(load_study(study), base, tmp_path / "meas.csv")
    pd.testing.assert_frame_equal(data.comparison, fresh, check_dtype=False)
    assert gather(load_study(study), base).comparison is None
    html = write_report(load_study(study), base, tmp_path / "meas.csv")["html"].read_text()
    check_page(html, read_results(base), fresh, data.physical)


def test_cost_is_the_sum_of_wall_times(tmp_path, write_study):
    study, base = synthetic(tmp_path, write_study)
    data = gather(load_study(study), base)
    results = read_results(base)
    assert data.cost["cpu_hours"] == pytest.approx(results["wall_time_s"].sum() / 3600.0)
    assert data.cost["done"] == 4 and data.cost["failed"] == 2 and data.cost["planned"] == 6


def test_cost_counts_each_runs_mpi_ranks_and_an_unreadable_record_is_named(tmp_path, write_study, monkeypatch):
    """CPU hours are wall time x the MPI ranks of the run's engine.txt; a record that cannot be read is
    an error naming it, not a run counted as one rank."""
    import demcal.report.data

    study, base = synthetic(tmp_path, write_study)
    # The made-up run ids are no study's plan: every row is taken as listed.
    monkeypatch.setattr(demcal.report.data, "current_results",
                        lambda study, base, responses=(), warn=None: read_results(base, responses))
    results = read_results(base)
    first = base / results["run_id"].iloc[0]
    first.mkdir()
    (first / "engine.txt").write_text('{"version": "v", "mpi": 4}')
    data = gather(load_study(study), base)
    wall = results["wall_time_s"]
    assert data.cost["cpu_hours"] == pytest.approx((wall.sum() + 3 * wall.iloc[0]) / 3600.0)
    (first / "engine.txt").write_text('{"version": "v", "mpi"')
    with pytest.raises(DemcalError, match=r"engine\.txt: run record is not valid JSON"):
        gather(load_study(study), base)


def test_page_renders_from_synthetic_results(tmp_path, write_study):
    """No run folders: the page still renders (figures listed as not drawn) and its numbers are the
    CSV's; the Markdown has the same numbers."""
    study, base = synthetic(tmp_path, write_study)
    loaded = load_study(study)
    paths = write_report(loaded, base)
    html = paths["html"].read_text()
    data = gather(loaded, base)
    check_page(html, read_results(base), data.comparison, data.physical)
    assert "point_index" not in html and "nan" not in re.sub(r"<[^>]+>", " ", html).split()
    assert "Not drawn" in html and "only 10 of 100 segments" in html
    # Without run folders the parameters are the study's, and the page says so (it had said params.json).
    assert "as the study file gives them" in html and "as the runs recorded them" not in html
    md = paths["markdown"].read_text()
    assert "## lift_speed = 0.1 m/s" in md and "## Run quality" in md and "Simulation vs measurement" in md
    mean = read_results(base).query("status == 'done' and lift_speed == 0.1")["repose_angle_deg"].mean()
    assert fmt(mean) in md and fmt(mean) in html


def test_missing_values_print_as_a_dash():
    assert fmt(float("nan")) == MISSING and fmt(None) == MISSING and fmt("nan") == MISSING
    assert fmt(1440.0) == "1440" and fmt(0.123456) == "0.1235" and fmt(3) == "3"


# --- on the engine ----------------------------------------------------------------------------------

@pytest.mark.engine
def test_page_of_a_real_study_shows_the_csv_numbers(engine, write_study, tmp_path, capsys):
    (tmp_path / "meas.csv").write_text(MEASURED)
    text = small_study_text(name="tiny", seeds="[1, 2]", segments=90)
    study = write_study(text.replace('seeds = [1, 2]', 'seeds = [1, 2]\nmeasurements = "meas.csv"'))
    runs = tmp_path / "runs"
    assert main(["run", str(study), "--runs-dir", str(runs), "--workers", "1"]) == 0
    base = runs / "tiny"
    (base / "comparison.csv").write_text("response,sim_mean\nrepose_angle_deg,99.0\n")  # stale
    assert main(["report", str(study), "--runs-dir", str(runs)]) == 0
    assert "report.html" in capsys.readouterr().out
    html = (base / "report" / "report.html").read_text()
    results = pd.read_csv(base / "results.csv")
    loaded = load_study(study)
    meas = load_measurements(loaded.measurements, "repose", list(EXPERIMENTS["repose"].conditions),
                             list(EXPERIMENTS["repose"].responses))
    comparison = comparison_table(results, meas, warn=lambda m: None)
    page = check_page(html, results, comparison, ["repose_angle_deg", "heap_height_m", "base_radius_m"])
    assert "<h2 id=\"c-study\">the study&#39;s values</h2>" in html and "point_index" not in html
    # Every seed's profile and one heap's views, inlined.
    assert html.count("data:image/png;base64,") == 3  # profiles, views, measured vs simulated
    assert "Not drawn" not in html
    cost = {r[0]: r[1] for t in page.tables if t["class"] == "cost" for r in t["rows"]}
    assert close(cost["CPU hours (wall time x MPI ranks)"], results["wall_time_s"].sum() / 3600.0)
    params = {(r[0], r[1]): r[2] for t in page.tables if t["class"] == "parameters" for r in t["rows"]}
    assert params[("contacts.stalk-stalk", "static_friction")] == "0.797"
    assert params[("physics", "rolling_friction_model")] == "epsd2"
    assert params[("repose", "segments")] == "90"


def test_a_page_of_measurements_in_the_summary_form(tmp_path, write_study):
    # The form papers report (mean, sd, n) has no single replicates: the figure had asked for them.
    study, base = synthetic(tmp_path, write_study, measured=False)
    summary = tmp_path / "summary.csv"
    summary.write_text("experiment,lift_speed,response,mean,sd,n\nrepose,0.1,repose_angle_deg,39.08,1.2,10\n")
    data = gather(load_study(study), base, summary)
    assert data.comparison["meas_n"].tolist() == [10]
    html = write_report(load_study(study), base, summary)["html"].read_text()
    check_page(html, read_results(base), data.comparison, data.physical)


def test_a_damaged_verdict_is_named_not_a_traceback(tmp_path, write_study):
    from demcal.report.diagnosis_page import write_page

    study = load_study(write_study())
    (tmp_path / "diagnosis").mkdir()
    (tmp_path / "diagnosis" / "verdict.json").write_text('{"status": "fits"')  # cut short by a full disk
    with pytest.raises(DemcalError, match=r"verdict\.json: verdict is not valid JSON"):
        write_page(study, tmp_path, None)


def test_a_target_is_not_shown_as_a_measured_mean_and_a_measured_response_is_physical(tmp_path, write_study):
    """A [targets] value sat in the column headed "measured mean" beside the measured responses, and a
    measured response outside the experiment's default list (heap_spread_m) went to the run-quality
    table, with no mean over seeds beside its measurement."""
    study, base = synthetic(tmp_path, write_study)
    (tmp_path / "meas.csv").write_text(MEASURED + "repose,1,heap_spread_m,0.031\nrepose,2,heap_spread_m,0.029\n"
                                       "repose,1,repose_angle_sd_deg,9\nrepose,2,repose_angle_sd_deg,8\n")
    study.write_text(study.read_text() + "\n[targets]\nheap_height_m = 0.05\n")
    data = gather(load_study(study), base)
    assert "heap_spread_m" in data.physical and "heap_spread_m" not in data.quality
    # A measured spread stays with the seeds' table, once.
    assert "repose_angle_sd_deg" not in data.physical
    assert list(data.seeds(data.groups[0]).columns).count("repose_angle_sd_deg") == 1
    group = next(g for g in data.groups if g.measured)
    table = data.summary_table(group)
    cols = {h: i for i, h in enumerate(table.headers)}
    assert {"measured mean", "measured standard error", "target [targets]"} <= set(cols)
    rows = {row[0].split(" (")[0]: row for row in table.rows}
    height = next(v for k, v in rows.items() if k.startswith("heap height") or "heap_height" in k)
    angle = next(v for k, v in rows.items() if "angle" in k)
    assert height[cols["measured mean"]] == MISSING and height[cols["target [targets]"]] == "0.05"
    assert angle[cols["measured mean"]] == fmt(np.mean([39.08, 38.2, 40.1]))
    assert angle[cols["target [targets]"]] == MISSING


def test_the_comparison_figure_labels_the_simulated_points_when_the_first_condition_has_none(
        tmp_path, write_study, monkeypatch):
    # The "simulated" legend entry had been given to the first condition's point only: where that
    # condition had no finished run, the figure's red points went unlabelled.
    import demcal.report.figures as figures

    study, base = synthetic(tmp_path, write_study)
    (tmp_path / "meas.csv").write_text("experiment,lift_speed,replicate,response,value\n"
                                       "repose,0.1,1,repose_angle_deg,39\nrepose,0.1,2,repose_angle_deg,38\n"
                                       "repose,0.2,1,repose_angle_deg,30\nrepose,0.2,2,repose_angle_deg,31\n")
    table = pd.read_csv(base / "results.csv", dtype={"run_id": str, "job_id": str})
    table.loc[table["lift_speed"] == 0.1, "status"] = "failed"
    table.to_csv(base / "results.csv", index=False)
    drawn = []
    monkeypatch.setattr(figures, "write_figure", lambda fig, path, **kw: drawn.append(fig))
    data = gather(load_study(study), base)
    assert figures.comparison_figure(data, tmp_path / "out") is not None
    labels = drawn[0].axes[0].get_legend_handles_labels()[1]
    assert labels == ["measured: mean ± SE over replicates", "simulated: mean ± SE over seeds"]


def test_headers_carry_the_units_of_standard_errors_and_of_parameter_paths():
    # slope_force_N_se and conditions.bond_normal_stiffness had been headed without a unit.
    from demcal.report.data import header

    assert header("slope_force_N_se") == "slope_force_N_se (N)"
    assert header("repose_angle_deg_se") == "repose_angle_deg_se (deg)"
    assert header("conditions.bond_normal_stiffness", {"conditions.bond_normal_stiffness": "N/m3"}) == \
        "conditions.bond_normal_stiffness (N/m3)"
    assert header("contacts.stalk-stalk.restitution", {"contacts.stalk-stalk.restitution": "-"}) == \
        "contacts.stalk-stalk.restitution"


def test_a_condition_without_a_finished_run_says_so(tmp_path, write_study):
    # Its section had had no figure and no word on why.
    study, base = synthetic(tmp_path, write_study)
    table = pd.read_csv(base / "results.csv", dtype={"run_id": str, "job_id": str})
    table.loc[table["lift_speed"] == 0.1, "status"] = "failed"
    table.to_csv(base / "results.csv", index=False)
    html = write_report(load_study(study), base)["html"].read_text()
    assert "Not drawn: no run of this condition has finished (3 failed)" in html
