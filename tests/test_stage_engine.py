"""The stage engine without the engine: steps on designs with known answers (a polynomial evaluator with
seeded noise), and the evaluator on the real runner with a backend that writes run statuses."""

from __future__ import annotations

import io
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest
from tests.conftest import small_study_text
from tests.stage_doubles import PolynomialEvaluator, StatusBackend

from demcal import doe
from demcal.calibration import steps
from demcal.calibration.evaluator import Evaluator
from demcal.calibration.stage import describe, planned_runs
from demcal.engine.binary import Engine
from demcal.errors import DemcalError
from demcal.experiments import load_study

A, B, C, D = "contacts.stalk-stalk.restitution", "contacts.stalk-stalk.static_friction", \
    "contacts.stalk-steel.restitution", "contacts.stalk-steel.static_friction"
FA, FB, FC, FD = doe.Factor(A, 0.4, 0.6), doe.Factor(B, 0.6, 0.8), doe.Factor(C, 0.4, 0.6), doe.Factor(D, 0.5, 0.7)


def coded(factor: doe.Factor, point: dict[str, float]) -> float:
    return float(factor.to_coded(point[factor.name]))


def quadratic(p: dict[str, float]) -> float:
    a, b = coded(FA, p), coded(FB, p)
    return 30 + 4 * a - 2 * b + 1.0 * a * b - 3 * a**2 + 0.5 * b**2


def test_bracket_walks_the_levels_and_measures_the_error_to_the_target() -> None:
    ev = PolynomialEvaluator({"y": lambda p: 10 * p[A]})
    res = steps.bracket(ev, [FA, FB], "y", target=5.5, levels=3)
    table = res.table
    assert list(table[A]) == pytest.approx([0.4, 0.5, 0.6]) and list(table[B]) == pytest.approx([0.6, 0.7, 0.8])
    assert list(table["relative_error"]) == pytest.approx([-1.5 / 5.5, -0.5 / 5.5, 0.5 / 5.5])
    assert [(f.low, f.high) for f in res.box] == [(0.5, 0.6), (0.7, 0.8)] and res.extensions == 0


@pytest.mark.parametrize(("law", "target"), [(lambda a: 10 / a, 20.0), (lambda a: 10 / a, 2.0),
                                             (lambda a: 3 * a, 20.0), (lambda a: 3 * a, 0.5)])
def test_bracket_extends_towards_the_target_whichever_way_the_response_runs(law, target: float) -> None:
    """Beyond the ladder's range on either side, for a response rising or falling with the factors:
    the extension heads for the target (a falling response once ran away from it, to a = 5.6e10)."""
    fx = doe.Factor("x", 1.0, 2.0)
    res = steps.bracket(PolynomialEvaluator({"y": lambda p: law(p["x"])}), [fx], "y", target=target, levels=3)
    assert res.box is not None and res.extensions <= 2
    lo, hi = law(res.box[0].low), law(res.box[0].high)
    assert min(lo, hi) <= target <= max(lo, hi)


def test_a_bracket_runs_no_more_points_than_the_dry_run_states() -> None:
    # Extended twice and refined to the last ladder: the dry run had counted every refining ladder's
    # ends, which are levels already run.
    fx = doe.Factor("x", 1.0, 2.0)
    opts = {"levels": 3, "max_extensions": 4, "refine_levels": 4, "max_refinements": 3}
    res = steps.bracket(PolynomialEvaluator({"y": lambda p: 3 * p["x"]}), [fx], "y", target=20.0,
                        refine_ratio=1.0001, **opts)
    assert res.extensions >= 1 and res.refinements == 3
    assert len(res.table) == 3 + res.extensions + (4 - 2) * 3
    cfg = SimpleNamespace(factors=[fx], steps=["bracket"], options={"bracket": opts})
    assert planned_runs(cfg, 1) == [("bracket", 3, 3 + 4 + 2 * 3)]


