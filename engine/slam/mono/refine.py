"""Affine patch alignment of landmark observations against their first view (keyframes only).

Frame-to-frame KLT (translation only) drifts: between two views of a slanted, curved surface the
patch around a feature is scaled, sheared and rotated, and a translation-only fit places the
feature where the deformed texture matches best, not where the surface point went. The error has
the same sign over consecutive frames (measured on the synthetic tube at 320x240: 0.06 px after one
frame, 0.37 px after 20, 0.60 px after 40; sensor noise changes nothing), and the windowed BA
cannot tell it from geometry: its residuals stay at ~0.3 px while the keyframes' relative poses are
off. Aligning the patch of the landmark's first observation with an affine warp and a gain/bias
(Gauss-Newton, started from the tracked position and the local affine of the neighbouring tracks)
measures each keyframe observation against one fixed template: 0.08 px after 20 frames, 0.12 px
after 40.
"""

from __future__ import annotations

import numba
import numpy as np
from scipy.spatial import cKDTree

from engine.types import F64


@numba.njit(cache=True)
def _bilinear(img, x, y):  # pragma: no cover - compiled
    h, w = img.shape
    x0 = int(np.floor(x))
    y0 = int(np.floor(y))
    if x0 < 0 or y0 < 0 or x0 + 1 >= w or y0 + 1 >= h:
        return np.nan
    fx = x - x0
    fy = y - y0
    a = img[y0, x0] + fx * (img[y0, x0 + 1] - img[y0, x0])
    b = img[y0 + 1, x0] + fx * (img[y0 + 1, x0 + 1] - img[y0 + 1, x0])
    return a + fy * (b - a)


@numba.njit(cache=True, parallel=True)
def _align(ref, cur, ref_uv, cur_uv, A0, half, iters, eps):  # pragma: no cover - compiled
    n = ref_uv.shape[0]
    side = 2 * half + 1
    m = side * side
    out = cur_uv.copy()
    rms = np.full(n, np.inf)
    ok = np.zeros(n, np.bool_)
    for i in numba.prange(n):
        T = np.empty(m)
        SD = np.empty((m, 6))
        Iw = np.empty(m)
        G = np.empty((side + 2, side + 2))
        # 1. The template (the first view's patch, zero mean and unit std where inside the image)
        # and its steepest-descent images for the affine warp (inverse compositional); the
        # gradients are central differences on the template's own grid, one pixel wider.
        for gy in range(side + 2):
            for gx in range(side + 2):
                G[gy, gx] = _bilinear(
                    ref, ref_uv[i, 0] + gx - half - 1, ref_uv[i, 1] + gy - half - 1
                )
        n_in = 0
        k = -1
        for dy in range(-half, half + 1):
            for dx in range(-half, half + 1):
                k += 1
                r0, c0 = dy + half + 1, dx + half + 1
                T[k] = G[r0, c0]
                gx = 0.5 * (G[r0, c0 + 1] - G[r0, c0 - 1])
                gy = 0.5 * (G[r0 + 1, c0] - G[r0 - 1, c0])
                if np.isnan(T[k]) or np.isnan(gx) or np.isnan(gy):
                    T[k] = np.nan
                    continue
                n_in += 1
                SD[k, 0], SD[k, 1] = gx, gy
                SD[k, 2], SD[k, 3], SD[k, 4], SD[k, 5] = gx * dx, gx * dy, gy * dx, gy * dy
        if 3 * n_in < m:
            continue
        tm, ts = 0.0, 0.0
        for k in range(m):
            if not np.isnan(T[k]):
                tm += T[k]
        tm /= n_in
        for k in range(m):
            if not np.isnan(T[k]):
                ts += (T[k] - tm) ** 2
        ts = np.sqrt(ts / n_in)
        if ts <= 1e-6:
            continue
        H = np.zeros((6, 6))
        for k in range(m):
            if np.isnan(T[k]):
                continue
            T[k] = (T[k] - tm) / ts
            for p in range(6):
                SD[k, p] /= ts
            for p in range(6):
                for q in range(p, 6):
                    H[p, q] += SD[k, p] * SD[k, q]
        for p in range(6):
            for q in range(p):
                H[p, q] = H[q, p]
        if np.linalg.det(H) <= 1e-12:
            continue
        Hi = np.linalg.inv(H)
        cx, cy = cur_uv[i, 0], cur_uv[i, 1]
        a00, a01, a10, a11 = A0[i, 0, 0], A0[i, 0, 1], A0[i, 1, 0], A0[i, 1, 1]
        converged = False
        err = 0.0
        for _ in range(iters):
            # 2. The current image under the warp, brought to the template's mean and std.
            used = 0
            s1, s2 = 0.0, 0.0
            k = -1
            for dy in range(-half, half + 1):
                for dx in range(-half, half + 1):
                    k += 1
                    Iw[k] = np.nan
                    if np.isnan(T[k]):
                        continue
                    v = _bilinear(cur, cx + a00 * dx + a01 * dy, cy + a10 * dx + a11 * dy)
                    if np.isnan(v):
                        continue  # outside the current image
                    Iw[k] = v
                    used += 1
                    s1 += v
                    s2 += v * v
            if 3 * used < m:
                break
            mu = s1 / used
            sd = np.sqrt(max(s2 / used - mu * mu, 1e-12))
            # 3. Gauss-Newton step on the template side, composed inversely into the warp.
            b = np.zeros(6)
            err = 0.0
            for k in range(m):
                if np.isnan(Iw[k]):
                    continue
                r = (Iw[k] - mu) / sd - T[k]
                err += r * r
                for p in range(6):
                    b[p] += SD[k, p] * r
            d = Hi @ b
            # W <- W o W(d)^-1: A <- A M, c <- c - A M dc, M = (I + dA)^-1.
            e00, e01, e10, e11 = 1.0 + d[2], d[3], d[4], 1.0 + d[5]
            det = e00 * e11 - e01 * e10
            if abs(det) < 1e-6:
                break
            m00, m01, m10, m11 = e11 / det, -e01 / det, -e10 / det, e00 / det
            n00 = a00 * m00 + a01 * m10
            n01 = a00 * m01 + a01 * m11
            n10 = a10 * m00 + a11 * m10
            n11 = a10 * m01 + a11 * m11
            sx = n00 * d[0] + n01 * d[1]
            sy = n10 * d[0] + n11 * d[1]
            cx -= sx
            cy -= sy
            a00, a01, a10, a11 = n00, n01, n10, n11
            if abs(sx) < eps and abs(sy) < eps:
                converged = True
                break
        if converged:
            out[i, 0], out[i, 1] = cx, cy
            rms[i] = np.sqrt(err / used)
            ok[i] = True
    return out, ok, rms


