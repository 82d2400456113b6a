"""Physics helpers shared by the experiments (SI units)."""

from __future__ import annotations

import math
from collections.abc import Mapping


def rayleigh_time(radius: float, density: float, shear_modulus: float, poisson_ratio: float) -> float:
    """Rayleigh wave time of a sphere (s): pi r sqrt(rho / G) / (0.1631 nu + 0.8766)."""
    return math.pi * radius * math.sqrt(density / shear_modulus) / (0.1631 * poisson_ratio + 0.8766)


def youngs_modulus(material: Mapping[str, float]) -> float:
    """Young's modulus (Pa) of an isotropic material from its shear modulus and Poisson's ratio."""
    return 2.0 * material["shear_modulus"] * (1.0 + material["poisson_ratio"])
