"""From the per-unit-area bond stiffness of the paper (EDEM's bonding model) to harmonic springs.

The paper (and EDEM's "bonding" model, after Potyondy and Cundall's parallel bond) gives a bond a
normal and a tangential stiffness per unit area, k_n and k_t in N/m^3 (the paper prints N/m^2). A bond
of radius R_b has the cross-section A_b = pi R_b^2, and a relative displacement delta between its two
particles gives the force

    F_n = k_n A_b delta_n (along the bond),    F_t = k_t A_b delta_t (across it).

This LIGGGHTS build only has central springs (``bond_style harmonic``, energy E = K (r - r0)^2, so the
spring constant is dF/dr = 2 K). The stalk's lattice (see `stalk`) reproduces both stiffnesses:

- axial, ring and radial bonds are stretched along their length: spring constant k = k_n A_b;
- shear between two neighbouring rings (ring j+1 displaced by u around the circumference relative to
  ring j) does not stretch the axial bonds to first order. It stretches the X of diagonals: a diagonal
  of length d = sqrt(a^2 + c^2) (a: ring spacing, c: chord between ring neighbours) lengthens by
  u c / d and pulls back around the ring with k_d u c^2 / d^2. Each axial pair has two diagonals, so
  the lattice's shear stiffness per axial pair is 2 k_d c^2 / d^2. Setting it equal to the bond's
  k_t A_b gives

      k_d = k_t A_b d^2 / (2 c^2)      (= k_t A_b when c = a).

The diagonals also stretch when the stalk is stretched along its axis, so the lattice's axial
stiffness is more than k_n A_b (see `beam.lattice_cell`, which gives the equivalent beam). Reducing the
axial springs to compensate would make them negative for k_t > k_n (the paper's result), so it is not
done; `beam` accounts for it exactly instead.

LIGGGHTS gets K = k / 2 for every bond.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from demcal.errors import DemcalError
from demcal.experiments.bending.stalk import Stalk


@dataclass(frozen=True)
class BondStiffness:
    """Bond stiffness per unit area (N/m^3) and the bond radius R_b (m) that gives its area."""

    normal: float
    tangential: float
    bond_radius: float

    def __post_init__(self) -> None:
        if not (self.normal > 0 and self.tangential > 0):
            raise DemcalError(f"bond stiffness must be > 0 N/m^3, got normal {self.normal}, "
                              f"tangential {self.tangential}")
        if not self.bond_radius > 0:
            raise DemcalError(f"bond radius must be > 0 m, got {self.bond_radius}")

    @property
    def area(self) -> float:
        """Bond cross-section A_b = pi R_b^2 (m^2)."""
        return math.pi * self.bond_radius**2


def ring_chord(radius: float, count: int) -> float:
    """Distance (m) between neighbours on a ring of `count` particles at `radius`."""
    return 2.0 * radius * math.sin(math.pi / count)


def diagonal_spring(stiffness: BondStiffness, ring_spacing: float, chord: Any) -> Any:
    """Spring constant (N/m) of one diagonal so that the X of two carries k_t A_b of shear; `chord`
    (m) a number or an array of one per diagonal."""
    d2 = ring_spacing**2 + chord**2
    return stiffness.tangential * stiffness.area * d2 / (2.0 * chord**2)


def spring_constants(stalk: Stalk, stiffness: BondStiffness) -> np.ndarray:
    """Spring constant dF/dr (N/m) of every bond of the stalk."""
    k = np.full(len(stalk.bonds), stiffness.normal * stiffness.area)
    diag = np.flatnonzero(stalk.bond_class == "diagonal")
    if len(diag):
        lay = stalk.layer[stalk.bonds[diag, 0]]
        chords = np.array([ring_chord(*stalk.layers[i]) for i in range(len(stalk.layers))])
        k[diag] = diagonal_spring(stiffness, stalk.ring_spacing, chords[lay])
    return k


@dataclass(frozen=True)
class BondType:
    """One LIGGGHTS bond type: harmonic K (N/m, E = K (r - r0)^2) and rest length r0 (m)."""

    type_id: int
    bond_class: str
    K: float
    r0: float


def bond_types(stalk: Stalk, stiffness: BondStiffness,
               length_resolution: float = 1e-9) -> tuple[np.ndarray, list[BondType]]:
    """Group bonds into LIGGGHTS bond types (same class, spring constant and rest length).

    Harmonic bonds take their rest length from the bond type, so bonds of different rest length need
    different types; lengths are grouped to `length_resolution` (m), far below any deformation of
    interest, so the stalk starts without prestress. Returns the type id of every bond (1-based) and
    the table of types.
    """
    k = spring_constants(stalk, stiffness)
    r0 = stalk.rest_lengths()
    keys: dict[tuple[str, float, int], int] = {}
    table: list[BondType] = []
    type_of = np.empty(len(k), dtype=np.int64)
    for b, (cls, kk, ll) in enumerate(zip(stalk.bond_class, k, r0, strict=True)):
        key = (str(cls), float(f"{kk:.9g}"), round(ll / length_resolution))
        tid = keys.get(key)
        if tid is None:
            tid = len(table) + 1
            keys[key] = tid
            table.append(BondType(tid, str(cls), harmonic_K(float(kk)), key[2] * length_resolution))
        type_of[b] = tid
    return type_of, table


def harmonic_K(spring_constant: float) -> float:
    """LIGGGHTS harmonic coefficient K (N/m) of a spring of constant dF/dr = 2 K."""
    return 0.5 * spring_constant
