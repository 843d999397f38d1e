"""Global colour correction across keyframe images and seam levelling along region borders.

correct_colors: the light moves with the scope (1/r^2 fall-off, vignetting, incidence angle), so
the same surface point has a different brightness in every image. Per surface sample, the
colours of its nearby samples (k nearest on the surface) are averaged in every image that sees
it; the reference colour of the sample is the geometric mean over those images; the gain of an
image at the sample is reference / image colour. The sparse gains of an image are spread over the
whole image by normalized Gaussian convolution in log space, holes are filled from the nearest
known value (cv2.distanceTransformWithLabels) and the field is smoothed again. Two parametrisations:
"rgb" (one gain per BGR channel) and "hsv" (a gain on value and one on saturation, hue kept).

level_seams: after the gains, adjacent regions nearly agree; the remaining jumps are levelled the
way of Waechter et al. 2014 (global part): one additive BGR offset per (vertex, label) pair,
least squares so that at every seam vertex the offset colours of all labels meeting there agree,
while offsets vary smoothly along each region's edges. The baker interpolates them over faces.

Conventions: see texture/README.md (BGR float colours 0..255, pixel centres at integers).
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass
from typing import Protocol

import cv2
import numba as nb
import numpy as np
import numpy.typing as npt
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.sparse.csgraph import reverse_cuthill_mckee
from scipy.spatial import cKDTree

from engine.errors import InputError
from engine.geometry.sampling import bilinear_sample

log = logging.getLogger(__name__)

F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]
MODES = ("rgb", "hsv")
LIGHTS = ("tip", None)


class _Views(Protocol):
    images: list[np.ndarray]
    K: np.ndarray
    T_world_image: list[np.ndarray]
    width: int
    height: int


class _Samples(Protocol):
    points: np.ndarray
    uv: np.ndarray
    visible: np.ndarray
    score: np.ndarray


# ----------------------------------------------------------------------------------------------
# Helpers
# ----------------------------------------------------------------------------------------------


def _check_views(views: _Views) -> None:
    if len(views.images) == 0:
        raise InputError("colour correction needs at least one view image")
    for v, img in enumerate(views.images):
        if img.shape != (views.height, views.width, 3) or img.dtype != np.uint8:
            raise InputError(
                f"view {v}: expected a {views.height}x{views.width}x3 uint8 BGR image, "
                f"got {img.shape} {img.dtype}"
            )


def border_weight(uv: npt.ArrayLike, width: int, height: int, border_frac: float = 0.1) -> F32:
    """Weight of a projection by its distance to the image border: 0 at the border, 1 from
    border_frac * min(width, height) pixels inwards (linear in between).

    Args:
        uv: (..., 2) pixel coordinates (x, y). width, height: image size. border_frac: fade width.

    Returns:
        (...) float32 weights in [0, 1].
    """
    uv = np.asarray(uv, np.float32)
    d = np.minimum.reduce([uv[..., 0], uv[..., 1], width - 1 - uv[..., 0], height - 1 - uv[..., 1]])
    return np.clip(d / max(border_frac * min(width, height), 1e-6), 0.0, 1.0).astype(np.float32)


def _to_vs(bgr: F32) -> F32:
    """(n, 3) BGR -> (n, 2) value (max channel) and saturation (1 - min / max)."""
    mx = bgr.max(axis=1)
    mn = bgr.min(axis=1)
    return np.stack([mx, 1.0 - mn / np.maximum(mx, 1e-3)], axis=1).astype(np.float32)


def _hsv_gain_image(img: F32, g_v: F32, g_s: F32) -> F32:
    """Per-channel gains that scale an image's HSV value by g_v and saturation by g_s (hue kept).

    Args:
        img: HxWx3 float32 BGR. g_v, g_s: HxW gain fields.

    Returns:
        HxWx3 float32 gains, corrected = img * gains.
    """
    mx = img.max(axis=2)
    mn = img.min(axis=2)
    s = 1.0 - mn / np.maximum(mx, 1e-3)
    v_new = g_v * mx
    mn_new = v_new * (1.0 - np.clip(s * g_s, 0.0, 1.0))
    # Each channel keeps its relative position between the min and the max channel.
    rel = (img - mn[..., None]) / np.maximum(mx - mn, 1e-3)[..., None]
    new = mn_new[..., None] + rel * (v_new - mn_new)[..., None]
    return (new / np.maximum(img, 0.5)).astype(np.float32)


def dense_field(
    xy: npt.ArrayLike,
    values: npt.ArrayLike,
    width: int,
    height: int,
    sigma_px: float,
    scale: int = 4,
    min_weight: float = 0.05,
) -> F32:
    """Spread sparse values over a whole image: first-order normalized Gaussian convolution, nearest
    fill (cv2.distanceTransformWithLabels) where no value is near, light blur.

    Args:
        xy: (n, 2) pixel coordinates (x, y) of the values. values: (n, C) values (here log gains).
        width, height: image size. sigma_px: smoothing scale (full-resolution pixels).
        scale: work on a grid `scale` times coarser (the field is smooth).
        min_weight: normalized-convolution weight below which a cell counts as unknown and is
            filled from the nearest known cell.

    Returns:
        (height, width, C) float32 field; zeros when there are no values.
    """
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    values = np.asarray(values, np.float32).reshape(len(xy), -1)
    C = values.shape[1]
    if len(xy) == 0:
        return np.zeros((height, width, C), np.float32)
    h, w = -(-height // scale), -(-width // scale)
    # Accumulate the values and their counts on the coarse grid (cell-centre coordinates).
    gx = (xy[:, 0] + 0.5) / scale - 0.5
    gy = (xy[:, 1] + 0.5) / scale - 0.5
    cx = np.clip(np.round(gx), 0, w - 1).astype(np.int64)
    cy = np.clip(np.round(gy), 0, h - 1).astype(np.int64)
    cell = cy * w + cx
    dx, dy = gx - cx, gy - cy  # offsets of the values inside their cells

    def acc(weights: F64) -> F64:
        return np.bincount(cell, weights, minlength=h * w).reshape(h, w)

    ones = np.ones(len(xy))
    mom = [acc(ones), acc(dx), acc(dy), acc(dx * dx), acc(dx * dy), acc(dy * dy)]
    fv = [[acc(values[:, c]), acc(values[:, c] * dx), acc(values[:, c] * dy)] for c in range(C)]
    # First-order normalized convolution: a weighted local linear fit around every cell, so the
    # field has no bias where the samples end on one side (footprint edges, image borders).
    sig = max(sigma_px / scale, 0.5)
    X, Y = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))

    def blur(a: F64) -> F64:
        return cv2.GaussianBlur(a, (0, 0), sig, borderType=cv2.BORDER_CONSTANT)

    # Moments about each cell centre (x - c), from blurs of moments about the sample's cell.
    def central(m0: F64, mx: F64, my: F64) -> tuple[F64, F64, F64]:
        b0, bx, by = blur(m0), blur(mx + X * m0), blur(my + Y * m0)
        return b0, bx - X * b0, by - Y * b0

    S0, Sx, Sy = central(*mom[:3])
    Sxx = blur(mom[3] + 2 * X * mom[1] + X * X * mom[0]) - 2 * X * (Sx + X * S0) + X * X * S0
    Syy = blur(mom[5] + 2 * Y * mom[2] + Y * Y * mom[0]) - 2 * Y * (Sy + Y * S0) + Y * Y * S0
    Sxy = (
        blur(mom[4] + X * mom[2] + Y * mom[1] + X * Y * mom[0])
        - X * (Sy + Y * S0) - Y * (Sx + X * S0) - X * Y * S0
    )  # fmt: skip
    ridge = 0.05 * sig * sig * S0  # keeps the slope small where the samples are nearly collinear
    known = S0 > min_weight * S0.max()
    # The fit's value at the cell centre: the first row of the inverse of the symmetric 3x3
    # moment matrix [[S0, Sx, Sy], [Sx, Sxx + ridge, Sxy], [Sy, Sxy, Syy + ridge]] (cofactors).
    a, b, c = S0[known], Sx[known], Sy[known]
    d, e, f = (Sxx + ridge)[known], Sxy[known], (Syy + ridge)[known]
    row = np.stack([d * f - e * e, c * e - b * f, b * e - c * d], -1)
    row /= (a * row[:, 0] + b * row[:, 1] + c * row[:, 2])[:, None]
    field = np.zeros((h, w, C), np.float32)
    for ch in range(C):
        rhs = np.stack(central(*fv[ch]), -1)[known]
        field[known, ch] = np.einsum("nj,nj->n", row, rhs)
    # Cells far from every sample take the value of the nearest known cell.
    if not known.all():
        unknown = (~known).astype(np.uint8)
        _, lab = cv2.distanceTransformWithLabels(
            unknown, cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL
        )
        ky, kx = np.nonzero(known)
        # Labels of zero pixels are numbered in row-major scan order starting at 1.
        lut = np.zeros((len(ky) + 1, C), np.float32)
        lut[1:] = field[ky, kx]
        field = lut[lab]
    # Smooth the filled field, then bring it to full resolution.
    field = cv2.GaussianBlur(field, (0, 0), 0.5 * sig, borderType=cv2.BORDER_REPLICATE)
    field = field.reshape(h, w, C)
    full = cv2.resize(field, (w * scale, h * scale), interpolation=cv2.INTER_LINEAR)
    return full.reshape(h * scale, w * scale, C)[:height, :width]


# ----------------------------------------------------------------------------------------------
# Global colour correction
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class LightModel:
    """Shading of a light at the scope tip (the camera centre), in log grey levels:
    log s = beta * log(cos_i / r^2) + a1 * rho^2 + a2 * rho^4 - offset, with r the distance (m)
    and cos_i the incidence angle between the surface normal and the direction to the camera,
    rho the image radius relative to the half diagonal (vignetting). beta absorbs the camera's
    gamma (1 / 2.2 for an sRGB-like response); offset makes the median shading of the data 0, so
    the corrected images keep their exposure.
    """

    beta: float = 0.0
    a1: float = 0.0
    a2: float = 0.0
    offset: float = 0.0

    def log_shading(self, cos: np.ndarray, r: np.ndarray, rho2: np.ndarray) -> np.ndarray:
        """Log shading at incidence cosines, distances (m) and squared relative radii."""
        geo = np.log(np.maximum(cos, _MIN_COS)) - 2.0 * np.log(np.maximum(r, 1e-9))
        return self.beta * geo + self.a1 * rho2 + self.a2 * rho2 * rho2 - self.offset


_MIN_COS = 0.1


def _rho2(x: np.ndarray, y: np.ndarray, views: _Views) -> np.ndarray:
    """Squared image radius about the principal point, relative to the half diagonal."""
    K = np.asarray(views.K, np.float64)
    return ((x - K[0, 2]) ** 2 + (y - K[1, 2]) ** 2) / (0.25 * (views.width**2 + views.height**2))


def _knn(points: np.ndarray, k: int) -> npt.NDArray[np.int64]:
    """(N, k') indices of the k' = min(k, N) nearest points of every point (itself first)."""
    P = np.asarray(points, np.float64)
    k = int(min(max(k, 1), len(P)))
    return cKDTree(P).query(P, k=k, workers=-1)[1].reshape(len(P), k)


def smooth_normals(
    points: np.ndarray, normals: np.ndarray, k: int = 24, nbr: np.ndarray | None = None
) -> F64:
    """Normals averaged over the k nearest samples (the incidence angle of the light model must
    not follow the facets of a marching-cubes mesh).

    Args:
        points: (N, 3). normals: (N, 3) unit normals, consistently oriented. k: neighbours.
        nbr: (N, >= k) nearest-neighbour indices sorted by distance, if already known.

    Returns:
        (N, 3) float64 unit normals.
    """
    n = np.asarray(normals, np.float64)
    nbr = _knn(points, k) if nbr is None else nbr[:, : int(min(max(k, 1), len(n)))]
    m = n[nbr].sum(axis=1)
    return m / np.maximum(np.linalg.norm(m, axis=1, keepdims=True), 1e-12)


def _obs_geometry(
    samples: _Samples, views: _Views, normals: np.ndarray, view: np.ndarray, sample: np.ndarray
) -> tuple[F64, F64, F64]:
    """Incidence cosine, distance to the camera (m) and rho^2 of observations (view, sample)."""
    P = np.asarray(samples.points, np.float64)[sample]
    C = np.array([np.asarray(T, np.float64)[:3, 3] for T in views.T_world_image]).reshape(-1, 3)
    d = C[view] - P
    r = np.linalg.norm(d, axis=1)
    cos = np.abs(np.einsum("nj,nj->n", normals[sample], d)) / np.maximum(r, 1e-12)
    uv = np.asarray(samples.uv[view, sample], np.float64)
    return cos, r, _rho2(uv[:, 0], uv[:, 1], views)


def fit_light(
    log_grey: np.ndarray, cos: np.ndarray, r: np.ndarray, rho2: np.ndarray, w: np.ndarray
) -> LightModel:
    """Fit the tip-light model to the log grey levels of samples seen in several views.

    The albedo of each sample is a free per-sample term (fixed effects): every quantity is
    centred on its weighted mean over the views that see the sample, and beta, a1, a2 follow by
    weighted least squares on the centred values.

    Args:
        log_grey: (V, N) log grey level of each sample in each view. cos, r, rho2: (V, N)
            incidence cosine, distance (m), squared relative radius. w: (V, N) weights, 0 = unseen.

    Returns:
        The LightModel (offset: median model shading over the weighted observations).
    """
    w = np.asarray(w)
    _, sample = np.nonzero(w > 0)
    sel = w > 0
    return _fit_light_obs(sample, log_grey[sel], cos[sel], r[sel], rho2[sel], w[sel], w.shape[1])


def _fit_light_obs(
    sample: np.ndarray,
    log_grey: np.ndarray,
    cos: np.ndarray,
    r: np.ndarray,
    rho2: np.ndarray,
    w: np.ndarray,
    n_samples: int,
) -> LightModel:
    """fit_light on a list of observations: (M,) sample index, log grey, geometry and weight."""
    w = np.asarray(w, np.float64)
    geo = np.log(np.maximum(cos, _MIN_COS)) - 2.0 * np.log(np.maximum(r, 1e-9))
    X = np.stack([geo, rho2, rho2 * rho2], axis=-1)
    y = np.where(w > 0, log_grey, 0.0).astype(np.float64)
    # Only samples with at least two weighted observations constrain the model.
    multi = np.bincount(sample[w > 0], minlength=n_samples) >= 2
    wm = w * multi[sample]
    ws = np.bincount(sample, wm, minlength=n_samples)
    # Centre per sample (removes the unknown albedo), then solve the 3x3 normal equations.
    den = np.maximum(ws, 1e-12)
    xm = np.stack([np.bincount(sample, wm * X[:, j], n_samples) for j in range(3)], 1)
    xm /= den[:, None]
    ym = np.bincount(sample, wm * y, n_samples) / den
    Xc = X - xm[sample]
    yc = y - ym[sample]
    A = (wm[:, None] * Xc).T @ Xc
    b = (wm[:, None] * Xc).T @ yc
    if not multi.any() or np.linalg.cond(A + 1e-12 * np.eye(3)) > 1e12:
        return LightModel()
    beta, a1, a2 = np.linalg.solve(A + 1e-9 * np.trace(A) * np.eye(3), b)
    m = LightModel(float(beta), float(a1), float(a2))
    sel = wm > 0
    off = float(np.median(m.log_shading(cos[sel], r[sel], rho2[sel])))
    return dataclasses.replace(m, offset=off)


@nb.njit(cache=True)
def _shading_kernel(
    near, P, nrm, M, c, pp, q, coef, min_cos, field, n_lit, lim
):  # pragma: no cover - numba
    H, W = near.shape
    beta, a1, a2, offset = coef[0], coef[1], coef[2], coef[3]
    for yy in range(H):
        for xx in range(W):
            # The pixel's ray direction (world) and its nearest sample's tangent plane.
            d0 = M[0, 0] * xx + M[0, 1] * yy + M[0, 2]
            d1 = M[1, 0] * xx + M[1, 1] * yy + M[1, 2]
            d2 = M[2, 0] * xx + M[2, 1] * yy + M[2, 2]
            j = near[yy, xx]
            n0, n1, n2 = nrm[j, 0], nrm[j, 1], nrm[j, 2]
            p0, p1, p2 = P[j, 0] - c[0], P[j, 1] - c[1], P[j, 2] - c[2]
            # Ray-plane intersection; fall back to the sample itself at grazing rays.
            den = n0 * d0 + n1 * d1 + n2 * d2
            t = (n0 * p0 + n1 * p1 + n2 * p2) / (den if abs(den) > 1e-9 else 1e-9)
            r_s = np.sqrt(p0 * p0 + p1 * p1 + p2 * p2)
            dn = np.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
            r = abs(t) * dn
            if not np.isfinite(r) or t <= 0 or r > 2.0 * r_s or r < 0.5 * r_s:
                r = r_s
            cos = abs(den) / dn
            rho2 = ((xx - pp[0]) ** 2 + (yy - pp[1]) ** 2) / q
            geo = np.log(max(cos, min_cos)) - 2.0 * np.log(max(r, 1e-9))
            shade = beta * geo + a1 * rho2 + a2 * rho2 * rho2 - offset
            # Gain = exp(clipped log gain); the light acts on the first n_lit channels.
            for ch in range(field.shape[2]):
                g = field[yy, xx, ch] - (shade if ch < n_lit else 0.0)
                field[yy, xx, ch] = np.exp(min(max(g, -lim), lim))


def _unlit_gain(
    field: F32,
    n_lit: int,
    lim: float,
    samples: _Samples,
    views: _Views,
    v: int,
    light: LightModel,
    idx: np.ndarray,
    normals: np.ndarray,
) -> F32:
    """Gains exp(clip(field - shading)) of view v, in place on the (H, W, C) float32 log field;
    the shading term only on the first n_lit channels.

    Model log shading at every pixel of view v: each pixel's ray meets the tangent plane of its
    nearest sample of `idx` (cv2.distanceTransformWithLabels), which gives its distance and
    incidence angle; the vignetting term uses the pixel's own radius."""
    H, W = views.height, views.width
    x, y = samples.uv[v, idx, 0], samples.uv[v, idx, 1]
    xi = np.clip(np.round(x), 0, W - 1).astype(np.int64)
    yi = np.clip(np.round(y), 0, H - 1).astype(np.int64)
    mask = np.ones((H, W), np.uint8)
    mask[yi, xi] = 0
    _, lab = cv2.distanceTransformWithLabels(mask, cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL)
    # Labels are numbered in scan order of the zero pixels; map them back to samples.
    zy, zx = np.nonzero(mask == 0)
    owner = np.full((H, W), -1, np.int64)
    owner[yi, xi] = idx
    lut = np.concatenate([[idx[0]], owner[zy, zx]])
    near = lut[lab]
    T = np.asarray(views.T_world_image[v], np.float64)
    K = np.asarray(views.K, np.float64)
    M = T[:3, :3] @ np.linalg.inv(K)
    q = 0.25 * (views.width**2 + views.height**2)
    coef = np.array([light.beta, light.a1, light.a2, light.offset])
    P = np.ascontiguousarray(samples.points, np.float64)
    _shading_kernel(
        near, P, np.ascontiguousarray(normals, np.float64), M, np.ascontiguousarray(T[:3, 3]),
        K[:2, 2].copy(), q, coef, _MIN_COS, field, n_lit, lim,
    )  # fmt: skip
    return field


@dataclass(frozen=True)
class _Obs:
    """Observations (sample seen in a view with a colour), sorted by view."""

    view: npt.NDArray[np.int64]  # (M,)
    sample: npt.NDArray[np.int64]  # (M,)
    log_gain: F32  # (M, C)
    valid: npt.NDArray[np.bool_]  # (M,) enough views see the sample
    model: F32  # (M,) the light model's part of the log gain
    light: LightModel


def sample_gains(
    samples: _Samples,
    views: _Views,
    mode: str = "rgb",
    knn: int = 8,
    blur_px: float = 1.0,
    min_views: int = 2,
    max_gain: float = 4.0,
    border_frac: float = 0.1,
    light: str | None = "tip",
    normals: np.ndarray | None = None,
) -> tuple[F32, npt.NDArray[np.bool_], F32, LightModel]:
    """Per-sample, per-view log gains that bring every view to the samples' reference colour.

    Args:
        samples: the surface samples (points, normals, uv, visible) of texture/views.py.
        views: the views (images, K, T_world_image, width, height).
        mode: "rgb" (3 channel gains, BGR order) or "hsv" (value gain, saturation gain).
        knn: the colour of a sample in a view is the mean over its knn nearest samples (those
            visible in the view), so small misregistrations and texture detail average out.
        blur_px: Gaussian blur of the images before sampling (sensor noise).
        min_views: a sample seen by fewer views gets no gain.
        max_gain: gains are clipped to [1 / max_gain, max_gain].
        border_frac: width of the border fade of the reference weights (see border_weight).
        light: "tip" fits the LightModel (a light at the camera centre) and takes the unlit
            colour times the median shading as the reference, so the gains also flatten the
            light; None takes the plain (weighted geometric) mean over the views.
        normals: (N, 3) normals for the light model (default: smooth_normals of the samples).

    Returns:
        (log_gain (V, N, C) float32, valid (V, N) bool, model (V, N) float32 the light model's
        part of the log gain (0 with light=None), the LightModel); C = 3 for rgb, 2 for hsv.
    """
    obs = _obs_gains(
        samples, views, mode, knn, blur_px, min_views, max_gain, border_frac, light, normals
    )
    V, N = len(views.images), len(samples.points)
    log_gain = np.zeros((V, N, obs.log_gain.shape[1]), np.float32)
    valid = np.zeros((V, N), bool)
    model = np.zeros((V, N), np.float32)
    log_gain[obs.view, obs.sample] = obs.log_gain
    valid[obs.view, obs.sample] = obs.valid
    model[obs.view, obs.sample] = obs.model
    return log_gain, valid, model, obs.light


def _obs_gains(
    samples: _Samples,
    views: _Views,
    mode: str,
    knn: int,
    blur_px: float,
    min_views: int,
    max_gain: float,
    border_frac: float,
    light: str | None,
    normals: np.ndarray | None,
    nbr: np.ndarray | None = None,
) -> _Obs:
    """sample_gains on the observations only (the work is proportional to what the views see);
    nbr: (N, >= knn) nearest-neighbour indices of the samples, if already known."""
    if mode not in MODES:
        raise InputError(f"unknown colour correction mode {mode!r}; expected one of {MODES}")
    if light not in LIGHTS:
        raise InputError(f"unknown light model {light!r}; expected one of {LIGHTS}")
    _check_views(views)
    P = np.asarray(samples.points, np.float64)
    V, N = len(views.images), len(P)
    if samples.visible.shape != (V, N) or samples.uv.shape != (V, N, 2):
        raise InputError(
            f"samples do not match the views: visible {samples.visible.shape}, uv "
            f"{samples.uv.shape}, expected ({V}, {N}) and ({V}, {N}, 2)"
        )
    C = 3 if mode == "rgb" else 2
    k = int(min(max(knn, 1), N))
    nbr = _knn(P, k) if nbr is None else nbr[:, :k]
    views_o, samples_o, logc_o = [], [], []
    col = np.zeros((N, 3), np.float32)
    for v in range(V):
        vis = samples.visible[v]
        idx = np.nonzero(vis)[0]
        if len(idx) == 0:
            continue
        img = np.asarray(views.images[v], np.float32)
        if blur_px > 0:
            img = cv2.GaussianBlur(img, (0, 0), blur_px)
        col[:] = 0.0
        col[idx] = bilinear_sample(img, samples.uv[v, idx])
        # Mean colour over the visible nearest neighbours of each visible sample.
        nb_ = nbr[idx]
        w = vis[nb_].astype(np.float32)
        cnt = w.sum(axis=1)
        mean = np.einsum("nk,nkc->nc", w, col[nb_]) / np.maximum(cnt, 1.0)[:, None]
        ok = cnt >= 0.5 * k
        val = mean[ok] if mode == "rgb" else _to_vs(mean[ok])
        views_o.append(np.full(int(ok.sum()), v, np.int64))
        samples_o.append(idx[ok])
        logc_o.append(np.log(np.maximum(val, 1e-2)).astype(np.float32))
    if not views_o:
        e = np.zeros(0, np.int64)
        z = np.zeros(0, np.float32)
        return _Obs(e, e, np.zeros((0, C), np.float32), np.zeros(0, bool), z, LightModel())
    ov, on, logc = np.concatenate(views_o), np.concatenate(samples_o), np.concatenate(logc_o)
    n_seen = np.bincount(on, minlength=N)
    # Weights: distance to the image border (fading to 0 within `border_frac` of the image
    # size), so the reference does not jump where a view's footprint ends.
    w = border_weight(samples.uv[ov, on], views.width, views.height, border_frac)
    # The light model's log shading of every observation (zero without a model).
    model = np.zeros(len(ov), np.float32)
    lm = LightModel()
    if light == "tip":
        if normals is None:
            normals = smooth_normals(P, samples.normals)
        cos, r, rho2 = _obs_geometry(samples, views, normals, ov, on)
        grey = logc.mean(axis=1) if mode == "rgb" else logc[:, 0]
        sel = w > 0
        lm = _fit_light_obs(on[sel], grey[sel], cos[sel], r[sel], rho2[sel], w[sel], N)
        model = lm.log_shading(cos, r, rho2).astype(np.float32)
        log.info("light model: beta %.3f, vignetting %.3f %.3f", lm.beta, lm.a1, lm.a2)
    # Reference: weighted geometric mean over the views of the unlit colour (the brightness
    # channels only in hsv mode: the light does not change saturation).
    unlit = logc.astype(np.float64)
    unlit[:, : 1 if mode == "hsv" else C] -= model[:, None]
    ws = np.maximum(np.bincount(on, w, minlength=N), 1e-9)
    ref = np.stack([np.bincount(on, w * unlit[:, c], minlength=N) for c in range(C)], 1)
    ref /= ws[:, None]
    valid = n_seen[on] >= min_views
    lim = np.log(max_gain)
    log_gain = np.where(valid[:, None], np.clip(ref[on] - logc, -lim, lim), 0.0)
    return _Obs(ov, on, log_gain.astype(np.float32), valid, -model, lm)


def correct_colors(
    samples: _Samples,
    labels: npt.ArrayLike,
    views: _Views,
    mode: str = "rgb",
    knn: int = 8,
    sigma_frac: float = 0.015,
    max_gain: float = 4.0,
    light: str | None = "tip",
) -> list[F32]:
    """Per-view multiplicative gain images that make all views agree on the surface colours.

    Args:
        samples: the surface samples of texture/views.py (points, normals, uv, visible).
        labels: (F,) chosen view per face (only checked here: every visible sample of every view
            takes part, so that the gains are defined wherever a region of the view may lie).
        views: the views (images uint8 BGR).
        mode: "rgb" (per BGR channel gains) or "hsv" (value and saturation gains, hue kept).
        knn: samples averaged around each sample (see sample_gains).
        sigma_frac: smoothing scale of the gain field as a fraction of the image diagonal.
        max_gain: gains are clipped to [1 / max_gain, max_gain].
        light: "tip" (flatten a light at the scope tip, see sample_gains) or None.

    Returns:
        V gain images (H, W, 3) float32, BGR channel gains (1 = no change); the corrected image is
        clip(image * gain).
    """
    labels = np.asarray(labels)
    if labels.ndim != 1:
        raise InputError(f"labels must be a 1-D array of view indices, got shape {labels.shape}")
    if labels.size and labels.max() >= len(views.images):
        raise InputError(f"label {labels.max()} out of range for {len(views.images)} views")
    # One neighbour query serves the normal smoothing (24) and the colour averaging (knn).
    nbr = _knn(samples.points, max(knn, 24) if light is not None else knn)
    normals = smooth_normals(samples.points, samples.normals, nbr=nbr) if light else None
    obs = _obs_gains(samples, views, mode, knn, 1.0, 2, max_gain, 0.1, light, normals, nbr)
    W, H = views.width, views.height
    sigma = sigma_frac * float(np.hypot(W, H))
    lim = np.log(max_gain)
    nb_light = 1 if mode == "hsv" else obs.log_gain.shape[1]  # channels the light acts on
    starts = np.searchsorted(obs.view, np.arange(len(views.images) + 1))
    gains = []
    for v in range(len(views.images)):
        sl = slice(starts[v], starts[v + 1])
        ok = obs.valid[sl]
        idx = obs.sample[sl][ok]
        # The light model's part at every pixel (sharp at occlusion edges) plus the smooth
        # spread of what it leaves at the samples (normalized convolution over the image).
        resid = obs.log_gain[sl][ok].copy()
        resid[:, :nb_light] -= obs.model[sl][ok, None]
        field = np.ascontiguousarray(dense_field(samples.uv[v, idx], resid, W, H, sigma))
        if light is not None and len(idx):
            field = _unlit_gain(field, nb_light, lim, samples, views, v, obs.light, idx, normals)
        else:
            field = np.exp(np.clip(field, -lim, lim))
        if mode == "rgb":
            gains.append(field.astype(np.float32))
        else:
            img = np.asarray(views.images[v], np.float32)
            gains.append(_hsv_gain_image(img, field[..., 0], field[..., 1]))
        if log.isEnabledFor(logging.DEBUG):
            log.debug("view %d: %d gain samples, median gain %.3f", v, len(idx), np.median(field))
    return gains


def gain_fields(gains: list[F32], max_gain: float = 2.0) -> list[np.ndarray]:
    """Gain images as viewable uint8 BGR pictures (for logging): mean channel gain on a log scale,
    1 / max_gain -> blue, 1 -> green, max_gain -> red (cv2.COLORMAP_JET).

    Args:
        gains: V gain images (H, W, 3) float32 from correct_colors.
        max_gain: gain shown at the ends of the colour map.

    Returns:
        V uint8 BGR images (H, W, 3).
    """
    out = []
    lim = np.log(max_gain)
    for g in gains:
        lg = np.log(np.maximum(np.asarray(g, np.float32).mean(axis=2), 1e-6))
        u8 = np.round(255.0 * np.clip(0.5 + 0.5 * lg / lim, 0.0, 1.0)).astype(np.uint8)
        out.append(cv2.applyColorMap(u8, cv2.COLORMAP_JET))
    return out


# ----------------------------------------------------------------------------------------------
# Seam levelling
# ----------------------------------------------------------------------------------------------


def _vertex_colors(
    vertices: F64, vids: npt.NDArray[np.int64], view: int, views: _Views, blur: F32
) -> tuple[F32, npt.NDArray[np.bool_]]:
    """Colours (n, 3) of vertices in one (blurred) view and whether they project into it."""
    T_cam_world = np.linalg.inv(np.asarray(views.T_world_image[view], np.float64))
    pc = vertices[vids] @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
    z = pc[:, 2]
    uv = (pc @ np.asarray(views.K, np.float64).T)[:, :2] / np.where(z > 0, z, 1.0)[:, None]
    ok = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 1] >= 0)
    ok &= (uv[:, 0] <= views.width - 1) & (uv[:, 1] <= views.height - 1)
    return bilinear_sample(blur, uv), ok


