"""Fringe evaluation helpers against surfaces and rigs with known answers."""

from __future__ import annotations

import numpy as np
import pytest

from engine.eval import fringe as ev

UM = 1e-6
MM = 1e-3


def test_coverage_counts_finite_pixels_of_the_region():
    r = np.full((4, 5), np.nan)
    r[0, :3] = 1.0
    region = np.zeros((4, 5), bool)
    region[0] = True
    assert ev.coverage(r, region) == pytest.approx(60.0)
    assert np.isnan(ev.coverage(r, np.zeros((4, 5), bool)))


def test_step_heights_of_tilted_noisy_levels():
    rng = np.random.default_rng(0)
    x, y = rng.uniform(0, 4 * MM, (2, 30000))
    lab = np.where(x < 1.5 * MM, 0, np.where(x < 3 * MM, 1, 2))
    levels = np.array([0.0, -0.68 * MM, -2.57 * MM])
    # A base tilted by 1 mrad about y; the steps' tops parallel to it.
    z = 1e-3 * x + levels[lab] + rng.normal(0, 1 * UM, x.size)
    got = ev.step_heights(np.column_stack([x, y, z]), lab)
    np.testing.assert_allclose(got, [0.68 * MM, 2.57 * MM], atol=0.1 * UM)
    # A level without points gives NaN, not a crash.
    assert np.isnan(ev.step_heights(np.column_stack([x, y, z]), np.where(lab == 2, 3, lab))[1])


def test_level_labels_erode_the_edges():
    z = np.zeros((20, 20))
    z[:, 10:] = -1 * MM
    lab = ev.level_labels(z, [0.0, -1 * MM], tol=10 * UM, erode=2)
    assert (lab[:, :8] == 0).all() and (lab[:, 12:] == 1).all()
    assert (lab[:, 8:12] == -1).all()


def test_depth_range_of_a_branch_with_known_focus():
    # Noise grows as s0 (1 + ((z - zf) / w)^2): within 2 s0 for |z - zf| <= w, a range of 2 w.
    rng = np.random.default_rng(1)
    zt = rng.uniform(-3 * MM, 0, 400000)
    s0, zf, w = 1 * UM, -1.2 * MM, 0.5 * MM
    ze = zt + rng.normal(0, 1, zt.size) * s0 * (1 + ((zt - zf) / w) ** 2)
    ze[zt > -0.1 * MM] = np.nan  # not measured there: out of range whatever the error
    r = ev.depth_range(zt, ze, bin_m=20 * UM)
    assert r["noise_m"] == pytest.approx(s0, rel=0.1)
    assert r["range_m"] == pytest.approx(2 * w, abs=60 * UM)
    assert r["from_m"] == pytest.approx(zf - w, abs=60 * UM)
    # A given noise level (another branch's) sets the threshold instead: 2.5 s0 reaches
    # |z - zf| <= w sqrt(1.5).
    wider = ev.depth_range(zt, ze, 20 * UM, noise=1.25 * s0)["range_m"]
    assert wider == pytest.approx(2 * w * np.sqrt(1.5), abs=60 * UM)


def test_off_surface_counts_walls_as_surface():
    def height(x, y):
        x = np.asarray(x, float)
        h = np.where(x < 1 * MM, 0.0, -1 * MM)
        return np.where(np.abs(x - 2 * MM) < 2 * MM, h, np.nan) + 0 * np.asarray(y, float)

    P = np.array(
        [
            [0.5 * MM, 0, 40 * UM],  # 40 um below the base: on
            [0.5 * MM, 0, -60 * UM],  # 60 um above it: off
            [1 * MM + 30 * UM, 0, -0.5 * MM],  # 30 um beside the wall, half way up: on
            [1 * MM + 80 * UM, 0, -0.5 * MM],  # 80 um beside it: off
            [9 * MM, 0, 0.0],  # over no specimen: off
        ]
    )
    np.testing.assert_array_equal(
        ev.off_surface(P, height, 50 * UM), [False, True, False, True, True]
    )


