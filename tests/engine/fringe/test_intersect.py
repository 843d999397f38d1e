"""Weighted multi-ray intersection: exact rays, noisy rays against the predicted covariance,
absent and parallel rays, distances."""

from __future__ import annotations

import numpy as np

from engine.active.fringe.intersect import intersect_rays, ray_covariance


def _rays_through(p: np.ndarray, dirs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Origins of rays along dirs through p, each moved along its own ray by a random amount."""
    t = rng.uniform(-0.05, 0.05, size=dirs.shape[:-1])
    return p + t[..., None] * dirs


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _perp_noise(d: np.ndarray, sigma: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Isotropic offsets perpendicular to each ray, sigma per ray (m)."""
    e = rng.normal(size=d.shape)
    e -= d * np.sum(e * d, axis=-1, keepdims=True)
    return e * sigma[..., None]


def test_exact_rays_meet_in_their_point():
    rng = np.random.default_rng(1)
    N, K = 200, 5
    p = rng.uniform(-0.01, 0.01, size=(N, 3))
    d = _unit(rng.normal(size=(N, K, 3)) * [0.4, 0.4, 1.0] + [0, 0, 1])
    o = _rays_through(p[:, None, :], d, rng)
    w = rng.uniform(0.1, 3.0, size=(N, K))
    pts, dist = intersect_rays(o, d * rng.uniform(0.5, 2.0, size=(N, K, 1)), w)
    np.testing.assert_allclose(pts, p, atol=1e-12)
    np.testing.assert_allclose(dist, 0.0, atol=1e-12)


def test_noisy_rays_scatter_as_the_predicted_covariance():
    """A fringe-like geometry: a vertical projector ray and four cameras at 30 deg around it.
    Per-ray perpendicular noise sigma_k; weights 1/sigma_k^2. The sample covariance of the
    solved points matches A^-1 and the mean is unbiased."""
    rng = np.random.default_rng(7)
    N = 20000
    p = np.array([1e-3, -2e-3, -0.5e-3])
    tilt = np.deg2rad(30)
    az = np.deg2rad([0, 90, 180, 270])
    cams = np.stack(
        [np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), np.cos(tilt) + 0 * az], 1
    )
    d1 = np.vstack([[0, 0, 1.0], cams])
    sigma1 = np.array([0.5e-6, 1e-6, 2e-6, 1.5e-6, 3e-6])
    d = np.broadcast_to(d1, (N, 5, 3)).copy()
    sigma = np.broadcast_to(sigma1, (N, 5))
    o = _rays_through(p, d, rng) + _perp_noise(d, sigma, rng)
    w = 1.0 / sigma**2
    pts, dist = intersect_rays(o, d, w)
    cov = ray_covariance(d[:1], w[:1])[0]
    sample = np.cov((pts - p).T)
    # The sample covariance of 20000 draws is within a few per cent of the truth.
    np.testing.assert_allclose(np.diag(sample), np.diag(cov), rtol=0.05)
    np.testing.assert_allclose(sample, cov, atol=0.05 * np.max(np.diag(cov)))
    assert np.all(np.abs(pts.mean(axis=0) - p) < 4 * np.sqrt(np.diag(cov) / N))
    # Adding rays shrinks the z uncertainty (2, 3, 4, 5 rays).
    sz = [np.sqrt(ray_covariance(d[:1, :k], w[:1, :k])[0, 2, 2]) for k in range(2, 6)]
    assert all(a > b for a, b in zip(sz, sz[1:], strict=False)), sz
    # The residual distances of the best ray are smallest on average (it pulls the point most).
    assert np.argmin(np.nanmean(dist, axis=0)) == 0


def test_absent_and_parallel_rays():
    rng = np.random.default_rng(3)
    p = np.array([[0.0, 0.0, 0.0], [1e-3, 2e-3, 3e-3], [0, 0, 0], [0, 0, 0]])
    d = _unit(np.array([[[0, 0, 1.0], [0.5, 0, 1], [0, 0.5, 1]]] * 4))
    o = _rays_through(p[:, None, :], d, rng)
    w = np.array(
        [
            [1.0, 1.0, 0.0],  # two rays: defined
            [0.0, 1.0, 2.0],  # the first absent
            [1.0, 0.0, 0.0],  # one ray: undefined
            [1.0, 1.0, 1.0],  # made parallel below
        ]
    )
    d[3, :] = [0, 0, 1.0]
    o[1, 0] = np.nan  # an absent ray may hold anything
    pts, dist = intersect_rays(o, d, w)
    np.testing.assert_allclose(pts[:2], p[:2], atol=1e-12)
    assert np.isnan(pts[2:]).all()
    assert np.isnan(dist[0, 2]) and np.isnan(dist[1, 0])
    np.testing.assert_allclose(dist[0, :2], 0, atol=1e-12)


def test_distances_of_an_offset_ray():
    """Two crossing rays and a third offset by 10 um: each distance to the weighted point is
    what the geometry gives."""
    o = np.array([[[0, 0, 0], [0, 0, 0], [10e-6, 0, 0]]], float)
    d = np.array([[[1, 0, 0], [0, 1, 0], [0, 0, 1]]], float)
    pts, dist = intersect_rays(o, d, np.array([[1.0, 1.0, 1.0]]))
    # Minimiser: y^2+z^2 + x^2+z^2 + (x-1e-5)^2+y^2 -> x = 5e-6, y = 0, z = 0.
    np.testing.assert_allclose(pts[0], [5e-6, 0, 0], atol=1e-15)
    np.testing.assert_allclose(dist[0], [0, 5e-6, 5e-6], atol=1e-15)
