"""Design points of a study: in-memory points, repeated points with seeds of their own, and study
parameter paths (with '-') as DOE factor names from `doe design` to `doe analyze`."""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd
import pytest
from tests.conftest import SHORT_BENDING, small_study_text

from demcal import doe
from demcal.cli import main
from demcal.engine.binary import Engine
from demcal.errors import DemcalError
from demcal.execution import runner
from demcal.experiments import load_study

REST = "contacts.stalk-stalk.restitution"
FRIC = "contacts.stalk-stalk.static_friction"


def _engine() -> Engine:
    """A stand-in for the engine: plan() only needs its version and MPI setting to name the runs."""
    return Engine(binary="liggghts", version="test")


def test_hyphenated_parameter_paths_are_factor_names() -> None:
    f = doe.Factor(REST, 0.4, 0.6)
    assert doe.parse_factors(f"{REST}=0.4:0.6")[0] == f
    design = doe.full_factorial([f, doe.Factor(FRIC, 0.6, 0.8)], center=2)
    design["y"] = 1 + 2 * design[f"{REST}_coded"] - design[f"{FRIC}_coded"] + 0.5 * (
        design[f"{REST}_coded"] * design[f"{FRIC}_coded"])
    fit = doe.fit(design, [f, doe.Factor(FRIC, 0.6, 0.8)], "y", model=f"{REST},{FRIC},{REST}:{FRIC}")
    assert fit.coefficients().set_index("term").loc[REST, "coded"] == pytest.approx(2)
    with pytest.raises(DemcalError, match="not valid"):
        doe.Factor("-x")


def test_with_points_validates_and_sets_the_design(write_study) -> None:
    study = load_study(write_study())
    sub = study.with_points([{REST: 0.4}, {REST: 0.6}])
    assert [c.contacts["stalk-stalk"]["restitution"] for c in sub.cases()] == [0.4, 0.6]
    assert study.design_points() == [{}]  # the original is untouched
    with pytest.raises(DemcalError, match="not a parameter of experiment repose"):
        study.with_points([{"contacts.stalk-stalk.wobble": 1.0}])
    with pytest.raises(DemcalError, match="restitution: must be <= 1"):
        study.with_points([{REST: 1.5}])
    with pytest.raises(DemcalError, match="same factors"):
        study.with_points([{REST: 0.4}, {FRIC: 0.7}])
    with pytest.raises(DemcalError, match="not a condition"):
        study.with_points([{REST: 0.4}], conditions={"wobble": 1})


def test_repeated_points_get_seeds_of_their_own(write_study) -> None:
    study = load_study(write_study(seeds="[1, 2]"))
    cases = study.with_points([{REST: 0.5}, {REST: 0.4}, {REST: 0.5}, {REST: 0.5}]).cases()
    assert [c.seed for c in cases] == [1, 2, 1, 2, 3, 4, 5, 6]
    jobs = runner.plan(study.with_points([{REST: 0.5}] * 3), _engine(), Path("runs"))
    assert len({j.run.id for j in jobs}) == 6  # the random deck: six distinct runs


def test_a_deck_without_randomness_shares_one_run_between_repetitions(tmp_path: Path) -> None:
    path = tmp_path / "bend.toml"
    path.write_text(SHORT_BENDING + "\n")
    study = load_study(path)
    kn = "conditions.bond_normal_stiffness"
    jobs = runner.plan(study.with_points([{kn: 5e8}, {kn: 5e8}]), _engine(), tmp_path)
    assert len(jobs) == 2 and len(runner.unique(jobs)) == 1
    # Two seeds of one point are still two identical runs: an error, as before.
    path.write_text(SHORT_BENDING.replace('experiment = "bending"', 'experiment = "bending"\nseeds = [1, 2]'))
    with pytest.raises(DemcalError, match="identical inputs"):
        runner.plan(load_study(path), _engine(), tmp_path)


def test_doe_design_to_study_to_results_to_doe_analyze(tmp_path: Path, capsys) -> None:
    """The round trip on factor paths with '-': `doe design` writes the table a study runs; the run
    folders are rendered (dry run), each is given a status.json as a finished run would write it (a
    known response surface: the engine is not run here), and `doe analyze` reads results.csv."""
    design = tmp_path / "design.csv"
    assert main(["doe", "design", "ccd", "--factors", f"{REST}=0.4:0.6,{FRIC}=0.6:0.8", "--center", "3",
                 "--alpha", "face", "--out", str(design)]) == 0
    study_file = tmp_path / "study.toml"
    study_file.write_text(small_study_text(name="trip") + f'\n[factors]\n"{REST}" = [0.4, 0.6]\n'
                          f'"{FRIC}" = [0.6, 0.8]\n[design]\nkind = "table"\nfile = "design.csv"\n')
    runs = tmp_path / "runs"
    assert main(["run", str(study_file), "--dry-run", "--runs-dir", str(runs)]) == 0
    table = pd.read_csv(runs / "trip" / "results.csv")
    assert len(table) == 11 and table.run_id.nunique() == 11  # 3 centre points, 3 seeds of their own
    for _, row in table.iterrows():
        r, f = row[REST], row[FRIC]
        angle = 30 + 20 * (r - 0.5) + 40 * (f - 0.7) - 500 * (r - 0.5) ** 2
        (runs / "trip" / row["run_id"] / "status.json").write_text(json.dumps({
            "status": "done", "reason": "", "wall_time_s": 1.0,
            "responses": {"repose_angle_deg": angle, "lost_fraction": 0.0}}))
    assert main(["status", str(study_file), "--runs-dir", str(runs)]) == 0
    out = tmp_path / "fit"
    assert main(["doe", "analyze", str(runs / "trip" / "results.csv"), "--factors",
                 f"{REST}=0.4:0.6,{FRIC}=0.6:0.8", "--response", "repose_angle_deg", "--out", str(out)]) == 0
    coefs = pd.read_csv(out / "coefficients.csv").set_index("term")
    assert coefs.loc[REST, "coded"] == pytest.approx(2.0, abs=1e-9)
    assert coefs.loc[f"{REST}^2", "coded"] == pytest.approx(-5.0, abs=1e-9)
    capsys.readouterr()