def test_screen_finds_the_active_effects_with_lenths_me() -> None:
    ev = PolynomialEvaluator({"y": lambda p: 10 + 3 * coded(FA, p) - 2 * coded(FB, p)},
                             noise=0.02)
    res = steps.screen(ev, [FA, FB, FC, FD], "y", kind="fractional", generators=f"{D}={A}*{B}*{C}")
    effects = res.effects.set_index("term")
    assert effects.loc[A, "effect"] == pytest.approx(6, abs=0.1)
    assert effects.loc[B, "effect"] == pytest.approx(-4, abs=0.1)
    assert bool(effects.loc[A, "active"]) and bool(effects.loc[B, "active"]) and not effects.loc[C, "active"]
    assert res.lenth["me"] > 0 and len(res.design) == 8
    pb = steps.screen(ev, [FA, FB, FC], "y", kind="pb")
    assert pb.effects.set_index("term").loc[A, "effect"] == pytest.approx(6, abs=0.1)


def test_screen_of_a_deck_without_noise_marks_every_effect_that_is_not_zero() -> None:
    # Exact levels and a law without noise: 5 of the 7 effect columns are exactly 0, so Lenth's s0 is 0.
    # The PSE had been nan, and nan marked no effect active.
    fa, fb, fc, fd = (doe.Factor(n, -1.0, 1.0) for n in "abcd")
    ev = PolynomialEvaluator({"y": lambda p: 10 + 3 * p["a"] - 2 * p["b"]})
    res = steps.screen(ev, [fa, fb, fc, fd], "y", kind="fractional", generators="d=a*b*c")
    assert res.lenth["pse"] == pytest.approx(1e-9 * 6) and res.lenth["me"] < 1e-7
    active = res.effects.set_index("term")["active"]
    assert active.to_dict() == {"a": True, "b": True, "c": False, "d": False, "a:b": False, "a:c": False,
                                "a:d": False}


def test_effects_at_the_level_of_rounding_are_not_active_on_a_deck_without_noise() -> None:
    # Coefficients that are no whole numbers leave inert effects of 1e-16 where exact ones give 0: against
    # a PSE of 0 they had been marked active, and went on as factors.
    rng = np.random.default_rng(3)
    for _ in range(50):
        ca, cb = rng.uniform(-5, 5, 2)
        ev = PolynomialEvaluator({"y": lambda p, ca=ca, cb=cb: 10.3 + ca * coded(FA, p) + cb * coded(FB, p)})
        res = steps.screen(ev, [FA, FB, FC, FD], "y", kind="fractional", generators=f"{D}={A}*{B}*{C}")
        active = res.effects.set_index("term")["active"]
        assert active[[A, B]].all() and not active.drop([A, B]).any()


def test_screen_gives_each_effect_its_standard_error_from_the_seed_replicates() -> None:
    law = lambda p: 10 + 3 * coded(FA, p)  # noqa: E731
    res = steps.screen(PolynomialEvaluator({"y": law}, seeds=[1, 2, 3, 4], noise=1.0), [FA, FB, FC, FD], "y",
                       kind="fractional", generators=f"{D}={A}*{B}*{C}")
    sd, dof = res.noise["sd"], res.noise["dof"]
    assert dof == 8 * 3 and 0.6 < sd < 1.4  # 24 dof: the pooled sd of unit noise is 1 +- 0.15
    effects = res.effects.set_index("term")
    # 8 points of 4 seeds: an effect is the difference of two means of 16 runs, se = sd / sqrt(8)
    assert effects["se"].to_numpy() == pytest.approx(sd / 8**0.5)
    assert effects.loc[A, "p"] < 1e-6
    # Over 200 noise realisations a null effect is beyond the noise at p < 0.05 about 10 times (sd 3).
    false = sum(steps.screen(PolynomialEvaluator({"y": law}, seeds=range(4 * r + 1, 4 * r + 5), noise=1.0),
                             [FA, FB, FC, FD], "y", kind="fractional", generators=f"{D}={A}*{B}*{C}"
                             ).effects.set_index("term").loc[C, "p"] < 0.05 for r in range(200))
    assert 2 <= false <= 22
    one_seed = steps.screen(PolynomialEvaluator({"y": law}, noise=1.0), [FA, FB, FC, FD], "y", kind="fractional",
                            generators=f"{D}={A}*{B}*{C}")
    assert one_seed.noise["dof"] == 0 and "se" not in one_seed.effects


