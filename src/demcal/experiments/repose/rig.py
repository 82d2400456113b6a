"""The cylinder-lifting rig that the repose and the mixture experiments share (docs/repose.md).

A steel tube on a steel plate is filled from a pouring slab at its top, lifted at constant speed once
the bulk is at rest, and the heap left on the plate settles. What is the same whatever fills the tube
lives here: the rig's conditions and their checks, the segment clump's geometry, the deck's phase
numbers (settle checks, pouring waves, the lift), the run's own log lines, its progress and its heap
plot. An experiment on this rig (`CylinderLifting`) says what it pours: its template, its geometry
(a `TubeGeometry`) and its contact tables.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Callable
from functools import cache, cached_property
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from demcal.core.physics import youngs_modulus
from demcal.core.schema import Field
from demcal.core.study import Case, read_case
from demcal.engine import meshes
from demcal.engine.dump import Snapshot, read_dump
from demcal.errors import DemcalError
from demcal.experiments.base import Experiment, RunFailed, last_thermo_step, log_count, log_value, read_messages
from demcal.experiments.repose.heap import (
    DEFAULT_MIN_PARTICLES,
    DEFAULT_SECTORS,
    FlankNotMeasurable,
    ReposeResult,
    default_settings,
    heap_moments,
    measure_snapshot,
)
from demcal.experiments.repose.plots import plot_heap_profile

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
# Lifting tests run at mm/s to cm/s (the reference paper: 0.05 m/s); 50 is 50 mm/s typed as m/s.
MAX_LIFT_SPEED = 2.0

# The rig's conditions and its segments', with their defaults and bounds.
RIG_CONDITIONS: dict[str, Field] = {
    "cylinder_inner_diameter": Field(default=0.06, low=0, high=MAX_SIZE, low_open=True, unit="m",
                                     series=True, doc="inner diameter of the lifted tube"),
    "cylinder_height": Field(default=0.25, low=0, high=MAX_SIZE, low_open=True, unit="m", series=True,
                             doc="height of the tube (the fill region)"),
    "lift_speed": Field(default=0.05, low=0, high=MAX_LIFT_SPEED, low_open=True, unit="m/s", series=True,
                        doc="lifting speed of the tube", note="a speed in mm/s?"),
    "segment_length": Field(default=0.02, low=0, high=MAX_SIZE, low_open=True, unit="m", series=True,
                            doc="length of a stalk segment, end to end"),
    "spheres_per_segment": Field(int, default=9, low=1, high=50, series=True, doc="spheres per segment clump"),
    "sphere_radius": Field(default=0.00215, low=MIN_SPHERE_RADIUS, high=MAX_SIZE, unit="m", series=True,
                           doc="radius of the clump spheres"),
    "plate_size": Field(default=0.4, low=0, high=10 * MAX_SIZE, low_open=True, unit="m", series=True,
                        doc="side of the square base plate"),
}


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


def spacing(length: float, radius: float, spheres: int) -> float:
    """Distance (m) between neighbouring sphere centres of a segment (`sphere_centres`); 0 for one sphere."""
    return (length - 2.0 * radius) / (spheres - 1) if spheres > 1 else 0.0


def sphere_centres(length: float, radius: float, spheres: int) -> np.ndarray:
    """Centres (m) of the spheres of a segment along x, symmetric about the origin."""
    if spheres == 1:
        return np.zeros((1, 3))
    x = np.linspace(-length / 2.0 + radius, length / 2.0 - radius, spheres)
    return np.column_stack([x, np.zeros(spheres), np.zeros(spheres)])


class TubeGeometry(ABC):
    """What the deck needs of the rig, derived from a case (pure). An experiment's geometry sets, besides
    the rig's values read here, `segments`, `timestep` (s), `max_radius` (m, the largest sphere) and
    `longest` (m, the particle length the pouring slab must hold twice), and gives the properties
    below that the bulk decides."""

    segments: int
    timestep: float
    max_radius: float
    longest: float

    def __init__(self, case: Case):
        c = case.conditions
        self.case = case
        self.cyl_radius = c["cylinder_inner_diameter"] / 2.0
        self.cyl_height = c["cylinder_height"]
        self.plate_size = c["plate_size"]
        self.length = c["segment_length"]
        self.radius = c["sphere_radius"]
        self.spheres = c["spheres_per_segment"]

    @property
    def numerics(self) -> dict[str, float]:
        return self.case.numerics

    @property
    @abstractmethod
    def particles(self) -> int:
        """Particles (clumps) of the bulk."""

    #: Spheres of the bulk, every clump's.
    total_spheres: int

    @property
    @abstractmethod
    def mean_particle_volume(self) -> float:
        """Mean solid volume (m3) of one particle of the bulk."""

    @property
    @abstractmethod
    def solid_volume(self) -> float:
        """Solid volume (m3) of the whole bulk."""

    @property
    @abstractmethod
    def bulk_mass(self) -> float:
        """Mass (kg) of the whole bulk."""

    @cached_property
    def pour(self) -> tuple[int, float]:
        """Particles per pouring wave (each filling `pour_fraction` of the slab with particles of the
        bulk's mean volume, low enough for random insertion to succeed) and the interval between waves (s)."""
        r, z0, z1 = self.fill_region
        per_wave = self.numerics["pour_fraction"] * math.pi * r**2 * (z1 - z0) / self.mean_particle_volume
        return max(1, math.floor(per_wave)), self.wave_interval

    @property
    def waves(self) -> int:
        """Pouring waves: each kind of particle is spread evenly over them."""
        return math.ceil(self.particles / self.pour[0])

    @property
    def pour_time(self) -> float:
        """Simulated time (s) the pouring takes."""
        return self.waves * self.pour[1]

    @property
    def insert_fraction(self) -> float:
        """Solid volume of the bulk over the tube's volume below the pouring slab."""
        return self.solid_volume / (math.pi * self.cyl_radius**2 * self.fill_region[1])

    @property
    def ke_threshold(self) -> float:
        """Kinetic energy (J) of the bulk below which it is at rest."""
        v = self.numerics["settle_velocity"]  # v * v: a huge v gives inf for check(), where v ** 2 raises
        return 0.5 * self.bulk_mass * (v * v)

    @abstractmethod
    def context(self) -> dict[str, Any]:
        """The deck template's values."""

    @property
    def plate_mesh(self) -> str:
        return f"meshes/repose-plate-{self.plate_size:g}m.stl"

    @property
    def cylinder_mesh(self) -> str:
        return f"meshes/repose-cylinder-d{2 * self.cyl_radius:g}m-h{self.cyl_height:g}m.stl"

    @cached_property
    def fill_region(self) -> tuple[float, float, float]:
        """Radius and z range (m) of the pouring slab at the top of the tube. Whole particles must be
        inside it (all_in), so it only needs to clear the wall by a fraction of a sphere."""
        top = self.cyl_height - 0.5 * self.max_radius
        return (self.cyl_radius - 0.1 * self.max_radius, top - max(2.0 * self.longest, self.cyl_height / 4.0), top)

    @property
    def wave_interval(self) -> float:
        """Time (s) between pouring waves: as fast as a wave falls out of the slab."""
        _, z0, z1 = self.fill_region
        return math.sqrt(2.0 * (z1 - z0) / 9.81)

    @property
    def check_every(self) -> int:
        """Timesteps between settle checks."""
        return max(1, round(self.numerics["check_interval"] / self.timestep))

    @property
    def chunk(self) -> float:
        """Simulated time (s) between settle checks."""
        return self.check_every * self.timestep

    def rig_context(self, moduli: list[float]) -> dict[str, Any]:
        """The deck's values of the rig and its phases; `moduli`: the Young's moduli (Pa) of the types."""
        n, dt = self.numerics, self.timestep
        chunk = self.chunk
        lift_speed = self.case.conditions["lift_speed"]
        fill_r, fill_z0, fill_z1 = self.fill_region
        margin = 0.05 * self.plate_size
        half = self.plate_size / 2.0 + margin
        return {
            "hard_particles": max(moduli) > 1e9,
            "soft_particles": min(moduli) < 5e6,
            "box": {"xlo": -half, "xhi": half, "ylo": -half, "yhi": half, "zlo": -margin,
                    # The lifted tube's mesh must stay inside the box.
                    "zhi": 2.0 * self.cyl_height + margin},
            "skin": self.max_radius,
            "bin_size": 3.0 * self.max_radius,  # the neighbour cutoff: two radii plus the skin
            "timestep": dt,
            "plate_mesh": self.plate_mesh,
            "cylinder_mesh": self.cylinder_mesh,
            "fill_radius": fill_r, "fill_zlo": fill_z0, "fill_zhi": fill_z1,
            "pour_every": max(1, round(self.wave_interval / dt)),
            "pour_velocity": -0.5,
            "check_every": self.check_every,
            "min_chunks": max(1, math.ceil(n["min_phase_time"] / chunk)),
            "fill_chunks": max(1, math.ceil((n["max_fill_time"] + self.pour_time) / chunk)),
            "settle_chunks": max(1, math.ceil(n["max_settle_time"] / chunk)),
            "ke_threshold": self.ke_threshold,
            "lift_speed": lift_speed,
            "lift_per_chunk": lift_speed * chunk,
            "lift_chunks": math.ceil(self.cyl_height / (lift_speed * chunk)) + 1,
            "clearance": 2.0 * self.max_radius,
            "timestep_warn_fraction": min(0.5, n["timestep_fraction"] * 1.1),
        }


class CylinderLifting(Experiment):
    """An experiment on the cylinder-lifting rig. A subclass names its deck template and its geometry,
    checks what it pours (`check`, calling `check_rig` and `check_fill`) and reads its responses."""

    template: str
    geometry: ClassVar[type[TubeGeometry]]

    def check_rig(self, case: Case, where: str, longest: float, particle: str = "a segment") -> None:
        """The rig's checks: its segments, a tube wide enough for the longest particle (`particle`, in
        words) to turn in, `longest` (m) end to end, the plate, the materials' moduli."""
        c = case.conditions
        sec = f"{where} [{self.name}]"
        if c["segment_length"] < 2 * c["sphere_radius"]:
            raise DemcalError(f"{sec} segment_length: {c['segment_length']:g} m is shorter than one "
                              f"sphere diameter (2 x sphere_radius = {2 * c['sphere_radius']:g} m); is one of "
                              "them in mm?")
        if c["spheres_per_segment"] == 1 and not math.isclose(c["segment_length"], 2 * c["sphere_radius"]):
            raise DemcalError(f"{sec}: a one-sphere segment has segment_length = 2 sphere_radius")
        gap = spacing(c["segment_length"], c["sphere_radius"], c["spheres_per_segment"]) - 2 * c["sphere_radius"]
        if gap > 1e-12:
            need = math.ceil((c["segment_length"] - 2 * c["sphere_radius"]) / (2 * c["sphere_radius"])) + 1
            raise DemcalError(f"{sec} spheres_per_segment: {c['spheres_per_segment']} spheres of radius "
                              f"{c['sphere_radius']:g} m leave gaps of {gap:.3g} m between neighbours along a "
                              f"{c['segment_length']:g} m segment, a chain of beads, not a stalk; use at least {need}")
        if c["cylinder_inner_diameter"] <= longest:
            raise DemcalError(f"{sec} cylinder_inner_diameter: {c['cylinder_inner_diameter']:g} m is "
                              f"narrower than {particle} ({longest:g} m long) can turn in")
        if c["plate_size"] < 2 * c["cylinder_inner_diameter"]:
            raise DemcalError(f"{sec} plate_size: {c['plate_size']:g} m must be at least twice the "
                              "cylinder diameter or the heap runs off the plate")
        # The energy density feeds the particles' cohesion model only: with the model off it is inert,
        # and two studies (or factor levels) differing in it would run one test.
        if case.physics["cohesion"] == "off" and case.physics["cohesion_energy_density"] > 0:
            raise DemcalError(f"{where} [physics] cohesion_energy_density: "
                              f"{case.physics['cohesion_energy_density']:g} J/m3 changes nothing while cohesion = "
                              '"off"; set [physics] cohesion = "sjkr" to use it')
        for name, material in case.materials.items():
            if not youngs_modulus(material) < math.inf:
                raise DemcalError(f"{where} [materials.{name}] shear_modulus: {material['shear_modulus']:g} Pa "
                                  "gives a Young's modulus 2 G (1 + nu) that is not finite")

    def check_fill(self, case: Case, geo: TubeGeometry, where: str, bulk: str) -> None:
        """The bulk (`bulk`: what it is, in words) fits below the pouring slab, and the timestep and every
        step count the deck derives are numbers LIGGGHTS can hold."""
        c, n = case.conditions, case.numerics
        sec, num = f"{where} [{self.name}]", f"{where} [numerics]"
        if geo.total_spheres < DEFAULT_MIN_PARTICLES:
            raise DemcalError(f"{sec}: {bulk} are {geo.total_spheres} spheres, fewer than the "
                              f"{DEFAULT_MIN_PARTICLES} a heap needs to be measured: every run would fail")
        if geo.fill_region[1] <= 0:
            raise DemcalError(f"{sec} cylinder_height: {c['cylinder_height']:g} m leaves no room below the "
                              f"pouring slab ({geo.fill_region[2] - geo.fill_region[1]:g} m deep): raise it")
        if geo.insert_fraction > MAX_INSERT_FRACTION:
            raise DemcalError(
                f"{sec}: {bulk} would fill {100 * geo.insert_fraction:.0f}% of the tube below its pouring slab "
                f"(at most {100 * MAX_INSERT_FRACTION:.0f}%): raise cylinder_height or cylinder_inner_diameter, "
                "or pour less")
        dt = geo.timestep
        if not 0 < dt < math.inf:
            raise DemcalError(f"{where} [materials]: the timestep ({dt:g} s, timestep_fraction of the Rayleigh "
                              "time of the smallest sphere, from its density and shear_modulus) is not a usable "
                              "number")

        def bound(count: float, what: str) -> None:
            if not count <= MAX_COUNT:
                raise DemcalError(f"{what} ({count:.3g}); LIGGGHTS counts steps in 32-bit integers "
                                  f"(at most {MAX_COUNT})")

        bound(n["check_interval"] / dt, f"{num} check_interval: {n['check_interval']:g} s is too many "
              f"timesteps of {dt:.3g} s between settle checks (the timestep is timestep_fraction "
              f"{n['timestep_fraction']:g} of the Rayleigh time of the smallest sphere, from [materials] density "
              "and shear_modulus: is one of them off by orders of magnitude?)")
        chunk = geo.chunk
        bound(n["min_phase_time"] / chunk, f"{num} min_phase_time: {n['min_phase_time']:g} s is too many "
              "settle checks")
        bound((n["max_fill_time"] + geo.pour_time) / chunk, f"{num} max_fill_time: {n['max_fill_time']:g} s "
              "is too many settle checks")
        bound(n["max_settle_time"] / chunk, f"{num} max_settle_time: {n['max_settle_time']:g} s is too many "
              "settle checks")
        bound(geo.wave_interval / dt, f"{sec}: the interval between pouring waves is too many timesteps")
        speed = c["lift_speed"]
        bound(geo.cyl_height / speed / chunk, f"{sec} lift_speed: {speed:g} m/s needs too many settle checks "
              "to lift the tube")
        if not speed * chunk < math.inf:
            raise DemcalError(f"{sec} lift_speed: {speed:g} m/s lifts the tube by more than a usable number of "
                              "metres per settle check")
        if not geo.ke_threshold < math.inf:
            raise DemcalError(f"{num} settle_velocity: {n['settle_velocity']:g} m/s gives a kinetic energy "
                              "threshold that is not a usable number")

    def inputs(self, case: Case) -> dict[str, str]:
        geo = self.geometry(case)
        return {
            "in.deck": self.render_deck(case, geo.context()),
            geo.plate_mesh: meshes.plate_stl(geo.plate_size),
            geo.cylinder_mesh: meshes.tube_stl(geo.cyl_radius, geo.cyl_height),
        }

    def read_heap(self, run_dir: Path, geo: TubeGeometry, spheres: int, poured: Callable[[int], str]
                  ) -> tuple[Any, ReposeResult | None, dict[str, float]]:
        """What every run of the rig yields: its final snapshot, the heap's measurement (None when too
        flat for an angle) and the responses of the heap, its moments and the lift record. RunFailed
        when fewer than `spheres` were poured (`poured(inserted)` says how many, in words)."""
        messages = read_messages(run_dir)
        inserted = log_count(messages, "inserted atoms")
        if inserted < spheres:
            raise RunFailed(f"{poured(inserted)} were poured within max_fill_time; raise it or "
                            "cylinder_inner_diameter")
        record = lift_record(messages, inserted, geo.timestep)
        snap = final_snapshot(run_dir)
        heap, responses = measured_heap(snap, heap_settings(geo.segments))
        return snap, heap, {**responses, **heap_moments(snap["x"], snap["y"], snap["z"]), **record}

    def progress(self, run_dir: Path, case: Case) -> str:
        """The phase a running heap is in and its simulated time against the phase's end."""
        geo = self.geometry(case)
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
        segments = self.geometry(read_case(Path(run_dir) / "params.json")).segments
        try:
            heap = measure_final_snapshot(final_snapshot(run_dir), heap_settings(segments))
        except FlankNotMeasurable:
            raise RunFailed("no heap profile to plot: the heap is too small or flat to carry an angle") from None
        plot_heap_profile(heap, path, title=title)


def heap_sectors(segments: int) -> int:
    """Azimuthal sectors for a heap of `segments` clumps: the measurement's default (8) for every size.
    Averaged over offset grids, the angle of real heaps of 160 to 350 clumps has a plateau from about 4
    to 10 sectors (more sectors flatten small heaps); see docs/repose-measurement.md."""
    return DEFAULT_SECTORS


def heap_settings(segments: int) -> dict[str, Any]:
    """The `measure_repose` settings for the final heap of a run of `segments` clumps: what the run's
    responses are measured with, and what `demcal measure repose` uses on a run's dump."""
    return {**default_settings(), "n_sectors": heap_sectors(segments)}


def measure_final_snapshot(snap: Snapshot, settings: dict[str, Any]) -> ReposeResult:
    """The repose measurement of a run's final snapshot (x, y, z, radius in m) with the heap settings
    of its size, its timestep and source kept; FlankNotMeasurable for a heap without an angle,
    RunFailed when there is no heap."""
    try:
        return measure_snapshot(snap, **settings)
    except FlankNotMeasurable as flat:
        raise flat from None
    except DemcalError as err:
        raise RunFailed(f"no measurable heap: {err}") from None


def final_snapshot(run_dir: Path) -> Snapshot:
    """The final heap of a run (its final.dump); RunFailed when there is none to read."""
    try:
        return read_dump(Path(run_dir) / "final.dump")
    except DemcalError as err:
        raise RunFailed(f"no measurable heap: {err}") from None


def measured_heap(snap: Snapshot, settings: dict[str, Any]) -> tuple[ReposeResult | None, dict[str, float]]:
    """The measurement of a final heap and its responses (`heap_responses`, `angle_measured` 1). A heap
    too small or flat to carry an angle is a measurement failure of the angle, not a run failure: the
    measurement is None, the angle and base radius NaN (left out, never averaged in), the height counts
    and `angle_measured` is 0. RunFailed when there is no heap at all."""
    try:
        heap = measure_final_snapshot(snap, settings)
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
    final = log_count(messages, "final atoms")
    return {
        "lost_fraction": (inserted - final) / inserted,
        "settled": float("phase settle reached its time cap" not in messages
                         and "phase fill reached its time cap" not in messages),
        "simulated_time_s": log_count(messages, "final step") * timestep,
        "timestep_rayleigh_fraction": log_value(messages, "timestep fraction of rayleigh time"),
        "timestep_hertz_fraction": log_value(messages, "timestep fraction of hertz time"),
    }
