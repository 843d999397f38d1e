"""Fringe-rig calibration from a display target in 3 or more unknown poses (issue 17).

1. `display_crossings`: where the x and y edges of the complementary binary fringes cross on the
   display, located to sub-pixel accuracy in each camera (an edge between a pattern and its
   complement stays put under defocus) and identified by the Gray code.
2. `start_poses`: a telecentric (affine) camera per camera and the target's rotations, solved
   jointly from the per-pose affine maps display -> image; the mirror image of the rig through
   the pose0 plane is resolved by the contract's rule (the display centre has z < 0 in every
   other pose); translations from the affine offsets.
3. `refine_poses`: the poses by least squares on the crossings' distances to the ray fields,
   the fields being the best linear fit for each trial of poses (variable projection), with
   robust outlier rejection.
4. `projector_points` / `fit_projector`: each camera's decoded projector coordinates on the dark
   target, its rays met with the pose's plane, the projector's ray field fitted through them.

World frame = the target's frame in pose0, metres. Pure functions over arrays.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from engine.active.fringe.capture import CaptureSpec
from engine.active.fringe.raymodel import FringeRig, RayDesign, RayField
from engine.config import FringeCalibConfig, FringeDecodeConfig
from engine.errors import CalibrationError

log = logging.getLogger(__name__)

MIN_CROSSINGS = 60  # per camera and pose, for its affine start
Progress = Callable[[str], None]


@dataclass(frozen=True)
class Crossings:
    """One camera's crossings in one pose: camera pixels (N, 2) and display pixel coordinates
    (N, 2) (x, y; integers at display pixel centres, edges at half-integers)."""

    uv: np.ndarray
    display: np.ndarray
    sigma: np.ndarray | None = None  # (N,) estimated position noise (pixels); None: equal


# ----------------------------------------------------------------------------- 1. crossings


def _frame(spec: CaptureSpec, kind: str, axis: str | None = None, inverse: bool = False):
    for i, f in enumerate(spec.frames):
        if f.kind == kind and f.axis == axis and f.inverse == inverse:
            return i, f
    return None, None


def _edge_points(D, k_across, k_along, ok, min_step):
    """Sub-pixel zero crossings of D between 4-neighbours, with the edge they belong to.

    Returns (points (N, 2) as (u, v), edge index m (N,), stripe index along (N,)).
    """
    H, W = D.shape
    out_p, out_m, out_n = [], [], []
    for du, dv in ((1, 0), (0, 1)):
        # pairs p0 = (v, u), p1 = p0 + (dv, du) and the window p0 - dir .. p1 + dir
        v0, u0 = np.mgrid[dv : H - 2 * dv, du : W - 2 * du]
        v0, u0 = v0.ravel(), u0.ravel()
        d0, d1 = D[v0, u0], D[v0 + dv, u0 + du]
        good = ((d0 > 0) != (d1 > 0)) & ok[v0, u0] & ok[v0 + dv, u0 + du]
        good &= np.abs(d0 - d1) > min_step
        v0, u0, d0, d1 = v0[good], u0[good], d0[good], d1[good]
        t = d0 / (d0 - d1)
        # the edge index from the Gray-code stripes of the 4 pixels across the pair
        ks = np.stack(
            [
                k_across[np.clip(v0 + j * dv, 0, H - 1), np.clip(u0 + j * du, 0, W - 1)]
                for j in range(-3, 5)
            ]
        )
        have = ks >= 0
        mean = np.sum(np.where(have, ks + 0.5, 0), axis=0) / np.maximum(have.sum(axis=0), 1)
        m = np.round(mean)
        sure = (have.sum(axis=0) >= 6) & (np.abs(mean - m) < 0.4)
        n = np.where(k_along[v0, u0] >= 0, k_along[v0, u0], k_along[v0 + dv, u0 + du])
        sure &= n >= 0
        out_p.append(np.column_stack([u0 + t * du, v0 + t * dv])[sure])
        out_m.append(m[sure].astype(np.int64))
        out_n.append(n[sure].astype(np.int64))
    return np.concatenate(out_p), np.concatenate(out_m), np.concatenate(out_n)


def _segment_lines(points, keys):
    """Total-least-squares lines through the points of each key: (unique keys, centroid (K, 2),
    unit direction (K, 2), spread along (K,), RMS across (K,), count (K,))."""
    uk, inv = np.unique(keys, return_inverse=True)
    cnt = np.bincount(inv).astype(float)
    c = np.column_stack([np.bincount(inv, points[:, j]) for j in (0, 1)]) / cnt[:, None]
    d = points - c[inv]
    sxx = np.bincount(inv, d[:, 0] ** 2) / cnt
    syy = np.bincount(inv, d[:, 1] ** 2) / cnt
    sxy = np.bincount(inv, d[:, 0] * d[:, 1]) / cnt
    # principal direction of the 2 x 2 scatter and the smaller eigenvalue (across)
    ang = 0.5 * np.arctan2(2 * sxy, sxx - syy)
    e = np.column_stack([np.cos(ang), np.sin(ang)])
    tr, det = sxx + syy, sxx * syy - sxy**2
    disc = np.sqrt(np.maximum(tr**2 / 4 - det, 0))
    return uk, c, e, np.sqrt(tr / 2 + disc), np.sqrt(np.maximum(tr / 2 - disc, 0)), cnt


def _edge_coordinate(m, period):
    """Display coordinate of binary edge m: between pixels ceil(m P / 2) - 1 and ceil(m P / 2)."""
    return np.ceil(m * period / 2 - 1e-9) - 0.5


def display_crossings(
    spec: CaptureSpec,
    images: np.ndarray,
    decode_cfg: FringeDecodeConfig,
    camera: int | None = None,
) -> Crossings:
    """Crossings of the display's x and y binary-fringe edges seen by one camera.

    Each edge is where a binary fringe and its complement are equally bright (their difference
    D changes sign): sub-pixel points by linear interpolation between neighbouring pixels,
    identified by the Gray code either side; per crossing a line through each edge's points
    within one fringe period, and the lines' intersection.

    Args:
        spec: the display capture's spec (Gray code x/y, complementary binary fringes x/y).
        images: (F, H, W) float [0, 1], spec.frames order.
        decode_cfg: its min_contrast (white - black, or the binary fringes' swing).
        camera: named in errors.

    Returns:
        Crossings (camera pixels, display pixel coordinates).
    """
    from engine.active.fringe.decode import decode_gray

    where = f"camera {camera}: " if camera is not None else ""
    wi, _ = _frame(spec, "white")
    bi, _ = _frame(spec, "black")
    white = images[wi] if wi is not None else None
    black = images[bi] if bi is not None else None
    D, k, period = {}, {}, {}
    for axis, length in (("x", spec.width), ("y", spec.height)):
        i0, f0 = _frame(spec, "binary", axis)
        i1, f1 = _frame(spec, "binary", axis, inverse=True)
        gray = [f for f in spec.frames if f.kind == "gray" and f.axis == axis]
        if f0 is None or f1 is None or f0.period != f1.period or not gray:
            raise CalibrationError(
                f"{where}the display capture needs Gray code and a binary fringe with its "
                f"inverse of one period along {axis}"
            )
        c, bits = decode_gray(spec, images, axis, white, black)
        if bits == 0 or length / 2**bits > f0.period / 2 + 1e-9:
            raise CalibrationError(
                f"{where}Gray stripes along {axis} ({length / 2**bits:g} px) wider than half "
                f"the binary period ({f0.period:g} px): the edges cannot be identified"
            )
        D[axis] = images[i0] - images[i1]
        coarse = (c + 0.5) * length / 2**bits - 0.5
        k[axis] = np.where(c >= 0, np.floor((coarse + 0.5) / (f0.period / 2)), -1).astype(np.int64)
        period[axis] = float(f0.period)
    thr = decode_cfg.min_contrast
    if white is not None and black is not None:
        lit = (white - black) > thr
    else:
        lit = np.maximum(np.abs(D["x"]), np.abs(D["y"])) > thr
    # x edges: D_x changes sign; their position along the edge is the y stripe, and vice versa
    # a sign change must exceed the noise, not the swing (defocus flattens the swing)
    px, mx, nx = _edge_points(D["x"], k["x"], k["y"], lit & (k["x"] >= 0), 0.2 * thr)
    py, ny, my = _edge_points(D["y"], k["y"], k["x"], lit & (k["y"] >= 0), 0.2 * thr)
    # Per stripe cell (kx, ky): the x stripe's centre line is midway between its two edge lines
    # (edges kx and kx + 1, their points within y stripe ky), likewise the y stripe's; the cell
    # centre is where the two centre lines cross. Blurred D is even about every stripe centre
    # (the binary wave is), so a centre stays put under any symmetric defocus even when bright
    # and dark stripes differ by a pixel (P / 2 not an integer), while the edges' zeros do not.
    big = 1 << 20
    lx = dict(zip(*_line_table(px, mx * big + nx), strict=True))
    ly = dict(zip(*_line_table(py, ny * big + my), strict=True))
    cells, p, quality, precision = [], [], [], []
    for key, (c0, e0, a0, r0, n0) in lx.items():
        kx, ky = divmod(int(key), big)
        right = lx.get((kx + 1) * big + ky)
        top, bottom = ly.get(ky * big + kx), ly.get((ky + 1) * big + kx)
        if right is None or top is None or bottom is None:
            continue
        cx_, ex_ = _mid_line(c0, e0, right[0], right[1])
        cy_, ey_ = _mid_line(top[0], top[1], bottom[0], bottom[1])
        nx_, ny_ = np.array([-ex_[1], ex_[0]]), np.array([-ey_[1], ey_[0]])
        det = nx_[0] * ny_[1] - nx_[1] * ny_[0]
        if abs(det) < 0.3:
            continue
        q = np.linalg.solve(np.array([nx_, ny_]), np.array([nx_ @ cx_, ny_ @ cy_]))
        counts = (n0, right[4], top[4], bottom[4])
        scatter = (r0, right[3], top[3], bottom[3])
        spread = (a0, right[2], top[2], bottom[2])
        inside = abs((q - cx_) @ ex_) < 0.8 * min(a0, right[2])
        inside &= abs((q - cy_) @ ey_) < 0.8 * min(top[2], bottom[2])
        if min(counts) < 6 or not inside or min(spread) <= 0:
            continue
        cells.append((kx, ky))
        p.append(q)
        quality.append(max(scatter))
        precision.append(max(scatter) / math.sqrt(min(counts)))
    if not cells:
        return Crossings(np.zeros((0, 2)), np.zeros((0, 2)))
    p, quality, cells = np.array(p), np.array(quality), np.array(cells)
    precision = np.array(precision) + 0.003  # the floor: what line fits never beat
    # straight edges: scatter across the lines within 3x the camera's typical (defocus sets it)
    good = quality < max(0.35, 3 * float(np.median(quality)))
    kx, ky = cells[good, 0], cells[good, 1]
    disp = np.column_stack(
        [
            0.5 * (_edge_coordinate(kx, period["x"]) + _edge_coordinate(kx + 1, period["x"])),
            0.5 * (_edge_coordinate(ky, period["y"]) + _edge_coordinate(ky + 1, period["y"])),
        ]
    )
    inside = (disp[:, 0] > 0) & (disp[:, 0] < spec.width - 1)
    inside &= (disp[:, 1] > 0) & (disp[:, 1] < spec.height - 1)
    return Crossings(p[good][inside], disp[inside], precision[good][inside])


def _line_table(points, keys):
    """Per key its line: key -> (centroid, direction, spread along, RMS across, count)."""
    uk, c, e, along, across, cnt = _segment_lines(points, keys)
    return uk, list(zip(c, e, along, across, cnt, strict=True))


def _mid_line(c0, e0, c1, e1):
    """The line midway between two nearly parallel lines (centroid, unit direction each)."""
    if e0 @ e1 < 0:
        e1 = -e1
    e = e0 + e1
    return 0.5 * (c0 + c1), e / np.linalg.norm(e)


# ----------------------------------------------------------------------------- 2. start


def _affine(xy: np.ndarray, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """uv = M xy + m by least squares: (M (2, 2), m (2,), RMS residual in pixels)."""
    A = np.column_stack([xy, np.ones(len(xy))])
    sol, *_ = np.linalg.lstsq(A, uv, rcond=None)
    res = A @ sol - uv
    return sol[:2].T, sol[2], float(np.sqrt(np.mean(np.sum(res**2, axis=1))))


def _target_points(display: np.ndarray, pitch: float) -> np.ndarray:
    return np.column_stack([display * pitch, np.zeros(len(display))])


def start_poses(
    obs: Sequence[Sequence[Crossings | None]], pitch: float, seed: int = 0
) -> tuple[list[np.ndarray], dict]:
    """Target poses and telecentric cameras from the per-pose affine maps display -> image.

    A telecentric camera c maps a world point X to A_c X + b_c (A_c 2 x 3); the target in pose
    k puts display point (x, y) at R_k (x, y, 0) + t_k, so its affine map has M_ck = A_c
    R_k[:, :2] and m_ck = A_c t_k + b_c, pose0 = identity (A_c[:, :2] = M_c0 for a camera that
    sees pose0; a camera too defocused there joins through the other poses). The A_c and the
    rotations are solved jointly over all cameras by nonlinear least squares (multi-start); the
    mirror solution (A_c S, S R_k S, S = diag(1, 1, -1)) is resolved so that the display centre
    has z < 0 in every pose but pose0; then A_c t_k + b_c = m_ck, linear, gives t_k and b_c.

    Args:
        obs: obs[c][k] the crossings of camera c in pose k (None when too few).
        pitch: display pixel pitch (m).
        seed: of the multi-start.

    Returns:
        (poses T_world_target (4 x 4) per pose, parametric: per camera A (2 x 3), b (2,) and
        the affine maps' RMS residuals in pixels).
    """
    C, K = len(obs), len(obs[0])
    M = [[None] * K for _ in range(C)]
    mo = [[None] * K for _ in range(C)]
    rms = [[None] * K for _ in range(C)]
    for c in range(C):
        for k in range(K):
            if obs[c][k] is not None:
                M[c][k], mo[c][k], rms[c][k] = _affine(obs[c][k].display * pitch, obs[c][k].uv)
    cams = [c for c in range(C) if sum(m is not None for m in M[c]) >= 2]
    if not any(M[c][0] is not None for c in cams):
        raise CalibrationError("no camera sees the target in pose0 (the world frame)")
    seen = {c: [k for k in range(K) if M[c][k] is not None] for c in cams}
    scale = {c: np.linalg.norm(M[c][seen[c][0]]) for c in cams}

    def unpack(x):
        A = {c: x[6 * j : 6 * j + 6].reshape(2, 3) for j, c in enumerate(cams)}
        rv = x[6 * len(cams) :].reshape(K - 1, 3)
        return A, [np.eye(3)] + [Rotation.from_rotvec(r).as_matrix() for r in rv]

    def resid(x):
        A, R = unpack(x)
        return np.concatenate(
            [((M[c][k] - A[c] @ R[k][:, :2]) / scale[c]).ravel() for c in cams for k in seen[c]]
        )

    rng = np.random.default_rng(seed)
    best = None
    for _ in range(48):
        # a camera's first two columns start from its affine map in its first pose (pose0's
        # when it sees it: exact there), the third and the rotations at random
        x0 = [
            np.column_stack([M[c][seen[c][0]], rng.normal(0, scale[c] / math.sqrt(2), 2)]).ravel()
            for c in cams
        ]
        x0.append(rng.normal(0, 0.2, 3 * (K - 1)))
        r = least_squares(resid, np.concatenate(x0), method="lm")
        if best is None or r.cost < best.cost:
            best = r
        if np.sqrt(np.mean(best.fun**2)) < 0.02:  # 2 % of the affine maps: the basin found
            break
    A, R = unpack(best.x)

    def translations(A):
        # A_c t_k + b_c = m_ck over every camera and pose seen, t_0 = 0: linear in t and b
        nt = 3 * (K - 1)
        rows, rhs = [], []
        for j, c in enumerate(cams):
            for k in seen[c]:
                row = np.zeros((2, nt + 2 * len(cams)))
                if k > 0:
                    row[:, 3 * (k - 1) : 3 * k] = A[c]
                row[:, nt + 2 * j : nt + 2 * j + 2] = np.eye(2)
                rows.append(row)
                rhs.append(mo[c][k])
        sol = np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)[0]
        t = [np.zeros(3)] + list(sol[:nt].reshape(K - 1, 3))
        return t, {c: sol[nt + 2 * j : nt + 2 * j + 2] for j, c in enumerate(cams)}

    t, b = translations(A)
    ref = next(c for c in cams if M[c][0] is not None)
    centre = np.array([*np.median(obs[ref][0].display, axis=0) * pitch, 0.0])
    zc = np.array([(R[k] @ centre + t[k])[2] for k in range(1, K)])
    if np.sum(zc > 0) > np.sum(zc < 0):
        # the mirror image through the pose0 plane: A S, S R S, S t
        S = np.diag([1.0, 1.0, -1.0])
        A = {c: A[c] @ S for c in cams}
        R = [S @ r @ S for r in R]
        t = [S @ tk for tk in t]
        zc = -zc
    if np.any(zc >= 0):
        log.warning("display centre not nearer the rig in every pose: z %s mm", zc * 1e3)
    poses = []
    for k in range(K):
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R[k], t[k]
        poses.append(T)
    parametric = {
        "model": "telecentric affine: (u, v) = A X + b, X world metres",
        "cameras": {
            str(c): {
                "A": A[c].tolist(),
                "b": b[c].tolist(),
                "affine_rms_px": [rms[c][k] for k in range(K)],
            }
            for c in cams
        },
        "rotation_fit_rms": float(np.sqrt(np.mean(best.fun**2))),
    }
    return poses, parametric


# ----------------------------------------------------------------------------- 3. refinement


def _pose_params(poses):
    return np.concatenate(
        [np.r_[Rotation.from_matrix(T[:3, :3]).as_rotvec(), T[:3, 3] * 1e3] for T in poses[1:]]
    )


def _poses_from(x):
    poses = [np.eye(4)]
    for p in x.reshape(-1, 6):
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = Rotation.from_rotvec(p[:3]).as_matrix(), p[3:] * 1e-3
        poses.append(T)
    return poses


def _robust_sigma(dist: np.ndarray) -> float:
    """Per-axis sigma of point-to-ray distances (2 degrees of freedom: median = 1.1774 sigma)."""
    return float(np.median(dist) / math.sqrt(2 * math.log(2)))


def ray_distances(field: RayField, uv: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Perpendicular distances (N,) of points X (N, 3) to the rays of pixels uv (N, 2)."""
    o, d = field.rays(uv[:, 0], uv[:, 1])
    r = X - o
    return np.linalg.norm(r - np.sum(r * d, axis=1, keepdims=True) * d, axis=1)


class _Moments:
    """Weighted moments of one camera's crossings for fast ray-field fits while poses change.

    In pose k a crossing at display point (x, y) (metres) is at X = R_k (x, y, 0) + t_k, affine
    in (x, y); so the normal equations of the ray fit (the same objective as RayDesign.fit, its
    slope penalty scaled by a fixed depth spread) are sums of B^T diag(w m) B and B^T (w m) over
    the monomials m of (x, y) up to degree 2, computed once per pose.
    """

    MONO = ((0, 0), (1, 0), (0, 1), (2, 0), (1, 1), (0, 2))

    def __init__(self, design, P, pose, weights, K, smoothing, zs):
        self.sw = np.sqrt(weights)
        inliers = weights > 0
        wn = weights / weights.sum()
        self.nb = design.B.shape[1]
        self.G, self.h = {}, {}
        for k in range(K):
            s = (pose == k) & inliers
            if not s.any():
                continue
            B = design.B[s]
            x, y = P[s, 0], P[s, 1]
            for a, b in self.MONO:
                wm = wn[s] * x**a * y**b
                self.G[k, a, b] = (B.T @ B.multiply(wm[:, None])).toarray()
                self.h[k, a, b] = B.T @ wm
        self.penalty = smoothing * np.kron(np.diag([1.0, zs**2]), design.P)

    def solve(self, poses) -> np.ndarray:
        """The fitted coefficients (nb, 4) of (ox, oy, sx, sy) for these poses."""
        nb = self.nb
        N = self.penalty.copy()
        rhs = np.zeros((2 * nb, 2))
        for k in {k for k, _, _ in self.G}:
            R, t = poses[k][:3, :3], poses[k][:3, 3]
            G = {m: self.G[(k, *m)] for m in self.MONO}
            h = {m: self.h[(k, *m)] for m in self.MONO}
            al, be, ga = R[2, 0], R[2, 1], t[2]
            N[:nb, :nb] += G[0, 0]
            Gz = al * G[1, 0] + be * G[0, 1] + ga * G[0, 0]
            N[:nb, nb:] += Gz
            N[nb:, :nb] += Gz
            N[nb:, nb:] += (
                al * al * G[2, 0] + 2 * al * be * G[1, 1] + be * be * G[0, 2]
                + 2 * al * ga * G[1, 0] + 2 * be * ga * G[0, 1] + ga * ga * G[0, 0]
            )  # fmt: skip
            for a in (0, 1):
                p, q, r = R[a, 0], R[a, 1], t[a]
                rhs[:nb, a] += p * h[1, 0] + q * h[0, 1] + r * h[0, 0]
                rhs[nb:, a] += (
                    al * p * h[2, 0] + (al * q + be * p) * h[1, 1] + be * q * h[0, 2]
                    + (al * r + ga * p) * h[1, 0] + (be * r + ga * q) * h[0, 1] + ga * r * h[0, 0]
                )  # fmt: skip
        sol = np.linalg.solve(N, rhs)
        return np.concatenate([sol[:nb], sol[nb:]], axis=1)


def refine_poses(
    obs: Sequence[Sequence[Crossings | None]],
    sizes: Sequence[tuple[int, int]],
    pitch: float,
    poses: list[np.ndarray],
    cfg: FringeCalibConfig,
    progress: Progress | None = None,
) -> tuple[list[np.ndarray], list[RayField], list[dict]]:
    """Poses and camera ray fields by least squares on the crossings' distances to their rays.

    For any trial of poses the ray fields are the linear least-squares fit (variable
    projection), so only the poses (6 per pose but pose0) are iterated. Crossings farther than
    cfg.outlier_sigma robust sigmas off their ray drop; repeated until the inliers settle or
    cfg.iterations rounds.

    Args:
        obs: obs[c][k] crossings (None: none). sizes: (width, height) per camera.
        pitch: display pitch (m). poses: the start. cfg: knots, smoothing, outlier_sigma,
        iterations. progress: called with a line per round.

    Returns:
        (poses, camera ray fields, per camera a residual report: rms_um, p95_um, crossings,
        outliers).
    """
    C, K = len(obs), len(poses)
    data = []
    for c in range(C):
        parts = [(k, o) for k, o in enumerate(obs[c]) if o is not None]
        if not parts:
            raise CalibrationError(f"camera {c} has no crossings in any pose")
        uv = np.concatenate([o.uv for _, o in parts])
        P = np.concatenate([_target_points(o.display, pitch) for _, o in parts])
        pose = np.concatenate([np.full(len(o.uv), k) for k, o in parts])
        design = RayDesign(uv[:, 0], uv[:, 1], *sizes[c], cfg.knots)
        # inverse-variance weights: a defocused camera's noisier crossings count less
        sig = np.concatenate(
            [o.sigma if o.sigma is not None else np.full(len(o.uv), 0.05) for _, o in parts]
        )
        data.append((uv, P, pose, design, np.ones(len(uv), bool), 1.0 / sig**2 / 400.0))

    def world(c, ps):
        uv, P, pose = data[c][:3]
        X = np.empty_like(P)
        for k in range(K):
            s = pose == k
            X[s] = P[s] @ ps[k][:3, :3].T + ps[k][:3, 3]
        return X

    def fields_and_resid(x, moments):
        ps = _poses_from(x)
        res = []
        for c in range(C):
            design = data[c][3]
            X = world(c, ps)
            g = design.B @ moments[c].solve(ps)
            xy = g[:, :2] + g[:, 2:] * X[:, 2:]
            res.append(((X[:, :2] - xy) * moments[c].sw[:, None]).ravel() * 1e6)  # um
        return np.concatenate(res)

    def fields(x, inliers):
        ps = _poses_from(x)
        return [
            data[c][3].fit(world(c, ps), cfg.smoothing, inliers[c] * data[c][5]) for c in range(C)
        ]

    x = _pose_params(poses)
    inliers = [d[4] for d in data]
    for it in range(cfg.iterations):
        if K > 1:
            ps = _poses_from(x)
            zs = [float(np.std(world(c, ps)[:, 2])) for c in range(C)]
            moments = [
                _Moments(
                    data[c][3],
                    data[c][1],
                    data[c][2],
                    inliers[c] * data[c][5],
                    K,
                    cfg.smoothing,
                    zs[c],
                )  # fmt: skip
                for c in range(C)
            ]
            r = least_squares(
                lambda x, m=moments: fields_and_resid(x, m), x, method="trf", x_scale=1.0,
                diff_step=1e-7, xtol=1e-10, ftol=1e-10, max_nfev=60,
            )  # fmt: skip
            x = r.x
        fits = fields(x, inliers)
        ps = _poses_from(x)
        changed = 0
        new = []
        for c in range(C):
            uv = data[c][0]
            # distances in units of each crossing's own noise: a defocused pose's crossings
            # are noisier, not outliers
            dist = ray_distances(fits[c], uv, world(c, ps)) * np.sqrt(data[c][5])
            sigma = _robust_sigma(dist[inliers[c]])
            keep = dist < cfg.outlier_sigma * max(sigma, 1e-12)
            changed += int(np.count_nonzero(keep != inliers[c]))
            new.append(keep)
        inliers = new
        rms = [
            float(
                np.sqrt(np.mean(ray_distances(fits[c], data[c][0], world(c, ps))[inliers[c]] ** 2))
            )
            * 1e6
            for c in range(C)
        ]
        if progress:
            progress(
                f"pose refinement round {it + 1}: camera ray RMS "
                + ", ".join(f"{v:.3f}" for v in rms)
                + f" um, {changed} crossings changed inlier state"
            )
        if changed == 0:
            break
    ps = _poses_from(x)
    fits = fields(x, inliers)
    reports = []
    for c in range(C):
        dist = ray_distances(fits[c], data[c][0], world(c, ps))[inliers[c]] * 1e6
        reports.append(
            {
                "rms_um": float(np.sqrt(np.mean(dist**2))),
                "p95_um": float(np.percentile(dist, 95)),
                "crossings": int(len(inliers[c])),
                "outliers": int(np.count_nonzero(~inliers[c])),
            }
        )
    return ps, fits, reports


# ----------------------------------------------------------------------------- 4. projector


def plane_points(field: RayField, uv: np.ndarray, T_world_target: np.ndarray) -> np.ndarray:
    """Where the rays of pixels uv (N, 2) meet the target plane of a pose: (N, 3) metres."""
    o, d = field.rays(uv[:, 0], uv[:, 1])
    n, p0 = T_world_target[:3, 2], T_world_target[:3, 3]
    t = ((p0 - o) @ n) / (d @ n)
    return o + t[:, None] * d


def fit_projector(
    proj_xy: np.ndarray,
    points: np.ndarray,
    size: tuple[int, int],
    cfg: FringeCalibConfig,
) -> tuple[RayField, dict, dict]:
    """The projector's ray field through 3-D points with known projector coordinates.

    Args:
        proj_xy: (N, 2) projector pixel coordinates. points: (N, 3) metres. size: the
        projector's (width, height). cfg: knots, smoothing, outlier_sigma.

    Returns:
        (ray field, residual report (rms_um, p95_um, points, outliers), parametric: the
        telecentric affine projector (x, y) = A X + b and its RMS in projector pixels).
    """
    design = RayDesign(proj_xy[:, 0], proj_xy[:, 1], *size, cfg.knots)
    keep = np.ones(len(points), bool)
    for _ in range(3):
        field = design.fit(points, cfg.smoothing, keep.astype(float))
        dist = ray_distances(field, proj_xy, points)
        sigma = _robust_sigma(dist[keep])
        new = dist < cfg.outlier_sigma * max(sigma, 1e-12)
        if np.array_equal(new, keep):
            break
        keep = new
    field = design.fit(points, cfg.smoothing, keep.astype(float))
    dist = ray_distances(field, proj_xy, points)[keep] * 1e6
    Ah = np.column_stack([points[keep], np.ones(np.count_nonzero(keep))])
    sol, *_ = np.linalg.lstsq(Ah, proj_xy[keep], rcond=None)
    aff_rms = float(np.sqrt(np.mean(np.sum((Ah @ sol - proj_xy[keep]) ** 2, axis=1))))
    report = {
        "rms_um": float(np.sqrt(np.mean(dist**2))),
        "p95_um": float(np.percentile(dist, 95)),
        "points": int(len(keep)),
        "outliers": int(np.count_nonzero(~keep)),
    }
    parametric = {"A": sol[:3].T.tolist(), "b": sol[3].tolist(), "affine_rms_px": aff_rms}
    return field, report, parametric


# ----------------------------------------------------------------------------- all of it


@dataclass(frozen=True)
class PoseCapture:
    """One pose's captures: the display sequence and the projector sequence on the dark target,
    per camera (F, H, W) float [0, 1] images, and the projector capture's saturation masks."""

    display_spec: CaptureSpec
    display: Sequence[np.ndarray]
    projector_spec: CaptureSpec
    projector: Sequence[np.ndarray]
    projector_saturated: Sequence[np.ndarray | None] | None = None


def calibrate(
    target: dict,
    captures: Sequence[PoseCapture],
    cfg: FringeCalibConfig,
    decode_cfg: FringeDecodeConfig,
    progress: Progress | None = None,
    projector_step: int = 2,
) -> FringeRig:
    """Calibrate a fringe rig from a display target in 3 or more unknown poses.

    Args:
        target: {"kind": "display", "width", "height", "pitch"} (metres).
        captures: one PoseCapture per pose, pose0 first (the world frame).
        cfg, decode_cfg: the calibration's and the decoder's settings.
        progress: called with one line per stage.
        projector_step: camera pixels between the samples of the projector fit.

    Returns:
        The FringeRig: camera and projector ray fields, the parametric start, the residuals
        (um) and the recovered poses.

    Raises:
        CalibrationError: fewer than 3 poses, inconsistent sizes or camera counts, a pose no
        camera sees, a camera with too few crossings.
    """
    from engine.active.fringe.decode import decode

    say = progress or (lambda s: log.info(s))
    if len(captures) < 3:
        raise CalibrationError(f"{len(captures)} calibration poses: expected at least 3")
    pitch = float(target["pitch"])
    C = len(captures[0].display)
    sizes = [(im.shape[2], im.shape[1]) for im in captures[0].display]
    pspec0 = captures[0].projector_spec
    for k, cap in enumerate(captures):
        if cap.display_spec.width != target["width"] or cap.display_spec.height != target["height"]:
            raise CalibrationError(
                f"pose{k}/display: source {cap.display_spec.width}x{cap.display_spec.height}, "
                f"expected the target's {target['width']}x{target['height']}"
            )
        for name, ims in (("display", cap.display), ("projector", cap.projector)):
            if len(ims) != C:
                raise CalibrationError(f"pose{k}/{name}: {len(ims)} cameras, pose0 has {C}")
            for c, im in enumerate(ims):
                if (im.shape[2], im.shape[1]) != sizes[c]:
                    raise CalibrationError(
                        f"pose{k}/{name}/cam{c}: images {im.shape[2]}x{im.shape[1]}, pose0 "
                        f"has {sizes[c][0]}x{sizes[c][1]}"
                    )
        if (cap.projector_spec.width, cap.projector_spec.height) != (
            pspec0.width,
            pspec0.height,
        ):
            raise CalibrationError(
                f"pose{k}/projector: source {cap.projector_spec.width}x"
                f"{cap.projector_spec.height}, pose0 has {pspec0.width}x{pspec0.height}"
            )
    K = len(captures)
    # 1. crossings on the display, per camera and pose
    obs: list[list[Crossings | None]] = [[None] * K for _ in range(C)]
    for k, cap in enumerate(captures):
        counts = []
        for c in range(C):
            cr = display_crossings(cap.display_spec, cap.display[c], decode_cfg, camera=c)
            obs[c][k] = cr if len(cr.uv) >= MIN_CROSSINGS else None
            counts.append(len(cr.uv))
        say(f"pose{k}: crossings per camera " + ", ".join(map(str, counts)))
        if all(obs[c][k] is None for c in range(C)):
            raise CalibrationError(
                f"pose{k}/display: no camera sees {MIN_CROSSINGS} or more crossings of the "
                "display's fringe edges"
            )
    for c in range(C):
        seen = [k for k in range(K) if obs[c][k] is not None]
        if len(seen) < 2:
            raise CalibrationError(
                f"cam{c}: {MIN_CROSSINGS} or more display crossings in {len(seen)} poses: "
                "expected at least 2"
            )
    # 2. the parametric start
    poses, parametric = start_poses(obs, pitch)
    say(
        "start: telecentric cameras and target rotations, fit RMS "
        f"{parametric['rotation_fit_rms']:.2e}; pose centres z "
        + ", ".join(f"{T[2, 3] * 1e3:.3f}" for T in poses)
        + " mm"
    )
    # 3. refinement of poses and camera ray fields
    poses, cams, cam_reports = refine_poses(obs, sizes, pitch, poses, cfg, say)
    # 4. the projector from its sequences on the dark target
    uvs, xys = [], []
    for k, cap in enumerate(captures):
        for c in range(C):
            sat = None if cap.projector_saturated is None else cap.projector_saturated[c]
            dec = decode(cap.projector_spec, cap.projector[c], decode_cfg, sat)
            h, w = dec.valid.shape
            vv, uu = np.mgrid[0:h:projector_step, 0:w:projector_step]
            ok = dec.valid[vv, uu] & np.isfinite(dec.x[vv, uu]) & np.isfinite(dec.y[vv, uu])
            uv = np.column_stack([uu[ok], vv[ok]]).astype(float)
            uvs.append(plane_points(cams[c], uv, poses[k]))
            xys.append(np.column_stack([dec.x[vv, uu][ok], dec.y[vv, uu][ok]]))
        say(f"pose{k}: projector decoded")
    points, proj_xy = np.concatenate(uvs), np.concatenate(xys)
    if len(points) == 0:
        raise CalibrationError("no camera decoded the projector's sequence in any pose")
    projector, proj_report, proj_param = fit_projector(
        proj_xy, points, (pspec0.width, pspec0.height), cfg
    )
    parametric["projector"] = proj_param
    residuals = {f"cam{c}": cam_reports[c] for c in range(C)}
    residuals["projector"] = proj_report
    return FringeRig(tuple(cams), projector, parametric, residuals, poses)
