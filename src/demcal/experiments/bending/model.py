"""Everything one bending run needs, derived from the stalk, the rig, the materials and the numerics.

`BendingModel.build()` returns a `BendingRun`: the stalk with its bond types, the rig placement, the
timestep, the mass scaling, the damping, the stop criterion and the template context of
`templates/bending.lmp.j2`, plus the input files (data file and meshes).

Quasi-static loading. The force at a given deflection is a static property, but the indenter moves at
the test speed, so the run must be slow compared with the stalk's first bending mode (frequency f1,
period 1/f1). The number of first-mode periods until the target deflection is reached,
Q = f1 t_target, measures this. Scaling the particle density by s changes f1 by 1/sqrt(s) and the
stable timestep by sqrt(s), so the number of steps to the target is proportional to Q and
independent of the bond stiffness. With ``mass_scaling = "auto"`` the density is scaled so that
Q equals `quasi_static_periods`; a number sets s directly. The scaling factor, Q, f1 and the timestep
are recorded in the run's record (`BendingRun.record`). Gravity is off by default: its preload is
negligible for a stalk as stiff as a real one (sag under self-weight ~ 1e-5 m over 150 mm), and it
would be scaled with the mass.

Damping. A mass-proportional viscous damping (`fix viscous`, F = -gamma v on every particle) with
gamma = 2 zeta omega1 m gives the first bending mode the damping ratio zeta (default 0.3, light):
it removes the ringing left by the start of the loading. At a constant loading speed it adds a
nearly constant drag of about zeta / (pi Q) of the force at the target deflection, which the slope of
the linear fit does not see.

Timestep. The stiffest particle has the sum of its bond spring constants k_sum, plus, if it touches
a support or the indenter, the Hertz contact stiffness dF/d(overlap) = 1.5 F / overlap at the force
expected at the stop deflection (taken as carried by one contact: an upper bound). The highest
frequency is below sqrt(2 k_sum / m) (Gershgorin), velocity Verlet is stable below 2 / omega_max, and
the timestep is `timestep_fraction` of that bound. The Rayleigh time, the usual criterion for
granular flows, is not used: it describes waves through many particles of the contact material in
contact with one another, not a bonded lattice resting on a few soft contacts, and with the light
particles of the automatic mass scaling it would make soft stalks cost ten times more steps. It is
recorded, and the deck's `fix check/timestep/gran` reports the timestep against it.

SI units throughout.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np

from demcal.core.physics import rayleigh_time, youngs_modulus
from demcal.errors import DemcalError
from demcal.experiments.bending.beam import EquivalentBeam, equivalent_beam
from demcal.experiments.bending.bond_stiffness import BondStiffness, BondType, bond_types, spring_constants
from demcal.experiments.bending.datafile import data_file_text
from demcal.experiments.bending.rig import RigGeometry, RigPlacement, place_rig, rig_meshes
from demcal.experiments.bending.stalk import Stalk, StalkGeometry, build_stalk

DATA_FILE = "stalk.data"
CURVE_FILE = "force_deflection.csv"


@dataclass(frozen=True)
class Material:
    """Density (kg/m^3), Poisson's ratio and shear modulus (Pa)."""

    density: float
    poisson: float
    shear_modulus: float

    @property
    def youngs_modulus(self) -> float:
        """Young's modulus (Pa) from G and nu (`core.physics.youngs_modulus`)."""
        return youngs_modulus({"shear_modulus": self.shear_modulus, "poisson_ratio": self.poisson})


