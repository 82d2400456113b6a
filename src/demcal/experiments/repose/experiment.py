"""Cylinder-lifting angle of repose of stalk segments (rigid 9-sphere clumps).

A steel tube standing on a steel plate is filled with randomly oriented segments; once the bulk is at
rest the tube is lifted at constant speed until its lower edge clears the highest particle, the heap
settles, and its final state is dumped. See docs/repose.md.
"""

from __future__ import annotations

import math
import re
from functools import cache, cached_property
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from demcal.core.errors import DemcalError
from demcal.core.physics import rayleigh_time, youngs_modulus
from demcal.core.schema import Field
from demcal.core.seeds import prime_seeds
from demcal.core.study import Case, read_case
from demcal.engine import deck, meshes
from demcal.engine.dump import read_dump
from demcal.experiments.base import Experiment, RunFailed, last_thermo_step
from demcal.experiments.repose.heap import (
    DEFAULT_SECTORS,
    FlankNotMeasurable,
    ReposeResult,
    default_settings,
    heap_moments,
    measure_repose,
)
from demcal.experiments.repose.plots import plot_heap_profile

LOG_LINE = re.compile(r"^demcal: (.+)$", re.MULTILINE)
# Solid fraction of the tube below the pouring slab that the poured bulk may need; a loose heap of
# segments packs at about 0.35-0.4.
MAX_INSERT_FRACTION = 0.3
# LIGGGHTS counts steps (run N, loop variables, insert_every) in 32-bit integers.
MAX_COUNT = 2**31 - 1
MAX_SEGMENTS = 200000
# Sizes of the rig and its segments (m): the bounds keep every derived quantity (volumes, areas, the
# timestep) a normal floating-point number.
MAX_SIZE = 10.0
MIN_SPHERE_RADIUS = 1e-5


@cache
def segment_volume(length: float, radius: float, spheres: int, samples: int = 4001) -> float:
    """Volume (m3) of the union of `spheres` equal spheres on a line spanning `length` end to end.

    The union is a solid of revolution, so its volume is the integral of pi rho(x)^2 along the axis,
    rho being the largest sphere cross-section at x. Exact up to the quadrature.
    """
    centres = sphere_centres(length, radius, spheres)[:, 0]
    return axial_union_volume(centres, np.full(spheres, radius), -length / 2.0, length / 2.0, samples)


def axial_union_volume(centres: np.ndarray, radii: np.ndarray, lo: float, hi: float, samples: int = 4001) -> float:
    """Volume (m3) of the union of spheres centred on the x axis at `centres` with `radii`, all of them
    between x = lo and x = hi: the integral of pi rho(x)^2, rho being the largest sphere cross-section
    at x (the union is a solid of revolution). Exact up to the quadrature."""
    x = np.linspace(lo, hi, samples)
    rho2 = np.clip(np.asarray(radii)[None, :] ** 2 - (x[:, None] - np.asarray(centres)[None, :]) ** 2,
                   0.0, None).max(axis=1)
    return float(np.pi * np.trapezoid(rho2, x))


def sphere_centres(length: float, radius: float, spheres: int) -> np.ndarray:
    """Centres (m) of the spheres of a segment along x, symmetric about the origin."""
    if spheres == 1:
        return np.zeros((1, 3))
    x = np.linspace(-length / 2.0 + radius, length / 2.0 - radius, spheres)
    return np.column_stack([x, np.zeros(spheres), np.zeros(spheres)])