def test_steepest_ascent_follows_the_gradient_with_the_others_at_midpoints() -> None:
    law = lambda p: 10 + 3 * coded(FA, p) - 2 * coded(FB, p) + 0 * p.get(C, 0)  # noqa: E731
    ev = PolynomialEvaluator({"y": law})
    data = steps.screen(ev, [FA, FB], "y", kind="factorial", center=1).design
    res = steps.steepest(ev, data, [FA, FB], "y", steps=3, step=0.5, others=[FC])
    path = res.path
    assert list(path["step"]) == [0, 1, 2, 3]
    # Coded direction (3, -2)/|.|: A rises, B falls, in the ratio of the slopes.
    da, db = path[f"{A}_coded"].iloc[1], path[f"{B}_coded"].iloc[1]
    assert da / db == pytest.approx(-1.5) and da > 0
    assert path["y"].is_monotonic_increasing
    assert path["y"].to_numpy() == pytest.approx(path["predicted"].to_numpy())
    assert all(ev.seen[r][C] == pytest.approx(0.5) for r in path["run_ids"])


@pytest.mark.parametrize("kind", ["ccd", "bbd"])
def test_response_surface_recovers_a_quadratic_and_tests_lack_of_fit(kind: str) -> None:
    factors = [FA, FB] if kind == "ccd" else [FA, FB, FC]
    ev = PolynomialEvaluator({"y": quadratic}, seeds=(1, 2, 3), noise=0.05)
    surf = steps.response_surface(ev, factors, "y", kind=kind, alpha="rotatable", center=3)
    coefs = surf.coefficients.set_index("term")["coded"]
    for term, value in {A: 4, B: -2, f"{A}:{B}": 1.0, f"{A}^2": -3, f"{B}^2": 0.5}.items():
        assert coefs[term] == pytest.approx(value, abs=0.1)
    assert len(surf.runs) == 3 * len(surf.design) and (surf.design["n"] == 3).all()
    anova = surf.anova.set_index(surf.anova.columns[0])
    assert "Lack of fit" in anova.index and "Pure error" in anova.index
    # The model is right: lack of fit is not significant against the seeds' pure error.
    assert anova.loc["Lack of fit", "p"] > 0.01


def test_a_deterministic_decks_replicated_centre_is_one_run_in_the_fit() -> None:
    """Its five centre points are one engine run (the seed does not enter the deck): fitted five times,
    the centre had weighed five-fold and the ANOVA had shown a pure error of 0 on 4 degrees of freedom.
    The fit takes each run once: 9 runs of a 2-factor CCD, 3 residual degrees of freedom, no pure error."""
    ev = PolynomialEvaluator({"y": quadratic}, seeds=(1,))
    surf = steps.response_surface(ev, [FA, FB], "y", kind="ccd", alpha="rotatable", center=5)
    assert len(surf.design) == 13 and surf.runs["run_id"].nunique() == 9
    assert surf.fit.df_resid == 3
    anova = surf.anova.set_index(surf.anova.columns[0])
    assert "Pure error" not in anova.index or anova.loc["Pure error", "df"] == 0


def test_optimise_meets_a_reachable_target_and_says_plainly_when_not() -> None:
    ev = PolynomialEvaluator({"y": quadratic})
    surf = steps.response_surface(ev, [FA, FB], "y", kind="ccd", alpha="rotatable", center=3)
    opt = steps.optimise(surf.fit, 29.0)
    assert opt.reachable and opt.predicted == pytest.approx(29.0, abs=1e-4)
    assert quadratic(opt.point) == pytest.approx(29.0, abs=1e-4)
    # The reported solution is the one nearest the centre among those found.
    dist = opt.solutions[[f"{A}_coded", f"{B}_coded"]].pow(2).sum(axis=1)
    assert dist.iloc[0] == pytest.approx(dist.min())
    live = steps.validate(ev, opt.point, "y", target=29.0).table
    assert live["y"].iloc[0] == pytest.approx(29.0, abs=1e-3)
    far = steps.optimise(surf.fit, 100.0)
    assert not far.reachable
    assert "cannot be reached inside the design region" in far.message and "closest point is" in far.message
    assert f"predicts {far.predicted:.6g}" in far.message


