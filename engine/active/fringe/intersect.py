"""Weighted least-squares intersection of several 3-D rays per point, batched.

A point p seen by rays (o_k, d_k) (|d_k| = 1) with weights w_k minimises
sum_k w_k |(I - d_k d_k^T)(p - o_k)|^2: the 3x3 normal equations A p = b with
A = sum_k w_k (I - d_k d_k^T), b = sum_k w_k (I - d_k d_k^T) o_k, solved for all points at once by
the closed-form inverse of the symmetric 3x3 A (its adjugate over its determinant).

When the weights are the inverse variances of the rays' perpendicular offsets (isotropic in the
plane normal to each ray), A^-1 is the covariance of the point (ray_covariance).
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

# A whose determinant is below this fraction of (trace / 3)^3 is singular: fewer than two rays,
# or rays (nearly) parallel.
_MIN_RELATIVE_DET = 1e-10


def _clean(
    o: np.ndarray, d: np.ndarray, w: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rays as (K, 3, N) origins and unit directions, (K, N) weights; an absent ray (weight 0 or
    anything non-finite) weighs 0 and has zero origin and direction."""
    norm = np.sqrt((d * d).sum(axis=1))
    use = (w > 0) & np.isfinite(w) & (norm > 0) & np.isfinite(norm) & np.isfinite(o).all(axis=1)
    inv = np.where(use, 1.0 / np.where(use, norm, 1.0), 0.0)
    d = np.where(use[:, None], d * inv[:, None], 0.0)
    return np.where(use[:, None], o, 0.0), d, np.where(use, w, 0.0)


def _normal_matrix(d: np.ndarray, w: np.ndarray) -> list[np.ndarray]:
    """The six entries (xx, xy, xz, yy, yz, zz) of A = sum_k w_k (I - d_k d_k^T), each (N,)."""
    s = w.sum(axis=0)
    wd = w[:, None] * d
    dx, dy, dz = d[:, 0], d[:, 1], d[:, 2]
    wx, wy, wz = wd[:, 0], wd[:, 1], wd[:, 2]
    return [
        s - (wx * dx).sum(axis=0),
        -(wx * dy).sum(axis=0),
        -(wx * dz).sum(axis=0),
        s - (wy * dy).sum(axis=0),
        -(wy * dz).sum(axis=0),
        s - (wz * dz).sum(axis=0),
    ]


def _inverse(A: list[np.ndarray]) -> tuple[list[np.ndarray], np.ndarray]:
    """The six entries of the inverse of each symmetric 3x3 A (NaN where singular) and a mask of
    the regular ones."""
    a, b, c, d, e, f = A
    # Cofactors of a symmetric matrix (the adjugate is symmetric too).
    c00, c01, c02 = d * f - e * e, c * e - b * f, b * e - c * d
    c11, c12, c22 = a * f - c * c, b * c - a * e, a * d - b * b
    det = a * c00 + b * c01 + c * c02
    scale = (a + d + f) / 3.0
    ok = np.isfinite(det) & (det > _MIN_RELATIVE_DET * scale**3) & (scale > 0)
    inv_det = np.where(ok, 1.0 / np.where(ok, det, 1.0), np.nan)
    return [x * inv_det for x in (c00, c01, c02, c11, c12, c22)], ok


def intersect_rays_kn(
    origins: np.ndarray, dirs: np.ndarray, weights: np.ndarray, clean: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """intersect_rays on rays laid out ray-major: origins, dirs (K, 3, N), weights (K, N).

    Args:
        origins, dirs, weights: as intersect_rays, ray-major.
        clean: normalise the directions and zero the absent rays; False when the caller's
            directions are unit, every value finite and absent rays weigh 0 (faster).

    Returns:
        points (3, N) and distances (K, N), as intersect_rays.
    """
    o, d, w = (np.asarray(a, np.float64) for a in (origins, dirs, weights))
    if clean:
        o, d, w = _clean(o, d, w)
    # b = sum_k w_k (o_k - d_k (d_k . o_k))
    do = (d * o).sum(axis=1)
    b = (w[:, None] * (o - d * do[:, None])).sum(axis=0)
    (i00, i01, i02, i11, i12, i22), _ = _inverse(_normal_matrix(d, w))
    p = np.stack(
        [
            i00 * b[0] + i01 * b[1] + i02 * b[2],
            i01 * b[0] + i11 * b[1] + i12 * b[2],
            i02 * b[0] + i12 * b[1] + i22 * b[2],
        ]
    )
    r = p[None] - o
    perp = r - d * (r * d).sum(axis=1)[:, None]
    dist = np.sqrt((perp * perp).sum(axis=1))
    return p, np.where(w > 0, dist, np.nan)


def _ray_major(origins, dirs, weights) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(N, K, 3), (N, K) inputs as (K, 3, N), (K, N) float64 arrays."""
    o = np.asarray(origins, dtype=np.float64)
    d = np.asarray(dirs, dtype=np.float64)
    w = np.asarray(weights, dtype=np.float64)
    if o.ndim != 3 or o.shape[2] != 3 or d.shape != o.shape or w.shape != o.shape[:2]:
        raise ValueError(
            f"expected origins and dirs (N, K, 3) and weights (N, K), got {o.shape}, "
            f"{d.shape}, {w.shape}"
        )
    t = (1, 2, 0)
    return o.transpose(t).copy(), d.transpose(t).copy(), w.T.copy()


def intersect_rays(
    origins: npt.ArrayLike, dirs: npt.ArrayLike, weights: npt.ArrayLike
) -> tuple[np.ndarray, np.ndarray]:
    """The weighted least-squares intersection of the rays of each point.

    Args:
        origins: (N, K, 3) a point on each ray.
        dirs: (N, K, 3) each ray's direction (any length > 0; normalised here).
        weights: (N, K) >= 0; 0 (or a non-finite ray) means the ray is absent.

    Returns:
        points (N, 3) minimising sum_k w_k |(I - d_k d_k^T)(p - o_k)|^2, NaN where the rays do not
        fix a point (fewer than two, or parallel); distances (N, K) of each ray to its point
        (NaN where the ray is absent or the point undefined).
    """
    p, dist = intersect_rays_kn(*_ray_major(origins, dirs, weights))
    return p.T, dist.T


def ray_covariance(dirs: npt.ArrayLike, weights: npt.ArrayLike) -> np.ndarray:
    """A^-1 for each point: its covariance (m^2) when weights are the inverse variances (1/m^2)
    of each ray's offset in each direction perpendicular to it.

    Args:
        dirs: (N, K, 3) directions; weights: (N, K) >= 0 (0 = absent).

    Returns:
        (N, 3, 3), NaN where the rays do not fix a point.
    """
    o, d, w = _ray_major(np.zeros_like(np.asarray(dirs, float)), dirs, weights)
    _, d, w = _clean(o, d, w)
    i00, i01, i02, i11, i12, i22 = _inverse(_normal_matrix(d, w))[0]
    return np.stack(
        [np.stack(r, axis=-1) for r in ((i00, i01, i02), (i01, i11, i12), (i02, i12, i22))],
        axis=-2,
    )
