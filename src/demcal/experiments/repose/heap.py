"""Angle of repose of a heap of spheres on a flat floor.

Method (docs/repose-measurement.md gives the reasoning and the measured accuracy):

1. Particles whose centre is below the floor (fallen off the plate) are left out. The heap axis is the
   centroid (x, y) of the highest 10 % of the particles, unless `centre` is given.
2. Around the axis the plane is cut into `n_sectors` equal azimuthal sectors and each sector into radial
   bins of equal area (bin edges at rho^2 = k * 2 * r_ref * bin_width, so a bin is `bin_width` wide at
   r_ref = half the radius holding 95 % of the stacked particles, those with tops above 1.5 of their
   own diameters).
   Equal areas give every bin about the same number of candidate particles, so the surface estimate is
   equally biased everywhere; a fixed width would put few particles in the bins near the axis and
   flatten the fitted slope.
3. The surface point of a bin is the particle with the highest top (z + r). On a slope the highest
   particle of a wide bin is simply the innermost one, so after a first fit the choice is repeated with
   the top detrended by the sector's slope (the particle lying least below the fitted line wins), which
   removes the dependence on bin width. A surface point keeps its own radius and height.
4. Heap height H = median over sectors of the highest surface point. Per sector, the surface points on
   the flank (outside the sector's peak) with heights between `fit_range` fractions of H (and never
   below 1.5 of the sphere's own diameters, the floor layer) are fitted with a straight line,
   height = a + b * rho; points further than max(3 robust SD, d/4) from the line are dropped and the
   line refitted. The sector angle is atan(-b); the reported angle is the mean over the sectors, the
   spread their standard deviation, the base radius the mean of the lines' floor crossings.
5. Steps 2 to 4 are made on `grids` sector x ring grids, each shifted by a fraction of a sector and of a
   ring, and the sector fits of all of them are pooled: where the bin edges fall is arbitrary, and on the
   rough surface of a real heap it moved the angle of one grid by about a degree.

Units: lengths in m, angles in degrees.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from demcal.errors import DemcalError

__all__ = [
    "DEFAULT_FIT_RANGE",
    "DEFAULT_SECTORS",
    "HeapProfile",
    "ReposeResult",
    "SectorFit",
    "default_settings",
    "heap_moments",
    "measure_dump",
    "measure_repose",
    "measure_snapshot",
    "synthetic_cone",
]

#: Sectors, fit band and offset grids: where the angle of real heaps of 160 to 350 clumps changes least
#: with the settings (docs/repose-measurement.md, "Sensitivity to the settings").
DEFAULT_SECTORS = 8
DEFAULT_FIT_RANGE = (0.2, 0.9)
#: Fewer particles than this cannot form a measurable heap.
DEFAULT_MIN_PARTICLES = 30
#: Surface points a sector needs on its flank for a line fit.
DEFAULT_MIN_FIT_POINTS = 5
#: Height / radius-holding-95%-of-particles above this means the column stood (a cone of 60 deg gives
#: about 2.0; see the docs).
DEFAULT_MAX_ASPECT = 2.0
#: A heap lower than this many particle diameters is a flat layer, not a heap.
DEFAULT_MIN_HEIGHT_DIAMETERS = 3.0
#: Mean flank angles above this are a standing (partly collapsed) column, not a repose angle.
DEFAULT_MAX_ANGLE_DEG = 70.0
#: Tops below this many of the sphere's own diameters above the floor belong to the floor layer (one
#: sphere deep): they are never fitted and do not count towards the heap's extent. Each sphere's own, not
#: the median: in a mixture the median is a seed's, and a stalk lying on the floor stands above 1.5 of
#: those (4.3 mm against 4.2), where 16 such strays had halved a 25 deg heap's angle.
FLOOR_LAYER_DIAMETERS = 1.5
#: Detrended re-selections of the surface points after the first fit (see step 3 of the method).
DEFAULT_REFINE = 1
#: Offset sector x ring grids averaged (see measure_repose).
DEFAULT_GRIDS = 4


@dataclass(frozen=True)
class SectorFit:
    """The line fit of one azimuthal sector (angles in deg, lengths in m)."""

    index: int
    azimuth_deg: float  # centre of the sector, counter-clockwise from +x
    n_points: int  # surface points used in the final fit (0 when the sector has no fit)
    angle_deg: float  # nan when the sector has too few flank points
    slope: float  # d height / d radius (dimensionless)
    intercept_m: float  # fitted surface height at the axis
    r2: float
    rms_residual_m: float
    base_radius_m: float  # where the fitted line meets the floor; nan for a non-falling line

    @property
    def ok(self) -> bool:
        """True when the sector has a fit."""
        return self.n_points > 0


@dataclass(frozen=True)
class HeapProfile:
    """Surface points of all sectors: radius from the heap axis and height above the floor (m)."""

    sector: np.ndarray  # int, sector index of each point
    radius_m: np.ndarray
    height_m: np.ndarray
    in_fit: np.ndarray  # bool, point used in its sector's final line fit


class FlankNotMeasurable(DemcalError):
    """A heap whose height is known but that carries no angle: too few sectors have a flank to fit (too
    small a heap, a short wall), or it spread into a layer lower than `min_height_diameters`. The height
    is a measurement; the angle is not."""

    def __init__(self, height_m: float, n_particles: int, message: str):
        super().__init__(message)
        self.height_m, self.n_particles = height_m, n_particles


@dataclass(frozen=True)
class ReposeResult:
    """Angle of repose and heap geometry. Lengths in m, angles in degrees."""

    angle_deg: float  # mean of the sector angles
    angle_sd_deg: float  # standard deviation of the sector angles (ddof=1)
    angle_sem_deg: float  # standard error of the mean over sectors
    angle_pooled_deg: float  # one line through the flank points of all sectors (a cross-check)
    height_m: float  # heap height above the floor (median over sectors of the highest surface point)
    base_radius_m: float  # mean over sectors of the fitted lines' floor crossing
    intercept_m: float  # mean over sectors of the fitted height at the axis (for drawing the mean line)
    n_particles: int  # particles above the floor, used for the measurement
    n_below_floor: int  # particles left out because their centre is below the floor
    r2_mean: float  # mean R^2 of the sector fits (fit quality)
    n_sectors: int
    n_sectors_used: int
    centre_m: tuple[float, float]  # heap axis (x, y)
    floor_z_m: float
    fit_range: tuple[float, float]  # fractions of the heap height bounding the fitted flank
    bin_width_m: float
    grids: int  # offset sector x ring grids averaged (sectors and profile: the grid starting at +x)
    sectors: tuple[SectorFit, ...] = field(repr=False)
    profile: HeapProfile = field(repr=False)
    timestep: int | None = None
    source: str | None = None

    @property
    def sector_angles_deg(self) -> list[float]:
        """Angle of each sector (nan where the sector had no fit)."""
        return [s.angle_deg for s in self.sectors]

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary (no per-point profile); nan becomes None."""

        def clean(v: float) -> float | None:
            return None if not math.isfinite(v) else float(v)

        return {
            "angle_deg": clean(self.angle_deg),
            "angle_sd_deg": clean(self.angle_sd_deg),
            "angle_sem_deg": clean(self.angle_sem_deg),
            "angle_pooled_deg": clean(self.angle_pooled_deg),
            "height_m": clean(self.height_m),
            "base_radius_m": clean(self.base_radius_m),
            "n_particles": self.n_particles,
            "n_below_floor": self.n_below_floor,
            "r2_mean": clean(self.r2_mean),
            "n_sectors": self.n_sectors,
            "n_sectors_used": self.n_sectors_used,
            "sector_angles_deg": [clean(a) for a in self.sector_angles_deg],
            "sector_r2": [clean(s.r2) for s in self.sectors],
            "centre_m": [float(self.centre_m[0]), float(self.centre_m[1])],
            "floor_z_m": float(self.floor_z_m),
            "fit_range": [float(self.fit_range[0]), float(self.fit_range[1])],
            "bin_width_m": float(self.bin_width_m),
            "grids": self.grids,
            "timestep": self.timestep,
            "source": self.source,
        }