def _affine_rays(A, slope, k1=0.0, w=64, h=48):
    """Rays of an affine device with a radial distortion about the grid centre."""

    def rays(u, v):
        u, v = np.asarray(u, float), np.asarray(v, float)
        du, dv = (u - w / 2) / w, (v - h / 2) / h
        f = 1 + k1 * (du**2 + dv**2)
        uu, vv = w / 2 + du * w * f, h / 2 + dv * h * f
        o = np.column_stack([A[0, 0] * uu + A[0, 1] * vv, A[1, 0] * uu + A[1, 1] * vv, 0 * uu])
        d = np.column_stack([np.full(u.size, slope[0]), np.full(u.size, slope[1]), np.ones(u.size)])
        return o, d / np.linalg.norm(d, axis=1, keepdims=True)

    return rays


def test_pixel_of_inverts_a_distorted_field():
    rays = _affine_rays(np.array([[10e-6, 1e-6], [-0.5e-6, 11e-6]]), (0.6, -0.2), k1=0.08)
    rng = np.random.default_rng(2)
    uv = rng.uniform([0, 0], [63, 47], (200, 2))
    z = rng.uniform(-1 * MM, 1 * MM, 200)
    X = np.column_stack([ev.lateral_at(rays, uv[:, 0], uv[:, 1], z), z])
    np.testing.assert_allclose(ev.pixel_of(rays, X, 64, 48), uv, atol=1e-6)
    # A point outside the image has no pixel.
    assert np.isnan(ev.pixel_of(rays, np.array([[5e-3, 5e-3, 0]]), 64, 48)).all()


def test_depth_bound_of_symmetric_cameras():
    # Vertical telecentric projector of pitch p; cameras tilted by theta in x (two, opposite) and
    # in y (one): one camera alone gives sigma_s p / tan(theta) along its axis.
    p, theta = 10e-6, np.radians(30)
    proj = _affine_rays(np.diag([p, p]), (0.0, 0.0))
    cams = [
        _affine_rays(np.diag([8e-6, 8e-6]), (np.tan(theta), 0)),
        _affine_rays(np.diag([8e-6, 8e-6]), (-np.tan(theta), 0)),
        _affine_rays(np.diag([8e-6, 8e-6]), (0, np.tan(theta))),
    ]
    xy = np.array([[20.0, 20.0], [30.0, 25.0]])
    X = np.column_stack([xy * p, [0.0, -0.2 * MM]])
    px = np.stack([ev.pixel_of(c, X, 64, 48) for c in cams], axis=1)
    s = 0.05  # source pixels
    sig = {"x": np.full((2, 3), s), "y": np.full((2, 3), s)}
    one = s * p / np.tan(theta)
    b2 = ev.depth_bound(proj, cams, X, xy, px, sig, 2)
    b3 = ev.depth_bound(proj, cams, X, xy, px, sig, 3)
    b4 = ev.depth_bound(proj, cams, X, xy, px, sig, 4)
    np.testing.assert_allclose(b2, one, rtol=1e-6)
    np.testing.assert_allclose(b3, one / np.sqrt(2), rtol=1e-6)
    np.testing.assert_allclose(b4, one / np.sqrt(3), rtol=1e-6)
    # Only x coded: the camera tilted in y tells nothing about depth.
    bx = ev.depth_bound(proj, cams, X, xy, px, {"x": sig["x"]}, 4)
    assert np.isnan(bx).all()
    np.testing.assert_allclose(
        ev.depth_bound(proj, cams, X, xy, px, {"x": sig["x"]}, 3), one / np.sqrt(2), rtol=1e-6
    )


def test_source_noise_formula():
    # sigma_I 2/255, 4 steps, B 0.3, period 20: (2/255) sqrt(1/2) / 0.3 * 20 / (2 pi).
    got = ev.source_noise(2 / 255, 4, 0.3, 20)
    assert got == pytest.approx((2 / 255) * np.sqrt(0.5) / 0.3 * 20 / (2 * np.pi))
