"""LIGGGHTS `read_data` file of a bonded stalk (atom_style hybrid granular molecular).

This build creates bonds only from a data file, so the whole stalk (atoms and bonds) is written here.
Atom lines of the hybrid style are ``id type x y z diameter density molecule``; all stalk particles
are one molecule, which lets the deck exclude every stalk-stalk pair from the granular contact
(`neigh_modify exclude molecule`) so bonded neighbours interact only through their bond.
Bond coefficients are not written here: the deck sets them (`bond_coeff`), so the stiffness stays
visible in the deck.
"""

from __future__ import annotations

import numpy as np

from demcal.experiments.bending.stalk import Stalk

Box = tuple[tuple[float, float], tuple[float, float], tuple[float, float]]


def data_file_text(stalk: Stalk, bond_type_of: np.ndarray, n_bond_types: int, density: float,
                   box: Box, atom_type: int = 1, n_atom_types: int = 2,
                   title: str = "demcal bonded stalk") -> str:
    """Text of the data file.

    density: particle density (kg/m^3), already mass-scaled if the run uses mass scaling;
    box: ((xlo, xhi), (ylo, yhi), (zlo, zhi)) in m, large enough for the rig meshes as well.
    """
    r = stalk.geometry.particle_radius
    lines: list[str] = [title, ""]
    lines.append(f"{stalk.n_particles} atoms")
    lines.append(f"{len(stalk.bonds)} bonds")
    lines.append(f"{n_atom_types} atom types")
    lines.append(f"{n_bond_types} bond types")
    for (lo, hi), ax in zip(box, "xyz", strict=True):
        lines.append(f"{lo:.9g} {hi:.9g} {ax}lo {ax}hi")
    lines += ["", "Atoms", ""]
    diameter = f"{2 * r:.9g}"
    rho = f"{density:.9g}"
    for i, (x, y, z) in enumerate(stalk.positions, start=1):
        lines.append(f"{i} {atom_type} {x:.12g} {y:.12g} {z:.12g} {diameter} {rho} 1")
    lines += ["", "Bonds", ""]
    for b, ((p, q), t) in enumerate(zip(stalk.bonds, bond_type_of, strict=True), start=1):
        lines.append(f"{b} {int(t)} {int(p) + 1} {int(q) + 1}")
    lines.append("")
    return "\n".join(lines)


def count_lines(text: str, section: str) -> int:
    """Number of entries in a section ('Atoms' or 'Bonds') of a data file text; for checks."""
    out, inside = 0, False
    for line in text.splitlines():
        s = line.strip()
        if s == section:
            inside = True
            continue
        if inside:
            if not s:
                if out:
                    break
                continue
            if s[0].isalpha():
                break
            out += 1
    return out
