"""Cylinder-lifting angle of repose of stalk segments (rigid 9-sphere clumps).

A steel tube standing on a steel plate is filled with randomly oriented segments; once the bulk is at
rest the tube is lifted at constant speed until its lower edge clears the highest particle, the heap
settles, and its final state is dumped. See docs/repose.md.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, ClassVar

from demcal.core.physics import rayleigh_time, youngs_modulus
from demcal.core.schema import Field
from demcal.core.seeds import prime_seeds
from demcal.core.study import Case, read_case
from demcal.errors import DemcalError
from demcal.experiments.base import RunFailed
from demcal.experiments.repose.heap import ReposeResult
from demcal.experiments.repose.rig import (
    MAX_SEGMENTS,
    RIG_CONDITIONS,
    CylinderLifting,
    TubeGeometry,
    final_snapshot,
    heap_settings,
    measure_final_snapshot,
    segment_volume,
    sphere_centres,
)


class ReposeGeometry(TubeGeometry):
    """Everything the repose deck needs, derived from a case (pure)."""

    def __init__(self, case: Case):
        super().__init__(case)
        c = case.conditions
        stalk = case.materials["stalk"]
        spread = case.physics["segment_length_spread"]
        # A length spread: thirds of the segments (by number) short, nominal and long.
        self.lengths = ([self.length * (1 - spread), self.length, self.length * (1 + spread)] if spread > 0
                        else [self.length])
        self.volumes = [segment_volume(length, self.radius, self.spheres) for length in self.lengths]
        self.volume = sum(self.volumes) / len(self.volumes)  # mean over segments
        self.segment_mass = stalk["density"] * self.volume
        # Segments a fill mass stands for (check() bounds it before it is rounded).
        self.fill_segments = c["fill_mass"] / self.segment_mass if self.segment_mass > 0 else math.inf
        self.segments = c["segments"] or (max(1, round(self.fill_segments))
                                          if self.fill_segments <= MAX_SEGMENTS else 0)
        self.timestep = case.numerics["timestep_fraction"] * rayleigh_time(
            self.radius, stalk["density"], stalk["shear_modulus"], stalk["poisson_ratio"])
        self.max_radius = self.radius
        # The slab holds two nominal lengths: what it always held, spread or not.
        self.longest = self.length

    @property
    def particles(self) -> int:
        return self.segments

    @property
    def total_spheres(self) -> int:
        return self.segments * self.spheres

    @property
    def mean_particle_volume(self) -> float:
        return self.volume

    @property
    def solid_volume(self) -> float:
        return self.segments * self.volume

    @property
    def bulk_mass(self) -> float:
        return self.segments * self.segment_mass

    def context(self) -> dict[str, Any]:
        case = self.case
        stalk, steel = case.materials["stalk"], case.materials["steel"]
        ss, sw = case.contact("stalk", "stalk"), case.contact("stalk", "steel")
        e_stalk, e_steel = youngs_modulus(stalk), youngs_modulus(steel)
        phys = case.physics
        # The cylinder gets a steel type of its own (3) only when the plate's friction differs from it,
        # so a deck without the switch is the two-type deck it always was.
        plate_ratio = phys["plate_friction_ratio"]
        n_types = 2 if plate_ratio == 1.0 else 3

        def pair(key: str, plate: float | None = None) -> list[float]:
            """Type-pair table of one contact property, row by row (steel never touches steel)."""
            wall = sw[key]
            if n_types == 2:
                return [ss[key], wall, wall, wall]
            first = plate if plate is not None else wall
            return [ss[key], first, wall, first, wall, wall, wall, wall, wall]

        wall_ced = phys["wall_cohesion_energy_density"]
        cohesion = [phys["cohesion_energy_density"] if i == 0 else wall_ced if (i < n_types or i % n_types == 0)
                    else 0.0 for i in range(n_types * n_types)]  # row-major: stalk-stalk, stalk-steel, steel-steel
        # A single segment kind keeps the seeds it always had; a spread adds a seed per extra kind.
        seeds = prime_seeds(case.seed, 3 if len(self.lengths) == 1 else 5)
        total = sum(self.volumes)
        templates = [{"id": "seg" if i == 0 else f"seg{i + 1}", "seed": seed, "length": length,
                      "fraction": round(v / total, 12),
                      "spheres": [[round(float(x), 12) for x in p] for p in sphere_centres(length, self.radius,
                                                                                           self.spheres)]}
                     for i, (length, v, seed) in enumerate(zip(self.lengths, self.volumes,
                                                               [seeds[0], *seeds[3:]], strict=True))]
        moduli = [e_stalk] + [e_steel] * (n_types - 1)
        return {
            **self.rig_context(moduli),
            "n_types": n_types,
            "youngs_modulus": moduli,
            "poisson_ratio": [stalk["poisson_ratio"]] + [steel["poisson_ratio"]] * (n_types - 1),
            "restitution": pair("restitution"),
            "static_friction": pair("static_friction", plate_ratio * sw["static_friction"]),
            "rolling_friction": pair("rolling_friction"),
            "rolling_friction_model": phys["rolling_friction_model"],
            "cohesion": phys["cohesion"],
            "wall_cohesion": "sjkr" if wall_ced > 0 else phys["cohesion"],
            "cohesion_energy_density": cohesion,
            "templates": templates,
            "spheres_per_segment": self.spheres,
            "sphere_radius": self.radius,
            "density": stalk["density"],
            "seeds": {"distribution": seeds[1], "insertion": seeds[2]},
            "segments": self.segments,
            "pour_rate": self.pour[0] / self.pour[1],
        }


class Repose(CylinderLifting):
    name = "repose"
    template = "repose.lmp.j2"
    geometry = ReposeGeometry
    materials = ("stalk", "steel")
    contact_pairs = ("stalk-stalk", "stalk-steel")
    physics: tuple[str, ...] = ("rolling_friction_model", "cohesion", "cohesion_energy_density",
                                          "wall_cohesion_energy_density", "plate_friction_ratio",
                                          "segment_length_spread")
    optional_responses: ClassVar[tuple[str, ...]] = ("repose_angle_deg", "repose_angle_sd_deg", "base_radius_m",
                                                     "fit_r2")
    series: ClassVar[dict[str, str]] = {
        "segments": "heap size", "cylinder_inner_diameter": "tube diameter", "lift_speed": "lifting speed",
        "segment_length": "segment length"}
    conditions: ClassVar[dict[str, Field]] = {
        **RIG_CONDITIONS,
        "segments": Field(int, default=0, low=0, high=MAX_SEGMENTS, series=True,
                          doc="number of stalk segments (0: use fill_mass)"),
        "fill_mass": Field(default=0.0, low=0, unit="kg", series=True,
                           doc="mass of stalk segments to fill (0: use segments)"),
    }
    responses: ClassVar[dict[str, str]] = {
        "repose_angle_deg": "angle of repose, mean over azimuthal sectors (deg)",
        "repose_angle_sd_deg": "spread of the angle over sectors (deg)",
        "heap_height_m": "heap height above the plate (m)",
        "base_radius_m": "heap base radius (m)",
        "heap_spread_m": "RMS horizontal distance of the sphere centres from their centroid (m)",
        "heap_mean_height_m": "mean height of the sphere centres above the plate (m)",
        "fit_r2": "mean R2 of the flank fits",
        "sectors_used": "azimuthal sectors with a flank fit (of 8)",
        "angle_measured": "1 if the heap carried a measurable angle, 0 if too small or flat (angle left out)",
        "n_particles": "spheres in the final heap",
        "lost_fraction": "fraction of spheres lost from the domain",
        "settled": "1 if the heap met the settle criterion, 0 if the time cap ended it",
        "simulated_time_s": "simulated time (s)",
        "timestep_rayleigh_fraction": "timestep over the Rayleigh time, as LIGGGHTS checks it",
        "timestep_hertz_fraction": ("timestep over the Hertz contact time at LIGGGHTS' last check (the settled "
                                    "heap; about twice that at the pour's impacts)"),
    }

    def check(self, case: Case, where: str) -> None:
        c = case.conditions
        sec = f"{where} [repose]"
        if (c["segments"] > 0) == (c["fill_mass"] > 0):
            raise DemcalError(f"{sec}: give exactly one of segments or fill_mass (> 0)")
        spread = case.physics["segment_length_spread"]
        if spread > 0 and c["segment_length"] * (1 - spread) < 2 * c["sphere_radius"]:
            raise DemcalError(f"{where} [physics] segment_length_spread: {spread:g} makes the shortest segments "
                              f"({c['segment_length'] * (1 - spread):g} m) shorter than one sphere diameter")
        if spread > 0 and c["spheres_per_segment"] == 1:
            raise DemcalError(f"{where} [physics] segment_length_spread: one-sphere segments have one length")
        self.check_rig(case, where, c["segment_length"] * (1 + spread))  # end to end already
        geo = ReposeGeometry(case)
        if not 0 < geo.segment_mass < math.inf:
            raise DemcalError(f"{where} [materials.stalk] density: a segment of density "
                              f"{case.materials['stalk']['density']:g} kg/m3 has a mass of {geo.segment_mass:g} "
                              "kg, not a usable number")
        if c["fill_mass"] > 0 and not geo.fill_segments <= MAX_SEGMENTS:
            raise DemcalError(f"{sec} fill_mass: {c['fill_mass']:g} kg is {geo.fill_segments:.3g} segments, "
                              f"more than {MAX_SEGMENTS}")
        self.check_fill(case, geo, where, f"{geo.segments} segments")

    def read_responses(self, run_dir: Path, case: Case) -> dict[str, float]:
        geo = ReposeGeometry(case)
        return self.read_heap(run_dir, geo, geo.total_spheres,
                              lambda n: f"only {n // geo.spheres} of {geo.segments} segments")[2]

    def condition_figures(self, runs: Sequence[tuple[int, str, Path]], out: Path, slug: str, title: str,
                          target: Mapping[str, float]) -> tuple[list[tuple[Path, str]], list[str]]:
        """The surface profiles of every seed's heap in one figure (against the measured angle), and a
        side and top view of the first heap."""
        from demcal.engine.dump import read_dump
        from demcal.experiments.repose.plots import plot_heap_profiles, plot_heap_views

        heaps, problems = [], []
        for seed, run_id, run_dir in runs:
            try:
                heaps.append((seed, run_id, run_dir, measure_final_heap(run_dir)))
            except (RunFailed, DemcalError) as err:
                problems.append(f"seed {seed} (run {run_id}): {getattr(err, 'reason', err)}")
        if not heaps:
            return [], problems
        angle = target.get("repose_angle_deg")
        profiles = plot_heap_profiles([(f"seed {s}", h) for s, _, _, h in heaps], out / f"profiles-{slug}.png",
                                      title=f"heap profiles, {title}", target_deg=angle)
        figures = [(profiles, "Surface profile of every seed's heap against the radius from its axis (equal "
                              "scales), points of the flank fit coloured by sector, the mean fitted flank (red) "
                              "and " + (f"the measured angle {angle:.2f} deg (dashed black)" if angle is not None
                                        else "no measured angle"))]
        seed, run_id, run_dir, heap = heaps[0]
        try:
            snap = read_dump(run_dir / "final.dump")
            views = plot_heap_views(snap["x"], snap["y"], snap["z"], snap["radius"], out / f"views-{slug}.png",
                                    title=f"{title}, seed {seed} (run {run_id})", floor_z=heap.floor_z_m)
            figures.append((views, f"Side and top view of the spheres of the seed-{seed} heap (equal scales)"))
        except DemcalError as err:
            problems.append(f"views of seed {seed}: {err}")
        return figures, problems


def run_heap_settings(run_dir: Path) -> tuple[dict[str, Any], int]:
    """`heap_settings` of the run in `run_dir` (from its params.json), and its segment count."""
    segments = ReposeGeometry(read_case(Path(run_dir) / "params.json")).segments
    return heap_settings(segments), segments


def measure_final_heap(run_dir: Path) -> ReposeResult:
    """The repose measurement of a run's final heap with the run's own settings; FlankNotMeasurable when
    the heap stands but carries no angle, RunFailed when there is no heap to measure."""
    return measure_final_snapshot(final_snapshot(run_dir), run_heap_settings(run_dir)[0])
