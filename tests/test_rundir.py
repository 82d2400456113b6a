from __future__ import annotations

import json

from demcal.engine.binary import Engine
from demcal.execution.rundir import RunDir, run_id
from demcal.experiments import load_study
from demcal.experiments.repose.experiment import Repose
from demcal.files import atomic_write

ENGINE = Engine(binary="/bin/true", version="LIGGGHTS (Version LIGGGHTS-PUBLIC 3.8.0)")


def test_run_id_depends_on_everything_that_determines_the_result():
    inputs = {"in.deck": "run 1\n", "meshes/a.stl": "solid\n"}
    rid = run_id(inputs, "v1")
    assert rid == run_id(dict(reversed(list(inputs.items()))), "v1")  # order of files is irrelevant
    assert len(rid) == 16
    assert rid != run_id({**inputs, "in.deck": "run 2\n"}, "v1")
    assert rid != run_id({**inputs, "meshes/a.stl": "solid x\n"}, "v1")
    assert rid != run_id(inputs, "v2")
    assert rid != run_id(inputs, "v1", mpi=2)
    # File boundaries count: moving text from one file into another changes the id.
    assert run_id({"a": "xy", "b": ""}, "v") != run_id({"a": "x", "b": "y"}, "v")


def test_same_case_same_id_and_seed_changes_it(write_study):
    study = load_study(write_study(seeds="[1, 2]"))
    a, b = (Repose().inputs(c) for c in study.cases())
    assert run_id(a, ENGINE.version) == run_id(Repose().inputs(study.cases()[0]), ENGINE.version)
    assert run_id(a, ENGINE.version) != run_id(b, ENGINE.version)


def test_prepare_writes_a_self_describing_folder(write_study, tmp_path):
    case = load_study(write_study()).cases()[0]
    inputs = Repose().inputs(case)
    run = RunDir(tmp_path / run_id(inputs, ENGINE.version))
    (run.path).mkdir()
    (run.path / "final.dump").write_text("stale")
    (run.path / "status.json").write_text('{"status": "running", "pid": 1}')
    run.prepare(inputs, case, ENGINE)
    assert not (run.path / "final.dump").exists()
    assert run.status() == {"status": "pending"}
    for name in ("in.deck", "params.json", "engine.txt", "command.txt", "README.md", *inputs):
        assert (run.path / name).is_file(), name
    assert run.case() == case
    assert json.loads((run.path / "engine.txt").read_text())["version"] == ENGINE.version
    assert "-in in.deck" in (run.path / "command.txt").read_text()
    assert "seed 1" in (run.path / "README.md").read_text()


def test_atomic_write_leaves_no_temporary_files(tmp_path):
    target = tmp_path / "sub" / "x.csv"
    atomic_write(target, "a\n")
    atomic_write(target, "b\n")
    assert target.read_text() == "b\n"
    assert [p.name for p in target.parent.iterdir()] == ["x.csv"]
