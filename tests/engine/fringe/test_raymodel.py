"""The per-pixel ray model: B-spline basis, known cameras recovered from noisy plane points."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.interpolate import BSpline
from scipy.spatial.transform import Rotation

from engine.active.fringe.raymodel import RayField, bspline_basis
from engine.errors import CalibrationError

W, H = 640, 480
NOISE = 2e-6  # metres, per coordinate of every 3-D point


def test_basis_matches_scipy_design_matrix():
    n, lo, hi = 7, -0.5, W - 0.5
    h = (hi - lo) / n
    t = lo + h * np.arange(-3, n + 4)
    x = np.random.default_rng(0).uniform(lo, hi - 1e-9, 500)
    dm = BSpline.design_matrix(x, t, 3).toarray()
    first, w = bspline_basis(x, lo, hi, n)
    dense = np.zeros_like(dm)
    for j in range(4):
        dense[np.arange(len(x)), first + j] = w[:, j]
    np.testing.assert_allclose(dense, dm, atol=1e-12)
    np.testing.assert_allclose(w.sum(axis=1), 1.0, atol=1e-12)


def _pinhole():
    """A tilted pinhole 40 mm before the planes: rays through one centre."""
    K = np.array([[1800.0, 0, 300.0], [0, 1750.0, 250.0], [0, 0, 1]])
    R = Rotation.from_euler("xyz", [8, -20, 5], degrees=True).as_matrix()
    C = np.array([0.014, -0.004, -0.040])

    def rays(u, v):
        d = (R @ np.linalg.solve(K, np.stack([u, v, np.ones_like(u)]))).T
        return np.broadcast_to(C, d.shape), d / np.linalg.norm(d, axis=1, keepdims=True)

    return rays


def _telecentric():
    """A telecentric camera tilted 30 degrees with radial and tangential distortion of its object
    side: parallel rays, 6 um per pixel."""
    R = Rotation.from_euler("xyz", [30, 4, 10], degrees=True).as_matrix()
    pitch = 6e-6

    def rays(u, v):
        x, y = (u - 310.0) / 400.0, (v - 230.0) / 400.0
        r2 = x * x + y * y
        f = 1 + 0.04 * r2 - 0.01 * r2 * r2
        xd = x * f + 0.004 * x * y
        yd = y * f + 0.002 * (r2 + 2 * y * y)
        p = np.stack([xd * 400 * pitch, yd * 400 * pitch, np.zeros_like(xd)])
        o = (R @ p).T
        d = np.broadcast_to(R[:, 2], o.shape)
        return o, d

    return rays


def _plane_points(rays, z, n, rng, noise=NOISE):
    """n random pixels, their rays met with the plane z, plus isotropic noise."""
    u, v = rng.uniform(-0.5, W - 0.5, n), rng.uniform(-0.5, H - 0.5, n)
    o, d = rays(u, v)
    X = o + d * ((z - o[:, 2]) / d[:, 2])[:, None]
    return u, v, X + rng.normal(0, noise, X.shape)


def _fit_and_error(rays, zs, seed):
    rng = np.random.default_rng(seed)
    parts = [_plane_points(rays, z, 4000, rng) for z in zs]
    u, v, X = (np.concatenate(p) for p in zip(*parts, strict=True))
    field = RayField.fit(u, v, X, W, H, knots=(8, 6), smoothing=1e-6)
    gu, gv = np.meshgrid(np.arange(0, W, 7.0), np.arange(0, H, 7.0))
    gu, gv = gu.ravel(), gv.ravel()
    zm = zs[1]
    o, d = rays(gu, gv)
    truth = o + d * ((zm - o[:, 2]) / d[:, 2])[:, None]
    got = field.at_z(gu, gv, zm)
    pos = np.linalg.norm(got - truth, axis=1)
    # direction error too: angle between fitted and true rays
    _, dfit = field.rays(gu, gv)
    ang = np.degrees(np.arccos(np.clip(np.sum(dfit * d, axis=1), -1, 1)))
    return field, pos, ang


@pytest.mark.parametrize("seed", [0, 1])
def test_recovers_pinhole(seed):
    field, pos, ang = _fit_and_error(_pinhole(), [-0.002, 0.0, 0.002], seed)
    # 3-D noise 2 um per coordinate: the smooth field averages it down to well below it
    rms = float(np.sqrt(np.mean(pos**2)))
    assert rms < 0.25 * NOISE, f"RMS ray position error {rms * 1e6:.3f} um"
    assert np.percentile(pos, 99) < 0.8 * NOISE
    assert np.percentile(ang, 99) < 0.03  # degrees: 0.5 um over the 2 mm to a plane
    # the rays of a pinhole pass through its centre: the nearest point of all rays is C
    gu, gv = np.meshgrid(np.arange(0, W, 40.0), np.arange(0, H, 40.0))
    o, d = field.rays(gu.ravel(), gv.ravel())
    P = np.eye(3)[None] - d[:, :, None] * d[:, None, :]
    c = np.linalg.solve(P.sum(0), np.einsum("nij,nj->i", P, o))
    np.testing.assert_allclose(c, [0.014, -0.004, -0.040], atol=2e-4)


@pytest.mark.parametrize("seed", [0, 1])
def test_recovers_telecentric_with_distortion(seed):
    field, pos, ang = _fit_and_error(_telecentric(), [-0.0015, 0.0, 0.0015], seed)
    rms = float(np.sqrt(np.mean(pos**2)))
    assert rms < 0.25 * NOISE, f"RMS ray position error {rms * 1e6:.3f} um"
    assert np.percentile(pos, 99) < 0.8 * NOISE
    assert np.percentile(ang, 99) < 0.04  # degrees: 1 um over the 1.5 mm to a plane
    # parallel rays: the fitted slopes hardly vary over the image
    gu, gv = np.meshgrid(np.arange(0, W, 20.0), np.arange(0, H, 20.0))
    s = field.values(gu, gv)[..., 2:]
    assert np.ptp(s[..., 0]) < 2e-3 and np.ptp(s[..., 1]) < 2e-3


def test_round_trip_and_shapes():
    field, _, _ = _fit_and_error(_telecentric(), [-0.0015, 0.0, 0.0015], 3)
    again = RayField.from_dict(field.to_dict())
    u = np.array([0.0, 100.25, W - 1.0])
    v = np.array([0.0, 33.5, H - 1.0])
    for a, b in zip(field.rays(u, v), again.rays(u, v), strict=True):
        np.testing.assert_array_equal(a, b)
    o, d = field.rays(u, v)
    assert o.shape == (3, 3) and d.shape == (3, 3)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0)
    np.testing.assert_array_equal(o[:, 2], 0.0)


def test_bad_input_is_a_calibration_error():
    rng = np.random.default_rng(0)
    u, v, X = _plane_points(_telecentric(), 0.0, 2000, rng, noise=0.0)
    with pytest.raises(CalibrationError, match="2 or more depths"):
        RayField.fit(u, v, X, W, H, (8, 6), 1e-6)
    with pytest.raises(CalibrationError, match="expected at least"):
        RayField.fit(u[:50], v[:50], X[:50], W, H, (8, 6), 1e-6)
    with pytest.raises(CalibrationError, match="equal counts"):
        RayField.fit(u, v[:10], X, W, H, (8, 6), 1e-6)
    with pytest.raises(CalibrationError, match="expected width"):
        RayField.from_dict({"width": 3})
