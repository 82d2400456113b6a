"""Geometry of a bonded-particle stalk: a tube of touching spheres and the bonds between them.

The stalk lies along x, centred at x = y = z = 0. Particles sit on rings spaced one diameter
(2 r) apart along the axis. A hollow stalk has one or more concentric layers of particles; the outer
layer's particles touch the outer diameter. A solid rod (wall thickness >= outer radius) fills the
section with layers down to the centre and puts a line of particles on the axis when there is room.

Bond classes (each class gets its own stiffness in `bond_stiffness`):
- ``axial``: a particle to the same particle of the next ring (carries the bending stress),
- ``ring``: neighbours around one ring of one layer,
- ``chord``: a particle to its second (up to `ring_bracing`-th) neighbour around the ring. A ring of
  central springs between neighbours only is a mechanism: it flattens under the indenter without
  resistance (an inextensional ovalisation, which the diagonals do not stop either). The chords give
  the ring the in-plane stiffness that the wall's bending stiffness gives a real stalk;
- ``diagonal``: a particle to the two angular neighbours of the next ring, an X in every lattice
  cell (carries the shear: a central-force lattice without diagonals has no shear stiffness),
- ``radial``: between adjacent layers of one ring, and from the axis line to the innermost layer.

All lengths are in metres.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from demcal.errors import DemcalError


@dataclass(frozen=True)
class StalkGeometry:
    """Dimensions of the model stalk (m).

    `wall_thickness` >= outer radius (or None) means a solid rod.
    """

    outer_diameter: float
    wall_thickness: float | None
    length: float
    particle_radius: float = 0.5e-3
    ring_bracing: int = 2

    def __post_init__(self) -> None:
        r = self.particle_radius
        if r <= 0:
            raise DemcalError(f"stalk particle_radius must be > 0 m, got {r}")
        if self.outer_diameter < 4 * r:
            raise DemcalError(f"stalk outer_diameter {self.outer_diameter} m must be at least 4 particle "
                              f"radii ({4 * r} m) to hold a ring of particles")
        if self.wall_thickness is not None and self.wall_thickness <= 0:
            raise DemcalError(f"stalk wall_thickness must be > 0 m, got {self.wall_thickness}")
        if self.ring_bracing < 1:
            raise DemcalError(f"stalk ring_bracing must be >= 1, got {self.ring_bracing}")
        if self.length < 4 * r:
            raise DemcalError(f"stalk length {self.length} m must be at least 4 particle radii ({4 * r} m)")

    @property
    def solid(self) -> bool:
        return self.wall_thickness is None or self.wall_thickness >= self.outer_diameter / 2.0


@dataclass
class Stalk:
    """Particles and bonds of a model stalk.

    positions: (N, 3) particle centres (m); ring: ring index of each particle along x;
    layer: layer index (0 = outer, -1 = the axis line); bonds: (M, 2) zero-based particle indices
    with i < j, unique; bond_class: class name of each bond; layers: (radius, count) per layer.
    """

    geometry: StalkGeometry
    positions: np.ndarray
    ring: np.ndarray
    layer: np.ndarray
    bonds: np.ndarray
    bond_class: np.ndarray
    layers: list[tuple[float, int]] = field(default_factory=list)
    ring_spacing: float = 0.0

    @property
    def n_particles(self) -> int:
        return len(self.positions)

    def rest_lengths(self) -> np.ndarray:
        """Rest length of every bond (m): the distance in the undeformed stalk, so it starts unstressed."""
        d = self.positions[self.bonds[:, 1]] - self.positions[self.bonds[:, 0]]
        return np.linalg.norm(d, axis=1)


def layer_layout(geometry: StalkGeometry) -> tuple[list[tuple[float, int]], bool]:
    """Radii and particle counts of the concentric layers, and whether an axis line is added.

    Layer l has its centres at R_l = D/2 - r - 2 r l and round(2 pi R_l / 2 r) particles (at least 3),
    so neighbours around a ring nearly touch.
    """
    r = geometry.particle_radius
    r0 = geometry.outer_diameter / 2.0 - r
    if geometry.solid:
        n_layers = math.floor((r0 - r) / (2 * r) + 1e-9) + 1
    else:
        assert geometry.wall_thickness is not None
        n_layers = max(1, round(geometry.wall_thickness / (2 * r)))
        n_layers = min(n_layers, math.floor((r0 - r) / (2 * r) + 1e-9) + 1)
    layers = []
    for lay in range(n_layers):
        radius = r0 - 2 * r * lay
        count = max(3, round(2 * math.pi * radius / (2 * r)))
        layers.append((radius, count))
    # An axis line only when it does not overlap the innermost layer by more than half a radius.
    axis_line = geometry.solid and layers[-1][0] >= 1.5 * r
    return layers, axis_line


def build_stalk(geometry: StalkGeometry) -> Stalk:
    """Place the particles and generate the bonds of a stalk (no duplicates, i < j in every pair)."""
    r = geometry.particle_radius
    a = 2 * r
    n_rings = math.floor(geometry.length / a + 1e-9)
    if n_rings < 2:
        raise DemcalError(f"stalk length {geometry.length} m holds fewer than 2 rings of particles")
    x_ring = (np.arange(n_rings) - (n_rings - 1) / 2.0) * a
    layers, axis_line = layer_layout(geometry)

    # index[(ring, layer, k)] -> particle id; layer -1 is the axis line (k = 0).
    pos: list[tuple[float, float, float]] = []
    ring_of: list[int] = []
    layer_of: list[int] = []
    index: dict[tuple[int, int, int], int] = {}
    for i, x in enumerate(x_ring):
        for lay, (radius, count) in enumerate(layers):
            for k in range(count):
                phi = 2 * math.pi * k / count
                index[(i, lay, k)] = len(pos)
                pos.append((float(x), radius * math.cos(phi), radius * math.sin(phi)))
                ring_of.append(i)
                layer_of.append(lay)
        if axis_line:
            index[(i, -1, 0)] = len(pos)
            pos.append((float(x), 0.0, 0.0))
            ring_of.append(i)
            layer_of.append(-1)

    bonds: dict[tuple[int, int], str] = {}

    def add(p: int, q: int, cls: str) -> None:
        key = (p, q) if p < q else (q, p)
        if key[0] == key[1]:
            return
        # A pair can be reached twice (e.g. the diagonals of a 3-particle ring); keep the first class.
        bonds.setdefault(key, cls)

    for i in range(n_rings):
        for lay, (_radius, count) in enumerate(layers):
            for k in range(count):
                p = index[(i, lay, k)]
                add(p, index[(i, lay, (k + 1) % count)], "ring")
                for m in range(2, min(geometry.ring_bracing, count // 2) + 1):
                    add(p, index[(i, lay, (k + m) % count)], "chord")
                if i + 1 < n_rings:
                    add(p, index[(i + 1, lay, k)], "axial")
                    add(p, index[(i + 1, lay, (k + 1) % count)], "diagonal")
                    add(p, index[(i + 1, lay, (k - 1) % count)], "diagonal")
        # Radial bonds: every particle of an inner layer to the two nearest of the layer outside it.
        for lay in range(1, len(layers)):
            n_out, n_in = layers[lay - 1][1], layers[lay][1]
            for k in range(n_in):
                phi = 2 * math.pi * k / n_in
                t = phi / (2 * math.pi) * n_out
                for kk in (math.floor(t), math.floor(t) + 1):
                    add(index[(i, lay, k)], index[(i, lay - 1, kk % n_out)], "radial")
        if axis_line:
            c = index[(i, -1, 0)]
            if i + 1 < n_rings:
                add(c, index[(i + 1, -1, 0)], "axial")
            inner = len(layers) - 1
            for k in range(layers[inner][1]):
                add(c, index[(i, inner, k)], "radial")

    pairs = np.array(sorted(bonds), dtype=np.int64).reshape(-1, 2)
    classes = np.array([bonds[tuple(p)] for p in pairs.tolist()], dtype=object)
    return Stalk(geometry=geometry, positions=np.array(pos, dtype=float), ring=np.array(ring_of),
                 layer=np.array(layer_of), bonds=pairs, bond_class=classes, layers=layers,
                 ring_spacing=a)