def measure_repose(
    x: np.ndarray,
    y: np.ndarray,
    z: np.ndarray,
    radius: np.ndarray,
    *,
    floor_z: float = 0.0,
    n_sectors: int = DEFAULT_SECTORS,
    fit_range: tuple[float, float] = DEFAULT_FIT_RANGE,
    bin_width: float | None = None,
    centre: tuple[float, float] | None = None,
    min_particles: int = DEFAULT_MIN_PARTICLES,
    min_fit_points: int = DEFAULT_MIN_FIT_POINTS,
    max_aspect: float = DEFAULT_MAX_ASPECT,
    min_height_diameters: float = DEFAULT_MIN_HEIGHT_DIAMETERS,
    max_angle_deg: float = DEFAULT_MAX_ANGLE_DEG,
    refine: int = DEFAULT_REFINE,
    grids: int = DEFAULT_GRIDS,
) -> ReposeResult:
    """Measure the angle of repose of a heap of spheres resting on the plane z = floor_z.

    Args:
        x, y, z: sphere centres (m).
        radius: sphere radii (m).
        floor_z: height of the floor (m).
        n_sectors: azimuthal sectors, each fitted on its own (>= 3).
        fit_range: (low, high) fractions of the heap height between which the flank is fitted.
        bin_width: radial bin width at the reference radius (m); default one median sphere diameter.
        centre: heap axis (x, y) in m; default found from the data.
        min_particles, min_fit_points, max_aspect, min_height_diameters, max_angle_deg: refusal rules,
            see the module constants and docs/repose-measurement.md.
        refine: detrended re-selections of the surface after the first fit (0 = plain maximum per bin).
        grids: sector x ring grids measured, each shifted by 1/grids of a sector and of a ring; the angle
            is the mean over the sectors of all of them (1 = one grid whose first sector starts at +x).

    Raises:
        FlankNotMeasurable: a heap without an angle, whose height is known (a flat layer, a flank with
            too few surface points).
        DemcalError: invalid input, or no heap to measure (too few particles, a column that did not
            collapse).
    """
    x, y, z, radius = (_as_1d(name, v) for name, v in (("x", x), ("y", y), ("z", z), ("radius", radius)))
    if not (len(x) == len(y) == len(z) == len(radius)):
        raise DemcalError(f"x, y, z and radius must have the same length, got {len(x)}, {len(y)}, {len(z)}, "
                          f"{len(radius)}")
    _check_options(n_sectors, fit_range, bin_width, min_particles, min_fit_points, refine, grids)
    if len(radius) and radius.min() <= 0:
        raise DemcalError("sphere radii must be positive")

    below = z < floor_z
    n_below = int(below.sum())
    if n_below:
        x, y, z, radius = x[~below], y[~below], z[~below], radius[~below]
    n = len(z)
    if n < min_particles:
        raise DemcalError(f"no heap to measure: only {n} particles above the floor z = {floor_z:g} m "
                          f"(at least {min_particles} needed)"
                          + (f"; {n_below} are below it" if n_below else ""))

    top = z + radius - floor_z
    diameter = 2.0 * float(np.median(radius))
    width = float(bin_width) if bin_width is not None else diameter

    if centre is None:
        # The top of the heap marks its axis; the highest tenth of a cone sits above half its height
        # and is far from stray particles that rolled away over the floor.
        k = max(10, math.ceil(0.1 * n))
        highest = np.argpartition(z, n - k)[n - k:]
        cx, cy = float(x[highest].mean()), float(y[highest].mean())
    else:
        cx, cy = float(centre[0]), float(centre[1])

    rho = np.hypot(x - cx, y - cy)
    # Sector position of each particle in units of sectors, from +x counter-clockwise.
    phase = np.mod(np.arctan2(y - cy, x - cx), 2 * np.pi) / (2 * np.pi) * n_sectors
    # Extent of the heap: spheres lying one deep on the floor (top about one diameter; strays that rolled
    # away) are left out, or a few far-off strays would coarsen the bins and hide a standing column.
    floor_layer = floor_layer_tops(radius)
    stacked = top > floor_layer
    r_ext = float(np.quantile(rho[stacked] if stacked.sum() >= 10 else rho, 0.95))
    r_ref = max(0.5 * r_ext, width)
    ring_pos = rho**2 / (2.0 * r_ref * width)

    # One grid of sectors x equal-area rings per offset; grid g is shifted by g / grids of a sector and of a
    # ring, so that averaging over the grids removes the arbitrary placement of the bin edges.
    layouts = []
    for g in range(grids):
        shift = g / grids
        sector = np.mod(np.floor(phase + shift).astype(np.int64), n_sectors)
        ring = np.floor(ring_pos + shift).astype(np.int64)
        key = sector * (int(ring.max()) + 1) + ring
        # Pass 0: plain highest top per bin. It defines the heap height.
        pts = _surface_points(key, top)
        peaks = np.full(n_sectors, np.nan)
        np.fmax.at(peaks, sector[pts], top[pts])
        layouts.append((sector, key, pts, peaks))
    height = float(np.nanmedian(np.concatenate([lay[3] for lay in layouts])))

    if height < min_height_diameters * diameter:
        # A heap that spread out still has a height a lab would read; only the angle is not there.
        raise FlankNotMeasurable(height, n, f"no angle to measure: the surface is only {height:.4g} m above the floor, "
                          f"{height / diameter:.1f} particle diameters (flat layer; at least "
                          f"{min_height_diameters:g} needed)")
    if r_ext <= 0 or height / r_ext > max_aspect:
        raise DemcalError(f"no heap to measure: the column did not collapse (height {height:.4g} m against "
                          f"a radius of {r_ext:.4g} m holding 95% of the stacked particles; height/radius "
                          f"{height / max(r_ext, 1e-300):.2f} > {max_aspect:g})")

    # Never fit the floor layer: a band reaching down to one diameter would take spheres lying on the
    # floor around a low heap as flank points.
    lo = np.maximum(fit_range[0] * height, floor_layer)  # per sphere
    hi = fit_range[1] * height
    grid_fits: list[list[SectorFit]] = []
    grid_points: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []
    for sector, key, pts, peaks in layouts:
        p_sector, p_rho, p_top = sector[pts], rho[pts], top[pts]
        # Radius of each sector's highest point: the flank is what lies outside it (a crater or a tilted
        # top must not add inward-rising points to the fit).
        peak_rho = np.zeros(n_sectors)
        at_peak = p_top == peaks[p_sector]
        np.maximum.at(peak_rho, p_sector[at_peak], p_rho[at_peak])
        slopes = np.zeros(n_sectors)
        for step in range(refine + 1):
            if step:
                # Detrend by the sector's current slope so that the least-buried particle of a bin wins.
                pts = _surface_points(key, top - slopes[sector] * rho)
                p_sector, p_rho, p_top = sector[pts], rho[pts], top[pts]
            fits, in_fit = _fit_sectors(p_sector, p_rho, p_top, peak_rho, n_sectors, lo[pts], hi, diameter,
                                        min_fit_points)
            slopes = np.array([f.slope if f.ok else 0.0 for f in fits])
        grid_fits.append(fits)
        grid_points.append((p_sector, p_rho, p_top, in_fit))

    used = [f for fits in grid_fits for f in fits if f.ok]
    needed = max(3, math.ceil(n_sectors / 2))
    if len(used) < needed * grids:
        n_used = (f"{len(used)} of the {n_sectors * grids} sectors of {grids} grids" if grids > 1
                  else f"{len(used)} of {n_sectors} sectors")
        raise FlankNotMeasurable(height, n, f"no heap to measure: only {n_used} have {min_fit_points} or more "
                          f"surface points between {fit_range[0]:g} and {fit_range[1]:g} of the heap height "
                          f"{height:.4g} m (at least {needed * grids} needed): the heap is too low or too few "
                          "particles for a flank (a spread-out layer), its flank a steep wall (a column that "
                          "did not collapse), or the fit range is too narrow")
    angles = np.array([f.angle_deg for f in used])
    angle = float(angles.mean())
    if angle > max_angle_deg:
        raise DemcalError(f"no heap to measure: the flank stands at {angle:.1f} deg (> {max_angle_deg:g}); "
                          "the column did not collapse")
    sd = float(angles.std(ddof=1))
    fitted = [(r[m], t[m]) for _, r, t, m in grid_points]
    pooled = _line_fit(np.concatenate([f[0] for f in fitted]), np.concatenate([f[1] for f in fitted]))[0]
    bases = np.array([f.base_radius_m for f in used])
    p_sector, p_rho, p_top, in_fit = grid_points[0]
    fits = grid_fits[0]

    return ReposeResult(
        angle_deg=angle,
        angle_sd_deg=sd,
        # Overlapping grids do not add independent sectors.
        angle_sem_deg=sd / math.sqrt(len(used) / grids),
        angle_pooled_deg=math.degrees(math.atan(-pooled)),
        height_m=height,
        base_radius_m=float(np.nanmean(bases)) if np.isfinite(bases).any() else math.nan,
        intercept_m=float(np.mean([f.intercept_m for f in used])),
        n_particles=n,
        n_below_floor=n_below,
        r2_mean=float(np.mean([f.r2 for f in used])),
        n_sectors=n_sectors,
        n_sectors_used=round(len(used) / grids),
        centre_m=(cx, cy),
        floor_z_m=float(floor_z),
        fit_range=(float(fit_range[0]), float(fit_range[1])),
        bin_width_m=width,
        grids=grids,
        sectors=tuple(fits),
        profile=HeapProfile(sector=p_sector, radius_m=p_rho, height_m=p_top, in_fit=in_fit),
    )