class Repose(Experiment):
    name = "repose"
    materials = ("stalk", "steel")
    contact_pairs = ("stalk-stalk", "stalk-steel")
    physics: ClassVar[tuple[str, ...]] = ("rolling_friction_model", "cohesion", "cohesion_energy_density",
                                          "wall_cohesion_energy_density", "plate_friction_ratio",
                                          "segment_length_spread")
    optional_responses: ClassVar[tuple[str, ...]] = ("repose_angle_deg", "repose_angle_sd_deg", "base_radius_m",
                                                     "fit_r2")
    series: ClassVar[dict[str, str]] = {
        "segments": "heap size", "cylinder_inner_diameter": "tube diameter", "lift_speed": "lifting speed",
        "segment_length": "segment length"}
    conditions: ClassVar[dict[str, Field]] = {
        "cylinder_inner_diameter": Field(default=0.06, low=0, high=MAX_SIZE, low_open=True, unit="m",
                                         series=True, doc="inner diameter of the lifted tube"),
        "cylinder_height": Field(default=0.25, low=0, high=MAX_SIZE, low_open=True, unit="m", series=True,
                                 doc="height of the tube (the fill region)"),
        "segments": Field(int, default=0, low=0, high=MAX_SEGMENTS, series=True,
                          doc="number of stalk segments (0: use fill_mass)"),
        "fill_mass": Field(default=0.0, low=0, unit="kg", series=True,
                           doc="mass of stalk segments to fill (0: use segments)"),
        "lift_speed": Field(default=0.05, low=0, low_open=True, unit="m/s", series=True,
                            doc="lifting speed of the tube"),
        "segment_length": Field(default=0.02, low=0, high=MAX_SIZE, low_open=True, unit="m", series=True,
                                doc="length of a stalk segment, end to end"),
        "spheres_per_segment": Field(int, default=9, low=1, high=50, series=True,
                                     doc="spheres per segment clump"),
        "sphere_radius": Field(default=0.00215, low=MIN_SPHERE_RADIUS, high=MAX_SIZE, unit="m", series=True,
                               doc="radius of the clump spheres"),
        "plate_size": Field(default=0.4, low=0, high=10 * MAX_SIZE, low_open=True, unit="m", series=True,
                            doc="side of the square base plate"),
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
        "timestep_hertz_fraction": "timestep over the Hertz contact time, as LIGGGHTS checks it",
    }

    def check(self, case: Case, where: str) -> None:
        c = case.conditions
        sec = f"{where} [repose]"
        if (c["segments"] > 0) == (c["fill_mass"] > 0):
            raise DemcalError(f"{sec}: give exactly one of segments or fill_mass (> 0)")
        if c["segment_length"] < 2 * c["sphere_radius"]:
            raise DemcalError(f"{sec} segment_length: {c['segment_length']:g} m is shorter than one "
                              f"sphere diameter ({2 * c['sphere_radius']:g} m)")
        spread = case.physics["segment_length_spread"]
        if spread > 0 and c["segment_length"] * (1 - spread) < 2 * c["sphere_radius"]:
            raise DemcalError(f"{where} [physics] segment_length_spread: {spread:g} makes the shortest segments "
                              f"({c['segment_length'] * (1 - spread):g} m) shorter than one sphere diameter")
        if spread > 0 and c["spheres_per_segment"] == 1:
            raise DemcalError(f"{where} [physics] segment_length_spread: one-sphere segments have one length")
        if c["spheres_per_segment"] == 1 and not math.isclose(c["segment_length"], 2 * c["sphere_radius"]):
            raise DemcalError(f"{sec}: a one-sphere segment has segment_length = 2 sphere_radius")
        longest = c["segment_length"] * (1 + spread)
        if c["cylinder_inner_diameter"] <= longest + 2 * c["sphere_radius"]:
            raise DemcalError(f"{sec} cylinder_inner_diameter: {c['cylinder_inner_diameter']:g} m is "
                              f"narrower than a segment ({longest:g} m long) can turn in")
        if c["plate_size"] < 2 * c["cylinder_inner_diameter"]:
            raise DemcalError(f"{sec} plate_size: {c['plate_size']:g} m must be at least twice the "
                              "cylinder diameter or the heap runs off the plate")
        for name, material in case.materials.items():
            if not youngs_modulus(material) < math.inf:
                raise DemcalError(f"{where} [materials.{name}] shear_modulus: {material['shear_modulus']:g} Pa "
                                  "gives a Young's modulus 2 G (1 + nu) that is not finite")
        geo = _Geometry(case)
        if not 0 < geo.segment_mass < math.inf:
            raise DemcalError(f"{where} [materials.stalk] density: a segment of density "
                              f"{case.materials['stalk']['density']:g} kg/m3 has a mass of {geo.segment_mass:g} "
                              "kg, not a usable number")
        if c["fill_mass"] > 0 and not geo.fill_segments <= MAX_SEGMENTS:
            raise DemcalError(f"{sec} fill_mass: {c['fill_mass']:g} kg is {geo.fill_segments:.3g} segments, "
                              f"more than {MAX_SEGMENTS}")
        if geo.fill_region[1] <= 0:
            raise DemcalError(f"{sec} cylinder_height: {c['cylinder_height']:g} m leaves no room below the "
                              f"pouring slab ({geo.fill_region[2] - geo.fill_region[1]:g} m deep): raise it")
        if geo.insert_fraction > MAX_INSERT_FRACTION:
            raise DemcalError(
                f"{sec}: {geo.segments} segments would fill {100 * geo.insert_fraction:.0f}% of the "
                f"tube below its pouring slab (at most {100 * MAX_INSERT_FRACTION:.0f}%): raise "
                "cylinder_height or cylinder_inner_diameter, or fill fewer segments")
        self._check_counts(case, geo, where)

    def _check_counts(self, case: Case, geo: _Geometry, where: str) -> None:
        """The timestep and every step count the deck derives must be numbers LIGGGHTS can hold."""
        n, sec, num = case.numerics, f"{where} [repose]", f"{where} [numerics]"
        dt = geo.timestep
        if not 0 < dt < math.inf:
            raise DemcalError(f"{where} [materials.stalk]: the timestep ({dt:g} s, timestep_fraction of the "
                              "Rayleigh time of density, shear_modulus and sphere_radius) is not a usable number")

        def bound(count: float, what: str) -> None:
            if not count <= MAX_COUNT:
                raise DemcalError(f"{what} ({count:.3g}); LIGGGHTS counts steps in 32-bit integers "
                                  f"(at most {MAX_COUNT})")

        bound(n["check_interval"] / dt, f"{num} check_interval: {n['check_interval']:g} s is too many "
              f"timesteps of {dt:.3g} s (from sphere_radius, density and shear_modulus) between settle checks")
        chunk = max(1, round(n["check_interval"] / dt)) * dt
        bound(n["min_phase_time"] / chunk, f"{num} min_phase_time: {n['min_phase_time']:g} s is too many "
              "settle checks")
        bound((n["max_fill_time"] + geo.pour_time) / chunk, f"{num} max_fill_time: {n['max_fill_time']:g} s "
              "is too many settle checks")
        bound(n["max_settle_time"] / chunk, f"{num} max_settle_time: {n['max_settle_time']:g} s is too many "
              "settle checks")
        bound(geo.pour[1] / dt, f"{sec}: the interval between pouring waves is too many timesteps")
        speed = case.conditions["lift_speed"]
        bound(geo.cyl_height / speed / chunk, f"{sec} lift_speed: {speed:g} m/s needs too many settle checks "
              "to lift the tube")
        if not speed * chunk < math.inf:
            raise DemcalError(f"{sec} lift_speed: {speed:g} m/s lifts the tube by more than a usable number of "
                              "metres per settle check")
        v = n["settle_velocity"]
        if not 0.5 * geo.segments * geo.segment_mass * v * v < math.inf:
            raise DemcalError(f"{num} settle_velocity: {v:g} m/s gives a kinetic energy threshold that is "
                              "not a usable number")

    def inputs(self, case: Case) -> dict[str, str]:
        geo = _Geometry(case)
        return {
            "in.deck": deck.render("repose.lmp.j2", geo.context()),
            geo.plate_mesh: meshes.plate_stl(geo.plate_size),
            geo.cylinder_mesh: meshes.tube_stl(geo.cyl_radius, geo.cyl_height),
        }

    def read_responses(self, run_dir: Path, case: Case) -> dict[str, float]:
        geo = _Geometry(case)
        messages = read_messages(run_dir)
        inserted = _count(messages, "inserted atoms")
        if inserted < geo.segments * geo.spheres:
            raise RunFailed(f"only {inserted // geo.spheres} of {geo.segments} segments were poured "
                            "within max_fill_time; raise it or cylinder_inner_diameter")
        record = lift_record(messages, inserted, geo.timestep)
        snap = _final_snapshot(run_dir)
        angle = measured_heap(snap, heap_settings(geo.segments))[1]
        return {**angle, **heap_moments(snap["x"], snap["y"], snap["z"]), **record}

    def progress(self, run_dir: Path, case: Case) -> str:
        """The phase a running heap is in and its simulated time against the phase's end."""
        geo = _Geometry(case)
        step = last_thermo_step(run_dir / "log.liggghts")
        if step is None:
            return "starting"
        try:
            text = (run_dir / "log.liggghts").read_text(errors="replace")
        except OSError:
            return "starting"
        t = step * geo.timestep
        fill_end = case.numerics["max_fill_time"] + geo.pour_time
        if "demcal: phase settle" in text:
            return f"writing the heap, {t:.2f} s simulated"
        if "demcal: phase lift" in text:
            return f"settle {t:.2f} s (at most {case.numerics['max_settle_time']:g} s more)"
        if "demcal: phase fill" in text:
            return f"lift {t:.2f} s (at most {geo.cyl_height / case.conditions['lift_speed']:.2g} s of lift)"
        return f"fill {t:.2f} of at most {fill_end:.2f} s"

    def plot(self, run_dir: Path, path: Path, title: str) -> None:
        plot_heap_profile(measure_final_heap(run_dir), path, title=title)