def level_seams(
    vertices: npt.ArrayLike,
    faces: npt.ArrayLike,
    labels: npt.ArrayLike,
    views: _Views,
    smooth: float = 1.0,
    blur_px: float = 1.5,
    anchor: float = 1e-3,
) -> F32:
    """Seam levelling (Waechter et al. 2014, global part) on the colour-corrected views.

    Unknowns: one additive BGR offset g[v, l] per vertex v and label l of a face around v.
    Energy: sum over seam vertices and label pairs (f[v,l1] + g[v,l1] - f[v,l2] - g[v,l2])^2
    (f = colour of vertex v in image l) + smooth * sum over edges (a, b) of a face of label l of
    (g[a,l] - g[b,l])^2 + anchor * sum g^2 (fixes the common shift). Solved per channel.

    Args:
        vertices: (M, 3) surface vertices (m). faces: (F, 3) vertex indices.
        labels: (F,) view index per face, -1 = no view (offset 0).
        views: the corrected views (images, K, T_world_image).
        smooth: weight of the smoothness term (Waechter et al. use 10; 1 levels the seams of a
            marching-cubes mesh better here: bench_texture, jump 0.31 -> 0.26 of (b)).
        blur_px: Gaussian blur of the images before sampling the vertex colours.
        anchor: weight pulling every offset to 0.

    Returns:
        (F, 3, 3) float32 additive BGR offsets (0..255 units) per face corner.
    """
    _check_views(views)
    vertices = np.asarray(vertices, np.float64)
    faces = np.asarray(faces, np.int64)
    labels = np.asarray(labels, np.int64)
    if faces.ndim != 2 or faces.shape[1] != 3 or len(faces) == 0:
        raise InputError(f"level_seams needs a (F, 3) face array with F > 0, got {faces.shape}")
    if labels.shape != (len(faces),):
        raise InputError(f"labels shape {labels.shape} does not match {len(faces)} faces")
    if labels.max() >= len(views.images) or labels.min() < -1:
        raise InputError(f"labels must be -1 or 0..{len(views.images) - 1}")
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise InputError(f"face indices out of range for {len(vertices)} vertices")
    offsets = np.zeros((len(faces), 3, 3), np.float32)
    lf = np.nonzero(labels >= 0)[0]
    if len(lf) == 0:
        return offsets
    # One unknown per (vertex, label) pair that occurs in a labelled face.
    corner_v = faces[lf].ravel()
    corner_l = np.repeat(labels[lf], 3)
    key = corner_l * len(vertices) + corner_v
    ukey, corner_u = np.unique(key, return_inverse=True)
    uv_vert, uv_lab = ukey % len(vertices), ukey // len(vertices)
    n = len(ukey)
    # Colour of each (vertex, label) pair in the label's image.
    f = np.zeros((n, 3), np.float32)
    fok = np.zeros(n, bool)
    for lab in np.unique(uv_lab):
        sel = np.nonzero(uv_lab == lab)[0]
        img = np.asarray(views.images[lab], np.float32)
        blur = cv2.GaussianBlur(img, (0, 0), blur_px) if blur_px > 0 else img
        f[sel], fok[sel] = _vertex_colors(vertices, uv_vert[sel], int(lab), views, blur)
    # Seam terms: consecutive pairs of the labels meeting at a vertex (sorted by vertex).
    order = np.argsort(uv_vert, kind="stable")
    same = uv_vert[order[1:]] == uv_vert[order[:-1]]
    a, b = order[:-1][same], order[1:][same]
    keep = fok[a] & fok[b]
    a, b = a[keep], b[keep]
    # Smoothness terms: edges of labelled faces, between the pairs of the face's label.
    cu = corner_u.reshape(-1, 3)
    e = np.concatenate([cu[:, [0, 1]], cu[:, [1, 2]], cu[:, [2, 0]]])
    e = np.unique(np.sort(e, axis=1), axis=0)
    # Normal equations of the least squares problem (sparse, symmetric positive definite).
    rows = np.concatenate([a, b, a, b])
    cols = np.concatenate([a, b, b, a])
    vals = np.concatenate([np.ones(len(a)), np.ones(len(a)), -np.ones(len(a)), -np.ones(len(a))])
    ea, eb = e[:, 0], e[:, 1]
    rows = np.concatenate([rows, ea, eb, ea, eb, np.arange(n)])
    cols = np.concatenate([cols, ea, eb, eb, ea, np.arange(n)])
    s = np.full(len(e), smooth)
    vals = np.concatenate([vals, s, s, -s, -s, np.full(n, anchor)])
    A = sp.csc_matrix((vals, (rows, cols)), shape=(n, n))
    # Right-hand side: residual d = f[a] - f[b] pulls g[b] - g[a] towards it.
    d = (f[a] - f[b]).astype(np.float64)
    rhs = np.zeros((n, 3))
    np.add.at(rhs, a, -d)
    np.add.at(rhs, b, d)
    solve = spla.factorized(A)
    g = np.stack([solve(rhs[:, c]) for c in range(3)], axis=1).astype(np.float32)
    offsets[lf] = g[cu]
    jump0 = np.abs(d).mean() if len(d) else 0.0
    jump1 = np.abs(d + g[a] - g[b]).mean() if len(d) else 0.0
    log.info("level_seams: %d seam pairs, mean |jump| %.2f -> %.2f", len(a), jump0, jump1)
    return offsets


