"""How a repose run's log is classified (the log lines are the ones templates/repose.lmp.j2 prints)."""

from __future__ import annotations

import pytest

from demcal.experiments.base import RunFailed
from demcal.experiments.repose import Repose, heap_sectors
from demcal.heap import DEFAULT_SECTORS
from demcal.study import load_study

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
    ({"demcal: final atoms 900": "demcal: final atoms 800"}, "11.1% of the particles left the domain"),
    ({"demcal: final step 1000": "demcal: phase lift reached its time cap"}, "without clearing the bulk"),
    ({"demcal: final atoms 900": "ERROR: something"}, "no 'demcal: final atoms' line"),
])
def test_unusable_runs_are_failures_with_a_reason(case, tmp_path, change, reason):
    lines = [change.get(line, line) for line in DONE]
    with pytest.raises(RunFailed, match=reason):
        Repose().read_responses(_log(tmp_path, lines), case)


def test_no_dump_means_no_heap(case, tmp_path):
    with pytest.raises(RunFailed, match="no measurable heap"):
        Repose().read_responses(_log(tmp_path, DONE), case)


def test_sectors_are_the_measurements_default_for_every_heap_size():
    # The angle of real heaps has a plateau over the sector count with the default (offset grids).
    assert {heap_sectors(n) for n in (40, 100, 200, 350, 360, 5000)} == {DEFAULT_SECTORS}
