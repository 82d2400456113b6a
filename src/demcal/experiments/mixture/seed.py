"""A wheat seed as a rigid clump of spheres on its long axis, approximating an ellipsoid.

The ellipsoid has semi-axes a = length/2 (x), b = width/2 and c = thickness/2. Spheres cannot be
flatter in one direction than the other, so the clump is built around the spheroid of the same length
whose circular cross-section has the ellipsoid's area: radius R0 = sqrt(b c).

Rule (docs/mixture.md):
- n sphere centres are evenly spaced on x in [-x_e, x_e];
- an inner sphere at x has the spheroid's cross-section radius there, R0 sqrt(1 - x^2/a^2), so the
  middle sphere of an odd clump has radius R0 (clump width = thickness = 2 R0 = sqrt(W T));
- the two end spheres have radius a - x_e, so the clump spans the length exactly;
- x_e is chosen so that the union of the spheres has the ellipsoid's volume 4/3 pi a b c (bisection;
  the union volume grows as x_e falls), starting from x_e0, where the end spheres also follow the
  spheroid (x_e0 + R0 sqrt(1 - x_e0^2/a^2) = a): above x_e0 when its union exceeds the volume (a
  short seed of 4 or 5 spheres), up to end spheres of radius R0 / 2, which are kept when even they
  leave the union too large (a seed shorter than about 5 mm of 5 spheres: `volume_error` says by how
  much); below it down to a - R0 (end spheres of radius R0, the largest union), which is kept when no
  x_e in [a - R0, x_e0] reaches the volume (a long, slender seed of 3 spheres).
- a clump whose volume is left more than MAX_VOLUME_ERROR off, or whose inner spheres reach past the
  seed's ends, is not run (`clump_misfit`): the study is refused with the sphere counts that fit.

All lengths in m.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cache

import numpy as np

from demcal.errors import DemcalError
from demcal.experiments.repose.rig import axial_union_volume

MIN_SPHERES = 3
MAX_SPHERES = 5
# The largest relative error of a clump's volume (its mass) against the ellipsoid's that a study may run.
MAX_VOLUME_ERROR = 0.02


@dataclass(frozen=True)
class SeedClump:
    """The clump of one seed: sphere centres on x and radii (m), and the ellipsoid it stands for."""

    length: float
    width: float
    thickness: float
    centres: tuple[float, ...]
    radii: tuple[float, ...]

    @property
    def volume(self) -> float:
        """Volume of the union of the spheres (m3), by quadrature along the axis."""
        return union_volume(self.centres, self.radii)

    @property
    def ellipsoid_volume(self) -> float:
        return 4.0 / 3.0 * math.pi * (self.length / 2) * (self.width / 2) * (self.thickness / 2)

    @property
    def volume_error(self) -> float:
        """Relative error of the clump's volume against the ellipsoid's."""
        return self.volume / self.ellipsoid_volume - 1.0

    @property
    def span(self) -> float:
        """End-to-end length of the clump (m)."""
        c, r = np.asarray(self.centres), np.asarray(self.radii)
        return float((c + r).max() - (c - r).min())

    @property
    def diameter(self) -> float:
        """Largest width of the clump (m): twice its largest sphere radius."""
        return 2.0 * max(self.radii)

    @property
    def min_radius(self) -> float:
        return min(self.radii)

    def spheres(self) -> list[list[float]]:
        """x y z r of each sphere, rounded for the deck."""
        return [[round(x, 12), 0.0, 0.0, round(r, 12)] for x, r in zip(self.centres, self.radii, strict=True)]


def clump_misfit(clump: SeedClump) -> str | None:
    """How the clump misses its seed, in words, where its volume is more than MAX_VOLUME_ERROR off the
    ellipsoid's or a sphere reaches past the seed's ends (an inner sphere of a short seed); else None."""
    out = []
    if abs(clump.volume_error) > MAX_VOLUME_ERROR:
        out.append(f"{100 * abs(clump.volume_error):.1f} % {'heavier' if clump.volume_error > 0 else 'lighter'} "
                   "than its ellipsoid")
    if clump.span > clump.length * (1.0 + 1e-9):
        out.append(f"{100 * (clump.span / clump.length - 1):.1f} % longer")
    return " and ".join(out) or None


def union_volume(centres: tuple[float, ...], radii: tuple[float, ...], samples: int = 8001) -> float:
    """Volume (m3) of the union of spheres on the x axis."""
    c, r = np.asarray(centres), np.asarray(radii)
    return axial_union_volume(c, r, float((c - r).min()), float((c + r).max()), samples)


@cache
def seed_clump(length: float, width: float, thickness: float, spheres: int) -> SeedClump:
    """The clump of `spheres` spheres for a seed of the given length, width and thickness (m; see the
    module rule)."""
    if not MIN_SPHERES <= spheres <= MAX_SPHERES:
        raise DemcalError(f"seed_spheres: {spheres} spheres; a seed clump has {MIN_SPHERES} to {MAX_SPHERES}")
    if not length >= width >= thickness > 0:
        raise DemcalError(f"seed_length >= seed_width >= seed_thickness > 0 is needed (got {length:g}, "
                          f"{width:g}, {thickness:g} m)")
    a = length / 2.0
    r0 = math.sqrt(width * thickness) / 2.0
    t = np.linspace(-1.0, 1.0, spheres)
    target = 4.0 / 3.0 * math.pi * a * (width / 2) * (thickness / 2)

    def make(xe: float) -> tuple[tuple[float, ...], tuple[float, ...]]:
        x = xe * t
        r = r0 * np.sqrt(np.clip(1.0 - (x / a) ** 2, 0.0, None))
        r[0] = r[-1] = a - xe
        return tuple(float(v) for v in x), tuple(float(v) for v in r)

    # End spheres on the spheroid: x + r0 sqrt(1 - x^2/a^2) = a, solved by bisection on [0, a].
    lo, hi = 0.0, a
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if mid + r0 * math.sqrt(max(0.0, 1.0 - (mid / a) ** 2)) < a:
            lo = mid
        else:
            hi = mid
    xe0 = 0.5 * (lo + hi)
    # The union volume falls as x_e grows: above the target at x_e0 (a short seed of many spheres, whose
    # end spheres overlap their neighbours deeply), x_e grows, but no further than end spheres of radius
    # r0 / 2 (smaller ones would set a timestep orders of magnitude shorter; the volume error that is
    # left is reported); below it, x_e falls to a - r0.
    above = union_volume(*make(xe0)) > target
    lo, hi = (xe0, max(xe0, a - r0 / 2)) if above else (a - r0, xe0)
    if union_volume(*make(lo)) <= target:
        best = lo
    elif union_volume(*make(hi)) >= target:
        best = hi
    else:
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            if union_volume(*make(mid)) > target:
                lo = mid
            else:
                hi = mid
        best = 0.5 * (lo + hi)
    centres, radii = make(best)
    return SeedClump(length, width, thickness, centres, radii)


def shape_mismatch(clump: SeedClump, samples: int = 200_000, seed: int = 1) -> tuple[float, float]:
    """Monte Carlo fractions of the ellipsoid's volume: (clump outside the ellipsoid, ellipsoid not
    covered by the clump). Their difference is the volume error; their sum the shape error."""
    rng = np.random.default_rng(seed)
    a, b, c = clump.length / 2, clump.width / 2, clump.thickness / 2
    half = np.array([a, max(b, clump.diameter / 2), max(c, clump.diameter / 2)])
    p = rng.uniform(-1.0, 1.0, (samples, 3)) * half
    box = 8.0 * half.prod()
    in_ell = (p[:, 0] / a) ** 2 + (p[:, 1] / b) ** 2 + (p[:, 2] / c) ** 2 <= 1.0
    cx, r = np.asarray(clump.centres), np.asarray(clump.radii)
    d2 = (p[:, None, 0] - cx[None, :]) ** 2 + p[:, None, 1] ** 2 + p[:, None, 2] ** 2
    in_clump = (d2 <= r[None, :] ** 2).any(axis=1)
    ell = clump.ellipsoid_volume
    return (float((in_clump & ~in_ell).mean() * box / ell), float((in_ell & ~in_clump).mean() * box / ell))