# ----------------------------------------------------------------------------------------------
# Local seam levelling: Poisson blending of a strip along the region borders
# ----------------------------------------------------------------------------------------------


def seam_distance(
    vertices: npt.ArrayLike, faces: npt.ArrayLike, labels: npt.ArrayLike, limit: float = np.inf
) -> F64:
    """Distance of every vertex to the nearest seam vertex, along the edges of labelled faces.

    A seam vertex lies on an edge between two faces of different labels (both >= 0); faces with
    label -1 neither make seams nor carry paths.

    Args:
        vertices: (M, 3) metres. faces: (F, 3). labels: (F,) view per face, -1 = none.
        limit: stop the search beyond this distance (m); farther vertices get inf.

    Returns:
        (M,) float64 distances (m), 0 on the seams, inf where no seam is within limit.
    """
    from scipy.sparse.csgraph import dijkstra

    from texture.views import face_adjacency

    vertices = np.asarray(vertices, np.float64)
    faces = np.asarray(faces, np.int64)
    labels = np.asarray(labels, np.int64)
    out = np.full(len(vertices), np.inf)
    pairs, edges = face_adjacency(faces)
    la, lb = labels[pairs[:, 0]], labels[pairs[:, 1]]
    seam_v = np.unique(edges[(la != lb) & (la >= 0) & (lb >= 0)])
    if len(seam_v) == 0:
        return out
    # Graph of the edges of labelled faces, weighted by their length.
    lf = faces[labels >= 0]
    e = np.unique(np.sort(np.concatenate([lf[:, [0, 1]], lf[:, [1, 2]], lf[:, [2, 0]]]), 1), axis=0)
    length = np.maximum(np.linalg.norm(vertices[e[:, 0]] - vertices[e[:, 1]], axis=1), 1e-12)
    n = len(vertices)
    g = sp.csr_matrix((length, (e[:, 0], e[:, 1])), shape=(n, n))
    return dijkstra(g, directed=False, indices=seam_v, min_only=True, limit=limit)