def neighbour_affine(uv_a: F64, uv_b: F64, k: int = 8, radius_px: float = 60.0) -> F64:
    """Local affine of the map uv_a -> uv_b at each point, fitted to its nearest neighbours.

    Args:
        uv_a, uv_b: Nx2 pixels of the same points in two images.
        k: neighbours per point. radius_px: neighbours farther than this in uv_a are left out.

    Returns:
        (N,2,2) local Jacobians (the identity where fewer than 4 neighbours are near).
    """
    n = len(uv_a)
    A = np.tile(np.eye(2), (n, 1, 1))
    if n < 5:
        return A
    # 1. The k nearest neighbours within the radius (the point itself included).
    kk = min(k + 1, n)
    dist, nn = cKDTree(uv_a).query(uv_a, kk)
    w = (dist**2 < radius_px**2).astype(np.float64)
    # 2. Weighted least squares of [A t] per point, batched through the normal equations.
    M = np.concatenate([uv_a[nn] - uv_a[:, None], np.ones((n, kk, 1))], axis=2)
    Y = uv_b[nn] - uv_b[:, None]
    N = np.einsum("nk,nki,nkj->nij", w, M, M)
    B = np.einsum("nk,nki,nkj->nij", w, M, Y)
    fit = (w.sum(1) >= 5) & (np.linalg.cond(N) < 1e8)
    A[fit] = np.transpose(np.linalg.solve(N[fit], B[fit])[:, :2], (0, 2, 1))
    return A


def align_to_first_view(
    ref: np.ndarray,
    cur: np.ndarray,
    ref_uv: F64,
    cur_uv: F64,
    half: int = 10,
    iters: int = 12,
    eps: float = 1e-3,
) -> tuple[F64, np.ndarray, F64]:
    """Align the patches around ref_uv in the first view's image with the current image.

    Args:
        ref, cur: the two tracking images (grey, same kind of normalisation).
        ref_uv: Nx2 pixels of the points in ref (the template centres).
        cur_uv: Nx2 tracked pixels in cur (the starting guess; their neighbours give the affine).
        half: the patch is (2 half + 1)^2 pixels. iters: Gauss-Newton steps at most.
        eps: convergence (px) of the centre.

    Returns:
        (Nx2 aligned pixels in cur, N bool converged, N residual rms over the template's std).
    """
    ref_uv = np.ascontiguousarray(ref_uv, np.float64).reshape(-1, 2)
    cur_uv = np.ascontiguousarray(cur_uv, np.float64).reshape(-1, 2)
    if len(ref_uv) == 0:
        return cur_uv.copy(), np.zeros(0, bool), np.zeros(0)
    A0 = neighbour_affine(ref_uv, cur_uv)
    return _align(
        np.ascontiguousarray(ref, np.float32),
        np.ascontiguousarray(cur, np.float32),
        ref_uv,
        cur_uv,
        A0,
        half,
        iters,
        eps,
    )
