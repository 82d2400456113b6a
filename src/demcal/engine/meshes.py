"""STL meshes of the test rigs, generated from their dimensions and written with meshio.

Meshes are part of a run's inputs (and of its hash), so they are produced as text by pure functions;
`demcal meshes` regenerates the committed copies in `meshes/` for users who want to look at them.
All lengths are in metres.
"""

from __future__ import annotations

import io
import tempfile
from functools import cache
from pathlib import Path

import meshio
import numpy as np

from demcal.errors import DemcalError


def tube(radius: float, height: float, z0: float = 0.0, facets: int = 64, rings: int = 8) -> meshio.Mesh:
    """An open cylindrical tube (no caps) about the z axis from z0 to z0 + height (lengths in m).

    `rings` splits the height so no triangle is much longer than it is wide, which keeps LIGGGHTS'
    mesh neighbour lists small.
    """
    if radius <= 0 or height <= 0 or facets < 8 or rings < 1:
        raise DemcalError(f"tube needs radius > 0, height > 0, facets >= 8, rings >= 1 (got {radius}, "
                          f"{height}, {facets}, {rings})")
    phi = np.linspace(0.0, 2.0 * np.pi, facets, endpoint=False)
    z = z0 + np.linspace(0.0, height, rings + 1)
    pts = np.array([[radius * np.cos(p), radius * np.sin(p), zz] for zz in z for p in phi])
    tris = []
    for k in range(rings):
        for j in range(facets):
            a, b = k * facets + j, k * facets + (j + 1) % facets
            c, d = a + facets, b + facets
            tris += [(a, b, d), (a, d, c)]
    return meshio.Mesh(pts, [("triangle", np.array(tris))])


def plate(size: float, z: float = 0.0, cells: int = 8) -> meshio.Mesh:
    """A square plate of side `size` centred on the z axis at height z, split into cells x cells squares."""
    if size <= 0 or cells < 1:
        raise DemcalError(f"plate needs size > 0 and cells >= 1 (got {size}, {cells})")
    s = np.linspace(-size / 2.0, size / 2.0, cells + 1)
    pts = np.array([[x, y, z] for y in s for x in s])
    n = cells + 1
    tris = []
    for i in range(cells):
        for j in range(cells):
            a = i * n + j
            tris += [(a, a + 1, a + n + 1), (a, a + n + 1, a + n)]
    return meshio.Mesh(pts, [("triangle", np.array(tris))])


def cylinder_rod(radius: float, length: float, centre: tuple[float, float, float], axis: str = "y",
                 facets: int = 32, rings: int = 4) -> meshio.Mesh:
    """A closed-surface-free cylinder (mantle only) of given radius and length (m) along `axis` ('x' or
    'y') centred at `centre` (m): the supports and the indenter of the bending rig."""
    m = tube(radius, length, z0=-length / 2.0, facets=facets, rings=rings)
    p = m.points.copy()
    if axis == "y":
        p = p[:, [0, 2, 1]]
    elif axis == "x":
        p = p[:, [2, 1, 0]]
    else:
        raise DemcalError(f"cylinder_rod axis must be 'x' or 'y', got {axis!r}")
    p += np.asarray(centre, dtype=float)
    return meshio.Mesh(p, m.cells)


def stl_text(mesh: meshio.Mesh) -> str:
    """ASCII STL text of a mesh (LIGGGHTS reads ASCII STL); numbers are rounded so the text, and the
    run hash that includes it, is identical on every machine."""
    rounded = meshio.Mesh(np.round(mesh.points, 9) + 0.0, mesh.cells)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "mesh.stl"
        meshio.write(path, rounded, file_format="stl", binary=False)
        return path.read_text()


@cache
def tube_stl(radius: float, height: float) -> str:
    """ASCII STL of `tube(radius, height)` (m), computed once per size: a study of thousands of runs
    shares a few rigs, and writing the text through meshio costs about 20 ms."""
    return stl_text(tube(radius, height))


@cache
def plate_stl(size: float) -> str:
    """ASCII STL of `plate(size)`, computed once per size (see tube_stl)."""
    return stl_text(plate(size))


def triangle_count(text: str) -> int:
    """Number of facets in an ASCII STL text (used by tests and sanity checks)."""
    return sum(1 for line in io.StringIO(text) if line.strip().startswith("facet normal"))
