"""How a repose run's log is classified (the log lines are the ones templates/repose.lmp.j2 prints)."""

from __future__ import annotations

import pytest

from demcal.experiments import load_study
from demcal.experiments.base import RunFailed
from demcal.experiments.repose.experiment import Repose, ReposeGeometry
from demcal.experiments.repose.heap import DEFAULT_SECTORS
from demcal.experiments.repose.rig import heap_sectors

DONE = ["demcal: inserted atoms 900", "demcal: final atoms 900", "demcal: final step 1000",
        "demcal: timestep fraction of rayleigh time 0.2", "demcal: timestep fraction of hertz time 0.05"]


@pytest.fixture
def case(write_study):
    return load_study(write_study()).cases()[0]


def _log(tmp_path, lines):
    (tmp_path / "log.liggghts").write_text("\n".join(["print \"demcal: not this\"", *lines]) + "\n")
    return tmp_path


@pytest.mark.parametrize(("change", "reason"), [
    ({"demcal: inserted atoms 900": "demcal: inserted atoms 450"}, "only 50 of 100 segments were poured"),
    ({"demcal: final step 1000": "demcal: phase lift reached its time cap"}, "without clearing the bulk"),
    ({"demcal: final atoms 900": "ERROR: something"}, "no 'demcal: final atoms' line"),
])
def test_unusable_runs_are_failures_with_a_reason(case, tmp_path, change, reason):
    lines = [change.get(line, line) for line in DONE]
    with pytest.raises(RunFailed, match=reason):
        Repose().read_responses(_log(tmp_path, lines), case)


def test_lost_particles_are_judged_against_the_limit_in_force(case):
    # The figure is recorded with the run; the limit is applied when the run finishes and again
    # whenever results are read (limits are not in the run's hash).
    numerics = case.numerics
    assert numerics["max_lost_fraction"] == 0.02
    assert Repose().limit_failure({"lost_fraction": 0.111}, 10.0, numerics).startswith(
        "11.1% of the particles left the domain")
    assert Repose().limit_failure({"lost_fraction": 0.01}, 10.0, numerics) is None
    assert Repose().limit_failure({"lost_fraction": 0.111}, 10.0, {**numerics, "max_lost_fraction": 0.2}) is None
    assert "over the limit of 5 s" in Repose().limit_failure({"lost_fraction": 0.0}, 6.0,
                                                             {**numerics, "timeout": 5.0})


def test_a_heap_still_moving_at_a_phase_cap_is_a_failure_not_a_replicate(case):
    # `settled` 0: the fill or the settle phase reached its time cap. Such a heap had been measured
    # mid-slump and averaged in like any other.
    numerics = case.numerics
    reason = Repose().limit_failure({"lost_fraction": 0.0, "settled": 0.0}, 10.0, numerics)
    assert reason is not None and "max_fill_time or max_settle_time" in reason
    assert Repose().limit_failure({"lost_fraction": 0.0, "settled": 1.0}, 10.0, numerics) is None


def test_no_dump_means_no_heap(case, tmp_path):
    with pytest.raises(RunFailed, match="no measurable heap"):
        Repose().read_responses(_log(tmp_path, DONE), case)


def test_sectors_are_the_measurements_default_for_every_heap_size():
    # The angle of real heaps has a plateau over the sector count with the default (offset grids).
    assert {heap_sectors(n) for n in (40, 100, 200, 350, 360, 5000)} == {DEFAULT_SECTORS}


def test_progress_within_a_run_reads_the_phase_and_simulated_time(case, tmp_path):
    repose = Repose()
    assert repose.progress(tmp_path, case) == "starting"
    thermo = "Step Atoms KinEng v_zmax\n    1000   900   0.5   0.1\n    2000   900   0.4   0.1\n"
    (tmp_path / "log.liggghts").write_text(thermo)
    dt = ReposeGeometry(case).timestep
    assert repose.progress(tmp_path, case).startswith(f"fill {2000 * dt:.2f} of at most ")
    (tmp_path / "log.liggghts").write_text(thermo + "demcal: phase fill ended ke 0.1 J\n    3000 900 0.3 0.1\n")
    assert repose.progress(tmp_path, case).startswith(f"lift {3000 * dt:.2f} s")
    (tmp_path / "log.liggghts").write_text(thermo + "demcal: phase fill ended\ndemcal: phase lift done\n"
                                           "    4000 900 0.3 0.1\n")
    assert repose.progress(tmp_path, case).startswith("settle ")


def test_a_heap_that_spread_into_a_flat_layer_keeps_its_height_and_has_no_angle(case, tmp_path):
    """Lower than three sphere diameters: a lab reads its height and no angle. Such a run had failed (and
    been retried with a new seed), so only the heaps that stood were averaged: the mean height of a
    slippery or low-friction rig came out too high."""
    import math

    import numpy as np

    rng = np.random.default_rng(5)
    n = 900
    x, y = rng.uniform(-0.1, 0.1, n), rng.uniform(-0.1, 0.1, n)
    z = 0.00215 + 0.0043 * (rng.random(n) < 0.3)  # one layer, a third of it two deep
    rows = [f"{i + 1} 1 {a:.5f} {b:.5f} {c:.5f} 0.00215" for i, (a, b, c) in enumerate(zip(x, y, z, strict=True))]
    (tmp_path / "final.dump").write_text(
        f"ITEM: TIMESTEP\n1\nITEM: NUMBER OF ATOMS\n{n}\nITEM: BOX BOUNDS ff ff ff\n-1 1\n-1 1\n0 1\n"
        "ITEM: ATOMS id type x y z radius\n" + "\n".join(rows) + "\n")
    out = Repose().read_responses(_log(tmp_path, DONE), case)
    assert out["angle_measured"] == 0.0 and math.isnan(out["repose_angle_deg"]) and math.isnan(out["base_radius_m"])
    assert 0.004 < out["heap_height_m"] < 0.0129