def test_an_unreachable_target_is_met_no_farther_out_than_the_designs_points() -> None:
    # A rising plane: its highest point in the +-alpha box of a rotatable CCD is the corner (alpha, alpha),
    # 2 coded units out, where the design has no point (its points lie within sqrt 2) and the quadratic
    # had been extrapolated. Within the design's radius the closest point lies on the diagonal at sqrt 2.
    ev = PolynomialEvaluator({"y": lambda p: 10 + coded(FA, p) + coded(FB, p)})
    surf = steps.response_surface(ev, [FA, FB], "y", kind="ccd", alpha="rotatable", center=3)
    a = 2**0.5
    box = [(-a, a), (-a, a)]
    corner = steps.optimise(surf.fit, 20.0, bounds=box)
    assert corner.predicted == pytest.approx(10 + 2 * a, abs=1e-6)
    inside = steps.optimise(surf.fit, 20.0, bounds=box, radius=a)
    assert not inside.reachable and inside.predicted == pytest.approx(10 + 2, abs=1e-6)
    assert [coded(FA, inside.point), coded(FB, inside.point)] == pytest.approx([1.0, 1.0], abs=1e-4)
    met = steps.optimise(surf.fit, 11.5, bounds=box, radius=a)
    assert met.reachable and met.predicted == pytest.approx(11.5, abs=1e-4)
    assert (met.solutions[[f"{A}_coded", f"{B}_coded"]].pow(2).sum(axis=1) <= 2 + 1e-6).all()


def _evaluator(tmp_path: Path, outcome, seeds: str = "[1]", require: tuple[str, ...] = ()
               ) -> tuple[Evaluator, StatusBackend]:
    tmp_path.mkdir(exist_ok=True)
    path = tmp_path / "study.toml"
    path.write_text(small_study_text(name="ev", seeds=seeds))
    backend = StatusBackend(outcome)
    return Evaluator(load_study(path), Engine(binary="liggghts", version="test"), tmp_path / "runs", backend,
                     stream=io.StringIO(), require=require), backend


def _angle(job) -> dict[str, float]:
    return {"repose_angle_deg": 100 * job.case.contacts["stalk-stalk"]["restitution"] + job.case.seed,
            "lost_fraction": 0.0}


def test_evaluator_means_over_seeds_and_lists_every_run_cumulatively(tmp_path: Path) -> None:
    ev, backend = _evaluator(tmp_path, _angle, seeds="[1, 2]")
    first = ev.evaluate([{A: 0.4}, {A: 0.5}])
    assert list(first["repose_angle_deg"]) == pytest.approx([41.5, 51.5])
    assert list(first["n"]) == [2, 2] and list(first["repose_angle_deg_se"]) == pytest.approx([0.5, 0.5])
    again = ev.evaluate([{A: 0.5}, {A: 0.6}])
    assert len(backend.ran) == 6  # the point run before is not run again
    assert again["run_ids"].iloc[0] == first["run_ids"].iloc[1]
    results = pd.read_csv(tmp_path / "runs" / "ev" / "results.csv")
    assert len(results) == 6 and set(results.run_id) == set(ev.run_ids) and (results.status == "done").all()
    with pytest.raises(DemcalError, match="restitution: must be <= 1"):
        ev.evaluate([{A: 1.5}])