def heap_sectors(segments: int) -> int:
    """Azimuthal sectors for a heap of `segments` clumps: the measurement's default (8) for every size.
    Averaged over offset grids, the angle of real heaps of 160 to 350 clumps has a plateau from about 4
    to 10 sectors (more sectors flatten small heaps); see docs/repose-measurement.md."""
    return DEFAULT_SECTORS


def heap_settings(segments: int) -> dict[str, Any]:
    """The `measure_repose` settings for the final heap of a run of `segments` clumps: what the run's
    responses are measured with, and what `demcal measure repose` uses on a run's dump."""
    return {**default_settings(), "n_sectors": heap_sectors(segments)}


def run_heap_settings(run_dir: Path) -> tuple[dict[str, Any], int]:
    """`heap_settings` of the run in `run_dir` (from its params.json), and its segment count."""
    segments = _Geometry(read_case(Path(run_dir) / "params.json")).segments
    return heap_settings(segments), segments


def measure_final_heap(run_dir: Path, segments: int | None = None) -> ReposeResult:
    """The repose measurement of a run's final heap; FlankNotMeasurable when the heap stands but carries
    no angle, RunFailed when there is no heap to measure."""
    settings = run_heap_settings(run_dir)[0] if segments is None else heap_settings(segments)
    return measure_snapshot(_final_snapshot(run_dir), settings)


