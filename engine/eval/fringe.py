"""Fringe scans against a known surface: coverage, step heights, depth range, gross outliers and
the Cramer-Rao-style bound of a point's depth from the fringe phase noise through the rig's rays.

Range images are world z (metres) on the projector's pixel grid, NaN where none; heights above a
base (towards the rig) are negative z. A surface is given as a height field `height(x, y) -> z`
(world metres, NaN off the specimen) and, per projector pixel, its true z.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import numpy.typing as npt
from scipy import ndimage

from engine.geometry.fitting import fit_plane

HeightField = Callable[[np.ndarray, np.ndarray], np.ndarray]
RaysFn = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]


def coverage(range_image: npt.ArrayLike, region: npt.ArrayLike) -> float:
    """Percent of the region's pixels with a finite value (NaN for an empty region)."""
    r = np.asarray(region, bool)
    n = int(r.sum())
    if n == 0:
        return float("nan")
    return 100.0 * float(np.isfinite(np.asarray(range_image, float)[r]).sum()) / n


def level_labels(z_true: npt.ArrayLike, levels: Sequence[float], tol: float, erode: int = 0):
    """Label each pixel with the index of the level its true z lies within tol of (-1: none),
    each level's region eroded by `erode` pixels (edges left out)."""
    z = np.asarray(z_true, float)
    lab = np.full(z.shape, -1, np.int32)
    for i, lv in enumerate(levels):
        m = np.abs(z - lv) <= tol
        if erode:
            m = ndimage.binary_erosion(m, iterations=erode, border_value=1)
        lab[m] = i
    return lab


def step_heights(points: npt.ArrayLike, labels: npt.ArrayLike, min_points: int = 50) -> list:
    """Heights of levels 1.. above level 0: a plane fitted to level 0's points, each level's
    height the mean distance of its points from that plane (metres; NaN when a level has fewer
    than min_points).

    Args:
        points: (N, 3) world points. labels: (N,) level index per point (-1: none).
    """
    P = np.asarray(points, float)
    lab = np.asarray(labels)
    ok = np.isfinite(P).all(axis=1)
    base = P[ok & (lab == 0)]
    if len(base) < min_points:
        return [float("nan")] * int(lab.max(initial=0))
    plane = fit_plane(base)
    out = []
    for i in range(1, int(lab.max(initial=0)) + 1):
        q = P[ok & (lab == i)]
        out.append(float(np.mean(np.abs(plane.distance(q)))) if len(q) >= min_points else np.nan)
    return out


def depth_range(
    z_true: npt.ArrayLike,
    z_est: npt.ArrayLike,
    bin_m: float,
    factor: float = 2.0,
    min_cover: float = 0.5,
    min_count: int = 30,
    noise: float | None = None,
) -> dict:
    """The depth range over which a range image measures within `factor` x its in-focus noise.

    The pixels are binned by their true z (bins of bin_m); a bin's error is the RMS of
    z_est - z_true over its measured pixels. The in-focus noise (unless given) is the smallest
    bin error among the bins with at least min_count pixels measured and min_cover of them
    measured; a bin is in range when it has that coverage and its error is at most factor x the
    noise. The range is the longest run of consecutive bins in range.

    Returns:
        {"range_m", "noise_m", "from_m", "to_m", "bins": [[z centre, RMS error, coverage]...]}.
    """
    zt = np.asarray(z_true, float).ravel()
    ze = np.asarray(z_est, float).ravel()
    have = np.isfinite(zt)
    zt, ze = zt[have], ze[have]
    if not len(zt):
        return {"range_m": 0.0, "noise_m": float("nan"), "from_m": None, "to_m": None, "bins": []}
    lo = np.floor(zt.min() / bin_m) * bin_m
    idx = ((zt - lo) / bin_m).astype(int)
    nb = int(idx.max()) + 1
    meas = np.isfinite(ze)
    total = np.bincount(idx, minlength=nb)
    count = np.bincount(idx[meas], minlength=nb)
    sq = np.bincount(idx[meas], weights=(ze[meas] - zt[meas]) ** 2, minlength=nb)
    with np.errstate(invalid="ignore", divide="ignore"):
        rms = np.sqrt(sq / count)
        cover = count / total
    usable = (count >= min_count) & (cover >= min_cover)
    if noise is None:
        noise = float(rms[usable].min()) if usable.any() else float("nan")
    good = usable & (rms <= factor * noise)
    best, start, run_from = 0, None, None
    for i in range(nb + 1):
        if i < nb and good[i]:
            start = i if start is None else start
            continue
        if start is not None and i - start > best:
            best, run_from = i - start, start
        start = None
    centres = lo + (np.arange(nb) + 0.5) * bin_m
    return {
        "range_m": best * bin_m,
        "noise_m": noise,
        "from_m": None if run_from is None else float(lo + run_from * bin_m),
        "to_m": None if run_from is None else float(lo + (run_from + best) * bin_m),
        "bins": [
            [float(c), float(e), float(v)]
            for c, e, v, t in zip(centres, rms, cover, total, strict=True)
            if t
        ],
    }


