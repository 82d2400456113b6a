"""Meshes of the three-point bending rig: two cylindrical supports and a cylindrical indenter.

The stalk lies along x at y = z = 0; the supports are rods along y under it at x = +-span/2, the
indenter is a rod along y over midspan. Each rod is placed so that its surface just touches the
stalk's outermost particle surface at its station (zero overlap, zero force), so the test starts in
contact. The cylinder mantles come from `demcal.engine.meshes.cylinder_rod`.
All lengths in metres.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass

import numpy as np

from demcal.engine.meshes import cylinder_rod, stl_text
from demcal.errors import DemcalError
from demcal.experiments.bending.stalk import Stalk


@dataclass(frozen=True)
class RigGeometry:
    """Span between the support axes, radii of the supports and of the indenter, rod length (m)."""

    span: float = 0.150
    support_radius: float = 5e-3
    indenter_radius: float = 5e-3
    rod_length: float = 10e-3
    facets: int = 64

    def __post_init__(self) -> None:
        for name in ("span", "support_radius", "indenter_radius", "rod_length"):
            if not getattr(self, name) > 0:
                raise DemcalError(f"bending rig {name} must be > 0 m, got {getattr(self, name)}")


@dataclass(frozen=True)
class RigPlacement:
    """Where the rods are: axis heights z (m) of the supports and of the indenter, and stations x (m)."""

    x_left: float
    x_right: float
    z_support: float
    z_indenter: float


def _surface_z(stalk: Stalk, x0: float, rod_radius: float, side: int) -> float:
    """Height of the axis of a rod at station x0 that touches the stalk from below (side=-1) or above
    (side=+1): the smallest clearance between the rod and any particle surface is zero."""
    r = stalk.geometry.particle_radius
    p = stalk.positions
    near = np.abs(p[:, 0] - x0) < rod_radius + r
    if not np.any(near):
        raise DemcalError(f"no stalk particle near x = {x0} m: the span is longer than the stalk")
    dx = p[near, 0] - x0
    reach = np.sqrt(np.maximum((rod_radius + r) ** 2 - dx**2, 0.0))
    # For each particle the rod axis height at which it would just touch; the rod stops at the first.
    if side > 0:
        return float(np.max(p[near, 2] + reach))
    return float(np.min(p[near, 2] - reach))


def place_rig(stalk: Stalk, rig: RigGeometry) -> RigPlacement:
    """Stations and heights of the rods for a stalk centred at the origin."""
    half = rig.span / 2.0
    if half + rig.support_radius > stalk.positions[:, 0].max() + stalk.geometry.particle_radius:
        raise DemcalError(f"bending span {rig.span} m does not fit on the stalk of length "
                          f"{stalk.geometry.length} m (the supports must lie under it)")
    return RigPlacement(
        x_left=-half, x_right=half,
        z_support=min(_surface_z(stalk, -half, rig.support_radius, -1),
                      _surface_z(stalk, half, rig.support_radius, -1)),
        z_indenter=_surface_z(stalk, 0.0, rig.indenter_radius, +1),
    )


def rig_meshes(rig: RigGeometry, place: RigPlacement) -> dict[str, tuple[str, str]]:
    """The three rods by role (support_left, support_right, indenter): (file name, ASCII STL text).

    The rods' positions depend on the stalk and the rig together, so a file is named by its role
    and a digest of its text (`meshes/bending-indenter-1a2b3c4d.stl`): different rigs never share a
    name, and `demcal meshes` can collect them beside the repose rig's."""
    def rod(radius: float, x: float, z: float) -> str:
        # Long thin triangles along the rod are fine for contact and keep the mesh cheap: the mesh
        # fixes cost more than the bonds when the rods are finely split (measured: 2x the step time).
        rings = max(2, math.ceil(rig.rod_length / (2 * math.pi * radius / rig.facets) / 10))
        return stl_text(cylinder_rod(radius, rig.rod_length, (x, 0.0, z), axis="y", facets=rig.facets,
                                     rings=rings))

    texts = {
        "support_left": rod(rig.support_radius, place.x_left, place.z_support),
        "support_right": rod(rig.support_radius, place.x_right, place.z_support),
        "indenter": rod(rig.indenter_radius, 0.0, place.z_indenter),
    }
    return {role: (f"meshes/bending-{role.replace('_', '-')}-{hashlib.sha256(text.encode()).hexdigest()[:8]}.stl",
                   text) for role, text in texts.items()}
