from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from demcal.cli.run import study_meshes
from demcal.engine import meshes
from demcal.errors import DemcalError

ROOT = Path(__file__).resolve().parents[1]


def test_tube_geometry():
    m = meshes.tube(0.03, 0.25, facets=64, rings=8)
    r = np.hypot(m.points[:, 0], m.points[:, 1])
    assert np.allclose(r, 0.03)
    assert m.points[:, 2].min() == 0.0 and m.points[:, 2].max() == pytest.approx(0.25)
    assert meshes.triangle_count(meshes.stl_text(m)) == 2 * 64 * 8


def test_plate_geometry():
    m = meshes.plate(0.4, cells=8)
    assert np.allclose(m.points[:, 2], 0.0)
    assert m.points[:, :2].min() == -0.2 and m.points[:, :2].max() == 0.2
    assert meshes.triangle_count(meshes.stl_text(m)) == 128


def test_bad_dimensions():
    with pytest.raises(DemcalError):
        meshes.tube(-0.01, 0.2)
    with pytest.raises(DemcalError):
        meshes.plate(0.0)


def test_committed_meshes_match_the_generator():
    studies = [*sorted((ROOT / "studies").glob("*.toml")), ROOT / "studies" / "bending" / "bending.toml"]
    generated = study_meshes(studies)
    assert generated, "the studies define no meshes"
    for name, text in generated.items():
        committed = ROOT / "meshes" / name
        assert committed.is_file(), f"meshes/{name} is missing: run `make meshes`"
        assert committed.read_text() == text, f"meshes/{name} is out of date: run `make meshes`"


def test_meshes_out_on_a_file_says_a_folder_is_wanted(tmp_path, capsys):
    from demcal.cli.app import main

    demo = ROOT / "studies" / "demo.toml"
    (tmp_path / "afile").write_text("")
    assert main(["meshes", str(demo), "--out", str(tmp_path / "afile")]) == 2
    assert "exists and is not a directory" in capsys.readouterr().err
    assert main(["meshes", str(demo), "--out", str(tmp_path / "afile" / "sub")]) == 2
    assert "afile is a file, not a folder" in capsys.readouterr().err
    assert main(["meshes", str(demo), "--out", str(tmp_path / "afile" / "sub" / "deeper")]) == 2
    assert "afile is a file, not a folder" in capsys.readouterr().err
