"""Reading LIGGGHTS `dump custom` files: layout, column order, snapshots, and every way a file can be bad."""

from __future__ import annotations

import gzip
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from demcal.engine.dump import iter_snapshots, read_dump, read_last_snapshot, write_dump
from demcal.errors import DemcalError

# Layout copied from a LIGGGHTS-PUBLIC 3.8.0 `dump custom ... id type x y z radius` (note the trailing
# space after the column names and after every atom line).
REAL_LAYOUT = (
    "ITEM: TIMESTEP\n"
    "40000\n"
    "ITEM: NUMBER OF ATOMS\n"
    "3\n"
    "ITEM: BOX BOUNDS pp pp fm\n"
    "-0.05 0.05\n"
    "-0.05 0.05\n"
    "0 0.15\n"
    "ITEM: ATOMS id type x y z radius \n"
    "65 1 0.00317223 -0.049046 0.00328758 0.002 \n"
    "36 1 0.0155481 -0.0500062 0.00199741 0.002 \n"
    "175 1 0.0242017 -0.0481914 0.00199723 0.002 \n"
)


def _atoms(n: int, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {
        "id": np.arange(1, n + 1),
        "type": rng.integers(1, 3, n),
        "x": rng.uniform(-0.1, 0.1, n),
        "y": rng.uniform(-0.1, 0.1, n),
        "z": rng.uniform(0.0, 0.1, n),
        "radius": np.full(n, 0.00215),
    }


def test_reads_the_engine_layout(tmp_path: Path) -> None:
    path = tmp_path / "d.liggghts"
    path.write_text(REAL_LAYOUT)
    snap = read_dump(path)
    assert snap.timestep == 40000
    assert snap.n_atoms == 3
    assert snap.columns == ["id", "type", "x", "y", "z", "radius"]
    assert snap.boundary == ("pp", "pp", "fm")
    np.testing.assert_array_equal(snap.box, [[-0.05, 0.05], [-0.05, 0.05], [0.0, 0.15]])
    np.testing.assert_array_equal(snap["id"], [65, 36, 175])
    assert snap.atoms["id"].dtype == np.int64
    np.testing.assert_array_equal(snap["y"], [-0.049046, -0.0500062, -0.0481914])
    np.testing.assert_array_equal(snap["radius"], [0.002] * 3)


def test_round_trip_of_written_dump(tmp_path: Path) -> None:
    atoms = _atoms(500)
    path = tmp_path / "d.liggghts"
    write_dump(path, atoms, timestep=123)
    snap = read_dump(path)
    assert snap.timestep == 123 and snap.n_atoms == 500
    for name, values in atoms.items():
        np.testing.assert_allclose(snap[name], values, rtol=1e-8)


def test_columns_in_other_order_with_extra_columns(tmp_path: Path) -> None:
    base = _atoms(50)
    rng = np.random.default_rng(1)
    shuffled = {"radius": base["radius"], "vx": rng.normal(size=50), "z": base["z"],
                "f_force[2]": rng.normal(size=50), "type": base["type"], "y": base["y"], "id": base["id"],
                "x": base["x"], "c_ke": rng.random(50)}
    path = tmp_path / "d.liggghts"
    write_dump(path, shuffled)
    snap = read_dump(path)
    assert snap.columns == list(shuffled)
    np.testing.assert_allclose(snap["x"], base["x"], rtol=1e-8)
    np.testing.assert_allclose(snap["f_force[2]"], shuffled["f_force[2]"], rtol=1e-8)
    sub = read_dump(path, columns=["z", "x"])
    assert sub.columns == ["z", "x"]
    np.testing.assert_allclose(sub["z"], base["z"], rtol=1e-8)


def _multi(path: Path) -> list[dict[str, np.ndarray]]:
    snaps = [_atoms(n, seed=n) for n in (40, 60, 80)]
    for i, atoms in enumerate(snaps):
        write_dump(path, atoms, timestep=1000 * (i + 1), append=i > 0)
    return snaps


def test_multi_snapshot_first_last_and_all(tmp_path: Path) -> None:
    path = tmp_path / "d.liggghts"
    snaps = _multi(path)
    first = read_dump(path)
    assert (first.timestep, first.n_atoms) == (1000, 40)
    np.testing.assert_allclose(first["x"], snaps[0]["x"], rtol=1e-8)
    last = read_last_snapshot(path)
    assert (last.timestep, last.n_atoms) == (3000, 80)
    np.testing.assert_allclose(last["z"], snaps[2]["z"], rtol=1e-8)
    assert [s.timestep for s in iter_snapshots(path)] == [1000, 2000, 3000]
    assert [s.n_atoms for s in iter_snapshots(path, columns=["id"])] == [40, 60, 80]


def test_last_snapshot_does_not_parse_earlier_ones(tmp_path: Path) -> None:
    path = tmp_path / "d.liggghts"
    _multi(path)
    # Spoil an atom line of the first snapshot: only a reader that parses it would fail.
    text = path.read_text().splitlines(keepends=True)
    text[12] = "garbage here\n"
    path.write_text("".join(text))
    assert read_last_snapshot(path).timestep == 3000
    with pytest.raises(DemcalError, match="malformed"):
        read_dump(path)


def test_optional_units_and_time_items(tmp_path: Path) -> None:
    path = tmp_path / "d.liggghts"
    block = REAL_LAYOUT.replace("ITEM: TIMESTEP\n", "ITEM: UNITS\nsi\nITEM: TIME\n0.4\nITEM: TIMESTEP\n")
    path.write_text(block + block.replace("40000", "50000"))
    assert read_last_snapshot(path).timestep == 50000
    assert read_dump(path).timestep == 40000


def test_triclinic_box(tmp_path: Path) -> None:
    path = tmp_path / "d.liggghts"
    tilted = "BOX BOUNDS xy xz yz pp pp ff\n-0.05 0.05 0.01\n-0.05 0.05 0\n0 0.15 0"
    path.write_text(REAL_LAYOUT.replace("BOX BOUNDS pp pp fm\n-0.05 0.05\n-0.05 0.05\n0 0.15", tilted))
    snap = read_dump(path)
    assert snap.triclinic and snap.boundary == ("pp", "pp", "ff")
    assert snap.box[0, 2] == pytest.approx(0.01)


def test_gzip_dump(tmp_path: Path) -> None:
    plain = tmp_path / "d.liggghts"
    _multi(plain)
    packed = tmp_path / "d.liggghts.gz"
    packed.write_bytes(gzip.compress(plain.read_bytes()))
    assert read_last_snapshot(packed).n_atoms == 80
    assert read_dump(packed).n_atoms == 40


def test_zero_atoms(tmp_path: Path) -> None:
    path = tmp_path / "d.liggghts"
    path.write_text(REAL_LAYOUT.split("65 1")[0].replace("\n3\n", "\n0\n"))
    snap = read_dump(path)
    assert snap.n_atoms == 0 and snap.columns == ["id", "type", "x", "y", "z", "radius"]


@pytest.mark.parametrize("setup, message", [
    (lambda p: None, "not found"),
    (lambda p: p.write_text(""), "empty"),
    (lambda p: p.mkdir(), "not a file"),
    (lambda p: p.write_text("step temp\n1 2\n"), "not a LIGGGHTS dump"),
])
def test_missing_empty_or_foreign_file(tmp_path: Path, setup, message: str) -> None:
    path = tmp_path / "d.liggghts"
    setup(path)
    with pytest.raises(DemcalError, match=message):
        read_dump(path)


def test_missing_columns_are_named(tmp_path: Path) -> None:
    path = tmp_path / "d.liggghts"
    atoms = _atoms(10)
    del atoms["radius"], atoms["y"]
    write_dump(path, atoms)
    with pytest.raises(DemcalError, match=r"y, radius.*id type x z"):
        read_dump(path)
    with pytest.raises(DemcalError, match="vx"):
        read_dump(path, columns=["vx"], required=())
    assert read_dump(path, required=()).columns == ["id", "type", "x", "z"]


@pytest.mark.parametrize("cut, message", [
    (lambda t: t[: t.rindex("0.00199741")], "truncated"),  # killed mid-line
    # a whole line missing
    (lambda t: t[: t.index("175 1")], "truncated: header says 3 atoms, the file holds 2"),
    (lambda t: t[: t.index("-0.05 0.05")], "truncated"),  # inside the header
    (lambda t: t[: t.index("ITEM: ATOMS")], "truncated"),
])
def test_truncated_file(tmp_path: Path, cut, message: str) -> None:
    path = tmp_path / "d.liggghts"
    path.write_text(cut(REAL_LAYOUT))
    with pytest.raises(DemcalError, match=message):
        read_dump(path)


def test_truncated_last_snapshot_of_many(tmp_path: Path) -> None:
    path = tmp_path / "d.liggghts"
    _multi(path)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) - 100])
    with pytest.raises(DemcalError, match=r"timestep 3000.*truncated"):
        read_last_snapshot(path)
    assert read_dump(path).timestep == 1000


