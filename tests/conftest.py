"""Shared fixtures: small study files and the real LIGGGHTS engine."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

from demcal.engine.binary import Engine, find_engine
from demcal.errors import DemcalError

# The paper's stalk and steel (its Table 1), as every test study uses them.
MATERIALS = """
[materials.stalk]
density = 1642.0
poisson_ratio = 0.4
shear_modulus = 5.52e6

[materials.steel]
density = 7810.0
poisson_ratio = 0.3
shear_modulus = 2.07e11
"""

# Head of a bending study of a short stalk (50 mm on a 40 mm span) that runs in seconds; tests append
# further [bending] keys.
SHORT_BENDING = """
[study]
name = "bend-short"
experiment = "bending"
""" + MATERIALS + """
[contacts.stalk-steel]
restitution = 0.5
static_friction = 0.7

[bending]
span = 0.040
length = 0.050"""
# The bond-stiffness stage as shipped (studies/bending/stage.toml), after its [stage] study line.
BENDING_STAGE = """response = "slope_force_N"
steps = ["bracket", "response_surface", "optimise", "validate"]

[factors]
"conditions.bond_normal_stiffness" = [1e8, 1.1e9]
"conditions.bond_tangential_stiffness" = [1e8, 1.1e9]

[response_surface]
kind = "ccd"
center = 5

[optimise]

[validate]
"""

SMALL_STUDY = """
[study]
name = "{name}"
experiment = "repose"
seeds = {seeds}

{materials}
[contacts.stalk-stalk]
restitution = 0.551
static_friction = 0.797
rolling_friction = 0.079

[contacts.stalk-steel]
restitution = 0.5
static_friction = 0.7
rolling_friction = 0.1

[physics]
rolling_friction_model = "epsd2"

[numerics]
settle_velocity = 0.02
max_fill_time = 0.8
max_settle_time = 1.0
{numerics}

[repose]
cylinder_inner_diameter = {diameter}
cylinder_height = {height}
segments = {segments}
lift_speed = 0.1
plate_size = 0.3
{extra}
"""


def small_study_text(name: str = "small", seeds: str = "[1]", segments: int = 100,
                     diameter: float = 0.05, height: float = 0.15, numerics: str = "",
                     extra: str = "") -> str:
    """A study of about 100 segments that LIGGGHTS runs in well under a minute."""
    return SMALL_STUDY.format(materials=MATERIALS, name=name, seeds=seeds, segments=segments, diameter=diameter,
                              height=height, numerics=numerics, extra=extra)


def demcal_cli(*args: str, cwd: Path | None = None, timeout: float = 1800) -> subprocess.CompletedProcess:
    """`demcal ARGS...` in a process of its own (as a user runs it), its output captured."""
    return subprocess.run([sys.executable, "-m", "demcal.cli", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=cwd)


@pytest.fixture
def write_study(tmp_path: Path):
    def write(text: str | None = None, filename: str = "study.toml", **kw) -> Path:
        path = tmp_path / filename
        path.write_text(text if text is not None else small_study_text(**kw))
        return path

    return write


@pytest.fixture(scope="session")
def engine() -> Engine:
    """The real LIGGGHTS. Missing engine: skip locally, fail in CI (where make installs it)."""
    try:
        return find_engine()
    except DemcalError as err:
        if os.environ.get("CI"):
            raise
        pytest.skip(str(err))


SLURM_SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "slurm-cluster.sh"


def _cluster_up(conf: str) -> bool:
    try:
        out = subprocess.run(["sinfo", "-h", "-o", "%t"], env={**os.environ, "SLURM_CONF": conf},
                             capture_output=True, text=True, timeout=20)
    except (OSError, subprocess.TimeoutExpired):
        return False
    return out.returncode == 0 and any(s in out.stdout for s in ("idle", "mix", "alloc"))


@pytest.fixture(scope="session")
def cluster():
    """A running single-node cluster: the one SLURM_CONF points at (`make test-slurm` starts it), or
    one started here with scripts/slurm-cluster.sh and stopped at the end. Skips when not root or
    when Slurm cannot be installed."""
    conf = os.environ.get("SLURM_CONF")
    if conf and _cluster_up(conf):
        yield Path(conf).parent
        return
    folder = Path(tempfile.mkdtemp(prefix="demcal-slurm-"))
    folder.chmod(0o755)  # munged, running as user munge, must reach its socket in there
    started = time.perf_counter()
    proc = subprocess.run(["bash", str(SLURM_SCRIPT), "start", str(folder)], capture_output=True, text=True,
                          timeout=300)
    if proc.returncode in (4, 5):  # not root / Slurm not installable: not a failure of demcal
        shutil.rmtree(folder, ignore_errors=True)
        pytest.skip(f"no test cluster: {proc.stderr.strip().splitlines()[-1]}")
    assert proc.returncode == 0, proc.stderr
    print(f"\ntest cluster started in {time.perf_counter() - started:.2f} s ({proc.stderr.strip()})")
    old = os.environ.get("SLURM_CONF")
    os.environ["SLURM_CONF"] = str(folder / "slurm.conf")
    try:
        yield folder
    finally:
        subprocess.run(["bash", str(SLURM_SCRIPT), "stop", str(folder)], capture_output=True, timeout=120)
        if old is None:
            os.environ.pop("SLURM_CONF", None)
        else:
            os.environ["SLURM_CONF"] = old
        shutil.rmtree(folder, ignore_errors=True)


def foreground_signals() -> None:
    """For a batch started as a shell job (`preexec_fn`): Ctrl-C's SIGINT at its default. A suite
    started in the background by a shell without job control inherits SIGINT ignored, and so would
    the batch (as a background job should); the tests mean a foreground job's Ctrl-C."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