def floor_layer_tops(radius: np.ndarray) -> np.ndarray:
    """The top (m above the floor) below which each sphere belongs to the floor layer (`FLOOR_LAYER_DIAMETERS`)."""
    return FLOOR_LAYER_DIAMETERS * 2.0 * radius


def heap_moments(x: np.ndarray, y: np.ndarray, z: np.ndarray, floor_z: float = 0.0) -> dict[str, float]:
    """Integral measures of a heap from every sphere centre above the floor (m): `heap_mean_height_m`,
    the mean height of the centres above the floor (the heap's centre of mass for equal spheres), and
    `heap_spread_m`, the root-mean-square horizontal distance of the centres from their centroid.

    They average over every particle instead of reading a flank or a peak, so a heap's seed-to-seed
    scatter is smaller in them than in the angle or the height (docs/repose.md, "Responses"), and a heap
    too flat to carry an angle still has them. For a cone of base radius R the spread is 0.548 R."""
    x, y, z = (_as_1d(name, v) for name, v in (("x", x), ("y", y), ("z", z)))
    above = z >= floor_z
    if above.sum() < 2:
        raise DemcalError(f"no heap to measure: {int(above.sum())} sphere centres above the floor z = {floor_z:g} m")
    x, y, z = x[above], y[above], z[above]
    rho2 = (x - x.mean()) ** 2 + (y - y.mean()) ** 2
    return {"heap_mean_height_m": float((z - floor_z).mean()), "heap_spread_m": float(math.sqrt(rho2.mean()))}


