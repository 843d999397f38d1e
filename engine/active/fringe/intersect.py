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


def _normal_matrix(dirs: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """A = sum_k w_k (I - d_k d_k^T), (N, 3, 3)."""
    wd = weights[..., None] * dirs
    return np.einsum("nk,ij->nij", weights, np.eye(3)) - np.einsum("nki,nkj->nij", wd, dirs)


def _inverse(A: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The inverse of each symmetric 3x3 A (NaN where singular) and a mask of the regular ones."""
    a, b, c = A[:, 0, 0], A[:, 0, 1], A[:, 0, 2]
    d, e, f = A[:, 1, 1], A[:, 1, 2], A[:, 2, 2]
    # Cofactors of a symmetric matrix (the adjugate is symmetric too).
    c00, c01, c02 = d * f - e * e, c * e - b * f, b * e - c * d
    c11, c12, c22 = a * f - c * c, b * c - a * e, a * d - b * b
    det = a * c00 + b * c01 + c * c02
    scale = (a + d + f) / 3.0
    ok = np.isfinite(det) & (det > _MIN_RELATIVE_DET * scale**3) & (scale > 0)
    inv_det = np.where(ok, 1.0 / np.where(ok, det, 1.0), np.nan)
    adj = np.stack(
        [
            np.stack([c00, c01, c02], axis=-1),
            np.stack([c01, c11, c12], axis=-1),
            np.stack([c02, c12, c22], axis=-1),
        ],
        axis=-2,
    )
    return adj * inv_det[:, None, None], ok


def _clean(
    origins: npt.ArrayLike, dirs: npt.ArrayLike, weights: npt.ArrayLike
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """float64 arrays with unit directions; absent rays (weight 0 or non-finite) weigh 0 and sit
    at the origin along z so they add nothing."""
    o = np.asarray(origins, dtype=np.float64)
    d = np.asarray(dirs, dtype=np.float64)
    w = np.asarray(weights, dtype=np.float64)
    if o.ndim != 3 or o.shape[2] != 3 or d.shape != o.shape or w.shape != o.shape[:2]:
        raise ValueError(
            f"expected origins and dirs (N, K, 3) and weights (N, K), got {o.shape}, "
            f"{d.shape}, {w.shape}"
        )
    norm = np.linalg.norm(d, axis=2)
    use = (w > 0) & np.isfinite(w) & np.isfinite(norm) & (norm > 0)
    use &= np.isfinite(o).all(axis=2)
    w = np.where(use, w, 0.0)
    d = np.where(use[..., None], d / np.where(use, norm, 1.0)[..., None], [0.0, 0.0, 1.0])
    o = np.where(use[..., None], o, 0.0)
    return o, d, w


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
    o, d, w = _clean(origins, dirs, weights)
    A = _normal_matrix(d, w)
    # b = sum_k w_k (o_k - d_k (d_k . o_k))
    b = np.einsum("nk,nki->ni", w, o - d * np.einsum("nki,nki->nk", d, o)[..., None])
    Ainv, _ = _inverse(A)
    p = np.einsum("nij,nj->ni", Ainv, b)
    r = p[:, None, :] - o
    perp = r - d * np.einsum("nki,nki->nk", r, d)[..., None]
    dist = np.linalg.norm(perp, axis=2)
    return p, np.where(w > 0, dist, np.nan)


def ray_covariance(dirs: npt.ArrayLike, weights: npt.ArrayLike) -> np.ndarray:
    """A^-1 for each point: its covariance (m^2) when weights are the inverse variances (1/m^2)
    of each ray's offset in each direction perpendicular to it.

    Args:
        dirs: (N, K, 3) directions; weights: (N, K) >= 0 (0 = absent).

    Returns:
        (N, 3, 3), NaN where the rays do not fix a point.
    """
    d = np.asarray(dirs, dtype=np.float64)
    _, d, w = _clean(np.zeros_like(d), d, weights)
    return _inverse(_normal_matrix(d, w))[0]
