"""Angle of repose on synthetic heaps of known shape, and the refusal rules."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from demcal.errors import DemcalError
from demcal.experiments.repose.heap import (
    DEFAULT_SECTORS,
    FlankNotMeasurable,
    heap_moments,
    measure_repose,
    synthetic_cone,
)

R_SPHERE = 0.00215  # sphere radius of the stalk clumps (m)


def _cylinder(radius: float, height: float, n: int, seed: int = 3) -> tuple[np.ndarray, ...]:
    """Spheres filling a cylinder standing on the floor at random (a column, or a flat layer)."""
    rng = np.random.default_rng(seed)
    rho = radius * np.sqrt(rng.random(n))
    phi = rng.uniform(0.0, 2.0 * np.pi, n)
    z = rng.uniform(R_SPHERE, height - R_SPHERE, n)
    return rho * np.cos(phi), rho * np.sin(phi), z, np.full(n, R_SPHERE)


# Angle x heap size x centre offset; a few thousand spheres of the clumps' size with a rough surface.
CASES = [
    (angle, base, n, centre, seed)
    for angle in (25.0, 30.0, 35.0, 40.0, 45.0)
    for base, n, centre, seed in [(0.10, 3500, (0.0, 0.0), 1), (0.12, 4000, (0.043, -0.027), 2),
                                  (0.15, 6000, (-0.11, 0.065), 3)]
]


@pytest.mark.parametrize("angle, base, n, centre, seed", CASES)
def test_angle_of_synthetic_cone_within_half_a_degree(angle, base, n, centre, seed) -> None:
    x, y, z, r = synthetic_cone(angle, base_radius=base, n=n, sphere_radius=R_SPHERE, centre=centre,
                                seed=seed)
    res = measure_repose(x, y, z, r)
    assert abs(res.angle_deg - angle) <= 0.5, res.angle_deg
    assert abs(res.angle_pooled_deg - angle) <= 0.5
    # Geometry: axis found, base radius and height of the known cone, good fits in every sector.
    assert math.hypot(res.centre_m[0] - centre[0], res.centre_m[1] - centre[1]) < 0.005
    assert res.base_radius_m == pytest.approx(base, rel=0.03)
    apex = base * math.tan(math.radians(angle))
    assert 0.8 * apex < res.height_m <= apex + R_SPHERE
    assert res.n_particles == n and res.n_sectors_used == res.n_sectors == DEFAULT_SECTORS
    assert res.r2_mean > 0.98
    assert 0.0 < res.angle_sd_deg < 1.5
    assert len(res.sector_angles_deg) == DEFAULT_SECTORS


def test_spread_over_sectors_sees_an_asymmetric_heap() -> None:
    # Squash one side of a 35 deg cone (y < 0 flank twice as wide): the sector angles must differ.
    x, y, z, r = synthetic_cone(35.0, n=5000, seed=4)
    y = np.where(y < 0, 2.0 * y, y)
    res = measure_repose(x, y, z, r)
    angles = np.array(res.sector_angles_deg)
    az = np.array([s.azimuth_deg for s in res.sectors])
    # Along +y the cone is untouched (35 deg); along -y its slope is halved: atan(tan 35 / 2) = 19.3 deg.
    assert np.all(np.abs(angles[(az > 15) & (az < 165)] - 35.0) < 1.0)
    assert abs(angles[np.argmin(np.abs(az - 270))] - 19.3) < 1.5
    assert res.angle_sd_deg > 5


def test_floor_height_is_respected() -> None:
    x, y, z, r = synthetic_cone(32.0, n=4000, floor_z=0.25, seed=5)
    res = measure_repose(x, y, z, r, floor_z=0.25)
    assert abs(res.angle_deg - 32.0) <= 0.5
    assert res.height_m < 0.1 and res.floor_z_m == 0.25
    # Measured from z = 0 the same spheres are a tall narrow column, not a heap.
    with pytest.raises(DemcalError, match="did not collapse"):
        measure_repose(x, y, z, r)


def test_particles_below_the_floor_and_strays_are_ignored() -> None:
    rng = np.random.default_rng(6)
    x, y, z, r = synthetic_cone(38.0, n=4000, seed=6)
    # 60 fell off the plate (below the floor); 40 rolled far away and lie on the floor.
    fx, fy = rng.uniform(-0.4, 0.4, 60), rng.uniform(-0.4, 0.4, 60)
    phi = rng.uniform(0, 2 * np.pi, 40)
    sx, sy = 0.25 * np.cos(phi), 0.25 * np.sin(phi)
    x = np.concatenate([x, fx, sx])
    y = np.concatenate([y, fy, sy])
    z = np.concatenate([z, rng.uniform(-0.3, -0.01, 60), np.full(40, R_SPHERE)])
    r = np.full(len(x), R_SPHERE)
    res = measure_repose(x, y, z, r)
    assert res.n_below_floor == 60 and res.n_particles == 4040
    assert abs(res.angle_deg - 38.0) <= 0.5


@pytest.mark.parametrize("sectors, fit_range", [(8, (0.2, 0.8)), (16, (0.2, 0.8)), (12, (0.3, 0.7))])
def test_other_sector_counts_and_fit_ranges(sectors, fit_range) -> None:
    x, y, z, r = synthetic_cone(36.0, base_radius=0.13, n=6000, seed=7)
    res = measure_repose(x, y, z, r, n_sectors=sectors, fit_range=fit_range)
    assert res.n_sectors == sectors and res.fit_range == fit_range
    assert abs(res.angle_deg - 36.0) <= 0.5
    # Fitted points all lie in the requested height band.
    h = res.profile.height_m[res.profile.in_fit]
    assert h.min() >= fit_range[0] * res.height_m and h.max() <= fit_range[1] * res.height_m


def test_given_centre_is_used() -> None:
    x, y, z, r = synthetic_cone(30.0, n=4000, centre=(0.02, 0.01), seed=8)
    res = measure_repose(x, y, z, r, centre=(0.02, 0.01))
    assert res.centre_m == (0.02, 0.01)
    assert abs(res.angle_deg - 30.0) <= 0.5


def test_result_as_json() -> None:
    res = measure_repose(*synthetic_cone(40.0, n=4000, seed=9))
    data = json.loads(json.dumps(res.to_dict(), allow_nan=False))
    for key in ("angle_deg", "angle_sd_deg", "height_m", "base_radius_m", "n_particles", "r2_mean"):
        assert key in data
    assert data["angle_deg"] == pytest.approx(res.angle_deg)
    assert len(data["sector_angles_deg"]) == DEFAULT_SECTORS and data["grids"] == res.grids == 4


def test_refuses_a_standing_column() -> None:
    with pytest.raises(DemcalError, match="column did not collapse"):
        measure_repose(*_cylinder(0.03, 0.15, 3000))


def test_refuses_a_short_column_with_a_vertical_wall() -> None:
    # Aspect below the limit, but no sloping flank to fit.
    with pytest.raises(DemcalError, match="steep wall"):
        measure_repose(*_cylinder(0.05, 0.075, 3000))


@pytest.mark.parametrize("height", [0.008, 0.025])
def test_refuses_a_flat_layer(height: float) -> None:
    with pytest.raises(DemcalError, match=r"no (heap|angle) to measure"):
        measure_repose(*_cylinder(0.12, height, 4000))


def test_a_flat_layer_has_a_height_and_no_angle() -> None:
    # Its height is a measurement (a run keeps it); the angle is not.
    with pytest.raises(FlankNotMeasurable, match=r"no angle to measure: the surface is only .* \(flat layer") as err:
        measure_repose(*_cylinder(0.12, 0.008, 4000))
    assert 0.006 < err.value.height_m < 0.0086


def test_refuses_too_few_particles() -> None:
    x, y, z, r = synthetic_cone(35.0, n=29, seed=10)
    with pytest.raises(DemcalError, match="only 29 particles"):
        measure_repose(x, y, z, r)
    x, y, z, r = synthetic_cone(35.0, n=200, seed=10)
    with pytest.raises(DemcalError, match=r"only 0 particles above the floor.*200 are below"):
        measure_repose(x, y, z, r, floor_z=1.0)


def test_refuses_a_fit_band_without_points() -> None:
    x, y, z, r = synthetic_cone(35.0, n=4000, seed=11)
    # Counted over the grids' sectors, not averaged: "0.25 of 8 sectors" had read as a fraction of one.
    with pytest.raises(DemcalError, match=r"only 0 of the 32 sectors of 4 grids have 5 or more surface points .* "
                                          r"\(at least 16 needed\)"):
        measure_repose(x, y, z, r, fit_range=(0.5, 0.505))


@pytest.mark.parametrize("kwargs, message", [
    ({"n_sectors": 2}, "sectors"),
    ({"fit_range": (0.8, 0.2)}, "fit range"),
    ({"bin_width": -1.0}, "bin width"),
    ({"grids": 0}, "grids"),
])
def test_rejects_bad_options(kwargs, message: str) -> None:
    with pytest.raises(DemcalError, match=message):
        measure_repose(*synthetic_cone(35.0, n=500), **kwargs)


def test_rejects_bad_arrays() -> None:
    x, y, z, r = synthetic_cone(35.0, n=500)
    bad = z.copy()
    bad[3] = np.nan
    with pytest.raises(DemcalError, match="z contains NaN"):
        measure_repose(x, y, bad, r)
    with pytest.raises(DemcalError, match="same length"):
        measure_repose(x[:-1], y, z, r)
    with pytest.raises(DemcalError, match="positive"):
        measure_repose(x, y, z, -r)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_low_heap_in_a_field_of_strays_on_the_floor(seed: int) -> None:
    # A heap only ~6.5 diameters high with 300 spheres lying one deep around it (up to 0.12 m out): the
    # floor layer must neither enter the fit nor widen the bins (without both guards this heap is
    # refused or measured near 0 deg). Low heaps are less accurate, hence 3 deg here.
    rng = np.random.default_rng(seed)
    x, y, z, _ = synthetic_cone(35.0, base_radius=0.045, n=800, seed=seed)
    rho, phi = rng.uniform(0.045, 0.12, 300), rng.uniform(0, 2 * np.pi, 300)
    x = np.concatenate([x, rho * np.cos(phi)])
    y = np.concatenate([y, rho * np.sin(phi)])
    z = np.concatenate([z, np.full(300, R_SPHERE)])
    res = measure_repose(x, y, z, np.full(len(x), R_SPHERE), n_sectors=8)
    assert abs(res.angle_deg - 35.0) < 3.0
    assert res.profile.height_m[res.profile.in_fit].min() >= 1.5 * 2 * R_SPHERE


def _rotated(x: np.ndarray, y: np.ndarray, angle: float) -> tuple[np.ndarray, np.ndarray]:
    c, s = math.cos(angle), math.sin(angle)
    return c * x - s * y, s * x + c * y


def test_offset_grids_make_the_angle_independent_of_where_the_sectors_start() -> None:
    # Low, rough heaps: turning the heap by a fraction of a sector moves the angle of one grid by up to a
    # degree; the mean over 4 offset grids moves less.
    spread = {1: [], 4: []}
    for seed in range(6):
        x, y, z, r = synthetic_cone(35.0, base_radius=0.06, n=1200, seed=seed, shell_depth_diameters=2.0)
        for grids in spread:
            angles = [measure_repose(*_rotated(x, y, 2 * math.pi / 8 * k / 8), z, r, n_sectors=8,
                                     grids=grids).angle_deg for k in range(8)]
            spread[grids].append(np.ptp(angles))
    assert np.mean(spread[4]) < 0.75 * np.mean(spread[1])


def test_one_grid_reports_its_own_sectors() -> None:
    x, y, z, r = synthetic_cone(33.0, n=4000, seed=14)
    one = measure_repose(x, y, z, r, grids=1)
    assert one.grids == 1
    assert one.angle_deg == pytest.approx(np.mean(one.sector_angles_deg))
    four = measure_repose(x, y, z, r, grids=4)
    # The first grid is the same in both; the reported angle averages all four.
    assert four.sector_angles_deg == one.sector_angles_deg
    assert abs(four.angle_deg - 33.0) <= 0.5 and four.n_sectors_used == DEFAULT_SECTORS


def test_heap_moments_of_a_solid_cone_are_its_centroid_height_and_gyration_radius() -> None:
    # Points filling a cone of radius R and height H uniformly: the centroid lies at H/4 and the RMS
    # distance from the axis is sqrt(3/10) R.
    rng = np.random.default_rng(0)
    radius, height = 0.1, 0.06
    x, y, z = rng.uniform(-radius, radius, (3, 400000))
    z = (z + radius) / (2 * radius) * height
    inside = np.hypot(x, y) <= radius * (1 - z / height)
    moments = heap_moments(x[inside] + 0.3, y[inside] - 0.2, z[inside] + 0.01, floor_z=0.01)
    assert moments["heap_mean_height_m"] == pytest.approx(height / 4, rel=0.01)
    assert moments["heap_spread_m"] == pytest.approx(math.sqrt(0.3) * radius, rel=0.01)


def test_heap_moments_need_particles_above_the_floor() -> None:
    with pytest.raises(DemcalError, match="no heap to measure"):
        heap_moments(np.zeros(3), np.zeros(3), np.full(3, -1.0))


@pytest.mark.parametrize("seed", [0, 1])
def test_stalks_lying_on_the_floor_around_a_heap_of_seeds_are_the_floor_layer(seed: int) -> None:
    # A mixture's heap: most spheres are seeds (r 1.4 mm), so the median diameter is a seed's, and a stalk
    # segment lying flat on the plate (spheres of r 2.15 mm, tops at 4.3 mm) stands above 1.5 of those
    # (4.2 mm). Judged by the median, 16 such strays had been fitted as flank and widened the bins: a
    # 25 deg heap read 5-7 deg. Each sphere's own diameter keeps them in the floor layer.
    r_seed, r_stalk = 0.0014, 0.00215
    x, y, z, r = synthetic_cone(25.0, base_radius=0.045, n=1200, sphere_radius=r_seed, seed=seed)
    rng = np.random.default_rng(seed)
    sx, sy = [], []
    for _ in range(16):
        rho, phi, turn = rng.uniform(0.05, 0.09), rng.uniform(0, 2 * np.pi), rng.uniform(0, np.pi)
        t = np.linspace(-0.00785, 0.00785, 9)
        sx.append(rho * np.cos(phi) + t * np.cos(turn))
        sy.append(rho * np.sin(phi) + t * np.sin(turn))
    n_stray = 16 * 9
    x, y = np.concatenate([x, *sx]), np.concatenate([y, *sy])
    z = np.concatenate([z, np.full(n_stray, r_stalk)])
    r = np.concatenate([r, np.full(n_stray, r_stalk)])
    assert 1.5 * 2 * np.median(r) < 2 * r_stalk  # the strays' tops clear the median-based floor layer
    res = measure_repose(x, y, z, r)
    assert abs(res.angle_deg - 25.0) < 2.5
    assert res.base_radius_m < 0.06