@dataclass(frozen=True)
class Numerics:
    """Numerical settings of the bending run (see the module docstring)."""

    timestep_fraction: float = 0.4
    mass_scaling: float | str = "auto"
    quasi_static_periods: float = 3.0
    damping_ratio: float = 0.3
    ramp_fraction: float = 0.25  # ramp time as a fraction of target deflection / speed
    stop_factor: float = 1.3  # the run stops at this multiple of the target deflection
    time_cap_factor: float = 4.0  # hard cap on simulated time, multiple of the expected time
    output_points: int = 300  # force-deflection rows up to the stop deflection
    gravity: bool = False
    skin: float = 0.25e-3

    def __post_init__(self) -> None:
        if isinstance(self.mass_scaling, str):
            if self.mass_scaling != "auto":
                raise DemcalError(f"bending mass_scaling must be 'auto' or a number > 0, "
                                  f"got {self.mass_scaling!r}")
        elif not self.mass_scaling > 0:
            raise DemcalError(f"bending mass_scaling must be > 0, got {self.mass_scaling}")
        if not 0 < self.timestep_fraction <= 0.5:
            raise DemcalError(f"bending timestep_fraction must be in (0, 0.5], got {self.timestep_fraction}")
        if not 0 <= self.damping_ratio < 1:
            raise DemcalError(f"bending damping_ratio must be in [0, 1), got {self.damping_ratio}")
        if not self.quasi_static_periods > 0:
            raise DemcalError("bending quasi_static_periods must be > 0")
        if not 0 < self.ramp_fraction < 1:
            raise DemcalError(f"bending ramp_fraction must be in (0, 1), got {self.ramp_fraction}")
        if not self.stop_factor > 1:
            raise DemcalError(f"bending stop_factor must be > 1, got {self.stop_factor}")


@dataclass(frozen=True)
class Contact:
    """Stalk-steel contact: restitution and static friction."""

    restitution: float = 0.5
    friction: float = 0.7


@dataclass(frozen=True)
class BendingModel:
    """Inputs of one bending run: stalk, rig, bond stiffness, materials, contact, test and numerics."""

    geometry: StalkGeometry
    rig: RigGeometry
    stiffness: BondStiffness
    stalk_material: Material
    steel: Material
    contact: Contact = field(default_factory=Contact)
    speed: float = 10e-3  # indenter speed, m/s
    target_deflection: float = 0.5e-3  # m
    numerics: Numerics = field(default_factory=Numerics)

    def build(self) -> BendingRun:
        """Derive the run (raises DemcalError for an impossible set-up)."""
        if not self.speed > 0:
            raise DemcalError(f"bending speed must be > 0 m/s, got {self.speed}")
        if not self.target_deflection > 0:
            raise DemcalError(f"bending target deflection must be > 0 m, got {self.target_deflection}")
        return BendingRun(self)


def hertz_overlap(force: float, radius: float, e_star: float) -> float:
    """Hertz overlap (m) of a sphere of `radius` on a flat under `force` (N), effective modulus e_star."""
    return (9.0 * force**2 / (16.0 * radius * e_star**2)) ** (1.0 / 3.0)