@pytest.mark.parametrize("edit, message", [
    (lambda t: t.replace("0.0155481", "0.01x55"), "malformed atom lines"),
    (lambda t: t.replace("36 1 0.0155481", "36 1 9 0.0155481"), r"malformed atom lines.*fields"),
    (lambda t: t.replace("0.0155481 ", ""), "missing or NaN value in column 'radius' at atom line 2"),
    (lambda t: t.replace("0.0155481", "nan"), "NaN value in column 'x' at atom line 2"),
    (lambda t: t.replace("\n3\n", "\nthree\n"), "NUMBER OF ATOMS is 'three'"),
    (lambda t: t.replace("\n3\n", "\n2\n"), "header says 2 atoms, the snapshot has 3"),
    (lambda t: t.replace("-0.05 0.05\n", "-0.05\n", 1), "x box bounds"),
    (lambda t: t.replace("ITEM: ATOMS id type x y z radius", "ITEM: ATOMS"), "names no columns"),
    (lambda t: t.replace("ITEM: ATOMS id type", "ITEM: ATOMS id id"), "repeats a column"),
    (lambda t: t.replace("ITEM: NUMBER OF ATOMS", "ITEM: NUMBER OF BEES"), "unknown dump header item"),
])
def test_malformed_file(tmp_path: Path, edit, message: str) -> None:
    path = tmp_path / "d.liggghts"
    path.write_text(edit(REAL_LAYOUT))
    with pytest.raises(DemcalError, match=message):
        read_dump(path)


