"""Multi-view fringe reconstruction on the projector's pixel grid.

For each projector grid pixel (xp, yp) and each camera: the sub-pixel camera position (u, v)
where the camera's decoded source coordinates equal (xp, yp) (homologous points by equal absolute
phase). Each camera pixel with a valid local Jacobian J = d(x, y)/d(u, v) proposes the four grid
points around its decoded (x, y), reached by one Newton step (u, v) + J^-1 ((xp, yp) - (x, y));
a grid point keeps the proposal with the shortest step. No proposal from a step that leaves the
pixel's neighbourhood (more than one pixel), a near-singular J, a kink in the decoded map (an
occlusion edge, a wrong unwrapping; J is smoothed over 5 x 5 valid pixels elsewhere), or a J far
from the camera's usual area ratio (mixed pixels across a blurred depth edge).

Each point is the weighted least-squares intersection (intersect.py) of the projector's ray at
(xp, yp) and the rays of the K-1 cameras with the highest modulation there:
- a camera ray weighs modulation^2: phase noise is ~ 1/modulation, and the position noise of
  the found (u, v) on the surface is about the same fraction of a projector pixel for every
  camera, so its inverse variance goes as modulation^2;
- the projector's coordinate (xp, yp) is exact (it is the grid point, not a measurement); its ray
  is only as wrong as its calibration. Its weight is cfg.projector_weight times the strongest
  camera ray's at that point, so the point lies (almost) on the projector ray and the cameras fix
  the depth along it.
Robustness: the camera ray farthest from its point, when farther than cfg.max_residual_um, is
dropped and the point re-solved, until none is; a point left with one camera after a drop
(cameras disagreed, no majority) is rejected, as is a projector + one camera point whose ray
gap exceeds the threshold or which disagrees with the point the other cameras agree on (three or
more rays) where they see it. Where all the cameras that see a point disagree with no majority,
the --max-rays result and every branch reject it too.

Noise: a camera's phase noise goes as 1 / modulation, and defocus lowers the modulation. A point
whose predicted noise, 1 / sqrt(sum over its cameras of (m / m_focus)^2) in units of an
in-focus camera's (m_focus: the camera's 95th-percentile modulation in the capture), exceeds
cfg.max_noise_ratio is not reported (merged and branches alike).

Branch i = the projector + camera i alone; the merged range image holds the K-ray points.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import cv2
import numpy as np

from engine.active.fringe.intersect import intersect_rays_kn
from engine.config import FringeScanConfig
from engine.errors import CalibrationError, InputError

# |det J| below this fraction of |J_x| |J_y| (the rows' lengths): the x and y phase gradients are
# (nearly) parallel in the camera, so the position is ill-defined.
_MIN_SINE = 0.05
# A pixel's forward and backward differences disagreeing by more than _KINK_SIGMAS robust sigmas
# of that disagreement over the map (at least _KINK_PX source pixels) is a kink or an edge in the
# decoded map (an occlusion, a wrong unwrapping): no Jacobian there.
_KINK_SIGMAS = 5.0
_KINK_PX = 0.5
# The Jacobian is smoothed over this many pixels square (its noise would add to the position's).
_JACOBIAN_BOX = 5
# |det J| (projector pixels per camera pixel) beyond this factor of its median over the camera:
# a blurred depth edge (mixed pixels) stretching or squeezing the map. A surface tilted by 20 deg
# changes it by about 1.5 at most for these cameras; on the simulator's two-step specimen this
# test cuts merged points > 50 um off from 0.27 % to 0.05 % (coverage 95.6 % -> 95.1 %).
_MAX_AREA_RATIO = 2.0


class _Rays(Protocol):
    width: int
    height: int

    def rays(self, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...


class _Rig(Protocol):
    cameras: Sequence[_Rays]
    projector: _Rays


class _Decoded(Protocol):
    x: np.ndarray
    y: np.ndarray
    modulation: np.ndarray
    valid: np.ndarray


@dataclass(frozen=True)
class ScanResult:
    """The merged points of a scan and its range images on the projector grid.

    points (M, 3) world metres; n_rays (M,) rays used (projector + cameras); modulation (M,) the
    highest camera modulation used; residual_um (M,) the largest ray-to-point distance (um);
    proj_xy (M, 2) the projector pixel of each point. range_image (Gh, Gw) float32 world z (m),
    NaN where none, on the grid xs = 0, step, ... < projector width (ys likewise; the full
    projector image at grid_step 1); branch_range: camera index -> its branch's range image;
    cameras (M, C) bool: which of the cameras in `camera_ids` each point used; cam_uv (M, C, 2)
    the sub-pixel camera position of each used camera ray (NaN where unused).
    """

    points: np.ndarray
    n_rays: np.ndarray
    modulation: np.ndarray
    residual_um: np.ndarray
    proj_xy: np.ndarray
    range_image: np.ndarray
    branch_range: dict[int, np.ndarray]
    camera_ids: tuple[int, ...]
    cameras: np.ndarray
    cam_uv: np.ndarray
    report: dict


def _median_sample(a: np.ndarray, every: int = 5) -> float:
    """The median of the finite values of every `every`-th element (a robust level, cheaply)."""
    sub = a.ravel()[::every]
    sub = sub[np.isfinite(sub)]
    return float(np.median(sub)) if sub.size else float("nan")


def _diff(a: np.ndarray, axis: int) -> np.ndarray:
    """Derivative of a (H, W) map along an axis (1: u, 0: v): central where both neighbours are
    finite, else one-sided, NaN where neither or where the two sides disagree (a kink or an
    edge, by _KINK_SIGMAS of the map's own noise); then averaged over the valid derivatives of
    a _JACOBIAN_BOX square (NaN where the pixel's own is)."""
    lo = (slice(None), slice(None, -1)) if axis == 1 else (slice(None, -1), slice(None))
    hi = (slice(None), slice(1, None)) if axis == 1 else (slice(1, None), slice(None))
    step = a[hi] - a[lo]
    fwd = np.full_like(a, np.nan)
    bwd = np.full_like(a, np.nan)
    fwd[lo] = step
    bwd[hi] = step
    gap = np.abs(fwd - bwd)  # finite where both sides are
    d = np.where(np.isnan(fwd), bwd, fwd)
    both = np.isfinite(gap)
    d[both] = 0.5 * (fwd[both] + bwd[both])
    # 1.4826 MAD of |fwd - bwd| (a folded normal: its median is 0.674 sigma).
    sigma = _median_sample(gap) / 0.674
    if np.isfinite(sigma):
        d[gap > max(_KINK_SIGMAS * sigma, _KINK_PX)] = np.nan
    ok = np.isfinite(d)
    box = (_JACOBIAN_BOX, _JACOBIAN_BOX)
    d[~ok] = 0.0
    s = cv2.boxFilter(d, -1, box, normalize=False, borderType=cv2.BORDER_CONSTANT)
    n = cv2.boxFilter(ok.astype(d.dtype), -1, box, normalize=False, borderType=cv2.BORDER_CONSTANT)
    s /= np.maximum(n, 1.0)
    s[~ok] = np.nan
    return s


def _bilinear(img: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """img at sub-pixel (u, v) (pixel centres at integers), NaN-aware: the nearest pixel's value
    where a corner is NaN."""
    h, w = img.shape
    u0 = np.clip(np.floor(u).astype(np.int64), 0, w - 2)
    v0 = np.clip(np.floor(v).astype(np.int64), 0, h - 2)
    fu, fv = u - u0, v - v0
    a, b = img[v0, u0], img[v0, u0 + 1]
    c, d = img[v0 + 1, u0], img[v0 + 1, u0 + 1]
    out = (a * (1 - fu) + b * fu) * (1 - fv) + (c * (1 - fu) + d * fu) * fv
    ui = np.clip(np.rint(u), 0, w - 1).astype(np.int64)
    near = img[np.clip(np.rint(v), 0, h - 1).astype(np.int64), ui]
    return np.where(np.isfinite(out), out, near)


def correspond(
    dec: _Decoded, step: int, grid_w: int, grid_h: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The sub-pixel camera position of each projector grid point in one camera.

    Args:
        dec: the camera's decoded capture (x, y, modulation, valid; H x W).
        step: projector pixels between grid points; grid_w, grid_h: the grid's size.

    Returns:
        u, v, modulation, each (grid_h * grid_w,) float64 (row-major over the grid), NaN where
        the camera has no position for that grid point.
    """
    ok = np.asarray(dec.valid, bool) & np.isfinite(dec.x) & np.isfinite(dec.y)
    # float32 (4e-5 source pixels at 640, far below the phase noise): half the memory traffic.
    X = np.where(ok, dec.x, np.nan).astype(np.float32)
    Y = np.where(ok, dec.y, np.nan).astype(np.float32)
    xu, xv, yu, yv = _diff(X, 1), _diff(X, 0), _diff(Y, 1), _diff(Y, 0)
    det = xu * yv - xv * yu
    rows = np.hypot(xu, xv) * np.hypot(yu, yv)
    good = ok & np.isfinite(det) & (np.abs(det) > _MIN_SINE * rows)
    # A blurred depth edge (mixed pixels) stretches or squeezes the map far from its usual area
    # ratio; a tilted surface only a little.
    ratio = np.abs(det) / _median_sample(np.where(good, np.abs(det), np.nan))
    good &= (ratio < _MAX_AREA_RATIO) & (ratio > 1 / _MAX_AREA_RATIO)
    vv, uu = np.nonzero(good)
    x, y = X[good] / step, Y[good] / step
    inv = 1.0 / det[good]
    # J^-1 = [[yv, -xv], [-yu, xu]] / det, in grid units (a step of one grid point = step pixels).
    j00, j01 = yv[good] * inv * step, -xv[good] * inv * step
    j10, j11 = -yu[good] * inv * step, xu[good] * inv * step
    gx0, gy0 = np.floor(x), np.floor(y)
    # The Newton step to the grid point below-left, then to its three neighbours (linear).
    du0 = j00 * (gx0 - x) + j01 * (gy0 - y)
    dv0 = j10 * (gx0 - x) + j11 * (gy0 - y)
    base = gy0.astype(np.int64) * grid_w + gx0.astype(np.int64)
    in_x = [(gx0 >= -ox) & (gx0 < grid_w - ox) for ox in (0, 1)]
    in_y = [(gy0 >= -oy) & (gy0 < grid_h - oy) for oy in (0, 1)]
    n = grid_w * grid_h
    cu = np.full(n, np.nan)
    cv = np.full(n, np.nan)
    props = []
    for ox, oy in ((0, 0), (1, 0), (0, 1), (1, 1)):
        du = du0 + (ox * j00 + oy * j01) if ox or oy else du0
        dv = dv0 + (ox * j10 + oy * j11) if ox or oy else dv0
        k = np.flatnonzero((np.abs(du) <= 1) & (np.abs(dv) <= 1) & in_x[ox] & in_y[oy])
        du, dv = du.take(k), dv.take(k)
        idx = base.take(k) + (oy * grid_w + ox)
        props.append((idx, du * du + dv * dv, uu.take(k) + du, vv.take(k) + dv))
    idx, dist, pu, pv = (np.concatenate([p[k] for p in props]) for k in range(4))
    # Per grid point the proposal with the shortest step.
    best = np.full(n, np.inf, dist.dtype)  # one dtype: ufunc.at's fast path
    np.minimum.at(best, idx, dist)
    win = dist == best[idx]
    cu[idx[win]] = pu[win]
    cv[idx[win]] = pv[win]
    h, w = X.shape
    inside = (cu >= 0) & (cu <= w - 1) & (cv >= 0) & (cv <= h - 1)
    cu[~inside] = np.nan
    cv[~inside] = np.nan
    m = np.full(n, np.nan)
    m[inside] = _bilinear(np.where(ok, dec.modulation, np.nan), cu[inside], cv[inside])
    return cu, cv, m


def _robust(
    O: np.ndarray, D: np.ndarray, W: np.ndarray, thr: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Intersect with outlier rays dropped, rays laid out ray-major: O, D (R, 3, N), W (R, N).

    Ray 0 is the projector's; rays 1.. the cameras' (unit directions, finite values, absent
    rays of weight 0). The camera ray farthest from its point,
    when farther than thr, drops and the point is re-solved, until none is. ok is False where
    the point is undefined, where one camera is left after a drop, or where a lone camera's ray
    is farther than thr.

    Returns:
        points (3, N), distances (R, N), the weights left (R, N), ok (N,).
    """
    W = W.copy()
    n = W.shape[1]
    dropped = np.zeros(n, bool)
    todo = np.arange(n)
    P = np.full((3, n), np.nan)
    dist = np.full(W.shape, np.nan)
    while len(todo):
        if len(todo) == n:
            p, d = intersect_rays_kn(O, D, W, clean=False)
        else:
            p, d = intersect_rays_kn(O[:, :, todo], D[:, :, todo], W[:, todo], clean=False)
        P[:, todo], dist[:, todo] = p, d
        cam = np.where(np.isnan(d[1:]), -np.inf, d[1:])
        worst = np.argmax(cam, axis=0)
        n_cam = (W[1:, todo] > 0).sum(axis=0)
        drop = (np.take_along_axis(cam, worst[None], axis=0)[0] > thr) & (n_cam >= 2)
        W[1 + worst[drop], todo[drop]] = 0.0
        dropped[todo[drop]] = True
        todo = todo[drop]
    n_cam = (W[1:] > 0).sum(axis=0)
    ok = np.isfinite(P).all(axis=0) & (n_cam >= 1)
    ok &= ~(dropped & (n_cam < 2))
    ok &= ~((n_cam == 1) & ~(np.where(W > 0, dist, 0.0).max(axis=0) <= thr))
    return P, dist, W, ok


def reconstruct(
    rig: _Rig,
    decoded: Sequence[_Decoded],
    cfg: FringeScanConfig,
    cameras: Sequence[int] | None = None,
) -> ScanResult:
    """Points and range images of one multi-camera fringe scan.

    Args:
        rig: the FringeRig (its camera and projector RayFields).
        decoded: one Decoded per rig camera, in capture order.
        cfg: the scan stage's config (max_rays, grid_step, max_residual_um, min_rays,
            projector_weight).
        cameras: the cameras to use (indices into decoded); None: all. One camera: its branch.

    Returns:
        The ScanResult (merged points, range image, per-branch range images, report).

    Raises:
        CalibrationError: the rig's camera count differs from the decoded cameras'.
        InputError: a camera index out of range.
    """
    t0 = time.perf_counter()
    if len(rig.cameras) != len(decoded):
        raise CalibrationError(
            f"the rig has {len(rig.cameras)} cameras, the capture {len(decoded)}"
        )
    ids = tuple(range(len(decoded))) if cameras is None else tuple(int(c) for c in cameras)
    if not ids or len(set(ids)) != len(ids) or min(ids) < 0 or max(ids) >= len(decoded):
        raise InputError(
            f"cameras {list(ids)}: expected distinct indices from 0 to {len(decoded) - 1}"
        )
    step = cfg.grid_step
    pw, ph = rig.projector.width, rig.projector.height
    xs, ys = np.arange(0, pw, step), np.arange(0, ph, step)
    gw, gh = len(xs), len(ys)
    thr = cfg.max_residual_um * 1e-6
    timings: dict[str, float] = {}

    # 1. Homologous points: per camera, its position of every projector grid point.
    t = time.perf_counter()
    corr = [correspond(decoded[i], step, gw, gh) for i in ids]
    C = len(ids)
    mod = np.stack([c[2] for c in corr], axis=1)  # (G, C), NaN where the camera has none
    seen = np.isfinite(mod).any(axis=1)
    g = np.nonzero(seen)[0]
    timings["correspond_s"] = time.perf_counter() - t

    # 2. Rays (ray-major, (C + 1, 3, n)): the projector's at each seen grid point, each
    # camera's at its positions.
    t = time.perf_counter()
    O = np.zeros((C + 1, 3, len(g)))
    D = np.zeros((C + 1, 3, len(g)))
    gx, gy = (g % gw) * step, (g // gw) * step
    o, d = rig.projector.rays(gx.astype(float), gy.astype(float))
    O[0], D[0] = o.T, d.T
    m = np.nan_to_num(mod[g], nan=0.0).T  # (C, n)
    for k, i in enumerate(ids):
        have = m[k] > 0
        o, d = rig.cameras[i].rays(corr[k][0][g[have]], corr[k][1][g[have]])
        O[k + 1][:, have], D[k + 1][:, have] = o.T, d.T
    timings["rays_s"] = time.perf_counter() - t

    # 3. Intersections: the reference (all cameras), the merged (K-1 best), the branches.
    t = time.perf_counter()
    wcam = m**2

    def weights(cam_w: np.ndarray) -> np.ndarray:
        return np.vstack([cfg.projector_weight * cam_w.max(axis=0), cam_w])

    ref_P, ref_d, ref_W, ref_ok = _robust(O, D, weights(wcam), thr)
    # The point three or more agreeing rays fix: the check on points with one camera. Where
    # two or more cameras see a point and the reference still failed, they disagreed with no
    # majority: no subset of them is trusted there either.
    trusted = ref_ok & ((ref_W[1:] > 0).sum(axis=0) >= 2)
    ambiguous = ~ref_ok & ((wcam > 0).sum(axis=0) >= 2)

    def checked(P, W, ok, rows=slice(None)):
        """ok without the points the cameras disagree on: lone-camera points off the trusted
        reference, any point where the reference is ambiguous."""
        lone = ok & ((W[1:] > 0).sum(axis=0) == 1) & trusted[rows]
        lone &= np.linalg.norm(P - ref_P[:, rows], axis=0) > thr
        bad = lone | (ok & ambiguous[rows])
        return ok & ~bad, int(bad.sum())

    K = C + 1 if cfg.max_rays is None else cfg.max_rays
    if K - 1 >= C:
        P, dist, W, ok = ref_P, ref_d, ref_W, ref_ok
    else:
        rank = np.argsort(-wcam, axis=0, kind="stable")
        keep = np.zeros_like(wcam, bool)
        np.put_along_axis(keep, rank[: K - 1], True, axis=0)
        P, dist, W, ok = _robust(O, D, weights(np.where(keep, wcam, 0.0)), thr)
    ok, disagree = checked(P, W, ok)
    n_rays = (W > 0).sum(axis=0)
    ok &= n_rays >= cfg.min_rays
    # Predicted noise against an in-focus camera's: defocus lowers a camera's modulation, and
    # its phase noise rises as 1 / modulation; a point only defocused cameras see is dropped.
    m_focus = np.array([np.nanpercentile(decoded[i].modulation[decoded[i].valid], 95)
                        if decoded[i].valid.any() else np.inf for i in ids])  # fmt: skip
    info = (np.where(W[1:] > 0, m, 0.0) / m_focus[:, None]) ** 2
    noise_ratio = 1.0 / np.sqrt(np.maximum(info.sum(axis=0), 1e-12))
    noisy = ok & (cfg.max_noise_ratio > 0) & (noise_ratio > cfg.max_noise_ratio)
    ok &= ~noisy
    branch_range: dict[int, np.ndarray] = {}
    branch_cov: dict[str, float] = {}
    for k, i in enumerate(ids):
        # Branch i: the projector and camera i, where camera i sees the point.
        rows = np.nonzero(wcam[k] > 0)[0]
        bO = np.stack([O[0][:, rows], O[k + 1][:, rows]])
        bD = np.stack([D[0][:, rows], D[k + 1][:, rows]])
        bP, _, bW, bok = _robust(bO, bD, weights(wcam[[k]][:, rows]), thr)
        bok, _ = checked(bP, bW, bok, rows)
        if cfg.max_noise_ratio > 0:
            bok &= m_focus[k] / m[k, rows] <= cfg.max_noise_ratio
        img = np.full(gh * gw, np.nan, np.float32)
        img[g[rows[bok]]] = bP[2, bok]
        branch_range[i] = img.reshape(gh, gw)
        branch_cov[f"cam{i}"] = float(bok.sum()) / (gh * gw)
    timings["intersect_s"] = time.perf_counter() - t

    # 4. The merged points and range image.
    sel = g[ok]
    rng = np.full(gh * gw, np.nan, np.float32)
    rng[sel] = P[2, ok]
    used = (W[1:, ok] > 0).T  # (M, C)
    resid = np.where(W[:, ok] > 0, dist[:, ok], 0.0).max(axis=0) * 1e6
    modu = np.where(used, m[:, ok].T, 0.0).max(axis=1)
    nr = n_rays[ok]
    uv = np.stack([np.stack([c[0][sel], c[1][sel]], axis=1) for c in corr], axis=1)
    uv[~used] = np.nan
    timings["total_s"] = time.perf_counter() - t0
    counts = np.bincount(nr, minlength=C + 2)
    report = {
        "grid": {"step": step, "width": gw, "height": gh},
        "cameras": [f"cam{i}" for i in ids],
        "max_rays": K,
        "projector_weight": cfg.projector_weight,
        "max_residual_um": cfg.max_residual_um,
        "points": int(ok.sum()),
        "coverage": {
            "merged": float(ok.sum()) / (gh * gw),
            "branches": branch_cov,
            "observed": {
                f"cam{i}": float(np.isfinite(mod[:, k]).sum()) / (gh * gw)
                for k, i in enumerate(ids)
            },
        },
        "rays_per_point": {str(n): int(counts[n]) for n in range(2, C + 2)},
        "rejected": {
            "seen": int(len(g)),
            "outlier_or_too_few_rays": int(len(g) - ok.sum() - disagree),
            "disagree_with_other_cameras": disagree,
            "noise_over_max_ratio": int(noisy.sum()),
        },
        "residual_um": _stats(resid),
        "timings_s": {k[:-2]: round(v, 4) for k, v in timings.items()},
    }
    return ScanResult(
        points=P[:, ok].T.copy(),
        n_rays=nr,
        modulation=modu,
        residual_um=resid,
        proj_xy=np.column_stack([(sel % gw) * step, (sel // gw) * step]).astype(np.int64),
        range_image=rng.reshape(gh, gw),
        branch_range=branch_range,
        camera_ids=ids,
        cameras=used,
        cam_uv=uv,
        report=report,
    )


def _stats(a: np.ndarray) -> dict:
    """Median, p95, max of an array (None when empty)."""
    if a.size == 0:
        return {"median": None, "p95": None, "max": None}
    return {
        "median": float(np.median(a)),
        "p95": float(np.percentile(a, 95)),
        "max": float(a.max()),
    }
