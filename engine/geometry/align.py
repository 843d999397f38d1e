"""Rigid and similarity alignment of 3-D point sets.

`umeyama` is the least-squares fit (Umeyama 1991) of ``dst ~ s R src + t``; `ransac_alignment`
fits it robustly to 3-D/3-D pairs of two cameras, scored by reprojection in both images (as
ORB-SLAM's Sim(3) loop), with ``with_scale`` switching between Sim(3) (monocular, scale drifts)
and SE(3) (stereo and RGB-D, metric); `refine_alignment` minimises the robust reprojection
errors. A similarity is a 4x4 ``[sR t; 0 1]`` named by its frames, ``S_b_a`` maps camera-a
points into camera b.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from engine.types import F64

Mask = npt.NDArray[np.bool_]

# Below this ratio of the second to the first singular value of the cross-covariance the points
# lie on a line (or in one point) and the rotation about that line is undetermined.
_RANK_TOL = 1e-10


def umeyama_batch(
    src: npt.ArrayLike, dst: npt.ArrayLike, with_scale: bool
) -> tuple[F64, F64, F64, Mask]:
    """Least-squares similarities (or rigid motions) of a batch of point sets (Umeyama 1991).

    Each minimises ``sum_i |dst_i - (s R src_i + t)|^2`` over its own set.

    Args:
        src, dst: (B, N, 3) corresponding points.
        with_scale: estimate the scale s; otherwise s = 1.

    Returns:
        (R (B, 3, 3), t (B, 3), s (B,), valid (B,): False where the points are collinear or
        coincide or the scale is not positive).
    """
    P = np.asarray(src, dtype=np.float64)
    Q = np.asarray(dst, dtype=np.float64)
    if P.shape != Q.shape or P.ndim != 3 or P.shape[2] != 3:
        raise ValueError(f"expected two (B, N, 3) arrays, got {P.shape} and {Q.shape}")
    n = P.shape[1]
    mp, mq = P.mean(1), Q.mean(1)
    Pc, Qc = P - mp[:, None], Q - mq[:, None]
    # Cross-covariance of the centred sets (eq. 38), its SVD, the reflection guard (eq. 43).
    U, d, Vt = np.linalg.svd(np.einsum("bni,bnj->bij", Qc, Pc) / n)
    D = np.ones((len(P), 3))
    D[:, 2] = np.sign(np.linalg.det(U) * np.linalg.det(Vt))
    # Rotation (eq. 40), scale (eq. 42), translation (eq. 41).
    R = np.einsum("bij,bj,bjk->bik", U, D, Vt)
    var = (Pc**2).sum((1, 2)) / n
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (d * D).sum(1) / var if with_scale else np.ones(len(P))
    t = mq - s[:, None] * np.einsum("bij,bj->bi", R, mp)
    valid = (d[:, 0] > 0) & (d[:, 1] > _RANK_TOL * d[:, 0]) & np.isfinite(s) & (s > 0)
    return R, t, s, valid


def umeyama(
    src: npt.ArrayLike, dst: npt.ArrayLike, with_scale: bool = False
) -> tuple[F64, F64, float]:
    """Least-squares similarity (or rigid) transform taking ``src`` onto ``dst`` (Umeyama 1991).

    Args:
        src: (N, 3) points. dst: (N, 3) corresponding points.
        with_scale: estimate the scale s; otherwise s = 1.

    Returns:
        (R (3, 3), t (3,), s) with ``dst ~ s R src + t``.

    Raises:
        ValueError: the shapes differ, or fewer than 3 non-collinear points.
    """
    x = np.asarray(src, dtype=np.float64)
    y = np.asarray(dst, dtype=np.float64)
    if x.shape != y.shape or x.ndim != 2 or x.shape[1] != 3:
        raise ValueError(f"expected two (N, 3) arrays, got {x.shape} and {y.shape}")
    R, t, s, valid = umeyama_batch(x[None], y[None], with_scale)
    if not valid[0]:
        raise ValueError("degenerate point configuration (fewer than 3 non-collinear points)")
    return R[0], t[0], float(s[0])


def similarity(R: F64, t: F64, s: float = 1.0) -> F64:
    """The 4x4 ``[sR t; 0 1]``."""
    S = np.eye(4)
    S[:3, :3], S[:3, 3] = s * np.asarray(R), t
    return S


def project_points(S: F64, P: F64, K: F64) -> tuple[F64, Mask]:
    """Pixels of points P mapped by the similarity S ([sR t; 0 1]) into a pinhole camera K.

    Returns:
        (Nx2 pixels, N bool: in front of the camera).
    """
    Q = P @ S[:3, :3].T + S[:3, 3]
    front = Q[:, 2] > 1e-9
    q = (Q @ K.T)[:, :2] / np.where(front, Q[:, 2], 1.0)[:, None]
    return q, front


def reprojection_errors(
    S_b_a: F64, Pa: F64, uvb: F64, Pb: F64, uva: F64, K: F64
) -> tuple[F64, F64]:
    """Reprojection errors of a similarity (or rigid motion) between two cameras of one K.

    Args:
        S_b_a: 4x4 [sR t; 0 1] mapping camera-a points into camera b.
        Pa, uvb: points of camera a and their observed pixels in image b.
        Pb, uva: points of camera b and their observed pixels in image a.
        K: 3x3 intrinsics.

    Returns:
        (errors (px) of Pa projected into b, of Pb projected into a; inf behind a camera).
    """
    qa, fa = project_points(S_b_a, Pa, K)
    qb, fb = project_points(np.linalg.inv(S_b_a), Pb, K)
    ea = np.where(fa, np.linalg.norm(qa - uvb, axis=1), np.inf)
    eb = np.where(fb, np.linalg.norm(qb - uva, axis=1), np.inf)
    return ea, eb


def ransac_alignment(
    Pa: F64,
    Pb: F64,
    uva: F64,
    uvb: F64,
    K: F64,
    gate_px: float,
    iterations: int,
    with_scale: bool,
    seed: int = 0,
    refine_nfev: int = 0,
) -> tuple[F64 | None, Mask]:
    """RANSAC similarity (with_scale) or rigid motion S_b_a from 3-D/3-D pairs, scored by
    reprojection in both images (ORB-SLAM's Sim(3) test; tolerant of depth errors, unlike a 3-D
    distance gate).

    A pair is an inlier when a's point reprojects within gate_px of its pixel in b and b's point
    within gate_px of its pixel in a.

    Args:
        Pa, Pb: Nx3 corresponding points in cameras a and b. uva, uvb: their Nx2 pixels.
        K: 3x3 intrinsics. gate_px: inlier gate. iterations: 3-point samples.
        with_scale: Sim(3) (monocular) or SE(3) (metric). seed: sampling.
        refine_nfev: 0, or a robust reprojection refit (`refine_alignment`, Huber at gate_px,
            at most this many evaluations) on the inliers before they are scored again.

    Returns:
        (4x4 S_b_a refit on the inliers, or None below 3 inliers; N bool inliers).
    """
    n = len(Pa)
    if n < 3:
        return None, np.zeros(n, bool)
    rng = np.random.default_rng(seed)
    # 1. All minimal samples at once (three distinct pairs each), their hypotheses.
    idx = np.argsort(rng.random((iterations, n)), axis=1)[:, :3]
    R, t, s, valid = umeyama_batch(Pa[idx], Pb[idx], with_scale)
    M = np.tile(np.eye(4), (int(valid.sum()), 1, 1))
    M[:, :3, :3], M[:, :3, 3] = s[valid, None, None] * R[valid], t[valid]
    Mi = np.linalg.inv(M)

    def errors(M: np.ndarray, P: np.ndarray, uv: np.ndarray) -> np.ndarray:
        Q = np.einsum("bij,nj->bni", M[:, :3, :3], P) + M[:, None, :3, 3]
        z = Q[..., 2]
        q = np.einsum("ij,bnj->bni", K, Q)[..., :2] / np.where(z > 1e-9, z, 1.0)[..., None]
        return np.where(z > 1e-9, np.linalg.norm(q - uv[None], axis=2), np.inf)

    # 2. Each hypothesis scored by reprojection both ways; the one with the most inliers wins.
    inl = (errors(M, Pa, uvb) < gate_px) & (errors(Mi, Pb, uva) < gate_px)
    if not len(inl) or inl.sum(1).max() < 3:
        return None, np.zeros(n, bool)
    best = inl[np.argmax(inl.sum(1))]
    # 3. Least-squares refit on its inliers (the winning sample where they are degenerate).
    R, t, s, ok = umeyama_batch(Pa[best][None], Pb[best][None], with_scale)
    S = similarity(R[0], t[0], s[0]) if ok[0] else M[np.argmax(inl.sum(1))]
    ea, eb = reprojection_errors(S, Pa, uvb, Pb, uva, K)
    best = (ea < gate_px) & (eb < gate_px)
    # 4. Optionally a robust reprojection refit on those inliers, scored again.
    if refine_nfev and best.sum() >= 3:
        S = refine_alignment(
            S, Pa[best], uvb[best], Pb[best], uva[best], K, with_scale, gate_px, refine_nfev
        )
        ea, eb = reprojection_errors(S, Pa, uvb, Pb, uva, K)
        best = (ea < gate_px) & (eb < gate_px)
    return S, best


def refine_alignment(
    S_b_a: F64,
    Pa: F64,
    uvb: F64,
    Pb: F64,
    uva: F64,
    K: F64,
    with_scale: bool,
    huber_px: float = 2.0,
    max_nfev: int = 50,
) -> F64:
    """Similarity (with_scale) or rigid motion S_b_a minimising the robust reprojection errors
    in both images (Levenberg-Marquardt-like trust region, Huber loss).

    Args:
        S_b_a: initial 4x4 [sR t; 0 1]. Pa, uvb: camera-a points and their pixels in image b.
        Pb, uva: camera-b points and their pixels in image a (Pa and Pb need not correspond).
        K: intrinsics. with_scale: also refine log s. huber_px: Huber threshold (px).
        max_nfev: most residual evaluations.

    Returns:
        The refined 4x4 S_b_a.
    """
    from scipy.optimize import least_squares
    from scipy.spatial.transform import Rotation

    s0 = float(np.cbrt(np.linalg.det(S_b_a[:3, :3]))) if with_scale else 1.0

    def matrix(x: np.ndarray) -> F64:
        s = np.exp(x[6]) if with_scale else 1.0
        return similarity(Rotation.from_rotvec(x[:3]).as_matrix(), x[3:6], s)

    def residuals(x: np.ndarray) -> np.ndarray:
        M = matrix(x)
        qa, _ = project_points(M, Pa, K)
        qb, _ = project_points(np.linalg.inv(M), Pb, K)
        return np.concatenate([(qa - uvb).ravel(), (qb - uva).ravel()])

    # Parameters: rotation vector, translation and (with scale) log s.
    x0 = np.r_[Rotation.from_matrix(S_b_a[:3, :3] / s0).as_rotvec(), S_b_a[:3, 3]]
    if with_scale:
        x0 = np.r_[x0, np.log(s0)]
    sol = least_squares(residuals, x0, loss="huber", f_scale=huber_px, max_nfev=max_nfev)
    return matrix(sol.x)
