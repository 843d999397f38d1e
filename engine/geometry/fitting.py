"""Geometric fits for users and for evaluation: planes, plane pairs, cylinders, point distances.

Least squares on Nx3 points (metres); RANSAC where the points may hold several surfaces.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy.optimize import least_squares

from engine.config import FitConfig
from engine.errors import InputError
from engine.types import F64

_TOL = {"ftol": 1e-12, "xtol": 1e-12, "gtol": 1e-12}


@dataclass(frozen=True)
class PlaneFit:
    """A plane normal . x = d (unit normal oriented away from the origin, d >= 0).

    rms/max_abs: residual distances (metres) of the inliers. inliers: mask over the input points.
    """

    normal: F64
    d: float
    rms: float
    max_abs: float
    inliers: npt.NDArray[np.bool_]

    def distance(self, points: npt.ArrayLike) -> F64:
        """Signed distances of points to the plane (metres)."""
        return np.asarray(points, float).reshape(-1, 3) @ self.normal - self.d


@dataclass(frozen=True)
class CylinderFit:
    """A cylinder: a point on the axis, unit axis direction, radius (metres), residuals.

    centre: the axis point nearest the inliers' mean. rms/max_abs: radial residual distances
    (metres) of the inliers. inliers: mask over the finite, not excluded points.
    diameter_std: the fit's own 1-sigma diameter uncertainty (metres), from its Jacobian with
    the residuals' own spread as the noise level (NaN with fewer than 7 inliers).
    """

    centre: F64
    axis: F64
    radius: float
    rms: float
    max_abs: float
    inliers: npt.NDArray[np.bool_]
    diameter_std: float = float("nan")

    @property
    def diameter(self) -> float:
        return 2.0 * self.radius

    def distance(self, points: npt.ArrayLike) -> F64:
        """Signed radial distances of points to the surface (metres)."""
        w = np.asarray(points, float).reshape(-1, 3) - self.centre
        return np.linalg.norm(w - np.outer(w @ self.axis, self.axis), axis=1) - self.radius


def _check(points: npt.ArrayLike, need: int, what: str) -> F64:
    P = np.asarray(points, float).reshape(-1, 3)
    P = P[np.all(np.isfinite(P), axis=1)]
    if len(P) < need:
        raise InputError(f"{what} needs at least {need} points, got {len(P)}")
    return P


def fit_plane(points: npt.ArrayLike) -> PlaneFit:
    """Total-least-squares plane through all points.

    Args:
        points: Nx3 points (non-finite rows are ignored).

    Returns:
        The PlaneFit (all points inliers).
    """
    P = _check(points, 3, "a plane")
    c = P.mean(axis=0)
    n = np.linalg.svd(P - c, full_matrices=False)[2][-1]
    return _plane_through(P, -n if n @ c < 0 else n, c)


def _plane_through(P: F64, n: F64, c: F64) -> PlaneFit:
    """The plane of unit normal n through point c, its residuals over all of P."""
    d = float(n @ c)
    r = P @ n - d
    return PlaneFit(
        n, d, float(np.sqrt(np.mean(r**2))), float(np.max(np.abs(r))), np.ones(len(P), bool)
    )


def _exclusion(points: npt.ArrayLike, exclude: npt.ArrayLike | None) -> npt.NDArray[np.bool_]:
    """The exclusion mask over the finite rows of points (all False without one)."""
    P = np.asarray(points, float).reshape(-1, 3)
    fin = np.all(np.isfinite(P), axis=1)
    if exclude is None:
        return np.zeros(int(fin.sum()), bool)
    ex = np.asarray(exclude, bool).ravel()
    if len(ex) != len(P):
        raise InputError(f"the exclusion mask has {len(ex)} entries for {len(P)} points")
    return ex[fin]


def robust_sigma(r: F64) -> float:
    """Robust standard deviation (scaled median absolute deviation) of residuals (0 for none)."""
    return float(1.4826 * np.median(np.abs(r - np.median(r)))) if len(r) else 0.0


def ransac_plane(
    points: npt.ArrayLike,
    threshold: float,
    iterations: int = 500,
    seed: int = 0,
    robust_k: float = 3.0,
) -> PlaneFit:
    """RANSAC plane, refined by least squares on its inliers.

    Args:
        points: Nx3 points. threshold: inlier distance (metres). iterations: samples.
        seed: random seed. robust_k: the refinement keeps points within robust_k robust sigmas
            of its plane (and within threshold), so biased points at creases and edges drop out.

    Returns:
        The PlaneFit with its inlier mask over the finite input points.
    """
    P = _check(points, 3, "a plane")
    rng = np.random.default_rng(seed)
    # All samples at once: three distinct points each, their planes scored in chunks (memory).
    idx = rng.integers(0, len(P), (iterations, 3))
    idx = idx[(idx[:, 0] != idx[:, 1]) & (idx[:, 0] != idx[:, 2]) & (idx[:, 1] != idx[:, 2])]
    s0, s1, s2 = P[idx[:, 0]], P[idx[:, 1]], P[idx[:, 2]]
    n = np.cross(s1 - s0, s2 - s0)
    norm = np.linalg.norm(n, axis=1)
    ok = norm > 1e-15
    n, s0 = n[ok] / norm[ok, None], s0[ok]
    best, count = None, -1
    step = max(1, 4_000_000 // len(P))
    for a in range(0, len(n), step):
        inl = (
            np.abs(P @ n[a : a + step].T - np.sum(s0[a : a + step] * n[a : a + step], 1))
            < threshold
        )
        c = inl.sum(axis=0)
        k = int(np.argmax(c))
        if c[k] > count:
            best, count = inl[:, k], int(c[k])
    if best is None or best.sum() < 3:
        raise InputError("no plane found (degenerate points)")
    return _refine(P, best, threshold, robust_k)


def _refine(
    P: F64,
    best: npt.NDArray[np.bool_],
    threshold: float,
    robust_k: float = 3.0,
    allowed: npt.NDArray[np.bool_] | None = None,
) -> PlaneFit:
    """Least squares on the inliers, the band narrowed to the inliers' own robust spread (never
    wider than threshold), until the inliers settle; only `allowed` points may join (all when
    None)."""
    allowed = np.ones(len(P), bool) if allowed is None else allowed
    for _ in range(5):
        f = fit_plane(P[best])
        r = np.abs(P @ f.normal - f.d)
        band = min(threshold, max(robust_k * robust_sigma(r[best]), 1e-9))
        new = allowed & (r < band)
        if new.sum() < 3 or np.array_equal(new, best):
            break
        best = new
    f = fit_plane(P[best])
    return PlaneFit(f.normal, f.d, f.rms, f.max_abs, best)


def fit_planes(
    points: npt.ArrayLike,
    count: int,
    threshold: float,
    min_points: int = 20,
    seed: int = 0,
    exclude: npt.ArrayLike | None = None,
    spots: Spots | None = None,
) -> list[PlaneFit]:
    """Several planes by sequential RANSAC (largest first).

    Args:
        points: Nx3 points. count: planes to find. threshold: inlier distance (metres).
        min_points: smallest plane kept. exclude: N mask of points left out of the fits (e.g.
            a scan's crease-flagged dots); they are never inliers.
        spots: the points' projector spots (an active scan's); when given, the points whose spot
            reaches across the line where its plane meets another found plane are left out and
            every plane is refitted (`spots_across_creases`, SPOT_ROUNDS rounds).

    Returns:
        Up to `count` PlaneFits, inlier masks over the finite input points.
    """
    P = _check(points, 3 * count, f"{count} planes")
    left = ~_exclusion(points, exclude)
    out = []
    for k in range(count):
        if left.sum() < min_points:
            break
        f = ransac_plane(P[left], threshold, seed=seed + k)
        if f.inliers.sum() < min_points:
            break
        mask = np.zeros(len(P), bool)
        mask[np.flatnonzero(left)[f.inliers]] = True
        out.append(PlaneFit(f.normal, f.d, f.rms, f.max_abs, mask))
        left &= ~mask & (np.abs(f.distance(P)) >= threshold)  # its whole band, not only inliers
    if spots is None or len(out) < 2:
        return out
    every = np.ones(len(P), bool)  # the spots' rows of the finite points
    spots = Spots(spots.origin, _per_point(spots.directions, points, every, "spots"), spots.cone)
    clear, cut = out, np.zeros(len(P), bool)
    for _ in range(SPOT_ROUNDS):
        new = spots_across_creases(clear, spots, [f.inliers for f in out])
        if np.array_equal(new, cut):
            break
        cut = new
        clear = [
            _refine(P, f.inliers & ~cut, threshold, _SPOT_ROBUST_K, allowed=f.inliers & ~cut)
            if (f.inliers & ~cut).sum() >= _MIN_CLEAR
            else f
            for f in out
        ]
    return clear


SPOT_ROUNDS = 10  # cut, refit, cut again with the refitted planes ... until the cut settles
_SPOT_ROBUST_K = 5.0  # the refits' band: this many robust sigmas of their inliers' residuals
_MIN_CLEAR = 10  # a plane left with fewer points clear of creases keeps all its inliers
_PARALLEL_DEG = 20.0  # planes closer than this to parallel do not meet in a crease


@dataclass(frozen=True)
class Spots:
    """The projector spots that lit the points of an active scan (camera frame, metres).

    origin: the projector's centre (3,). directions: Nx3 unit rays of each point's dot.
    cone: the spot's half-angle (radians) that counts as its reach, e.g. 2.5 spot sigmas.
    """

    origin: F64
    directions: F64
    cone: float


def spots_across_creases(
    planes: list[PlaneFit],
    spots: Spots,
    members: list[npt.NDArray[np.bool_]] | None = None,
    samples: int = 16,
) -> npt.NDArray[np.bool_]:
    """Points whose projector spot reaches across a crease or an edge between fitted planes.

    A spot cut by the line where two faces meet falls on both, and the camera sees the two parts
    through different perspectives: its centre is biased along the epipolar line, which puts the
    point millimetres off along its ray when a face is seen obliquely. The spot's cone (cone
    half-angle about its projector ray, `samples` rays on its rim) is cast onto the point's own
    plane; it is cut if its rim reaches the other side of another plane that is not parallel.

    Args:
        planes: the fitted planes (their inlier masks tell each point's plane).
        spots: the points' spots (directions: one row per point of the inlier masks).
        members: per plane, the points tested against it (default: its inliers).

    Returns:
        Mask over the points: True where the spot crosses a crease.
    """
    o, d = np.asarray(spots.origin, float), np.asarray(spots.directions, float)
    a = np.where(np.abs(d[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    u = np.cross(d, a)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    v = np.cross(d, u)
    th = np.linspace(0.0, 2.0 * np.pi, samples, endpoint=False)
    rim = d[:, None, :] + np.tan(spots.cone) * (
        np.cos(th)[None, :, None] * u[:, None, :] + np.sin(th)[None, :, None] * v[:, None, :]
    )
    cut = np.zeros(len(d), bool)
    members = members or [f.inliers for f in planes]
    for i, f in enumerate(planes):
        sel = np.flatnonzero(members[i])
        if not len(sel):
            continue
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            t0 = (f.d - o @ f.normal) / (d[sel] @ f.normal)
            t = (f.d - o @ f.normal) / (rim[sel] @ f.normal)
            for j, g in enumerate(planes):
                if j == i or plane_tilt(f, g) < _PARALLEL_DEG:
                    continue
                side0 = np.sign((o + t0[:, None] * d[sel]) @ g.normal - g.d)
                side = np.sign((o + t[..., None] * rim[sel]) @ g.normal - g.d)
                # A rim ray that misses the plane (behind the projector, parallel) counts as cut.
                cut[sel] |= np.any((side != side0[:, None]) | ~np.isfinite(t) | (t <= 0), axis=1)
    return cut


def plane_angle(a: PlaneFit, b: PlaneFit) -> float:
    """Angle between two planes' normals in degrees (0..180, as oriented)."""
    return float(np.degrees(np.arccos(np.clip(a.normal @ b.normal, -1.0, 1.0))))


def plane_tilt(a: PlaneFit, b: PlaneFit) -> float:
    """Angle between two planes whatever their normals' orientation (0..90 degrees): 0 for
    parallel planes."""
    ang = plane_angle(a, b)
    return min(ang, 180.0 - ang)


def plane_separation(a: PlaneFit, b: PlaneFit, points_b: npt.ArrayLike | None = None) -> float:
    """Distance between two (near-)parallel planes (metres).

    Args:
        a, b: the planes. points_b: b's points; when given, the mean distance of those points to
            plane a, else |d_a - d_b| along a's normal (b's normal flipped to agree).

    Returns:
        The separation in metres.
    """
    if points_b is not None:
        return float(np.mean(np.abs(a.distance(points_b))))
    s = 1.0 if a.normal @ b.normal >= 0 else -1.0
    return float(abs(a.d - s * b.d))


def fit_parallel_planes(
    points_a: npt.ArrayLike, points_b: npt.ArrayLike
) -> tuple[PlaneFit, PlaneFit, float]:
    """Two parallel planes with one common normal (total least squares on both point sets, each
    about its own centroid): the distance between parallel faces as a coordinate measuring
    machine reports it. A face seen by few points borrows its orientation from the other.

    Args:
        points_a, points_b: the two faces' Nx3 points (metres; at least 3 each, non-finite rows
            ignored).

    Returns:
        (plane a, plane b, separation |d_a - d_b| in metres); both planes share the normal
        (oriented away from the origin for a).
    """
    A, B = _check(points_a, 3, "a plane"), _check(points_b, 3, "a plane")
    ca, cb = A.mean(axis=0), B.mean(axis=0)
    n = np.linalg.svd(np.vstack([A - ca, B - cb]), full_matrices=False)[2][-1]
    if n @ ca < 0:
        n = -n
    fa, fb = _plane_through(A, n, ca), _plane_through(B, n, cb)
    return fa, fb, abs(fa.d - fb.d)


def perpendicular_basis(n: npt.ArrayLike) -> tuple[F64, F64]:
    """Two unit vectors (e1, e2) that make a right-handed frame with the unit vector n."""
    n = np.asarray(n, float)
    e1 = np.cross(n, [1.0, 0, 0] if abs(n[0]) < 0.9 else [0, 1.0, 0])
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(n, e1)


# `fit cylinder`'s default: limb points seen edge-on left out
CYLINDER_MAX_INCIDENCE_DEG = FitConfig().max_incidence_deg
_MIN_COS = 0.2  # along-ray residuals: rays more grazing than this count as this steep


def _per_point(
    values: npt.ArrayLike, points: npt.ArrayLike, keep: npt.NDArray[np.bool_], what: str
) -> F64:
    """Rows of a per-point array (N or Nx3, or one broadcast row) for the kept points."""
    P = np.asarray(points, float).reshape(-1, 3)
    v = np.asarray(values, float)
    if v.ndim <= 1 and v.size in (1, 3) and what == "origin":
        v = np.broadcast_to(v.reshape(1, -1), (len(P), v.size))
    if len(v) != len(P):
        raise InputError(f"{what} has {len(v)} entries for {len(P)} points")
    return v[np.all(np.isfinite(P), axis=1)][keep]


def fit_cylinder(
    points: npt.ArrayLike,
    axis_guess: npt.ArrayLike | None = None,
    threshold: float | None = None,
    robust_k: float = 5.0,
    exclude: npt.ArrayLike | None = None,
    origin: npt.ArrayLike | None = None,
    sigma: npt.ArrayLike | None = None,
    max_incidence_deg: float | None = None,
) -> CylinderFit:
    """Least-squares cylinder (axis and radius), optionally weighted, along rays, and trimmed.

    Args:
        points: Nx3 points of one cylinder patch. axis_guess: an approximate axis direction
            (default: the patch's direction of least curvature from its principal axes).
        threshold: if given, refit robustly on points within this radial distance (metres) of
            the fit and within robust_k robust sigmas of it.
        exclude: N mask of points left out of the fit (e.g. a scan's crease-flagged dots,
            whose spots are cut by an occluding edge); the inlier mask then covers the rest.
        origin: the viewpoint the points were measured from (3 values, or Nx3: one per point),
            e.g. a triangulating scanner's camera centre. Residuals are then measured along each
            point's viewing ray (its radial distance over the cosine between the ray and the
            surface normal), where a triangulation's error lies, instead of radially.
        sigma: N per-point standard deviations (metres) of those residuals (e.g. a scan's
            depth_sigma along the rays); each point is weighted by 1/sigma, the maximum-
            likelihood fit for Gaussian errors. Only their ratios matter: diameter_std takes
            its noise level from the residuals. Default: equal weights.
        max_incidence_deg: with origin, points whose viewing ray meets the fitted surface
            farther than this from its normal (a limb seen edge-on) are left out and the fit
            redone. A scan's depth there is the least certain: the spot is stretched most, and
            its shape correction rests on a neighbourhood cut by the limb.

    Returns:
        The CylinderFit (inliers: mask over the finite, not excluded points).
    """
    if max_incidence_deg is not None and origin is None:
        raise InputError("max_incidence_deg needs the origin the points were seen from")
    ex = _exclusion(points, exclude)
    P = _check(points, 6, "a cylinder")[~ex]
    if len(P) < 6:
        raise InputError(f"a cylinder needs at least 6 points not excluded, got {len(P)}")
    U = None
    if origin is not None:
        U = P - _per_point(origin, points, ~ex, "origin")
        U /= np.maximum(np.linalg.norm(U, axis=1, keepdims=True), 1e-300)
    s = np.ones(len(P)) if sigma is None else _per_point(sigma, points, ~ex, "sigma")
    if not np.all(np.isfinite(s) & (s > 0)):
        raise InputError("sigma must be finite and positive for every point used")
    c0 = P.mean(axis=0)
    _, _, Vt = np.linalg.svd(P - c0, full_matrices=False)
    a0 = np.asarray(axis_guess, float) if axis_guess is not None else Vt[0]
    a0 = a0 / np.linalg.norm(a0)
    # Start: circle fit in the plane across the axis.
    e1, e2 = perpendicular_basis(a0)
    q = np.column_stack([(P - c0) @ e1, (P - c0) @ e2])
    A = np.column_stack([2 * q, np.ones(len(q))])
    sol = np.linalg.lstsq(A, np.sum(q**2, axis=1), rcond=None)[0]
    r0 = float(np.sqrt(max(sol[2] + sol[0] ** 2 + sol[1] ** 2, 1e-12)))
    centre0 = c0 + sol[0] * e1 + sol[1] * e2

    def unpack(x: F64) -> tuple[F64, F64, float]:
        # Five parameters: the axis's crossing of the plane through centre0 across a0, its two
        # tilts, the radius (no sliding along the axis: the minimum is then unique).
        ax = a0 + x[2] * e1 + x[3] * e2
        return centre0 + x[0] * e1 + x[1] * e2, ax / np.linalg.norm(ax), x[4]

    def radial(x: F64, sel: npt.NDArray[np.bool_]) -> tuple[F64, F64]:
        c, ax, r = unpack(x)
        w = P[sel] - c
        w -= np.outer(w @ ax, ax)
        rho = np.linalg.norm(w, axis=1)
        return rho - r, w / np.maximum(rho, 1e-300)[:, None]

    def resid(x: F64, sel: npt.NDArray[np.bool_]) -> F64:
        d, n = radial(x, sel)
        if U is not None:
            d = d / np.maximum(np.abs(np.einsum("ij,ij->i", n, U[sel])), _MIN_COS)
        return d / s[sel]

    keep = np.ones(len(P), bool)
    x = np.array([0, 0, 0, 0, r0])
    # All points first; then a robust (soft L1) refit scaled to the residuals' robust spread,
    # keeping points within robust_k sigmas of it (and within threshold radially).
    x = least_squares(resid, x, args=(keep,), method="lm", **_TOL).x
    min_cos = None if max_incidence_deg is None else np.cos(np.radians(max_incidence_deg))
    for _ in range(3 if threshold is not None or min_cos is not None else 0):
        every = np.ones(len(P), bool)
        r = np.abs(resid(x, every))
        scale = max(robust_sigma(r[keep]), 1e-300)
        d, n = radial(x, every)
        keep = np.ones(len(P), bool)
        if threshold is not None:
            keep &= (r < robust_k * scale) & (np.abs(d) < threshold)
        if min_cos is not None:
            keep &= np.abs(np.einsum("ij,ij->i", n, U)) >= min_cos
        if keep.sum() < 6:
            raise InputError(f"a cylinder needs at least 6 inliers, got {keep.sum()}")
        x = least_squares(
            resid, x, args=(keep,), loss="soft_l1", f_scale=scale, x_scale="jac", **_TOL
        ).x
    c, ax, r = unpack(x)
    res = radial(x, keep)[0]
    c = c + ax * ((P[keep].mean(axis=0) - c) @ ax)
    return CylinderFit(
        c,
        ax,
        float(abs(r)),
        float(np.sqrt(np.mean(res**2))),
        float(np.max(np.abs(res))),
        keep,
        _diameter_std(resid, x, keep),
    )


def _diameter_std(resid, x: F64, keep: npt.NDArray[np.bool_]) -> float:
    """1-sigma diameter uncertainty of a fit: (J^T J)^-1 scaled by the residual variance.

    Args:
        resid: the fit's residual function resid(x, keep); x[-1] is the radius.
        x: the fitted parameters. keep: the points fitted.

    Returns:
        The diameter's standard deviation (metres), NaN if undetermined.
    """
    dof = int(keep.sum()) - len(x)
    if dof < 1:
        return float("nan")
    # Central-difference Jacobian, steps relative to the radius.
    h = 1e-6 * max(abs(x[-1]), 1e-9)
    J = np.column_stack(
        [(resid(x + h * e, keep) - resid(x - h * e, keep)) / (2 * h) for e in np.eye(len(x))]
    )
    s2 = float(np.sum(resid(x, keep) ** 2)) / dof
    try:
        cov = s2 * np.linalg.inv(J.T @ J)
    except np.linalg.LinAlgError:
        return float("nan")
    return float(2.0 * np.sqrt(cov[-1, -1])) if cov[-1, -1] >= 0 else float("nan")


def point_distance(p: npt.ArrayLike, q: npt.ArrayLike) -> float:
    """Distance between two picked points (metres)."""
    return float(np.linalg.norm(np.asarray(p, float).ravel() - np.asarray(q, float).ravel()))