def test_evaluator_retries_a_failed_run_once_with_a_new_seed(tmp_path: Path) -> None:
    def flaky(job):
        return "engine crashed" if job.case.seed == 1 and job.case.contacts["stalk-stalk"]["restitution"] == 0.4 \
            else _angle(job)

    ev, _ = _evaluator(tmp_path, flaky)
    runs = ev.evaluate_runs([{A: 0.4}, {A: 0.5}])
    assert list(runs["retry"]) == [1, 0] and runs["seed"].iloc[0] == 1 + 1 + 10_001  # own + largest + gap
    assert ev.retries[0]["reason"] == "engine crashed"
    results = pd.read_csv(tmp_path / "runs" / "ev" / "results.csv")
    assert sorted(results.status) == ["done", "done", "failed"] and 10_003 in set(results.seed)

    ev, _ = _evaluator(tmp_path / "always", lambda job: "out of memory")
    with pytest.raises(DemcalError, match=r"1 design point\(s\) have no run left after a retry with a new "
                                          r"seed: .*out of memory"):
        ev.evaluate([{A: 0.4}])
    assert ev.evaluate_runs([{A: 0.4}], strict=False).empty and "out of memory" in ev.missing[0]


def test_a_retry_is_said_and_listed_under_the_point_and_replicate_it_stands_in_for(tmp_path: Path) -> None:
    # A retry had been invisible: no line said it, and results.csv listed it as point 0, replicate 1.
    def flaky(job):
        return "engine crashed" if job.case.seed == 2 and job.case.contacts["stalk-stalk"]["restitution"] == 0.5 \
            else _angle(job)

    ev, _ = _evaluator(tmp_path, flaky, seeds="[1, 2]")
    ev.evaluate_runs([{A: 0.4}, {A: 0.5}])
    retry = ev.retries[0]
    assert (f"retry: run {retry['run_id']} (seed 2) is unusable (engine crashed): its point runs again with seed "
            f"{2 + 2 + 10_001} as run {retry['retry_run_id']}") in ev.stream.getvalue()
    results = pd.read_csv(tmp_path / "runs" / "ev" / "results.csv", dtype={"run_id": str}).set_index("run_id")
    assert (results.loc[retry["retry_run_id"], ["point_index", "replicate"]] == [1, 2]).all()
    lines = describe({"stage": "s", "study": "ev", "response": "repose_angle_deg", "calibration": {A: 0.4},
                      "engine_runs": 5, "runs_run": 5, "retries": ev.retries})
    assert lines[-2] == "  5 engine runs (5 run now, the rest found done on disk: earlier runs of this stage, or of " \
                        "another stage on the same study)"
    assert lines[-1].startswith(f"  1 unusable run(s) retried with a new seed: {retry['run_id']} (engine crashed)")
    # The values read from the stages it uses are said too (they were only in summary.json).
    assert f"  inherited ([[uses]]): {A} = 0.45" in describe({"stage": "s", "study": "ev", "response": "r",
                                                               "calibration": {}, "engine_runs": 0,
                                                               "inherited": {A: 0.45}})


class KilledOnce(StatusBackend):
    """A backend whose first run at restitution 0.4 with seed 1 is killed from outside (a transient
    failure, run again by the next batch); every other run gives `_angle`."""

    def __init__(self) -> None:
        super().__init__(_angle)
        self.killed = False

    def run(self, jobs, engine, on_done, retry_failed=False, stream=None, on_tick=None) -> None:
        for job in jobs:
            if not self.killed and job.case.seed == 1 and job.case.contacts["stalk-stalk"]["restitution"] == 0.4:
                self.killed = True
                job.prepare(engine)
                status = {"status": "failed", "reason": "killed from outside demcal", "transient": True,
                          "attempt": 1, "responses": {}, "wall_time_s": 0.1}
                job.run.write_status(status)
                self.ran.append(job.run.id)
                on_done(job.run, status)
            else:
                super().run([job], engine, on_done, retry_failed, stream, on_tick)


def test_a_stage_started_again_keeps_the_retry_of_a_run_killed_from_outside(tmp_path: Path) -> None:
    """The retry seed is the run's own + the study's largest + 10001, whenever asked; a run killed from
    outside whose retry is done on disk is not run again on resuming, so the point keeps the value it
    was decided on."""
    ev, _ = _evaluator(tmp_path, _angle)
    ev.backend = KilledOnce()
    first = ev.evaluate_runs([{A: 0.4}, {A: 0.5}])
    assert list(first["seed"]) == [10_003, 1] and list(first["retry"]) == [1, 0]
    again, backend = _evaluator(tmp_path, _angle)  # a new process on the same runs folder
    second = again.evaluate_runs([{A: 0.4}, {A: 0.5}])
    assert backend.ran == []
    pd.testing.assert_frame_equal(first, second)
    assert again.retries[0]["retry_seed"] == 10_003


