"""`demcal measure repose`: JSON and summary output, options, plot, errors."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pytest

from demcal.cli import main
from demcal.cli import measure as measure_cli
from demcal.engine.dump import write_dump
from demcal.errors import DemcalError
from demcal.experiments import load_study
from demcal.experiments.repose import rig
from demcal.experiments.repose.experiment import measure_final_heap
from demcal.experiments.repose.heap import DEFAULT_FIT_RANGE, DEFAULT_SECTORS, synthetic_cone
from demcal.experiments.repose.rig import heap_settings


def _parser() -> argparse.ArgumentParser:
    # The same wiring as the demcal dispatcher: a `register(subparsers)` hook and `func(args)`.
    parser = argparse.ArgumentParser(prog="demcal")
    measure_cli.register(parser.add_subparsers(dest="command", required=True))
    return parser


def _run(argv: list[str]) -> int:
    args = _parser().parse_args(argv)
    return args.func(args)


def _heap_dump(path: Path, angle: float = 37.0, floor_z: float = 0.0, seed: int = 12) -> Path:
    x, y, z, r = synthetic_cone(angle, n=4000, floor_z=floor_z, centre=(0.01, -0.02), seed=seed)
    n = len(x)
    # An early snapshot (the filled column) first, then the final heap: the last one is measured.
    column = {"id": np.arange(1, n + 1), "type": np.ones(n, dtype=int), "x": x * 0.3, "y": y * 0.3,
              "z": z * 3.0 + floor_z, "radius": r}
    write_dump(path, column, timestep=1000)
    write_dump(path, {"id": np.arange(1, n + 1), "type": np.ones(n, dtype=int), "x": x, "y": y, "z": z,
                      "radius": r}, timestep=90000, append=True)
    return path


def test_json_output(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    dump = _heap_dump(tmp_path / "heap.liggghts")
    assert _run(["measure", "repose", str(dump), "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    for key in ("angle_deg", "angle_sd_deg", "height_m", "base_radius_m", "n_particles"):
        assert key in data
    assert abs(data["angle_deg"] - 37.0) <= 0.5
    assert data["n_particles"] == 4000 and data["timestep"] == 90000
    assert data["base_radius_m"] == pytest.approx(0.12, rel=0.03)
    assert data["n_sectors"] == DEFAULT_SECTORS and data["fit_range"] == list(DEFAULT_FIT_RANGE)


def test_summary_output(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    dump = _heap_dump(tmp_path / "heap.liggghts", angle=28.0)
    assert _run(["measure", "repose", str(dump)]) == 0
    out = capsys.readouterr().out
    assert out.startswith("angle of repose  28.")
    assert "heap height" in out and "base radius" in out and "particles        4000" in out


def test_floor_z_option(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    dump = _heap_dump(tmp_path / "heap.liggghts", angle=33.0, floor_z=0.3)
    assert _run(["measure", "repose", str(dump), "--json", "--floor-z", "0.3"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert abs(data["angle_deg"] - 33.0) <= 0.5 and data["floor_z_m"] == 0.3
    with pytest.raises(DemcalError, match="no heap"):
        _run(["measure", "repose", str(dump), "--json"])


def test_sectors_and_fit_range_options(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    dump = _heap_dump(tmp_path / "heap.liggghts")
    assert _run(["measure", "repose", str(dump), "--json", "--sectors", "8", "--fit-range", "0.25:0.75"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["n_sectors"] == 8 and len(data["sector_angles_deg"]) == 8
    assert data["fit_range"] == [0.25, 0.75]


@pytest.mark.parametrize("bad", ["0.8:0.2", "0.2", "a:b", "0:1.5"])
def test_bad_fit_range_is_a_usage_error(bad: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        _parser().parse_args(["measure", "repose", "d", "--fit-range", bad])
    assert exc.value.code == 2
    assert "--fit-range" in capsys.readouterr().err


def test_plot_is_written(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    dump = _heap_dump(tmp_path / "heap.liggghts")
    (tmp_path / "plots").mkdir()
    png = tmp_path / "plots" / "profile.png"
    assert _run(["measure", "repose", str(dump), "--json", "--plot", str(png)]) == 0
    assert json.loads(capsys.readouterr().out)["plot"] == str(png)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert png.stat().st_size > 10_000


def test_errors_are_demcal_errors(tmp_path: Path) -> None:
    with pytest.raises(DemcalError, match="not found"):
        _run(["measure", "repose", str(tmp_path / "missing.liggghts")])
    flat = tmp_path / "flat.liggghts"
    rng = np.random.default_rng(13)
    n = 500
    write_dump(flat, {"x": rng.uniform(-0.1, 0.1, n), "y": rng.uniform(-0.1, 0.1, n),
                      "z": np.full(n, 0.00215), "radius": np.full(n, 0.00215)})
    with pytest.raises(DemcalError, match="flat layer"):
        _run(["measure", "repose", str(flat), "--json"])
    no_radius = tmp_path / "noradius.liggghts"
    write_dump(no_radius, {"id": np.arange(3), "x": np.zeros(3), "y": np.zeros(3), "z": np.zeros(3)})
    with pytest.raises(DemcalError, match="radius"):
        _run(["measure", "repose", str(no_radius)])


def test_plot_into_a_missing_directory_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    dump = _heap_dump(tmp_path / "heap.liggghts")
    png = tmp_path / "nowhere" / "profile.png"
    assert main(["measure", "repose", str(dump), "--plot", str(png)]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    assert captured.err.count("\n") == 1 and str(png) in captured.err and "does not exist" in captured.err
    assert not png.parent.exists()


# ---- a dump inside a run folder is measured with the run's own settings


@pytest.fixture
def run_folder(tmp_path: Path, write_study) -> Path:
    """A repose run folder as the runner leaves it: params.json of a 200-segment case, final.dump."""
    case = load_study(write_study(segments=200)).cases()[0]
    run = tmp_path / "runs" / "small" / "0123456789abcdef"
    run.mkdir(parents=True)
    (run / "params.json").write_text(json.dumps(case.record()))
    x, y, z, r = synthetic_cone(34.0, n=4000, seed=21)
    write_dump(run / "final.dump", {"id": np.arange(1, 4001), "type": np.ones(4000, dtype=int), "x": x,
                                    "y": y, "z": z, "radius": r}, timestep=5000)
    return run


@pytest.fixture
def run_rule(monkeypatch: pytest.MonkeyPatch) -> None:
    """A sector rule of runs that differs from the measurement's default, so that the test can tell the
    run's settings from the defaults."""
    monkeypatch.setattr("demcal.experiments.repose.rig.heap_sectors", lambda segments: segments // 20)
    assert rig.heap_sectors(200) == 10 != DEFAULT_SECTORS


def test_run_dump_uses_the_runs_settings(run_folder: Path, run_rule: None,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    assert _run(["measure", "repose", str(run_folder / "final.dump"), "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    settings = heap_settings(200)
    assert data["n_sectors"] == settings["n_sectors"] == 10
    assert data["fit_range"] == list(settings["fit_range"])
    # Exactly what the runner put into results.csv for this run.
    assert data["angle_deg"] == measure_final_heap(run_folder).angle_deg
    assert data["settings_from"] == {"n_sectors": "run", "fit_range": "run", "bin_width_m": "run",
                                     "floor_z_m": "run"}
    assert data["run_params"] == str(run_folder / "params.json")


def test_options_override_the_runs_settings_and_say_so(run_folder: Path, run_rule: None,
                                                       capsys: pytest.CaptureFixture[str]) -> None:
    dump = str(run_folder / "final.dump")
    assert _run(["measure", "repose", dump, "--json", "--sectors", "9", "--bin-width", "0.005"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["n_sectors"] == 9 and data["bin_width_m"] == 0.005
    assert data["settings_from"]["n_sectors"] == "--sectors"
    assert data["settings_from"]["bin_width_m"] == "--bin-width"
    assert data["settings_from"]["fit_range"] == "run"
    assert _run(["measure", "repose", dump, "--fit-range", "0.3:0.7"]) == 0
    out = capsys.readouterr().out
    assert f"settings from    run (200 segments, {run_folder / 'params.json'})" in out
    assert "  sectors        10  (run)" in out
    assert "  fit range      0.3:0.7 of the heap height  (--fit-range)" in out
    assert "  bin width      4.30 mm  (run: one median sphere diameter)" in out
    assert "  floor z        0 m  (run)" in out


def test_dump_outside_a_run_says_it_uses_the_defaults(tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    dump = _heap_dump(tmp_path / "heap.liggghts")
    assert _run(["measure", "repose", str(dump)]) == 0
    out = capsys.readouterr().out
    assert "settings from    defaults (no repose run's params.json beside the dump)" in out
    assert f"  sectors        {DEFAULT_SECTORS}  (default)" in out
    assert _run(["measure", "repose", str(dump), "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["run_params"] is None and set(data["settings_from"].values()) == {"default"}


def test_unreadable_params_json_is_an_error(run_folder: Path) -> None:
    record = json.loads((run_folder / "params.json").read_text())
    (run_folder / "params.json").write_text("{not json")
    with pytest.raises(DemcalError, match=r"params\.json: cannot read the run.s settings"):
        _run(["measure", "repose", str(run_folder / "final.dump")])
    # Incomplete records name what they lack, not the constructor's arguments.
    (run_folder / "params.json").write_text('{"experiment": "repose", "study": "s", "extra": 1}')
    with pytest.raises(DemcalError, match=r"not a run description \(missing materials, .*replicate; unknown "
                                          r"key\(s\) extra\); the runner writes it"):
        _run(["measure", "repose", str(run_folder / "final.dump")])
    del record["conditions"]["cylinder_inner_diameter"]
    (run_folder / "params.json").write_text(json.dumps(record))
    with pytest.raises(DemcalError, match=r"cannot read the run.s settings \(it has no 'cylinder_inner_diameter'\)"):
        _run(["measure", "repose", str(run_folder / "final.dump")])


# ---- help texts


def test_top_level_help_describes_demcal(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert "Command-line entry point" not in out
    assert "calibrates DEM" in out and "LIGGGHTS" in out
    assert "typical sequence" in out
    for example in ("demcal run studies/demo.toml", "demcal compare studies/demo.toml",
                    "demcal measure repose runs/demo/", "demcal doe analyze"):
        assert example in out


def test_measure_repose_help_says_what_it_reads_and_writes(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["measure", "repose", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert "last snapshot of a LIGGGHTS 'dump custom' file" in out
    assert "params.json" in out and "the run's own settings" in out
    assert "Nothing is written unless --plot PNG is given" in out
    assert "example: demcal measure repose runs/demo/RUN_ID/final.dump" in out
