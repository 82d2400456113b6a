"""Derived set-up of a bending run: rig placement, mass scaling, timestep, stations, input files."""

from __future__ import annotations

import math

import numpy as np
import pytest

from demcal.errors import DemcalError
from demcal.experiments.bending.bond_stiffness import BondStiffness
from demcal.experiments.bending.datafile import count_lines
from demcal.experiments.bending.model import BendingModel, Material, Numerics
from demcal.experiments.bending.rig import RigGeometry
from demcal.experiments.bending.stalk import StalkGeometry


def _model(kn: float = 5e8, span: float = 0.04, length: float = 0.05, **numerics: float) -> BendingModel:
    return BendingModel(geometry=StalkGeometry(4.45e-3, 0.5e-3, length), rig=RigGeometry(span=span),
                        stiffness=BondStiffness(kn, kn, 0.5e-3),
                        stalk_material=Material(1642.0, 0.4, 5.52e6), steel=Material(7810.0, 0.3, 8e10),
                        numerics=Numerics(**numerics))


def _vertices(stl: str) -> np.ndarray:
    return np.array([[float(v) for v in line.split()[1:]] for line in stl.splitlines()
                     if line.strip().startswith("vertex")])


def test_rods_touch_the_stalk_without_overlap() -> None:
    run = _model().build()
    files = run.files()
    r = 0.5e-3
    pos = run.stalk.positions
    for role, x0, below in (("support_left", -0.02, True), ("support_right", 0.02, True),
                            ("indenter", 0.0, False)):
        name, text = run.meshes[role]
        assert files[name] == text and name.startswith("meshes/bending-")
        v = _vertices(text)
        centre_z = (v[:, 2].max() + v[:, 2].min()) / 2
        assert (v[:, 0].max() + v[:, 0].min()) / 2 == pytest.approx(x0, abs=1e-9)
        radius = (v[:, 2].max() - v[:, 2].min()) / 2
        gap = np.hypot(pos[:, 0] - x0, pos[:, 2] - centre_z) - radius - r
        assert gap.min() == pytest.approx(0.0, abs=2e-6)  # in contact, no overlap beyond faceting
        assert (centre_z < 0) == below
    assert count_lines(files["stalk.data"], "Atoms") == run.stalk.n_particles


def test_auto_mass_scaling_sets_quasi_static_periods_and_keeps_steps() -> None:
    soft, stiff = _model(5e8).build(), _model(5e10).build()
    for run in (soft, stiff):
        assert run.quasi_static_periods == pytest.approx(3.0)
    # Density follows the stiffness, so the timestep and the number of steps barely change.
    assert stiff.mass_scale == pytest.approx(100 * soft.mass_scale, rel=1e-9)
    assert stiff.expected_steps == pytest.approx(soft.expected_steps, rel=0.3)
    fixed = _model(5e8, mass_scaling=1.0).build()
    assert fixed.mass_scale == 1.0
    assert fixed.quasi_static_periods == pytest.approx(3.0 * math.sqrt(soft.mass_scale))


def test_damping_gamma_gives_the_first_mode_its_ratio() -> None:
    run = _model(damping_ratio=0.3).build()
    assert run.gamma / run.particle_mass == pytest.approx(2 * 0.3 * 2 * math.pi * run.f1)
    assert _model(damping_ratio=0.0).build().gamma == 0.0


def test_timestep_below_the_stability_bound() -> None:
    run = _model().build()
    assert run.timestep == pytest.approx(0.4 * run.dt_bound)
    k_axial = 5e8 * math.pi * 0.5e-3**2
    assert run.dt_bound < 2.0 / math.sqrt(2 * k_axial / run.particle_mass)


def test_stations_are_symmetric() -> None:
    run = _model(length=0.05).build()  # 50 rings: no ring at x = 0, two equally near
    st = run.stations()
    assert st["mid"][0] == pytest.approx(-st["mid"][1])
    assert st["left"][0] == pytest.approx(-st["right"][1])
    assert st["mid"][1] - st["mid"][0] == pytest.approx(1.5e-3)


def test_impossible_setups_are_refused() -> None:
    with pytest.raises(DemcalError, match="span"):
        _model(span=0.06, length=0.05).build()
    with pytest.raises(DemcalError):
        Numerics(mass_scaling="fast")
    with pytest.raises(DemcalError):
        Numerics(damping_ratio=1.5)