def measure_snapshot(snap: Any, settings: dict[str, Any]) -> ReposeResult:
    """The repose measurement of a read dump snapshot (x, y, z, radius in m) with the heap settings of
    its size; FlankNotMeasurable for a heap without an angle, RunFailed when there is no heap."""
    try:
        return measure_repose(snap["x"], snap["y"], snap["z"], snap["radius"], **settings)
    except FlankNotMeasurable as flat:
        raise flat from None
    except DemcalError as err:
        raise RunFailed(f"no measurable heap: {err}") from None


def _final_snapshot(run_dir: Path) -> Any:
    try:
        return read_dump(Path(run_dir) / "final.dump")
    except DemcalError as err:
        raise RunFailed(f"no measurable heap: {err}") from None


def read_messages(run_dir: Path) -> list[str]:
    """The deck's own `demcal: ...` lines of a run's log."""
    return LOG_LINE.findall((run_dir / "log.liggghts").read_text(errors="replace"))


def measured_heap(snap: Any, settings: dict[str, Any]) -> tuple[ReposeResult | None, dict[str, float]]:
    """The measurement of a final heap and its responses (`heap_responses`, `angle_measured` 1). A heap
    too small or flat to carry an angle is a measurement failure of the angle, not a run failure: the
    measurement is None, the angle and base radius NaN (left out, never averaged in), the height counts
    and `angle_measured` is 0. RunFailed when there is no heap at all."""
    try:
        heap = measure_snapshot(snap, settings)
    except FlankNotMeasurable as flat:
        return None, {"repose_angle_deg": math.nan, "repose_angle_sd_deg": math.nan, "heap_height_m": flat.height_m,
                      "base_radius_m": math.nan, "fit_r2": math.nan, "sectors_used": 0,
                      "n_particles": flat.n_particles, "angle_measured": 0.0}
    return heap, {**heap_responses(heap), "angle_measured": 1.0}


