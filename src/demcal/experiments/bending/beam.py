"""Beam theory for three-point bending, and the equivalent beam of the discrete stalk.

Three-point bending of a simply supported beam of span S under a midspan force F (Timoshenko):

    delta = F S^3 / (48 EI) + F S / (4 kappa G A),

the first term from bending, the second from shear; the shear term matters for short spans
(it scales as (h / S)^2 relative to the bending term).

The discrete stalk is a lattice of central springs (see `stalk` and `bond_stiffness`). Its wall is
built of cells one ring spacing a long and one chord c wide, each with one axial spring k_a, one ring
spring k_c and two diagonals k_d of length d = sqrt(a^2 + c^2) (plus its share of the ring chords,
which add to the hoop stiffness only). For an axial strain e_a, a hoop strain
e_c and a shear strain g, the strain energy of one cell is

    W = 1/2 k_a (e_a a)^2 + 1/2 k_c (e_c c)^2 + k_d (e_a a^2 + e_c c^2)^2 / d^2 + k_d g^2 a^2 c^2 / d^2.

In bending the hoop direction is free (the ring may change its radius), so e_c takes the value that
minimises W: the relaxed axial stiffness of one column of cells is k_eff = (M11 - M12^2 / M22) / a^2
with M11 = k_a a^2 + 2 k_d a^4/d^2, M22 = k_c c^2 + 2 k_d c^4/d^2, M12 = 2 k_d a^2 c^2/d^2.
The shear stiffness of one column is k_s = 2 k_d c^2 / d^2.
A layer of n columns at radius R then has

    EI = k_eff a sum(z_k^2) = k_eff a n R^2 / 2,     EA = k_eff a n,     kappa G A = k_s a n / 2,

the last one being the thin-walled tube's shear area (half the wall area). Layers add up; the axis
line of a solid rod adds only to EA. Bond moments, which EDEM's bonds also carry, are absent here:
for a bond of radius R_b they would add a fraction of about R_b^2 / (4 R^2) to EI.

All quantities are SI: N, m, N m^2, Pa.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from demcal.errors import DemcalError
from demcal.experiments.bending.bond_stiffness import BondStiffness, ring_chord, spring_constants
from demcal.experiments.bending.stalk import Stalk


@dataclass(frozen=True)
class LatticeCell:
    """Stiffness of one column of wall cells: relaxed and hoop-constrained axial, and shear (N/m)."""

    k_axial_relaxed: float
    k_axial_constrained: float
    k_shear: float


def lattice_cell(k_axial: float, k_ring: float, k_diagonal: float, a: float, c: float,
                 chord_hoop: float = 0.0) -> LatticeCell:
    """Column stiffnesses of a wall cell with springs k_axial, k_ring, k_diagonal (N/m); a, c in m.

    chord_hoop: sum over the cell's chord bonds of k_m c_m^2 (N m), their share of the hoop stiffness
    (a uniform hoop strain e_c stretches a chord of length c_m by e_c c_m).
    """
    d2 = a * a + c * c
    m11 = k_axial * a**2 + 2 * k_diagonal * a**4 / d2
    m22 = k_ring * c**2 + chord_hoop + 2 * k_diagonal * c**4 / d2
    m12 = 2 * k_diagonal * a**2 * c**2 / d2
    return LatticeCell(k_axial_relaxed=(m11 - m12**2 / m22) / a**2, k_axial_constrained=m11 / a**2,
                       k_shear=2 * k_diagonal * c**2 / d2)


@dataclass(frozen=True)
class EquivalentBeam:
    """Section properties of a beam that bends like the discrete stalk."""

    EI: float  # bending stiffness, N m^2
    EA: float  # axial stiffness, N
    kGA: float  # shear stiffness kappa G A, N
    mass_per_length: float  # kg/m

    def deflection(self, force: float, span: float) -> float:
        """Midspan deflection (m) under a midspan force (N) on a simply supported span (m)."""
        return three_point_deflection(force, span, self.EI, self.kGA)

    def stiffness(self, span: float) -> float:
        """Force per midspan deflection F/delta (N/m) on a span (m), bending and shear."""
        return 1.0 / three_point_deflection(1.0, span, self.EI, self.kGA)

    def first_frequency(self, span: float) -> float:
        """First bending eigenfrequency (Hz) of the simply supported span (Euler-Bernoulli)."""
        return simply_supported_frequency(self.EI, self.mass_per_length, span)


def equivalent_beam(stalk: Stalk, stiffness: BondStiffness, density: float) -> EquivalentBeam:
    """Equivalent beam of a stalk with given bond stiffness and particle density (kg/m^3)."""
    k = spring_constants(stalk, stiffness)
    r0 = stalk.rest_lengths()
    a = stalk.ring_spacing
    EI = EA = kGA = 0.0
    for lay, (radius, count) in enumerate(stalk.layers):
        c = ring_chord(radius, count)

        def first(cls: str, lay: int = lay) -> float:
            sel = (stalk.bond_class == cls) & (stalk.layer[stalk.bonds[:, 0]] == lay) & (
                stalk.layer[stalk.bonds[:, 1]] == lay)
            return float(k[np.flatnonzero(sel)[0]])

        # Chords of this layer's rings, shared out per particle (each particle is one column).
        in_layer = (stalk.layer[stalk.bonds[:, 0]] == lay) & (stalk.layer[stalk.bonds[:, 1]] == lay)
        chords = np.flatnonzero((stalk.bond_class == "chord") & in_layer)
        n_in_layer = int(np.sum(stalk.layer == lay))
        chord_hoop = float(np.sum(k[chords] * r0[chords] ** 2)) / n_in_layer if len(chords) else 0.0
        cell = lattice_cell(first("axial"), first("ring"), first("diagonal"), a, c, chord_hoop)
        phi = 2 * math.pi * np.arange(count) / count
        sum_z2 = float(np.sum((radius * np.sin(phi)) ** 2))
        EI += cell.k_axial_relaxed * a * sum_z2
        EA += cell.k_axial_relaxed * a * count
        kGA += cell.k_shear * a * float(np.sum(np.cos(phi) ** 2))
    if np.any(stalk.layer == -1):
        EA += stiffness.normal * stiffness.area * a
    n_rings = int(stalk.ring.max()) + 1
    r = stalk.geometry.particle_radius
    mass = stalk.n_particles * density * 4.0 / 3.0 * math.pi * r**3
    return EquivalentBeam(EI=EI, EA=EA, kGA=kGA, mass_per_length=mass / (n_rings * a))


def three_point_deflection(force: float, span: float, EI: float, kGA: float | None = None) -> float:
    """Midspan deflection (m) of a simply supported beam under a midspan force: bending + shear.

    kGA=None leaves out the shear term (Euler-Bernoulli).
    """
    if span <= 0 or EI <= 0:
        raise DemcalError(f"beam needs span > 0 and EI > 0 (got {span}, {EI})")
    delta = force * span**3 / (48.0 * EI)
    if kGA is not None:
        delta += force * span / (4.0 * kGA)
    return delta


def tube_second_moment(outer_diameter: float, wall_thickness: float | None) -> float:
    """Second moment of area I (m^4) of a round tube; wall_thickness None or >= D/2: solid rod."""
    D = outer_diameter
    d = 0.0 if wall_thickness is None or wall_thickness >= D / 2 else D - 2 * wall_thickness
    return math.pi * (D**4 - d**4) / 64.0


def tube_shear_coefficient(outer_diameter: float, wall_thickness: float | None, poisson: float) -> float:
    """Timoshenko shear coefficient of a round tube (Cowper 1966): 6/7 for a solid rod at nu = 0,
    about 1/2 for a thin wall."""
    D = outer_diameter
    d = 0.0 if wall_thickness is None or wall_thickness >= D / 2 else D - 2 * wall_thickness
    m2 = (d / D) ** 2
    nu = poisson
    return 6 * (1 + nu) * (1 + m2) ** 2 / ((7 + 6 * nu) * (1 + m2) ** 2 + (20 + 12 * nu) * m2)


def simply_supported_frequency(EI: float, mass_per_length: float, span: float) -> float:
    """First eigenfrequency (Hz) of a simply supported Euler-Bernoulli beam: pi/(2 S^2) sqrt(EI/mu)."""
    return math.pi / (2.0 * span**2) * math.sqrt(EI / mass_per_length)


def modulus_from_stiffness(force: float, deflection: float, span: float, outer_diameter: float,
                           wall_thickness: float | None) -> float:
    """Young's modulus (Pa) of a tube that gives `force` at midspan `deflection` (bending only)."""
    return force * span**3 / (48.0 * deflection * tube_second_moment(outer_diameter, wall_thickness))