class BendingRun:
    """The derived set-up of one run; see the module docstring for the choices."""

    def __init__(self, model: BendingModel) -> None:
        self.model = model
        m, nm = model, model.numerics
        g = m.geometry
        self.stalk: Stalk = build_stalk(g)
        self.bond_type_of, self.bond_table = bond_types(self.stalk, m.stiffness)
        self.placement: RigPlacement = place_rig(self.stalk, m.rig)
        beam_real: EquivalentBeam = equivalent_beam(self.stalk, m.stiffness, m.stalk_material.density)
        self.beam = beam_real

        speed, target = m.speed, m.target_deflection
        self.ramp_time = nm.ramp_fraction * target / speed
        # During the smooth ramp the indenter covers half the distance it would at full speed.
        self.target_time = target / speed + 0.5 * self.ramp_time
        f1_real = beam_real.first_frequency(m.rig.span)
        if nm.mass_scaling == "auto":
            self.mass_scale = (f1_real * self.target_time / nm.quasi_static_periods) ** 2
        else:
            self.mass_scale = float(nm.mass_scaling)
        self.density = m.stalk_material.density * self.mass_scale
        self.f1 = f1_real / math.sqrt(self.mass_scale)
        self.quasi_static_periods = self.f1 * self.target_time

        r = g.particle_radius
        self.particle_mass = self.density * 4.0 / 3.0 * math.pi * r**3
        # Expected force at the stop deflection, and the indenter travel it takes including the Hertz
        # overlaps at the indenter and the supports (each taken as one particle contact: an upper bound).
        self.stop_deflection = nm.stop_factor * target
        f_stop = beam_real.stiffness(m.rig.span) * self.stop_deflection
        e1, e2 = m.stalk_material, m.steel
        e_star = 1.0 / ((1 - e1.poisson**2) / e1.youngs_modulus + (1 - e2.poisson**2) / e2.youngs_modulus)
        overlap = hertz_overlap(f_stop, r, e_star)
        self.expected_travel = self.stop_deflection + overlap + hertz_overlap(f_stop / 2, r, e_star)
        # Stiffest particle: its bonds plus a wall contact carrying the whole force (dF/dd = 1.5 F/d).
        k = spring_constants(self.stalk, m.stiffness)
        k_sum = np.zeros(self.stalk.n_particles)
        np.add.at(k_sum, self.stalk.bonds[:, 0], k)
        np.add.at(k_sum, self.stalk.bonds[:, 1], k)
        self.k_contact = 1.5 * f_stop / overlap
        omega_max = math.sqrt(2.0 * (float(k_sum.max()) + self.k_contact) / self.particle_mass)
        self.dt_bound = 2.0 / omega_max
        self.dt_rayleigh = rayleigh_time(r, self.density, m.stalk_material.shear_modulus, m.stalk_material.poisson)
        self.timestep = nm.timestep_fraction * self.dt_bound
        self.gamma = 2.0 * nm.damping_ratio * (2.0 * math.pi * self.f1) * self.particle_mass

        expected_time = self.expected_travel / speed + 0.5 * self.ramp_time
        self.time_cap = nm.time_cap_factor * expected_time
        self.expected_steps = expected_time / self.timestep
        stop_time = self.target_time * nm.stop_factor
        self.output_every = max(1, round(stop_time / nm.output_points / self.timestep))
        self.check_every = max(self.output_every, round(0.02 * expected_time / self.timestep))
        self.max_chunks = math.ceil(self.time_cap / (self.check_every * self.timestep))
        self.box = self._box()

    def _box(self) -> tuple[tuple[float, float], tuple[float, float], tuple[float, float]]:
        m, p = self.model, self.placement
        r = m.geometry.particle_radius
        xext = max(float(np.abs(self.stalk.positions[:, 0]).max()) + r,
                   m.rig.span / 2 + m.rig.support_radius) + 2e-3
        yext = max(m.geometry.outer_diameter, m.rig.rod_length) / 2 + 2e-3
        zlo = p.z_support - m.rig.support_radius - 2e-3
        zhi = p.z_indenter + m.rig.indenter_radius + 2e-3 + 2 * self.expected_travel
        # Particles must stay inside a fixed boundary; the stalk bends down by a few deflections only.
        zlo = min(zlo, -m.geometry.outer_diameter - 10 * self.stop_deflection)
        return ((-xext, xext), (-yext, yext), (zlo, zhi))

    def stations(self) -> dict[str, tuple[float, float, float]]:
        """Slices of particles (x range, m) whose centre of mass gives the deflection, and its initial
        height: the ring(s) nearest midspan and nearest each support (both rings when two are equally
        near, so the groups are symmetric about the midspan)."""
        pos = self.stalk.positions
        a = self.stalk.ring_spacing
        rings = np.unique(pos[:, 0])
        out: dict[str, tuple[float, float, float]] = {}
        for name, x0 in (("mid", 0.0), ("left", self.placement.x_left), ("right", self.placement.x_right)):
            dist = np.abs(rings - x0)
            chosen = rings[dist <= dist.min() + 1e-3 * a]
            sel = (pos[:, 0] >= chosen.min() - 0.25 * a) & (pos[:, 0] <= chosen.max() + 0.25 * a)
            out[name] = (float(chosen.min() - 0.25 * a), float(chosen.max() + 0.25 * a),
                         float(pos[sel, 2].mean()))
        return out

    def files(self) -> dict[str, str]:
        """Input files other than the deck: the stalk data file and the rig meshes."""
        files = {DATA_FILE: data_file_text(self.stalk, self.bond_type_of, len(self.bond_table),
                                           self.density, self.box)}
        files.update(dict(self.meshes.values()))
        return files

    @cached_property
    def meshes(self) -> dict[str, tuple[str, str]]:
        """The rig's meshes by role: (file name, STL text)."""
        return rig_meshes(self.model.rig, self.placement)

    def context(self) -> dict[str, Any]:
        """Template context of `bending.lmp.j2`; every value is a number or a fixed identifier."""
        m = self.model
        st = self.stations()
        return {
            "data_file": DATA_FILE,
            "curve_file": CURVE_FILE,
            "meshes": {role: name for role, (name, _) in self.meshes.items()},
            "n_particles": self.stalk.n_particles,
            "n_bonds": len(self.stalk.bonds),
            "bond_types": [{"id": b.type_id, "cls": b.bond_class, "K": f"{b.K:.9g}", "r0": f"{b.r0:.9g}"}
                           for b in self.bond_table],
            "youngs_modulus": [f"{m.stalk_material.youngs_modulus:.9g}", f"{m.steel.youngs_modulus:.9g}"],
            "poisson_ratio": [f"{m.stalk_material.poisson:.9g}", f"{m.steel.poisson:.9g}"],
            "restitution": f"{m.contact.restitution:.9g}",
            "friction": f"{m.contact.friction:.9g}",
            "hard_particles": m.steel.youngs_modulus > 1e9 or m.stalk_material.youngs_modulus > 1e9,
            "soft_particles": min(m.steel.youngs_modulus, m.stalk_material.youngs_modulus) < 5e6,
            "timestep": f"{self.timestep:.9g}",
            "skin": f"{m.numerics.skin:.9g}",
            "gravity": m.numerics.gravity,
            "gamma": f"{self.gamma:.9g}",
            "speed": f"{m.speed:.9g}",
            "ramp_time": f"{self.ramp_time:.9g}",
            "stations": {k: [f"{v:.9g}" for v in vals] for k, vals in st.items()},
            "stop_deflection": f"{self.stop_deflection:.9g}",
            "output_every": self.output_every,
            "check_every": self.check_every,
            "max_chunks": self.max_chunks,
            "span": f"{m.rig.span:.9g}",
            "mass_scale": f"{self.mass_scale:.9g}",
        }

    def record(self) -> dict[str, float]:
        """Numbers a reader of the run needs to judge it (mass scaling, quasi-staticity, timestep)."""
        return {
            "n_particles": float(self.stalk.n_particles),
            "n_bonds": float(len(self.stalk.bonds)),
            "mass_scale": self.mass_scale,
            "first_mode_hz": self.f1,
            "quasi_static_periods": self.quasi_static_periods,
            "timestep_s": self.timestep,
            "timestep_bound_s": self.dt_bound,
            "contact_stiffness_N_per_m": self.k_contact,
            "rayleigh_time_s": self.dt_rayleigh,
            "damping_gamma_kg_per_s": self.gamma,
            "beam_EI_Nm2": self.beam.EI,
            "beam_kGA_N": self.beam.kGA,
            "beam_force_at_target_N": self.beam.stiffness(self.model.rig.span) * self.model.target_deflection,
            "expected_steps": self.expected_steps,
        }


__all__ = ["BendingModel", "BendingRun", "BondType", "Contact", "Material", "Numerics"]
