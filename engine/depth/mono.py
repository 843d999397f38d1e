"""Monocular dense depth of a keyframe from dense optical flow to neighbouring views.

For every neighbour view the keyframe's dense optical flow (OpenCV DIS or DeepFlow) is computed
both ways; a forward-backward check keeps the pixels whose flow is consistent. Each kept pixel is
triangulated on the keyframe's own ray: with the ray X = z r (r = K^-1 [u v 1], so z is the
z-depth) fixed, the depth z solves the two projection equations in the neighbour in least squares
(a per-pixel 1-D DLT, closed form). The depth's sensitivity, the pixels the neighbour projection
moves per unit of relative depth change, gives each view's relative depth std
flow_sigma / sensitivity; views with too little parallax (angle or sensitivity) are dropped.
Across views, each pixel keeps the depth the largest inverse-variance weight agrees with
(relative difference below consistency_rel), averages the agreeing views in log depth and gets
a confidence from the agreeing share of the weight and the fused std.

Images must be undistorted pinhole images with intrinsics K (`Undistorter` makes them); poses
are T_world_cam (4x4, metres or any consistent unit: the depth is in the poses' unit).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence

import cv2
import numba
import numpy as np

from engine.camera import pose_inverse
from engine.config import MonoDepthConfig
from engine.errors import FrameError, InputError
from engine.geometry.colour import to_grey
from engine.geometry.rays import pixel_rays
from engine.types import F32, F64, U8, CameraModel, DepthMap

log = logging.getLogger(__name__)

# ln z is computed only where the triangulation's denominator is above this (pixels^2)
_MIN_DENOMINATOR = 1e-12
# a view whose triangulated point is nearer than this share of the baseline is rejected
_MIN_DEPTH_BASELINES = 0.05
# a view whose centre is this close to the keyframe's (relative to its distance from the world
# origin) has no baseline at all
_MIN_BASELINE_REL = 1e-9


class Undistorter:
    """Remaps images of a distorted camera onto the pinhole camera with the same K.

    Args:
        cam: the camera model (OpenCV pinhole distortion or fisheye).
    """

    def __init__(self, cam: CameraModel):
        self.K = np.asarray(cam.K, dtype=np.float64)
        size = (cam.width, cam.height)
        if cam.model == "fisheye":
            m1, m2 = cv2.fisheye.initUndistortRectifyMap(
                self.K, cam.D[:4], np.eye(3), self.K, size, cv2.CV_32FC1
            )
        else:
            m1, m2 = cv2.initUndistortRectifyMap(
                self.K, cam.D, np.eye(3), self.K, size, cv2.CV_32FC1
            )
        self._maps = (m1, m2)

    def __call__(self, image: np.ndarray, nearest: bool = False) -> np.ndarray:
        """The undistorted image (bilinear; nearest for depth or masks, which keeps NaN)."""
        interp = cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR
        return cv2.remap(image, *self._maps, interp, borderMode=cv2.BORDER_CONSTANT)


def _flow_input(image: np.ndarray, cfg: MonoDepthConfig) -> U8:
    """Grey (optionally locally contrast-normalised) uint8 image at the flow scale."""
    g = to_grey(image)
    if cfg.flow_scale != 1.0:
        g = cv2.resize(g, None, fx=cfg.flow_scale, fy=cfg.flow_scale, interpolation=cv2.INTER_AREA)
    if not cfg.normalise:
        return g
    # Local mean/std normalisation removes the smooth shading of a light that moves with the scope.
    f = g.astype(np.float32)
    mean, var = _local_moments(f, cfg.normalise_sigma_px * cfg.flow_scale)
    n = (f - mean) / np.sqrt(np.maximum(var, 4.0))
    return np.clip(n * 40.0 + 128.0, 0, 255).astype(np.uint8)


def _local_moments(f: F32, sigma: float) -> tuple[F32, F32]:
    """Gaussian-windowed local mean and variance, blurred at a quarter of the size when the
    window is wide (the moments are smooth)."""
    q = 4 if sigma >= 8.0 else 1
    h, w = f.shape
    small = cv2.resize(f, (w // q, h // q), interpolation=cv2.INTER_AREA) if q > 1 else f
    m = cv2.GaussianBlur(small, (0, 0), sigma / q)
    m2 = cv2.GaussianBlur(small * small, (0, 0), sigma / q)
    if q > 1:
        m = cv2.resize(m, (w, h), interpolation=cv2.INTER_LINEAR)
        m2 = cv2.resize(m2, (w, h), interpolation=cv2.INTER_LINEAR)
    return m, m2 - m * m


def make_flow(cfg: MonoDepthConfig):
    """The dense optical flow object of the config (has calc(prev, next, None) -> HxWx2)."""
    if cfg.flow == "deepflow":
        return cv2.optflow.createOptFlow_DeepFlow()
    preset = {
        "dis_medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
        "dis_fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
    }[cfg.flow]
    dis = cv2.DISOpticalFlow_create(preset)
    return dis


def _dense_flow(flow, a: U8, b: U8, shape: tuple[int, int], scale: float) -> F32:
    """Flow a -> b at full resolution (HxWx2 pixels)."""
    f = flow.calc(a, b, None)
    if scale != 1.0:
        f = cv2.resize(f, (shape[1], shape[0]), interpolation=cv2.INTER_LINEAR) / scale
    return f


def _forward_backward(fwd: F32, bwd: F32, u: F32, v: F32) -> F32:
    """|fwd(x) + bwd(x + fwd(x))| per pixel (inf where x + fwd(x) leaves the image)."""
    mx, my = u + fwd[..., 0], v + fwd[..., 1]
    back = cv2.remap(
        bwd, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=np.nan
    )
    err = np.hypot(fwd[..., 0] + back[..., 0], fwd[..., 1] + back[..., 1])
    h, w = u.shape
    inside = (mx >= 0) & (mx <= w - 1) & (my >= 0) & (my <= h - 1)
    return np.where(inside & np.isfinite(err), err, np.inf).astype(np.float32)


@numba.njit(parallel=True, cache=True, fastmath=True)
def _triangulate_kernel(rays, uv, K, R, t, z, sens, par):  # pragma: no cover - compiled
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    # Neighbour centre in the reference frame: c = -R^T t.
    c0 = -(R[0, 0] * t[0] + R[1, 0] * t[1] + R[2, 0] * t[2])
    c1 = -(R[0, 1] * t[0] + R[1, 1] * t[1] + R[2, 1] * t[2])
    c2 = -(R[0, 2] * t[0] + R[1, 2] * t[1] + R[2, 2] * t[2])
    for i in numba.prange(rays.shape[0]):
        r0, r1, r2 = rays[i, 0], rays[i, 1], rays[i, 2]
        A0 = R[0, 0] * r0 + R[0, 1] * r1 + R[0, 2] * r2
        A1 = R[1, 0] * r0 + R[1, 1] * r1 + R[1, 2] * r2
        C = R[2, 0] * r0 + R[2, 1] * r1 + R[2, 2] * r2
        xn = (uv[i, 0] - cx) / fx
        yn = (uv[i, 1] - cy) / fy
        # z (A_x - xn C) = xn t_z - t_x, same in y; weighted by the focal (pixel residuals).
        ax = fx * (A0 - xn * C)
        ay = fy * (A1 - yn * C)
        bx = fx * (xn * t[2] - t[0])
        by = fy * (yn * t[2] - t[1])
        den = ax * ax + ay * ay
        zz = (ax * bx + ay * by) / den if den > _MIN_DENOMINATOR else np.nan
        w = C * zz + t[2]
        if not (np.isfinite(zz) and w > 0):
            z[i], sens[i], par[i] = np.nan, 0.0, 0.0
            continue
        z[i] = zz
        # d(pixel)/d(ln z) of the neighbour projection f (A z + t_xy) / (C z + t_z).
        gx = fx * zz * (A0 * t[2] - C * t[0]) / (w * w)
        gy = fy * zz * (A1 * t[2] - C * t[1]) / (w * w)
        sens[i] = np.sqrt(gx * gx + gy * gy)
        # Angle between the reference ray and the ray from the neighbour centre to the point.
        X0, X1, X2 = r0 * zz, r1 * zz, r2 * zz
        d0, d1, d2 = X0 - c0, X1 - c1, X2 - c2
        nx = np.sqrt(X0 * X0 + X1 * X1 + X2 * X2)
        nd = np.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        cosang = (X0 * d0 + X1 * d1 + X2 * d2) / (nx * nd)
        par[i] = np.arccos(min(1.0, max(-1.0, cosang)))


def triangulate_on_rays(rays: F64, uv_nbr: F64, K: F64, T_nbr_ref: F64) -> tuple[F64, F64, F64]:
    """Depth along the reference rays that best reprojects onto the neighbour pixels.

    Args:
        rays: ...x3 reference rays r = K^-1 [u v 1] (z component 1).
        uv_nbr: ...x2 matching pixels in the neighbour image.
        K: 3x3 pinhole intrinsics (both views).
        T_nbr_ref: 4x4 neighbour-from-reference transform.

    Returns:
        (z ...: reference z-depth (NaN where undetermined or behind the neighbour),
        sensitivity ...: neighbour pixels moved per unit of relative depth change (0 where z is
        NaN), parallax ...: triangulation angle in radians (0 where z is NaN)).
    """
    shape = np.shape(rays)[:-1]
    r = np.ascontiguousarray(rays, dtype=np.float64).reshape(-1, 3)
    uv = np.ascontiguousarray(uv_nbr, dtype=np.float64).reshape(-1, 2)
    T = np.asarray(T_nbr_ref, dtype=np.float64)
    R, t = np.ascontiguousarray(T[:3, :3]), np.ascontiguousarray(T[:3, 3])
    z, sens, par = (np.empty(len(r)) for _ in range(3))
    _triangulate_kernel(r, uv, np.asarray(K, dtype=np.float64), R, t, z, sens, par)
    return z.reshape(shape), sens.reshape(shape), par.reshape(shape)


def _check_inputs(
    ref_image: np.ndarray, ref_T: F64, neighbours: Sequence[tuple[np.ndarray, F64]], K: F64
) -> None:
    if len(neighbours) == 0:
        raise InputError("monocular depth needs at least one neighbour view")
    K = np.asarray(K)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise InputError(f"K must be a finite 3x3 pinhole matrix, got shape {K.shape}")
    for i, (img, T) in enumerate([(ref_image, ref_T), *neighbours]):
        if img.shape[:2] != ref_image.shape[:2]:
            raise FrameError(
                f"view {i} is {img.shape[1]}x{img.shape[0]}, the keyframe is "
                f"{ref_image.shape[1]}x{ref_image.shape[0]}"
            )
        T = np.asarray(T)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise InputError(f"pose of view {i} must be a finite 4x4 T_world_cam")


def depth_from_views(
    ref_image: np.ndarray,
    ref_T_world_cam: F64,
    neighbours: Sequence[tuple[np.ndarray, F64]],
    K: F64,
    cfg: MonoDepthConfig | None = None,
    mask: U8 | None = None,
) -> DepthMap:
    """Dense depth of a keyframe from dense flow to neighbour views with known poses.

    Args:
        ref_image: the keyframe's undistorted image, uint8 BGR or grey, HxW.
        ref_T_world_cam: 4x4 pose of the keyframe (world-from-camera).
        neighbours: (undistorted image, T_world_cam) of other views of the same camera, best
            first (the first cfg.max_neighbours are used).
        K: 3x3 pinhole intrinsics of every image.
        cfg: the stage config (defaults if None).
        mask: optional HxW uint8 valid region of the keyframe (0 = invalid: border, highlights).

    Returns:
        DepthMap with z-depth in the poses' unit (NaN unknown), confidence in [0, 1], K, and
        R_cam_depth = identity.
    """
    cfg = cfg or MonoDepthConfig()
    K = np.asarray(K, dtype=np.float64)
    ref_T = np.asarray(ref_T_world_cam, dtype=np.float64)
    _check_inputs(ref_image, ref_T, neighbours, K)
    views = list(neighbours)[: cfg.max_neighbours]
    h, w = ref_image.shape[:2]
    u, v = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    rays = pixel_rays(CameraModel(K=K, D=np.zeros(5), width=w, height=h))
    flow = make_flow(cfg)
    ref_in = _flow_input(ref_image, cfg)
    T_ref_world = pose_inverse(ref_T)
    logz = np.full((len(views), h, w), np.nan)
    weight = np.zeros((len(views), h, w))
    for j, (img, T_world_nbr) in enumerate(views):
        # 1. Warp the neighbour by its rotation (the homography of the plane at infinity) so the
        #    flow left to find is the parallax of the translation alone.
        T_nbr_ref = pose_inverse(T_ref_world @ np.asarray(T_world_nbr, dtype=np.float64))
        baseline = float(np.linalg.norm(T_nbr_ref[:3, 3]))
        if baseline <= _MIN_BASELINE_REL * max(np.linalg.norm(ref_T[:3, 3]), 1e-300):
            log.debug("view %d: no baseline, skipped", j)
            continue
        H = K @ T_nbr_ref[:3, :3].T @ np.linalg.inv(K)  # neighbour pixel -> derotated pixel
        derot = cv2.warpPerspective(to_grey(img), H, (w, h), flags=cv2.INTER_LINEAR)
        # 2. Dense flow both ways and the forward-backward check.
        nbr_in = _flow_input(derot, cfg)
        fwd = _dense_flow(flow, ref_in, nbr_in, (h, w), cfg.flow_scale)
        bwd = _dense_flow(flow, nbr_in, ref_in, (h, w), cfg.flow_scale)
        fb = _forward_backward(fwd, bwd, u, v)
        # 3. Triangulate on the keyframe rays: flow ends mapped back into the neighbour image.
        ends = np.stack([u + fwd[..., 0], v + fwd[..., 1]], axis=-1).reshape(-1, 1, 2)
        uv = cv2.perspectiveTransform(ends.astype(np.float64), np.linalg.inv(H)).reshape(h, w, 2)
        z, sens, parallax = triangulate_on_rays(rays, uv, K, T_nbr_ref)
        # 4. Keep the pixels with consistent flow, enough parallax and a small depth std.
        with np.errstate(invalid="ignore", divide="ignore"):
            rel_sigma = cfg.flow_sigma_px / sens
            ok = (
                (fb <= cfg.fb_max_px)
                & (z > _MIN_DEPTH_BASELINES * baseline)
                & (parallax >= np.deg2rad(cfg.min_parallax_deg))
                & (rel_sigma <= cfg.max_rel_sigma)
            )
        logz[j][ok] = np.log(z[ok])
        weight[j][ok] = 1.0 / rel_sigma[ok] ** 2
        log.debug("view %d: baseline %.4g, %.1f %% usable", j, baseline, 100.0 * ok.mean())
    depth, conf = _fuse_views(logz, weight, cfg)
    if mask is not None:
        if mask.shape[:2] != (h, w):
            raise FrameError(f"mask is {mask.shape[1]}x{mask.shape[0]}, the keyframe {w}x{h}")
        conf[mask == 0] = 0.0
    keep = conf >= cfg.min_confidence
    depth = np.where(keep, depth, np.nan).astype(np.float32)
    conf = np.where(keep, conf, 0.0).astype(np.float32)
    log.debug("mono depth: %.1f %% dense from %d views", 100.0 * keep.mean(), len(views))
    if cfg.fill_max_px > 0:
        region = None if mask is None else _lit_region(mask)
        depth, conf = fill_holes(depth, conf, region, cfg.fill_max_px, cfg.fill_confidence)
    return DepthMap(depth=depth, confidence=conf, K=K.copy(), R_cam_depth=np.eye(3))


def _lit_region(mask: U8, highlight_px: int = 31) -> np.ndarray:
    """The valid region of a mask with its small holes (specular highlights) closed."""
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (highlight_px, highlight_px))
    return cv2.morphologyEx((mask > 0).astype(np.uint8), cv2.MORPH_CLOSE, kernel) > 0


def _blur(a: F32, sigma: float) -> F32:
    """Gaussian blur, computed at a lower resolution when the kernel is wide (smooth result)."""
    q = max(1, int(sigma // 4))
    h, w = a.shape
    if q == 1:
        return cv2.GaussianBlur(a, (0, 0), sigma)
    small = cv2.resize(a, (max(1, w // q), max(1, h // q)), interpolation=cv2.INTER_AREA)
    small = cv2.GaussianBlur(small, (0, 0), sigma / q)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)


def fill_holes(
    depth: F32,
    conf: F32,
    region: np.ndarray | None,
    max_px: float,
    fill_confidence: float,
    min_support: float = 0.05,
) -> tuple[F32, F32]:
    """Fill depth holes near measured depth by confidence-weighted normalised convolution of log
    depth at doubling scales (each hole pixel takes the finest scale with enough support).

    Real endoscopic tissue has smooth, textureless, shaded walls where dense flow finds no
    consistent match; the surface there is smooth, so interpolating the surrounding depth gives a
    surface the fusion can mesh and the texturing can cover.

    Args:
        depth: HxW float32 depth, NaN unknown. conf: HxW float32 confidence (0 unknown).
        region: HxW bool pixels that may be filled (the lit region), or None for all.
        max_px: fill only pixels at most this far (pixels) from a measured one.
        fill_confidence: confidence given to filled pixels.
        min_support: share of the Gaussian window's weight a scale needs to fill a pixel.

    Returns:
        (depth, confidence) with the holes filled (the measured pixels unchanged).
    """
    known = np.isfinite(depth) & (conf > 0)
    if not known.any() or known.all():
        return depth, conf
    dist = cv2.distanceTransform((~known).astype(np.uint8), cv2.DIST_L2, 5)
    todo = ~known & (dist <= max_px)
    if region is not None:
        todo &= region
    w = np.where(known, conf, 0.0).astype(np.float32)
    wz = np.where(known, conf * np.log(np.where(known, depth, 1.0)), 0.0).astype(np.float32)
    out_z = np.full(depth.shape, np.nan, np.float32)
    sigma = 2.0
    # Coarser scales for the pixels the finer ones could not reach.
    while todo.any():
        last = sigma >= max_px / 2.0
        W, Z = _blur(w, sigma), _blur(wz, sigma)
        ok = todo & (W > (1e-6 if last else min_support))
        out_z[ok] = Z[ok] / W[ok]
        todo &= ~ok
        if last:
            break
        sigma *= 2.0
    filled = np.isfinite(out_z)
    depth = np.where(filled, np.exp(out_z), depth).astype(np.float32)
    conf = np.where(filled, np.float32(fill_confidence), conf).astype(np.float32)
    return depth, conf


@numba.njit(parallel=True, cache=True)
def _fuse_kernel(logz, weight, tol, need, rel, depth, conf):  # pragma: no cover - compiled
    n, h, w = logz.shape
    for y in numba.prange(h):
        for x in range(w):
            depth[y, x], conf[y, x] = np.nan, 0.0
            # 1. The view whose depth the largest weight agrees with.
            best, best_support, total = -1, 0.0, 0.0
            for j in range(n):
                if weight[j, y, x] <= 0:
                    continue
                total += weight[j, y, x]
                support = 0.0
                for i in range(n):
                    if weight[i, y, x] > 0 and abs(logz[i, y, x] - logz[j, y, x]) <= tol:
                        support += weight[i, y, x]
                if support > best_support:
                    best, best_support = j, support
            if best < 0:
                continue
            # 2. Inverse-variance mean (log depth) of the views agreeing with it.
            s_w, s_z, count = 0.0, 0.0, 0
            for i in range(n):
                if weight[i, y, x] > 0 and abs(logz[i, y, x] - logz[best, y, x]) <= tol:
                    s_w += weight[i, y, x]
                    s_z += weight[i, y, x] * logz[i, y, x]
                    count += 1
            if count < need:
                continue
            # 3. Confidence: the agreeing share of the weight times the fused precision.
            sigma = 1.0 / np.sqrt(s_w)
            depth[y, x] = np.exp(s_z / s_w)
            conf[y, x] = (s_w / total) / (1.0 + (sigma / rel) ** 2)


def _fuse_views(logz: F64, weight: F64, cfg: MonoDepthConfig) -> tuple[F64, F64]:
    """Per-pixel consensus over views: (depth HxW, NaN where too few agree; confidence HxW)."""
    n, h, w = logz.shape
    depth, conf = np.empty((h, w)), np.empty((h, w))
    tol = float(np.log1p(cfg.consistency_rel))
    need = min(cfg.min_consistent, n)
    _fuse_kernel(logz, weight, tol, need, float(cfg.consistency_rel), depth, conf)
    return depth, conf