def poisson_strip(
    image: npt.ArrayLike,
    region: npt.ArrayLike,
    seam: npt.ArrayLike,
    seam_value: npt.ArrayLike,
    free: npt.ArrayLike,
) -> F32:
    """Poisson blending of a strip of texels (local seam levelling, Waechter et al. 2014 sec. 5.2).

    Unknowns: the `free` texels. Guidance field: the image's own gradient between 4-neighbour
    texels of the same region. Dirichlet values: `seam_value` at the `seam` texels, the image
    itself at every other texel of the region (the strip's inner border keeps its colour).
    Neighbours in another region or outside every chart are left out (natural boundary).
    Equivalently the correction d = result - image is harmonic on the free texels, equal to
    seam_value - image on the seam and 0 beyond the strip.

    Args:
        image: (h, w, C) float texels.
        region: (h, w) int region (chart) id per texel, -1 = no texel.
        seam: (h, w) bool Dirichlet texels on the seams. seam_value: (h, w, C) their values.
        free: (h, w) bool texels to solve for (texels also in `seam` stay fixed).

    Returns:
        (h, w, C) float32 image with the seam values at the seam texels and the blended strip.
    """
    img = np.asarray(image, np.float32)
    region = np.asarray(region)
    seam = np.asarray(seam, bool) & (region >= 0)
    free = np.asarray(free, bool) & (region >= 0) & ~seam
    h, w, C = img.shape
    out = img.copy()
    out[seam] = np.asarray(seam_value, np.float32)[seam]
    n = int(free.sum())
    if n == 0:
        return out
    # Correction d at every texel: known on the seam, 0 elsewhere, unknown on the free texels.
    d = np.zeros((h, w, C), np.float64)
    d[seam] = out[seam] - img[seam]
    index = np.full((h, w), -1, np.int64)
    index[free] = np.arange(n)
    fy, fx = np.nonzero(free)
    deg = np.zeros(n)
    rhs = np.zeros((n, C))
    rows, cols = [], []
    for dy, dx in ((-1, 0), (1, 0), (0, -1), (0, 1)):
        qy, qx = fy + dy, fx + dx
        ok = (qy >= 0) & (qy < h) & (qx >= 0) & (qx < w)
        ok[ok] = region[qy[ok], qx[ok]] == region[fy[ok], fx[ok]]
        p, qy, qx = np.nonzero(ok)[0], qy[ok], qx[ok]
        deg[p] += 1.0
        q = index[qy, qx]
        # Free neighbours couple; known neighbours move their correction to the right side.
        rows.append(p[q >= 0])
        cols.append(q[q >= 0])
        rhs[p[q < 0]] += d[qy[q < 0], qx[q < 0]]
    r, c = np.concatenate(rows), np.concatenate(cols)
    # A tiny pull to 0 keeps free components without any known neighbour well posed.
    A = sp.csr_matrix(
        (
            np.concatenate([deg + 1e-6, -np.ones(len(r))]),
            (np.r_[np.arange(n), r], np.r_[np.arange(n), c]),
        ),
        shape=(n, n),
    )
    # Direct solve, all channels at once: the strips are narrow, so in reverse Cuthill-McKee
    # order the factor stays banded (SPD: no pivoting needed).
    perm = reverse_cuthill_mckee(A, symmetric_mode=True)
    lu = spla.splu(
        A[perm][:, perm].tocsc(), permc_spec="NATURAL", diag_pivot_thresh=0.0,
        options={"SymmetricMode": True},
    )  # fmt: skip
    sol = np.empty_like(rhs)
    sol[perm] = lu.solve(rhs[perm])
    out[fy, fx] = (img[fy, fx] + sol).astype(np.float32)
    log.debug("poisson_strip: %d free texels, %d seam texels", n, int(seam.sum()))
    return out