def test_a_point_keeps_the_seeds_that_ran_when_one_fails_after_its_retry(tmp_path: Path) -> None:
    def no_flank(job):  # seed 1 and its retry at restitution 0.4 leave a heap without an angle
        if job.case.seed != 2 and job.case.contacts["stalk-stalk"]["restitution"] == 0.4:
            return "no measurable heap"
        return _angle(job)

    ev, _ = _evaluator(tmp_path, no_flank, seeds="[1, 2]")
    table = ev.evaluate([{A: 0.4}, {A: 0.5}])
    assert list(table["n"]) == [1, 2] and list(table["repose_angle_deg"]) == pytest.approx([42, 51.5])
    assert list(ev.evaluate_runs([{A: 0.4}, {A: 0.5}])["seed"]) == [2, 1, 2]  # as the response surface reads it
    assert ev.left_out == ev.missing  # listed once over both evaluations, for the stage's summary
    lines = describe({"stage": "s", "study": "ev", "response": "repose_angle_deg", "calibration": {A: 0.4},
                      "engine_runs": 5, "left_out": ev.left_out})
    assert lines[-1].startswith("  1 run(s) failed after a retry and were left out of their points' means: ")
    assert len(ev.missing) == 1 and "no measurable heap" in ev.missing[0]
    assert "1 run(s) failed again after a retry with a new seed and are left out" in ev.stream.getvalue()


def test_a_run_without_the_stage_response_is_retried_when_the_evaluator_requires_it(tmp_path: Path) -> None:
    def flat(job):  # seed 1 at restitution 0.4 leaves a heap too flat to carry an angle
        if job.case.seed == 1 and job.case.contacts["stalk-stalk"]["restitution"] == 0.4:
            return {"repose_angle_deg": None, "lost_fraction": 0.0}
        return _angle(job)

    ev, _ = _evaluator(tmp_path / "kept", flat)
    assert ev.evaluate_runs([{A: 0.4}])["repose_angle_deg"].isna().all()  # not required: kept as it is
    ev, _ = _evaluator(tmp_path / "required", flat, require=("repose_angle_deg",))
    runs = ev.evaluate_runs([{A: 0.4}, {A: 0.5}])
    assert list(runs["retry"]) == [1, 0] and runs["repose_angle_deg"].notna().all()
    assert ev.retries[0]["reason"] == "done without repose_angle_deg"


def test_a_deck_without_randomness_retries_the_same_run_and_shares_repeated_points(tmp_path: Path) -> None:
    from tests.conftest import SHORT_BENDING

    kn = "conditions.bond_normal_stiffness"
    attempts: dict[str, int] = {}

    def first_fails(job):
        attempts[job.run.id] = attempts.get(job.run.id, 0) + 1
        if job.case.conditions["bond_normal_stiffness"] == 5e8 and attempts[job.run.id] == 1:
            return "bond broke"
        return {"slope_force_N": job.case.conditions["bond_normal_stiffness"] * 1e-11}

    path = tmp_path / "bend.toml"
    path.write_text(SHORT_BENDING + "\n")
    backend = StatusBackend(first_fails)
    ev = Evaluator(load_study(path), Engine(binary="liggghts", version="test"), tmp_path / "runs", backend,
                   stream=io.StringIO())
    table = ev.evaluate([{kn: 5e8}, {kn: 5e8}, {kn: 6e8}])
    assert list(table["slope_force_N"]) == pytest.approx([5e-3, 5e-3, 6e-3])
    assert table["run_ids"].iloc[0] == table["run_ids"].iloc[1]  # the repetition shares the run
    assert len(ev.retries) == 1 and ev.retries[0]["retry_run_id"] == ev.retries[0]["run_id"]
    assert len(backend.ran) == 3 and len(ev.run_ids) == 2
    ev.evaluate([{kn: 5e8}])  # done now: nothing runs again
    assert len(backend.ran) == 3


