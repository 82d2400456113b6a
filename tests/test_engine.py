from __future__ import annotations

import os

import pytest

from demcal.core.errors import DemcalError
from demcal.engine import binary as engine_module
from demcal.engine.binary import find_engine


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