def default_settings() -> dict[str, Any]:
    """The analysis settings of `measure_repose` as keyword arguments, with their defaults
    (`bin_width` None: one median sphere diameter)."""
    return {"floor_z": 0.0, "n_sectors": DEFAULT_SECTORS, "fit_range": DEFAULT_FIT_RANGE, "bin_width": None,
            "refine": DEFAULT_REFINE, "grids": DEFAULT_GRIDS}


def measure_snapshot(snapshot: Any, **options: Any) -> ReposeResult:
    """`measure_repose` on a `demcal.engine.dump.Snapshot` (needs columns x, y, z, radius in m)."""
    result = measure_repose(snapshot["x"], snapshot["y"], snapshot["z"], snapshot["radius"], **options)
    return _with_origin(result, snapshot.timestep, str(snapshot.source))


def measure_dump(path: str | Path, **options: Any) -> ReposeResult:
    """Measure the heap in the last snapshot of a dump file (the final state of a run).

    Options as for `measure_repose`. Raises DemcalError for an unreadable dump or no heap.
    """
    from demcal.engine.dump import read_last_snapshot  # local: keeps this module importable as pure maths

    snapshot = read_last_snapshot(path, columns=("x", "y", "z", "radius"))
    return measure_snapshot(snapshot, **options)


