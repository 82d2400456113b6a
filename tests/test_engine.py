from __future__ import annotations

import os

import pytest

from demcal.engine import binary as engine_module
from demcal.engine.binary import Engine, find_engine
from demcal.errors import DemcalError


def test_missing_engine_says_how_to_get_one(monkeypatch):
    monkeypatch.setenv("DEMCAL_LIGGGHTS", "no-such-liggghts-binary")
    with pytest.raises(DemcalError, match="apt-get install -y --no-install-recommends liggghts"):
        find_engine()


def test_explicit_binary_must_be_liggghts(tmp_path):
    fake = tmp_path / "not-liggghts"
    fake.write_text("#!/bin/sh\necho hello\n")
    fake.chmod(0o755)
    with pytest.raises(DemcalError, match="does not look like LIGGGHTS"):
        engine_module._version.cache_clear()
        find_engine(str(fake))


@pytest.mark.engine
def test_version_line_is_cached_by_binary_identity(engine, tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    engine_module._version.cache_clear()
    assert find_engine(engine.binary).version == engine.version
    assert (tmp_path / "demcal" / "engine-versions.json").is_file()

    def refuse(binary: str) -> str:
        raise AssertionError("the engine was asked again")

    monkeypatch.setattr(engine_module, "_ask_version", refuse)
    engine_module._version.cache_clear()
    assert find_engine(engine.binary).version == engine.version
    engine_module._version.cache_clear()


@pytest.mark.engine
def test_mpi_command_line(engine):
    cmd = find_engine(engine.binary, mpi=2).command()
    assert cmd[-5:] == [engine.binary, "-in", "in.deck", "-log", "log.liggghts"]
    assert "-np" in cmd and cmd[cmd.index("-np") + 1] == "2"
    with pytest.raises(DemcalError, match="--mpi must be >= 1"):
        find_engine(engine.binary, mpi=0)
    assert os.path.isabs(engine.binary)


def test_the_cluster_launcher_starts_the_ranks(tmp_path, monkeypatch):
    # A cluster task exports DEMCAL_MPI_LAUNCHER from [cluster] launcher; srun takes -n.
    srun = tmp_path / "srun"
    srun.write_text("#!/bin/sh\n")
    srun.chmod(0o755)
    monkeypatch.setenv("PATH", f"{tmp_path}{os.pathsep}{os.environ['PATH']}")
    monkeypatch.setenv("DEMCAL_MPI_LAUNCHER", "srun")
    engine = Engine(binary="/usr/bin/liggghts", version="v", mpi=4)
    assert engine.command()[:3] == [str(srun), "-n", "4"]
    monkeypatch.setenv("DEMCAL_MPI_LAUNCHER", "aprun")
    with pytest.raises(DemcalError, match="DEMCAL_MPI_LAUNCHER must be one of mpirun, srun"):
        engine.command()
    assert Engine(binary="/usr/bin/liggghts", version="v", mpi=1).command()[0] == "/usr/bin/liggghts"
