"""Cylinder-lifting angle of repose of a mixture of stalk segments and wheat seeds.

The rig, the phases (fill, lift, settle) and the heap measurement are those of the repose experiment
(docs/repose.md); the bulk is a mixture of 9-sphere stalk segments and seeds, each seed a clump of 3-5
spheres approximating an ellipsoid (`demcal.experiments.mixture.seed`). Both kinds are poured in the
same waves: each has its own template, distribution and insertion, all insertions at the same steps,
so every wave holds both kinds and the run pours exactly the numbers asked for (one distribution with
mass weights over both templates splits each wave at random, and the totals drift by a particle or
two). See docs/mixture.md.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from demcal.core.physics import rayleigh_time, youngs_modulus
from demcal.core.schema import Field
from demcal.core.seeds import prime_seeds
from demcal.core.study import Case
from demcal.errors import DemcalError
from demcal.experiments.mixture.seed import (
    MAX_SPHERES,
    MAX_VOLUME_ERROR,
    MIN_SPHERES,
    SeedClump,
    clump_misfit,
    seed_clump,
)
from demcal.experiments.repose.experiment import Repose
from demcal.experiments.repose.heap import ReposeResult
from demcal.experiments.repose.rig import (
    MAX_SEGMENTS,
    MAX_SIZE,
    MIN_SPHERE_RADIUS,
    RIG_CONDITIONS,
    CylinderLifting,
    TubeGeometry,
    segment_volume,
    sphere_centres,
)

# Seeds in one run at most (with up to 5 spheres each, a million spheres).
MAX_SEEDS = 200000
# Atom types of the deck.
STALK, SEED, STEEL = 1, 2, 3
# The responses that count each kind within the heap's base radius (`heap_kinds`).
KINDS = ("segments_in_heap", "seeds_in_heap", "seed_mass_fraction_in_heap")


class MixtureGeometry(TubeGeometry):
    """Everything the mixture deck needs, derived from a case (pure)."""

    def __init__(self, case: Case):
        super().__init__(case)
        c = case.conditions
        self.segments = c["segments"]
        stalk, seed = case.materials["stalk"], case.materials["seed"]
        self.segment_volume = segment_volume(self.length, self.radius, self.spheres)
        self.segment_mass = stalk["density"] * self.segment_volume
        self.seed: SeedClump = seed_clump(c["seed_length"], c["seed_width"], c["seed_thickness"],
                                          c["seed_spheres"])
        self.seed_volume = self.seed.volume
        self.seed_mass = seed["density"] * self.seed_volume
        if c["seed_mass"] > 0:
            mass = c["seed_mass"]
        else:
            f = c["seed_mass_fraction"]
            mass = f / (1.0 - f) * self.segments * self.segment_mass
        # Seeds the seed mass stands for (check() bounds it before it is rounded).
        self.seed_count = mass / self.seed_mass if self.seed_mass > 0 else math.inf
        self.seeds = max(1, round(self.seed_count)) if self.seed_count <= MAX_SEEDS else 1
        self.total_spheres = self.segments * self.spheres + self.seeds * len(self.seed.radii)
        self.max_radius = max(self.radius, max(self.seed.radii))
        self.longest = max(self.length, self.seed.length)
        self.timestep = case.numerics["timestep_fraction"] * min(
            rayleigh_time(self.radius, stalk["density"], stalk["shear_modulus"], stalk["poisson_ratio"]),
            rayleigh_time(self.seed.min_radius, seed["density"], seed["shear_modulus"], seed["poisson_ratio"]))

    @property
    def mixture_mass(self) -> tuple[float, float]:
        """Mass (kg) of all segments and of all seeds."""
        return self.segments * self.segment_mass, self.seeds * self.seed_mass

    @property
    def particles(self) -> int:
        return self.segments + self.seeds

    @property
    def solid_volume(self) -> float:
        return self.segments * self.segment_volume + self.seeds * self.seed_volume

    @property
    def mean_particle_volume(self) -> float:
        return self.solid_volume / (self.segments + self.seeds)

    @property
    def bulk_mass(self) -> float:
        return sum(self.mixture_mass)

    def context(self) -> dict[str, Any]:
        case = self.case
        names = ("stalk", "seed", "steel")
        mats = [case.materials[m] for m in names]
        moduli = [youngs_modulus(m) for m in mats]

        def table(key: str) -> list[float]:
            # Row-major over the types stalk, seed, steel; steel-steel never touches (stalk-steel's value).
            out = []
            for a in names:
                for b in names:
                    out.append(case.contact("stalk", "steel")[key] if a == b == "steel"
                               else case.contact(a, b)[key])
            return out

        seeds = prime_seeds(case.seed, 6)
        waves = self.waves
        rig = self.rig_context(moduli)
        return {
            **rig,
            "youngs_modulus": moduli,
            "poisson_ratio": [m["poisson_ratio"] for m in mats],
            "restitution": table("restitution"),
            "static_friction": table("static_friction"),
            "rolling_friction": table("rolling_friction"),
            "rolling_friction_model": case.physics["rolling_friction_model"],
            "stalk_spheres": [[round(float(v), 12) for v in p] + [self.radius]
                              for p in sphere_centres(self.length, self.radius, self.spheres)],
            "seed_spheres": self.seed.spheres(),
            "segment_length": self.length,
            "seed_size": [self.seed.length, self.seed.width, self.seed.thickness],
            "stalk_density": case.materials["stalk"]["density"],
            "seed_density": case.materials["seed"]["density"],
            "seeds": {"stalk": seeds[0], "seed": seeds[1], "segment_distribution": seeds[2],
                      "seed_distribution": seeds[3], "segment_insertion": seeds[4], "seed_insertion": seeds[5]},
            "waves": waves,
            "segments": self.segments,
            "seed_count": self.seeds,
            "total_spheres": self.total_spheres,
            # Per wave count / waves of each kind, at the interval the deck really has (whole steps).
            "segment_rate": self.segments / (waves * rig["pour_every"] * self.timestep),
            "seed_rate": self.seeds / (waves * rig["pour_every"] * self.timestep),
        }


class Mixture(CylinderLifting):
    name = "mixture"
    template = "mixture.lmp.j2"
    geometry = MixtureGeometry
    materials = ("stalk", "seed", "steel")
    contact_pairs = ("stalk-stalk", "stalk-seed", "seed-seed", "stalk-steel", "seed-steel")
    physics: tuple[str, ...] = ("rolling_friction_model",)
    optional_responses: ClassVar[tuple[str, ...]] = (*Repose.optional_responses, *KINDS)
    series: ClassVar[dict[str, str]] = {
        "seed_mass_fraction": "mixture fraction", "seed_mass": "seed mass", "segments": "number of segments",
        "cylinder_inner_diameter": "tube diameter", "lift_speed": "lifting speed"}
    conditions: ClassVar[dict[str, Field]] = {
        "segments": Field(int, default=100, low=1, high=MAX_SEGMENTS, series=True,
                          doc="number of stalk segments"),
        "seed_mass": Field(default=0.0, low=0, high=1e3, unit="kg", series=True,
                           doc="mass of seeds (0: use seed_mass_fraction)"),
        "seed_mass_fraction": Field(default=0.0, low=0, high=1, high_open=True, series=True,
                                    doc="seed mass over the mixture's mass (0: use seed_mass)"),
        "seed_length": Field(default=0.00708, low=MIN_SPHERE_RADIUS, high=MAX_SIZE, unit="m", series=True,
                             doc="seed length (ellipsoid axis, the clump's axis)"),
        "seed_width": Field(default=0.00327, low=MIN_SPHERE_RADIUS, high=MAX_SIZE, unit="m", series=True,
                            doc="seed width (ellipsoid axis)"),
        "seed_thickness": Field(default=0.00298, low=MIN_SPHERE_RADIUS, high=MAX_SIZE, unit="m", series=True,
                                doc="seed thickness (ellipsoid axis)"),
        "seed_spheres": Field(int, default=5, low=MIN_SPHERES, high=MAX_SPHERES, series=True,
                              doc="spheres per seed clump"),
        **RIG_CONDITIONS,
    }
    responses: ClassVar[dict[str, str]] = {
        **{k: v for k, v in Repose.responses.items() if k != "n_particles"},
        "n_particles": "spheres in the final heap (both kinds)",
        "segments_in_heap": "stalk segments within the heap's base radius",
        "seeds_in_heap": "seeds within the heap's base radius",
        "seed_mass_fraction_in_heap": "seed mass over the mass within the heap's base radius",
        "seeds": "seeds poured",
        "seed_mass_poured_kg": "mass of the seeds poured: seeds x the clump's mass (kg)",
        "seed_clump_mass_kg": "mass of one seed clump, its density x the union volume of its spheres (kg)",
        "seed_clump_volume_error": "the clump's volume over the ellipsoid's (length, width, thickness), minus 1",
    }

    def series_for(self, conditions: Mapping[str, Any]) -> dict[str, str]:
        # The seeds are given by mass or by mass fraction, never both: a study of the one varies the
        # amount of seed by it, and a series in the other would mean rewriting the study.
        out = super().series_for(conditions)
        by_fraction = conditions["seed_mass_fraction"]
        out.pop("seed_mass" if isinstance(by_fraction, list) or by_fraction > 0 else "seed_mass_fraction", None)
        return out

    def check(self, case: Case, where: str) -> None:
        c = case.conditions
        sec = f"{where} [mixture]"
        if (c["seed_mass"] > 0) == (c["seed_mass_fraction"] > 0):
            raise DemcalError(f"{sec}: give exactly one of seed_mass or seed_mass_fraction (> 0)")
        if not c["seed_length"] >= c["seed_width"] >= c["seed_thickness"]:
            raise DemcalError(f"{sec} seed_width: seed_length >= seed_width >= seed_thickness is needed (got "
                              f"{c['seed_length']:g}, {c['seed_width']:g}, {c['seed_thickness']:g} m)")
        self.check_rig(case, where, max(c["segment_length"], c["seed_length"]),
                       "a segment or a seed")
        geo = MixtureGeometry(case)
        misfit = clump_misfit(geo.seed)
        if misfit:
            size = (c["seed_length"], c["seed_width"], c["seed_thickness"])
            fits = [n for n in range(MIN_SPHERES, MAX_SPHERES + 1) if not clump_misfit(seed_clump(*size, n))]
            use = (f"use {' or '.join(map(str, fits))} spheres" if fits else
                   f"no clump of {MIN_SPHERES} to {MAX_SPHERES} spheres comes closer; change the seed's size")
            raise DemcalError(f"{sec} seed_spheres: {c['seed_spheres']} spheres make the "
                              f"{' x '.join(f'{1e3 * v:g}' for v in size)} mm seed {misfit} (the clump's volume "
                              f"sets its mass; at most {100 * MAX_VOLUME_ERROR:g} % off is run): {use}")
        for name, mass in (("stalk", geo.segment_mass), ("seed", geo.seed_mass)):
            if not 0 < mass < math.inf:
                raise DemcalError(f"{where} [materials.{name}] density: {case.materials[name]['density']:g} "
                                  f"kg/m3 gives a {name} particle of {mass:g} kg, not a usable number")
        if not 1 <= geo.seed_count <= MAX_SEEDS:
            key = "seed_mass" if c["seed_mass"] > 0 else "seed_mass_fraction"
            raise DemcalError(f"{sec} {key}: {c[key]:g} makes {geo.seed_count:.3g} seeds of "
                              f"{geo.seed_mass:.3g} kg (1 to {MAX_SEEDS} allowed)")
        self.check_fill(case, geo, where, f"{geo.segments} segments and {geo.seeds} seeds")

    def read_responses(self, run_dir: Path, case: Case) -> dict[str, float]:
        geo = MixtureGeometry(case)
        snap, heap, responses = self.read_heap(
            run_dir, geo, geo.total_spheres,
            lambda n: f"only {n} of {geo.total_spheres} spheres ({geo.segments} segments, {geo.seeds} seeds)")
        # A heap too flat for an angle still has a height and a spread; the counts "within the base
        # radius" then have no radius to count in.
        kinds = heap_kinds(snap, heap, geo) if heap else dict.fromkeys(KINDS, math.nan)
        return {**responses, **kinds, "seeds": geo.seeds, "seed_mass_poured_kg": geo.seeds * geo.seed_mass,
                "seed_clump_mass_kg": geo.seed_mass, "seed_clump_volume_error": geo.seed.volume_error}


def heap_kinds(snap: Any, heap: ReposeResult, geo: MixtureGeometry) -> dict[str, float]:
    """Segments and seeds whose spheres lie on the plate within the heap's base radius (sphere counts
    over spheres per clump), and the seeds' share of the mass there."""
    rho = np.hypot(snap["x"] - heap.centre_m[0], snap["y"] - heap.centre_m[1])
    radius = heap.base_radius_m if math.isfinite(heap.base_radius_m) else math.inf
    inside = (rho <= radius) & (snap["z"] >= 0.0)
    kind = snap["type"]
    segments = float((inside & (kind == STALK)).sum()) / geo.spheres
    seeds = float((inside & (kind == SEED)).sum()) / len(geo.seed.radii)
    mass = segments * geo.segment_mass + seeds * geo.seed_mass
    return {"segments_in_heap": round(segments, 1), "seeds_in_heap": round(seeds, 1),
            "seed_mass_fraction_in_heap": seeds * geo.seed_mass / mass if mass > 0 else math.nan}