ROLL = "contacts.stalk-stalk.rolling_friction"
THREE = f'\n[factors]\n"{REST}" = [0.4, 0.6]\n"{FRIC}" = [0.6, 0.8]\n"{ROLL}" = [0.075, 0.125]\n'


@pytest.mark.parametrize(("design", "argv", "rows"), [
    ('kind = "bbd"\ncenter = 2', ["bbd", "--center", "2"], 14),
    ('kind = "bbd"', ["bbd"], 15),  # the same default centre points
    ('kind = "ccd"\nalpha = "face"', ["ccd", "--alpha", "face", "--center", "3"], 17),
    ('kind = "ccd"\nalpha = 1.5\ncenter = 1', ["ccd", "--alpha", "1.5", "--center", "1"], 15),
    ('kind = "fractional"\ngenerators = "x3=x1*x2"', ["fractional", "--generators", f"{ROLL}={REST}*{FRIC}"], 4),
    ('kind = "factorial"\ncenter = 1', ["factorial", "--center", "1"], 9),
    ('kind = "pb"', ["pb"], 4),
    ('kind = "levels"\nlevels = 3', ["levels", "--levels", "3"], 3),
])
def test_design_kinds_of_a_study_are_the_doe_designs(write_study, tmp_path: Path, design: str, argv: list[str],
                                                    rows: int) -> None:
    study = load_study(write_study(small_study_text(name="kinds") + THREE + f"[design]\n{design}\n"))
    points = study.design_points()
    out = tmp_path / "design.csv"
    assert main(["doe", "design", *argv, "--factors", f"{REST}=0.4:0.6,{FRIC}=0.6:0.8,{ROLL}=0.075:0.125",
                 "--out", str(out)]) == 0
    table = pd.read_csv(out)
    assert len(points) == rows == len(table)
    mine = [p[n] for p in points for n in (REST, FRIC, ROLL)]
    assert mine == pytest.approx(table[[REST, FRIC, ROLL]].to_numpy().ravel().tolist())


def test_a_ccd_over_the_axial_range_stays_inside_it(write_study) -> None:
    study = load_study(write_study(small_study_text(name="ax") + THREE + '[design]\nkind = "ccd"\n'
                                   'ccd_range = "axial"\n'))
    values = [p[REST] for p in study.design_points()]
    assert min(values) == pytest.approx(0.4) and max(values) == pytest.approx(0.6)
    cube = sorted(set(round(v, 9) for v in values))
    assert cube[1] == pytest.approx(0.5 - 0.1 / 8 ** 0.25)  # the cube at 1/alpha of the range
    # Cases: every point x seeds; the repeated centre points get seeds of their own.
    assert len({c.seed for c in study.cases()}) == 3


def test_a_table_column_the_factors_do_not_list_is_refused(tmp_path: Path) -> None:
    # The column had gone unused: without [factors] the study ran its baseline once per row.
    (tmp_path / "design.csv").write_text(f"{REST},{FRIC}\n0.4,0.6\n0.5,0.7\n0.6,0.8\n")
    study = tmp_path / "study.toml"
    study.write_text(small_study_text(name="t") + f'\n[factors]\n"{REST}" = [0.4, 0.6]\n'
                     '[design]\nkind = "table"\nfile = "design.csv"\n')
    with pytest.raises(DemcalError, match=rf"column '{FRIC}' is a parameter the study's \[factors\] does not list"):
        load_study(study)
    (tmp_path / "design.csv").write_text(f"{REST}\n0.4\n0.5\n")
    study.write_text(small_study_text(name="t") + '\n[design]\nkind = "table"\nfile = "design.csv"\n')
    with pytest.raises(DemcalError, match=r"column .* is a parameter the study's \[factors\] does not list"):
        load_study(study)
    (tmp_path / "design.csv").write_text("note\nx\ny\n")
    with pytest.raises(DemcalError, match=r"kind = 'table' needs \[factors\]"):
        load_study(study)