def synthetic_cone(
    angle_deg: float,
    *,
    base_radius: float = 0.12,
    n: int = 4000,
    sphere_radius: float = 0.00215,
    centre: tuple[float, float] = (0.0, 0.0),
    floor_z: float = 0.0,
    shell_fraction: float = 0.8,
    shell_depth_diameters: float = 1.0,
    protruding_fraction: float = 0.03,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Spheres forming a cone-shaped heap of known angle with a rough surface, for testing the method.

    Most spheres (`shell_fraction`) lie in a surface layer: random position over the base (uniform in
    area), top buried a random depth of up to `shell_depth_diameters` diameters below the cone; a few
    (`protruding_fraction`) stick out by up to one radius, like loose particles on a real heap; the rest
    fill the cone's interior at random. Sphere centres never go below floor_z + r. Lengths in m.

    Returns:
        x, y, z, radius arrays.
    """
    rng = np.random.default_rng(seed)
    slope = math.tan(math.radians(angle_deg))
    apex = base_radius * slope
    d = 2.0 * sphere_radius
    n_shell = round(n * shell_fraction)
    n_inner = n - n_shell

    rho = base_radius * np.sqrt(rng.random(n_shell))
    depth = rng.uniform(0.0, shell_depth_diameters * d, n_shell)
    loose = rng.random(n_shell) < protruding_fraction
    depth[loose] = -rng.uniform(0.0, sphere_radius, int(loose.sum()))
    z = apex - slope * rho - depth - sphere_radius

    # Interior: rejection sampling of uniform points in the cone, in vectorised batches.
    inner_rho: list[np.ndarray] = []
    inner_z: list[np.ndarray] = []
    have = 0
    while have < n_inner:
        m = 2 * (n_inner - have) + 16
        r_try = base_radius * np.sqrt(rng.random(m))
        z_try = rng.uniform(sphere_radius, apex, m)
        ok = z_try + sphere_radius <= apex - slope * r_try
        inner_rho.append(r_try[ok])
        inner_z.append(z_try[ok])
        have += int(ok.sum())
    rho = np.concatenate([rho, *inner_rho])[:n]
    z = np.concatenate([z, *inner_z])[:n]
    z = np.maximum(z, sphere_radius) + floor_z
    phi = rng.uniform(0.0, 2.0 * np.pi, n)
    x = centre[0] + rho * np.cos(phi)
    y = centre[1] + rho * np.sin(phi)
    return x, y, z, np.full(n, sphere_radius)


# --------------------------------------------------------------------------------------------------
# internals


def _with_origin(result: ReposeResult, timestep: int, source: str) -> ReposeResult:
    return replace(result, timestep=int(timestep), source=source)


def _as_1d(name: str, values: Any) -> np.ndarray:
    arr = np.asarray(values, dtype=np.float64)
    if arr.ndim != 1:
        raise DemcalError(f"{name} must be a 1-D array, got shape {arr.shape}")
    if not np.isfinite(arr).all():
        raise DemcalError(f"{name} contains NaN or infinite values (a failed run?)")
    return arr


def _check_options(n_sectors: int, fit_range: tuple[float, float], bin_width: float | None,
                   min_particles: int, min_fit_points: int, refine: int, grids: int) -> None:
    if int(n_sectors) != n_sectors or not 3 <= n_sectors <= 360:
        raise DemcalError(f"number of sectors must be an integer from 3 to 360, got {n_sectors}")
    if len(fit_range) != 2 or not 0.0 <= fit_range[0] < fit_range[1] <= 1.0:
        raise DemcalError(f"fit range must be two fractions of the heap height with 0 <= low < high <= 1, "
                          f"got {fit_range}")
    if bin_width is not None and not (math.isfinite(bin_width) and bin_width > 0):
        raise DemcalError(f"bin width must be a positive length in m, got {bin_width}")
    if int(grids) != grids or not 1 <= grids <= 64:
        raise DemcalError(f"number of grids must be an integer from 1 to 64, got {grids}")
    if min_particles < 1 or min_fit_points < 3 or refine < 0:
        raise DemcalError("min_particles >= 1, min_fit_points >= 3 and refine >= 0 are required")


def _surface_points(key: np.ndarray, score: np.ndarray) -> np.ndarray:
    """Index of the particle with the highest score in each bin (one sort, no Python loop)."""
    order = np.lexsort((-score, key))
    sorted_key = key[order]
    first = np.ones(len(order), dtype=bool)
    first[1:] = sorted_key[1:] != sorted_key[:-1]
    return order[first]


def _line_fit(xv: np.ndarray, yv: np.ndarray) -> tuple[float, float, float, float]:
    """Least-squares line y = a + b x: (b, a, R^2, rms residual)."""
    xm, ym = xv.mean(), yv.mean()
    sxx = float(((xv - xm) ** 2).sum())
    if sxx == 0.0:
        return math.nan, math.nan, math.nan, math.nan
    b = float(((xv - xm) * (yv - ym)).sum()) / sxx
    a = float(ym - b * xm)
    res = yv - (a + b * xv)
    syy = float(((yv - ym) ** 2).sum())
    r2 = 1.0 - float((res**2).sum()) / syy if syy > 0 else math.nan
    return b, a, r2, float(np.sqrt((res**2).mean()))


def _fit_sectors(p_sector: np.ndarray, p_rho: np.ndarray, p_top: np.ndarray, peak_rho: np.ndarray,
                 n_sectors: int, lo: np.ndarray, hi: float, diameter: float,
                 min_points: int) -> tuple[list[SectorFit], np.ndarray]:
    band = (p_top >= lo) & (p_top <= hi) & (p_rho >= peak_rho[p_sector])
    in_fit = np.zeros(len(p_top), dtype=bool)
    fits = []
    width = 360.0 / n_sectors
    for s in range(n_sectors):
        idx = np.flatnonzero(band & (p_sector == s))
        fit = None
        if len(idx) >= min_points:
            b, a, _, _ = _line_fit(p_rho[idx], p_top[idx])
            if math.isfinite(b):
                # One robust pass: holes and loose particles on the surface must not tilt the line.
                res = p_top[idx] - (a + b * p_rho[idx])
                mad = 1.4826 * float(np.median(np.abs(res - np.median(res))))
                keep = idx[np.abs(res) <= max(3.0 * mad, 0.25 * diameter)]
                if len(keep) >= min_points:
                    b, a, r2, rms = _line_fit(p_rho[keep], p_top[keep])
                    if math.isfinite(b):
                        in_fit[keep] = True
                        base = -a / b if b < 0 else math.nan
                        fit = SectorFit(s, (s + 0.5) * width, len(keep), math.degrees(math.atan(-b)), b, a,
                                        r2, rms, base)
        if fit is None:
            fit = SectorFit(s, (s + 0.5) * width, 0, math.nan, math.nan, math.nan, math.nan, math.nan,
                            math.nan)
        fits.append(fit)
    return fits, in_fit