def heap_responses(heap: ReposeResult) -> dict[str, float]:
    """The responses a cylinder-lifting test reads off its measured heap."""
    return {"repose_angle_deg": heap.angle_deg, "repose_angle_sd_deg": heap.angle_sd_deg,
            "heap_height_m": heap.height_m, "base_radius_m": heap.base_radius_m, "fit_r2": heap.r2_mean,
            "sectors_used": heap.n_sectors_used, "n_particles": heap.n_particles}


def lift_record(messages: list[str], inserted: int, timestep: float) -> dict[str, float]:
    """What every cylinder-lifting run records besides its heap: the share of spheres lost, whether
    the phases settled, the simulated time and the timestep checks. RunFailed when the tube was
    lifted whole (the bulk jammed in it)."""
    if "phase lift reached its time cap" in messages:
        raise RunFailed("the tube was lifted by its full height without clearing the bulk")
    final = _count(messages, "final atoms")
    return {
        "lost_fraction": (inserted - final) / inserted,
        "settled": float("phase settle reached its time cap" not in messages
                         and "phase fill reached its time cap" not in messages),
        "simulated_time_s": _count(messages, "final step") * timestep,
        "timestep_rayleigh_fraction": _value(messages, "timestep fraction of rayleigh time"),
        "timestep_hertz_fraction": _value(messages, "timestep fraction of hertz time"),
    }


def _value(messages: list[str], key: str) -> float:
    """The number at the end of the deck's `demcal: <key> <number>` line."""
    for m in messages:
        if m.startswith(key):
            return float(m.split()[-1])
    raise RunFailed(f"the log has no 'demcal: {key}' line: the deck did not reach that point")


def _count(messages: list[str], key: str) -> int:
    return int(_value(messages, key))