def test_evaluator_crosses_points_with_the_condition_series(tmp_path: Path) -> None:
    path = tmp_path / "series.toml"
    path.write_text(small_study_text(name="series").replace("lift_speed = 0.1", "lift_speed = [0.05, 0.1]"))

    def law(job):
        return {"repose_angle_deg": 100 * job.case.contacts["stalk-stalk"]["restitution"]
                + 10 * job.case.conditions["lift_speed"], "lost_fraction": 0.0}

    ev = Evaluator(load_study(path), Engine(binary="liggghts", version="test"), tmp_path / "runs",
                   StatusBackend(law), stream=io.StringIO())
    table = ev.evaluate([{A: 0.4}, {A: 0.6}])
    assert list(table[A]) == [0.4, 0.4, 0.6, 0.6] and list(table["lift_speed"]) == [0.05, 0.1, 0.05, 0.1]
    assert list(table["repose_angle_deg"]) == pytest.approx([40.5, 41.0, 60.5, 61.0])
    one = ev.evaluate([{A: 0.4}], conditions=[{"lift_speed": 0.1}])
    assert one["run_ids"].iloc[0] == table["run_ids"].iloc[1]
    with pytest.raises(DemcalError, match="already a condition series"):
        ev.evaluate([{"conditions.lift_speed": 0.2}])


def test_a_retry_of_a_point_that_sets_a_condition_finds_its_condition_set(tmp_path: Path) -> None:
    """A bending point sets the bond stiffness, a condition: its failed run is retried all the same."""
    from tests.conftest import SHORT_BENDING

    kn = "conditions.bond_normal_stiffness"
    attempts: dict[str, int] = {}

    def first_fails(job):
        attempts[job.run.id] = attempts.get(job.run.id, 0) + 1
        if attempts[job.run.id] == 1:
            return "bond broke"
        return {"slope_force_N": job.case.conditions["bond_normal_stiffness"] * 1e-11}

    path = tmp_path / "bend.toml"
    path.write_text(SHORT_BENDING + "\n")
    ev = Evaluator(load_study(path), Engine(binary="liggghts", version="test"), tmp_path / "runs",
                   StatusBackend(first_fails), stream=io.StringIO())
    table = ev.evaluate([{kn: 7e8}, {kn: 9e8}])
    assert list(table["slope_force_N"]) == pytest.approx([7e-3, 9e-3]) and len(ev.retries) == 2


def test_a_run_stopped_from_outside_runs_once_more_when_the_stage_resumes(tmp_path: Path) -> None:
    import json

    ev, _ = _evaluator(tmp_path, lambda job: "LIGGGHTS caught SIGTERM sent from outside demcal")
    with pytest.raises(DemcalError, match="no run left after a retry"):
        ev.evaluate([{A: 0.4}])
    for status in (tmp_path / "runs" / "ev").glob("*/status.json"):  # as the driver marks such a run
        status.write_text(json.dumps({**json.loads(status.read_text()), "transient": True, "attempt": 1}))
    again, backend = _evaluator(tmp_path, _angle)
    table = again.evaluate([{A: 0.4}])
    assert table["repose_angle_deg"].iloc[0] == pytest.approx(41.0)
    assert table["run_ids"].iloc[0] == ev.retries[0]["run_id"] and len(backend.ran) == 1  # the retry is not needed


def test_a_retry_seed_is_never_another_replicates_seed(tmp_path: Path) -> None:
    # Seeds 1 and 10002: seed + 10001 would make the retry of seed 1 a copy of replicate 2.
    def flaky(job):
        return "engine crashed" if job.case.seed == 1 else _angle(job)

    ev, _ = _evaluator(tmp_path, flaky, seeds="[1, 10002]")
    runs = ev.evaluate_runs([{A: 0.4}])
    assert sorted(runs["seed"]) == [10_002, 1 + 10_002 + 10_001] and runs["run_id"].is_unique