def off_surface(
    points: npt.ArrayLike, height: HeightField, radius: float, samples: int = 9
) -> np.ndarray:
    """True where a point lies farther than radius from the height field's surface, its walls
    included; a point over no specimen at all counts as off.

    A point within radius vertically is on; else the field is sampled on a samples x samples
    grid over the disc of that radius about it: it is on when a sample lies within radius of it,
    or when the samples' heights straddle its z (a wall passes within the disc).
    """
    P = np.asarray(points, float).reshape(-1, 3)
    with np.errstate(invalid="ignore"):
        off = ~(np.abs(P[:, 2] - height(P[:, 0], P[:, 1])) <= radius)
    idx = np.flatnonzero(off & np.isfinite(P).all(axis=1))
    if not len(idx):
        return off
    g = np.linspace(-radius, radius, samples)
    dx, dy = (a.ravel() for a in np.meshgrid(g, g))
    disc = dx**2 + dy**2 <= radius**2
    dx, dy = dx[disc], dy[disc]
    for chunk in np.array_split(idx, max(1, len(idx) // 20000 + 1)):
        p = P[chunk]
        h = height(p[:, :1] + dx, p[:, 1:2] + dy)
        with np.errstate(invalid="ignore"):
            near = np.nanmin(dx**2 + dy**2 + (p[:, 2:] - h) ** 2, axis=1, initial=np.inf)
            near = near <= radius**2
            straddle = (np.nanmin(h, axis=1, initial=np.inf) <= p[:, 2]) & (
                np.nanmax(h, axis=1, initial=-np.inf) >= p[:, 2]
            )
        off[chunk] = ~(near | straddle)
    return off


def lateral_at(rays: RaysFn, u: np.ndarray, v: np.ndarray, z: np.ndarray) -> np.ndarray:
    """(N, 2) world x, y where the rays of pixels (u, v) reach depth z."""
    o, d = rays(np.asarray(u, float).ravel(), np.asarray(v, float).ravel())
    t = (np.asarray(z, float).ravel() - o[:, 2]) / d[:, 2]
    return o[:, :2] + t[:, None] * d[:, :2]


def pixel_of(
    rays: RaysFn, points: npt.ArrayLike, width: int, height: int, iterations: int = 8
) -> np.ndarray:
    """The (sub-pixel) pixel whose ray passes through each world point, by Newton's method on
    the ray field from an affine start (NaN where it does not converge inside the image).

    Args:
        rays: (u, v) -> (origins (N, 3), unit dirs (N, 3)) of a device's pixels.
        points: (N, 3) world points. width, height: the device's pixel grid.

    Returns:
        (N, 2) pixel coordinates (u, v).
    """
    X = np.asarray(points, float).reshape(-1, 3)
    # Affine start: a least-squares map (x, y, z) -> (u, v) over a coarse grid of rays at the
    # points' depths.
    gu, gv = np.meshgrid(np.linspace(0, width - 1, 9), np.linspace(0, height - 1, 9))
    zs = np.nanpercentile(X[:, 2], [5, 95]) if np.isfinite(X[:, 2]).any() else np.zeros(2)
    rows, uv = [], []
    for z in zs:
        lat = lateral_at(rays, gu.ravel(), gv.ravel(), np.full(gu.size, z))
        rows.append(np.column_stack([lat, np.full(gu.size, z), np.ones(gu.size)]))
        uv.append(np.column_stack([gu.ravel(), gv.ravel()]))
    M = np.linalg.lstsq(np.concatenate(rows), np.concatenate(uv), rcond=None)[0]
    p = np.column_stack([X, np.ones(len(X))]) @ M
    h = 0.5
    for _ in range(iterations):
        f = lateral_at(rays, p[:, 0], p[:, 1], X[:, 2]) - X[:, :2]
        fu = (lateral_at(rays, p[:, 0] + h, p[:, 1], X[:, 2]) - X[:, :2] - f) / h
        fv = (lateral_at(rays, p[:, 0], p[:, 1] + h, X[:, 2]) - X[:, :2] - f) / h
        J = np.stack([fu, fv], axis=2)
        with np.errstate(invalid="ignore", divide="ignore"):
            p = p - np.linalg.solve(J, f[..., None])[..., 0]
    with np.errstate(invalid="ignore"):
        res = np.linalg.norm(lateral_at(rays, p[:, 0], p[:, 1], X[:, 2]) - X[:, :2], axis=1)
        ok = (
            (res < 1e-9)
            & (p[:, 0] >= -0.5)
            & (p[:, 0] <= width - 0.5)
            & (p[:, 1] >= -0.5)
            & (p[:, 1] <= height - 0.5)
        )
    p[~ok] = np.nan
    return p


def source_noise(sigma_i: float, steps: int, modulation: npt.ArrayLike, period: float):
    """Noise of the source coordinate a camera pixel decodes (source pixels): the phase noise of
    N-step phase shifting, sigma_phi = sigma_I sqrt(2 / N) / B, times period / (2 pi).

    Args:
        sigma_i: image noise (fraction of full scale). steps: N. modulation: B (fraction of full
            scale). period: the finest fringe period (source pixels).
    """
    with np.errstate(divide="ignore"):
        return sigma_i * np.sqrt(2.0 / steps) / np.asarray(modulation, float) * period / (2 * np.pi)


def depth_bound(
    projector: RaysFn,
    cameras: Sequence[RaysFn],
    points: npt.ArrayLike,
    proj_xy: npt.ArrayLike,
    cam_pixels: npt.ArrayLike,
    source_sigma: dict[str, np.ndarray],
    k_rays: int,
) -> np.ndarray:
    """Cramer-Rao-style bound (1 sigma, metres) of each point's depth along the projector's ray.

    The projector pixel is known exactly; a camera pixel that sees the point decodes the source
    coordinate s with noise sigma_s (per axis). A depth change dz moves the point the camera pixel
    sees along that pixel's ray, so s changes by g = J_p^-1 (slope_c - slope_p) dz, with slope
    = (dx/dz, dy/dz) of a ray and J_p the derivative of the projector's ray position at that depth
    with respect to its source pixel. Each camera gives the information g^T diag(sigma_s^-2) g
    about z; the bound combines the K-1 cameras of the largest information (one camera pixel's
    measurement per camera per point, optimally weighted): 1 / sqrt(sum of information).

    Args:
        projector, cameras: ray functions (u, v) -> (origins, unit dirs) of the rig's devices.
        points: (N, 3) world points. proj_xy: (N, 2) their projector pixels.
        cam_pixels: (N, C, 2) each camera's pixel of each point (NaN where it does not see it).
        source_sigma: axis ("x", "y") -> (N, C) source-coordinate noise of that camera there.
        k_rays: the projector ray + k_rays - 1 cameras.

    Returns:
        (N,) depth sigma in metres, NaN where fewer than k_rays - 1 cameras see the point.
    """
    X = np.asarray(points, float).reshape(-1, 3)
    xy = np.asarray(proj_xy, float).reshape(-1, 2)
    px = np.asarray(cam_pixels, float)
    _, dp = projector(xy[:, 0], xy[:, 1])
    slope_p = dp[:, :2] / dp[:, 2:]
    h = 0.5
    base = lateral_at(projector, xy[:, 0], xy[:, 1], X[:, 2])
    jx = (lateral_at(projector, xy[:, 0] + h, xy[:, 1], X[:, 2]) - base) / h
    jy = (lateral_at(projector, xy[:, 0], xy[:, 1] + h, X[:, 2]) - base) / h
    Jinv = np.linalg.inv(np.stack([jx, jy], axis=2))
    info = np.zeros((len(X), len(cameras)))
    for c, cam in enumerate(cameras):
        seen = np.isfinite(px[:, c]).all(axis=1)
        _, dc = cam(np.where(seen, px[:, c, 0], 0.0), np.where(seen, px[:, c, 1], 0.0))
        g = np.einsum("nij,nj->ni", Jinv, dc[:, :2] / dc[:, 2:] - slope_p)
        for a, axis in enumerate("xy"):
            if axis in source_sigma:
                with np.errstate(divide="ignore", invalid="ignore"):
                    info[:, c] += g[:, a] ** 2 / np.asarray(source_sigma[axis])[:, c] ** 2
        info[~seen, c] = 0.0
    info = np.where(np.isfinite(info), info, 0.0)
    top = -np.sort(-info, axis=1)[:, : k_rays - 1]
    with np.errstate(divide="ignore"):
        sigma = 1.0 / np.sqrt(top.sum(axis=1))
    return np.where((top > 0).sum(axis=1) >= k_rays - 1, sigma, np.nan)
