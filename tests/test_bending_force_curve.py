"""Force-curve post-processing on synthetic curves."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from demcal.experiments.bending.force_curve import (
    CurveError,
    force_at,
    linear_fit,
    peak_force,
    read_curve,
    responses,
)


def test_linear_curve_with_offset_and_noise() -> None:
    rng = np.random.default_rng(1)
    d = np.linspace(0, 0.7e-3, 300)
    f = 1200.0 * d + 0.01 + rng.normal(0, 0.002, d.size)
    out = responses(d, f, target=0.5e-3)
    assert out["slope"] == pytest.approx(1200.0, rel=0.02)
    assert out["force_at_deflection"] == pytest.approx(0.61, abs=0.006)
    assert out["slope_force"] == pytest.approx(0.6, rel=0.02)
    assert out["linear_r2"] > 0.99
    assert "peak_force" not in out


def test_force_at_interpolates() -> None:
    d = np.array([0.0, 1.0, 2.0, 3.0])
    f = np.array([0.0, 10.0, 30.0, 30.0])
    assert force_at(d, f, 1.5) == pytest.approx(20.0)
    with pytest.raises(CurveError):
        force_at(d, f, 4.0)


def test_ringing_curve_has_low_r2() -> None:
    d = np.linspace(0, 0.6e-3, 400)
    f = 1000.0 * d * (1 + 0.3 * np.sin(2 * np.pi * d / 0.1e-3))
    fit = linear_fit(d, f, 0.1e-3, 0.5e-3)
    assert fit.r2 < 0.98
    smooth = linear_fit(d, 1000.0 * d, 0.1e-3, 0.5e-3)
    assert smooth.r2 == pytest.approx(1.0)


def test_linear_part_ignores_points_after_target() -> None:
    d = np.concatenate([np.linspace(0, 1e-3, 100), np.linspace(1e-3, 0.2e-3, 50)])
    f = np.concatenate([1000 * np.linspace(0, 1e-3, 100), np.linspace(1.0, 0.0, 50)])
    fit = linear_fit(d, f, 0.1e-3, 0.5e-3)
    assert fit.slope == pytest.approx(1000.0)


def test_peak_and_failure_criterion() -> None:
    d = np.linspace(0, 4e-3, 401)
    f = np.where(d < 2e-3, 1000 * d, 2.0 - 3000 * (d - 2e-3))
    f = np.maximum(f, 0.1)
    pk = peak_force(d, f, drop_fraction=0.3)
    assert pk.failed
    assert pk.force == pytest.approx(2.0, rel=0.01)
    assert pk.deflection == pytest.approx(2e-3, rel=0.01)
    out = responses(d, f, target=0.5e-3, failure_drop=0.3)
    assert out["failed"] == 1.0 and out["peak_force"] == pytest.approx(2.0, rel=0.01)
    rising = peak_force(d, 1000 * d, drop_fraction=0.3)
    assert not rising.failed and rising.force == pytest.approx(4.0)


def test_curve_too_short_or_not_loaded() -> None:
    d = np.linspace(0, 0.3e-3, 50)
    with pytest.raises(CurveError, match="never reached"):
        responses(d, 1000 * d, target=0.5e-3)


def test_read_curve(tmp_path: Path) -> None:
    p = tmp_path / "force_deflection.csv"
    p.write_text("time_s,force_N,deflection_m,indenter_travel_m\n0,0,0,0\n1,1,0.1,0.2\n2,2,0.2,0.4\n")
    t, d, f = read_curve(p)
    assert list(d) == [0, 0.1, 0.2] and list(f) == [0, 1, 2] and list(t) == [0, 1, 2]
    p.write_text("time_s,force_N,deflection_m\n0,nan,0\n1,1,0.1\n2,2,0.2\n")
    with pytest.raises(CurveError, match="NaN"):
        read_curve(p)
    p.write_text("time_s,force_N,deflection_m\n")
    with pytest.raises(CurveError):
        read_curve(p)