class _Geometry:
    """Everything the deck needs, derived from a case (pure)."""

    def __init__(self, case: Case):
        c = case.conditions
        self.case = case
        self.cyl_radius = c["cylinder_inner_diameter"] / 2.0
        self.cyl_height = c["cylinder_height"]
        self.plate_size = c["plate_size"]
        self.length = c["segment_length"]
        self.radius = c["sphere_radius"]
        self.spheres = c["spheres_per_segment"]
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

    @property
    def plate_mesh(self) -> str:
        return f"meshes/repose-plate-{self.plate_size:g}m.stl"

    @property
    def cylinder_mesh(self) -> str:
        return f"meshes/repose-cylinder-d{2 * self.cyl_radius:g}m-h{self.cyl_height:g}m.stl"

    @cached_property
    def fill_region(self) -> tuple[float, float, float]:
        """Radius and z range (m) of the pouring slab at the top of the tube. Whole segments must be
        inside it (all_in), so it only needs to clear the wall by a fraction of a sphere."""
        top = self.cyl_height - 0.5 * self.radius
        return (self.cyl_radius - 0.1 * self.radius, top - max(2.0 * self.length, self.cyl_height / 4.0),
                top)

    @cached_property
    def pour(self) -> tuple[int, float]:
        """Segments per pouring wave and the interval between waves (s): each wave fills the
        `pour_fraction` of the slab (low enough for random insertion to succeed), and waves come as
        fast as a wave falls out of the slab."""
        r, z0, z1 = self.fill_region
        per_wave = self.numerics["pour_fraction"] * math.pi * r**2 * (z1 - z0) / self.volume
        interval = math.sqrt(2.0 * (z1 - z0) / 9.81)
        return max(1, math.floor(per_wave)), interval

    @property
    def insert_fraction(self) -> float:
        """Solid volume of all segments over the tube volume: the bulk must fit below the slab."""
        return self.segments * self.volume / (math.pi * self.cyl_radius**2 * self.fill_region[1])

    def context(self) -> dict:
        case, n = self.case, self.numerics
        stalk, steel = case.materials["stalk"], case.materials["steel"]
        ss, sw = case.contact("stalk", "stalk"), case.contact("stalk", "steel")
        e_stalk, e_steel = youngs_modulus(stalk), youngs_modulus(steel)
        check_every = max(1, round(n["check_interval"] / self.timestep))
        chunk = check_every * self.timestep
        lift_speed = case.conditions["lift_speed"]
        fill_r, fill_z0, fill_z1 = self.fill_region
        margin = 0.05 * self.plate_size
        half = self.plate_size / 2.0 + margin
        phys = case.physics
        # The plate gets a steel type of its own only when its friction differs from the cylinder's, so
        # a deck without the switch is the two-type deck it always was.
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
        return {
            "hard_particles": max(e_stalk, e_steel) > 1e9,
            "soft_particles": min(e_stalk, e_steel) < 5e6,
            "box": {"xlo": -half, "xhi": half, "ylo": -half, "yhi": half, "zlo": -margin,
                    # The lifted tube's mesh must stay inside the box.
                    "zhi": 2.0 * self.cyl_height + margin},
            "skin": self.radius,
            "bin_size": 3.0 * self.radius,  # the neighbour cutoff: two radii plus the skin
            "n_types": n_types,
            "youngs_modulus": [e_stalk] + [e_steel] * (n_types - 1),
            "poisson_ratio": [stalk["poisson_ratio"]] + [steel["poisson_ratio"]] * (n_types - 1),
            "restitution": pair("restitution"),
            "static_friction": pair("static_friction", plate_ratio * sw["static_friction"]),
            "rolling_friction": pair("rolling_friction"),
            "rolling_friction_model": phys["rolling_friction_model"],
            "cohesion": phys["cohesion"],
            "wall_cohesion": "sjkr" if wall_ced > 0 else phys["cohesion"],
            "cohesion_energy_density": cohesion,
            "timestep": self.timestep,
            "plate_mesh": self.plate_mesh,
            "cylinder_mesh": self.cylinder_mesh,
            "templates": templates,
            "spheres_per_segment": self.spheres,
            "sphere_radius": self.radius,
            "density": stalk["density"],
            "seeds": {"distribution": seeds[1], "insertion": seeds[2]},
            "fill_radius": fill_r, "fill_zlo": fill_z0, "fill_zhi": fill_z1,
            "segments": self.segments,
            "pour_rate": self.pour[0] / self.pour[1],
            "pour_every": max(1, round(self.pour[1] / self.timestep)),
            "pour_velocity": -0.5,
            "check_every": check_every,
            "min_chunks": max(1, math.ceil(n["min_phase_time"] / chunk)),
            "fill_chunks": max(1, math.ceil((n["max_fill_time"] + self.pour_time) / chunk)),
            "settle_chunks": max(1, math.ceil(n["max_settle_time"] / chunk)),
            "ke_threshold": 0.5 * self.segments * self.segment_mass * n["settle_velocity"] ** 2,
            "lift_speed": lift_speed,
            "lift_per_chunk": lift_speed * chunk,
            "lift_chunks": math.ceil(self.cyl_height / (lift_speed * chunk)) + 1,
            "clearance": 2.0 * self.radius,
            "timestep_warn_fraction": min(0.5, n["timestep_fraction"] * 1.1),
        }

    @property
    def pour_time(self) -> float:
        """Simulated time (s) the pouring takes."""
        per_wave, interval = self.pour
        return math.ceil(self.segments / per_wave) * interval

    @property
    def numerics(self) -> dict[str, float]:
        return self.case.numerics