DECK = """\
atom_style granular
atom_modify map array
boundary p p fm
newton off
communicate single vel yes
units si
region domain block -0.05 0.05 -0.05 0.05 0 0.15 units box
create_box 1 domain
neighbor 0.002 bin
neigh_modify delay 0
fix m1 all property/global youngsModulus peratomtype 5e6
fix m2 all property/global poissonsRatio peratomtype 0.4
fix m3 all property/global coefficientRestitution peratomtypepair 1 0.5
fix m4 all property/global coefficientFriction peratomtypepair 1 0.5
pair_style gran model hertz tangential history
pair_coeff * *
timestep 1e-5
fix gravi all gravity 9.81 vector 0.0 0.0 -1.0
fix zwall all wall/gran model hertz tangential history primitive type 1 zplane 0.0
region ins block -0.04 0.04 -0.04 0.04 0.02 0.14 units box
fix pts all particletemplate/sphere 15485863 atom_type 1 density constant 2500 radius constant 0.002
fix pdd all particledistribution/discrete 32452843 1 pts 1.0
fix ins all insert/pack seed 49979687 distributiontemplate pdd maxattempt 200 insert_every once &
    overlapcheck yes all_in yes region ins particles_in_region 200
fix integr all nve/sphere
thermo 1000
run 1
dump d1 all custom 10000 dump.liggghts id type x y z radius
run 30000
"""


@pytest.mark.engine
@pytest.mark.skipif(shutil.which("liggghts") is None, reason="liggghts not installed")
def test_reads_a_real_engine_dump(tmp_path: Path) -> None:
    (tmp_path / "in.deck").write_text(DECK)
    with open(tmp_path / "out.txt", "w") as out:  # `-screen none` crashes this build; redirect instead
        subprocess.run(["liggghts", "-in", "in.deck"], cwd=tmp_path, stdout=out, stderr=subprocess.STDOUT,
                       check=True, timeout=120)
    path = tmp_path / "dump.liggghts"
    steps = [s.timestep for s in iter_snapshots(path)]
    assert len(steps) >= 3 and steps == sorted(steps)
    last = read_last_snapshot(path)
    assert last.timestep == steps[-1] and last.n_atoms == 200
    assert last.columns == ["id", "type", "x", "y", "z", "radius"]
    assert sorted(last["id"]) == list(range(1, 201))
    np.testing.assert_allclose(last["radius"], 0.002)
    # Poured spheres have come to rest on the floor: centres at least about one radius above it.
    assert last["z"].min() > 0.0015 and last["z"].max() < 0.15
