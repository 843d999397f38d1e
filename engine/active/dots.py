"""Projected dot matrix: dot extraction, epipolar correspondence and triangulation.

Extraction: the dark-field image is binarised against a local background and a local peak
(far dots are weak, near ones saturate), blobs are labelled and each gets its intensity-weighted
sub-pixel centre of gravity.

Correspondence: each camera dot's ray, between the working depths z_min..z_max, projects into the
projector's (undistorted) image plane as a segment of its epipolar line; the projector dots near
that segment are its candidates, nearest first. A candidate is accepted only if the dot's 4
nearest camera neighbours are matched consistently with it: each neighbour's projector dot must
sit at the grid offset predicted from the camera displacement (the neighbour assumed at the same
depth); otherwise the next-nearest candidate is tried, and this repeats until no assignment
changes. Dots without a consistent candidate, and all but the most consistent claimant of a
projector dot, are rejected (a mismatch is worse than a missing dot). A group of linked matches
that agrees with itself is tested as a whole against the same group shifted by any grid step:
the shift leaves every neighbour consistent, so only the group's distances from its epipolar
lines, in units of the calibrated residual scale, tell the two apart; a group that the lines do
not prefer over every shift by a clear margin is rejected and reported as ambiguous, not
guessed. Triangulation: the closest point between the camera ray and the projector ray, keeping
the gap as a quality figure.

Metres; OpenCV camera frame; x_p = R x_c + T.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace

import cv2
import numba
import numpy as np
import numpy.typing as npt
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from engine.active.rays import ActiveRig, normalised_to_rays, projector_rays, triangulate
from engine.active.refine import RefineConfig, refine_points
from engine.camera import undistort_points
from engine.config import ExtractConfig, MatchConfig
from engine.errors import FrameError
from engine.geometry.colour import to_grey
from engine.geometry.fitting import Spots, robust_sigma
from engine.types import F64

log = logging.getLogger(__name__)

MATCHED, NO_CANDIDATE, INCONSISTENT, DUPLICATE = 0, 1, 2, 3
STATUS_NAMES = {
    MATCHED: "matched",
    NO_CANDIDATE: "no candidate",
    INCONSISTENT: "inconsistent",
    DUPLICATE: "duplicate",
}
_STRIDE = 3  # the image statistics are taken on every 3rd pixel of every 3rd row


def _mad(a: np.ndarray) -> float:
    """Robust standard deviation (scaled median absolute deviation) of an image's pixels,
    estimated on a regular subsample of them."""
    return robust_sigma(a[::_STRIDE, ::_STRIDE].ravel())


@dataclass(frozen=True)
class DotDetections:
    """Blobs found in a dot image.

    uv: Nx2 sub-pixel centres of gravity (pixels). area: N pixel counts. peak: N peak levels
    above the background (DN). noise: the estimated background noise sigma (DN). asymmetry: N
    distances (px) between each blob's plain and windowed centres of gravity (large for a dot
    cut by a crease or an edge, or merged with a glint's halo; zero without refinement).
    cov: Nx2x2 blob covariances (px^2) from the windowed second moments with the window divided
    out (NaN where that fails; None without refinement).
    """

    uv: F64
    area: npt.NDArray[np.int64]
    peak: F64
    noise: float
    asymmetry: F64 | None = None
    cov: F64 | None = None


@numba.njit(cache=True)
def _window_iterations(
    res: np.ndarray,
    labels: np.ndarray,
    ids: np.ndarray,
    uv: np.ndarray,
    sigma: float,
    r: int,
    iterations: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The windowed centroid iterations of every blob (numba: one small loop per blob).

    Returns:
        (Nx2 centres, Nx2 int rounded centres of the last window, N x (2r+1) x (2r+1) weights of
        the last window).
    """
    h, w = res.shape
    n = len(ids)
    k = 2 * r + 1
    c = uv.copy()
    ci = np.empty((n, 2), np.int64)
    wt = np.zeros((n, k, k))
    for b in range(n):
        for _ in range(iterations):
            cu, cv = int(np.rint(c[b, 0])), int(np.rint(c[b, 1]))
            ci[b, 0], ci[b, 1] = cu, cv
            sw = su = sv = 0.0
            for a in range(k):
                y = cv - r + a
                for e in range(k):
                    x = cu - r + e
                    wt[b, a, e] = 0.0
                    if x < 0 or x >= w or y < 0 or y >= h:
                        continue
                    lab = labels[y, x]
                    if lab != ids[b] and lab != 0:
                        continue
                    g = np.exp(-((x - c[b, 0]) ** 2 + (y - c[b, 1]) ** 2) / (2 * sigma**2))
                    v = g * res[y, x]
                    wt[b, a, e] = v
                    sw += v
                    su += v * x
                    sv += v * y
            if sw > 0 and abs(su / sw - uv[b, 0]) < r and abs(sv / sw - uv[b, 1]) < r:
                c[b, 0], c[b, 1] = su / sw, sv / sw
            else:
                c[b, 0], c[b, 1] = uv[b, 0], uv[b, 1]
    return c, ci, wt


def _windowed_centroid(
    res: np.ndarray, labels: np.ndarray, ids: np.ndarray, uv: F64, sigma: float, iterations: int = 5
) -> tuple[F64, F64]:
    """Refine centres by Gaussian-windowed centroids over each blob and the background around it.

    The window (sigma px, radius 3 sigma) follows the estimate; pixels of other blobs are masked
    out, so close neighbours do not pull the centre. A centre that moves more than the radius is
    kept at its plain centre of gravity.

    Returns:
        (Nx2 centres, Nx2x2 blob covariances: the windowed second moments about the centre with
        the Gaussian window divided out, NaN where they are not positive definite).
    """
    r = int(np.ceil(3 * sigma))
    off = np.arange(-r, r + 1)
    c, ci, wt = _window_iterations(
        np.ascontiguousarray(res, np.float64),
        np.ascontiguousarray(labels, np.int32),
        np.asarray(ids, np.int32),
        np.ascontiguousarray(uv, np.float64),
        float(sigma),
        r,
        iterations,
    )
    U = ci[:, 0, None, None] + off[None, None, :]
    V = ci[:, 1, None, None] + off[None, :, None]
    U, V = np.broadcast_arrays(U, V)
    # Second moments of the last window about the centre; a Gaussian blob's covariance S seen
    # through the window W = sigma^2 I has moments (S^-1 + W^-1)^-1.
    du = (U - c[:, 0, None, None]).reshape(len(c), -1)
    dv = (V - c[:, 1, None, None]).reshape(len(c), -1)
    wt = np.maximum(wt, 0).reshape(len(c), -1)
    sw = np.maximum(wt.sum(axis=1), 1e-300)
    m = (
        np.stack([np.sum(wt * du * du, 1), np.sum(wt * du * dv, 1), np.sum(wt * dv * dv, 1)], 1)
        / sw[:, None]
    )
    M = np.stack([m[:, [0, 1]], m[:, [1, 2]]], axis=1)
    det = M[:, 0, 0] * M[:, 1, 1] - M[:, 0, 1] ** 2
    ok = det > 1e-9
    inv = np.full_like(M, np.nan)
    inv[ok] = np.linalg.inv(M[ok]) - np.eye(2) / sigma**2
    det_i = inv[:, 0, 0] * inv[:, 1, 1] - inv[:, 0, 1] ** 2
    ok &= (det_i > 1e-12) & (inv[:, 0, 0] > 0)
    cov = np.full_like(M, np.nan)
    cov[ok] = np.linalg.inv(inv[ok])
    return c, cov


def irregular_blobs(
    det: DotDetections,
    ratio: float = 2.2,
    clearance_px: float = 12.0,
    k: int = 6,
    max_asymmetry_px: float = 0.4,
) -> npt.NDArray[np.bool_]:
    """Flag blobs unlike their neighbours (glints, merged dots) and the dots right beside them,
    and lopsided blobs (a spot cut by a crease or an edge: its centre is not the dot's).

    Args:
        det: the detections. ratio: a blob whose area or peak exceeds this multiple of its k
            nearest neighbours' median, or whose area is below that median over ratio**2
            (a fragment), is irregular. clearance_px: blobs this close to an
            irregular one are flagged too (its halo biases their centres).
        max_asymmetry_px: blobs whose plain and windowed centres differ by more are flagged.

    Returns:
        N mask of blobs to leave out of matching.
    """
    n = len(det.uv)
    lopsided = np.zeros(n, bool) if det.asymmetry is None else det.asymmetry > max_asymmetry_px
    if n <= k:
        return lopsided
    tree = cKDTree(det.uv)
    _, nb = tree.query(det.uv, k=k + 1)
    nb = nb[:, 1:]
    med_area = np.median(det.area[nb], axis=1)
    big = det.area > ratio * med_area
    small = det.area * ratio**2 < med_area  # a fragment (a dot cut by a silhouette)
    bright = det.peak > ratio * np.median(det.peak[nb], axis=1)
    bad = big | bright
    out = bad | small
    for i in np.flatnonzero(bad):
        out[tree.query_ball_point(det.uv[i], clearance_px)] = True
    return out | lopsided


def extract_dots(image: npt.ArrayLike, cfg: ExtractConfig | None = None) -> DotDetections:
    """Find the dots of a dark-field image with sub-pixel centres of gravity.

    Args:
        image: HxW grey or HxWx3 BGR uint8 image.
        cfg: extraction parameters.

    Returns:
        The DotDetections (possibly empty).
    """
    cfg = cfg or ExtractConfig()
    img = np.asarray(image)
    if img.ndim == 3:
        img = to_grey(img)
    if img.ndim != 2 or img.size == 0:
        raise FrameError(f"expected a grey or BGR image, got shape {np.shape(image)}")
    grey = img.astype(np.float32)
    # Background (dark field plus stray light) and its noise.
    kern = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (cfg.background_px, cfg.background_px))
    # (The opening of a uint8 image is exact in uint8, and four times faster than in float.)
    src = img if img.dtype == np.uint8 else grey
    bg = cv2.blur(
        cv2.morphologyEx(src, cv2.MORPH_OPEN, kern).astype(np.float32), (cfg.background_px,) * 2
    )
    res = grey - bg
    # The opening sits at the noise minima: re-centre on the dark field.
    res -= np.median(res[::_STRIDE, ::_STRIDE])
    noise = _mad(res) or 1.0
    # Binarise the dot-matched smoothed image against its own noise and the local peak (weak
    # far or grazing dots and saturated near ones alike).
    smooth = cv2.GaussianBlur(res, (0, 0), cfg.detect_sigma)
    noise_s = _mad(smooth) or noise
    peak = cv2.dilate(smooth, np.ones((cfg.window, cfg.window), np.uint8))
    thr = np.maximum(cfg.snr * noise_s, cfg.rel_threshold * peak)
    binary = (smooth > thr).astype(np.uint8)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(binary, connectivity=8)
    # Intensity-weighted centre of gravity of each blob.
    w = np.where(labels > 0, np.maximum(res, 0), 0).astype(np.float64).ravel()
    lab = labels.ravel()
    v, u = np.divmod(np.arange(lab.size), img.shape[1])
    sw = np.bincount(lab, w, n)
    su = np.bincount(lab, w * u, n)
    sv = np.bincount(lab, w * v, n)
    pk = np.zeros(n)
    inb = np.flatnonzero(lab)
    np.maximum.at(pk, lab[inb], np.maximum(res.ravel()[inb], 0))
    area = stats[:, cv2.CC_STAT_AREA]
    x0, y0 = stats[:, cv2.CC_STAT_LEFT], stats[:, cv2.CC_STAT_TOP]
    x1, y1 = x0 + stats[:, cv2.CC_STAT_WIDTH], y0 + stats[:, cv2.CC_STAT_HEIGHT]
    inside = (x0 > 0) & (y0 > 0) & (x1 < img.shape[1]) & (y1 < img.shape[0])
    keep = (np.arange(n) > 0) & (area >= cfg.min_area) & (area <= cfg.max_area) & (sw > 0)
    keep &= inside  # a blob cut by the image border has a biased centre
    cog = np.column_stack([su[keep] / sw[keep], sv[keep] / sw[keep]])
    uv, cov = cog, None
    if cfg.window_sigma > 0 and len(uv):
        uv, cov = _windowed_centroid(res, labels, np.flatnonzero(keep), cog, cfg.window_sigma)
    log.debug("extract_dots: %d blobs, %d kept, noise %.2f DN", n - 1, keep.sum(), noise)
    return DotDetections(
        uv=uv,
        area=area[keep].astype(np.int64),
        peak=pk[keep],
        noise=noise,
        asymmetry=np.linalg.norm(uv - cog, axis=1),
        cov=cov,
    )


# The reasons a found dot is not matched, as DotMatches.summary counts them: its status, and
# the second looks that leave it inconsistent (counted among the inconsistent too).
REJECTION_REASONS = (
    "no candidate",
    "inconsistent",
    "duplicate",
    "off surface",
    "small group",
    "off epipolar line",
    "ambiguous group",
)


@dataclass(frozen=True)
class DotMatches:
    """Correspondences and 3-D points of every camera dot (index i over the detections).

    cam_uv: Nx2 camera dots. proj_index: N matched projector dot (-1 if none). status: N codes
    (MATCHED, NO_CANDIDATE, INCONSISTENT, DUPLICATE). points: Nx3 triangulated points in the
    camera frame (NaN unless matched). gap: N ray gaps (metres, NaN unless matched).
    epipolar_px: N distance of the chosen projector dot from the epipolar segment (pixels).
    n_consistent: N consistent neighbours of the final assignment. candidates: NxK candidate
    projector dots (-1 padded). cam_rays: Nx3 unit camera rays. epipolar_uv: NxSx2 the epipolar
    segment z_min..z_max sampled in projector pixels (distorted), for display. creased: N
    matched dots whose neighbourhood spans a crease and that lie on neither clean side of it
    (left uncorrected). off_surface: N dots matched but rejected
    by the second pass as off their neighbours' surface (their status is INCONSISTENT).
    spot_sigma_px: the projector spot's Gaussian sigma (projector pixels) the second pass
    estimated from the blobs. small_group: N dots whose match was consistent with its neighbours
    but in a group of fewer than MatchConfig.min_island (status INCONSISTENT). off_line: N dots
    whose centre lay too far from its epipolar segment (MatchConfig.line_k; INCONSISTENT).
    ambiguous: N dots of a group the epipolar lines do not tell from a grid-step shift of it
    (MatchConfig.group_k; INCONSISTENT). groups: one entry per ambiguous group: its dots, the
    shift (columns, rows) nearest to it and the growth of its squared line distances under that
    shift (residual-scale units; negative: the shift fits the lines better).
    """

    cam_uv: F64
    proj_index: npt.NDArray[np.int64]
    status: npt.NDArray[np.int64]
    points: F64
    gap: F64
    epipolar_px: F64
    n_consistent: npt.NDArray[np.int64]
    candidates: npt.NDArray[np.int64]
    cam_rays: F64
    epipolar_uv: F64
    creased: npt.NDArray[np.bool_] | None = None
    off_surface: npt.NDArray[np.bool_] | None = None
    spot_sigma_px: float | None = None
    small_group: npt.NDArray[np.bool_] | None = None
    off_line: npt.NDArray[np.bool_] | None = None
    ambiguous: npt.NDArray[np.bool_] | None = None
    groups: tuple[dict, ...] = ()

    @property
    def matched(self) -> npt.NDArray[np.bool_]:
        """Mask of the matched camera dots."""
        return self.status == MATCHED

    def summary(self) -> dict:
        """Counts per status, of the off-surface, small-group and off-line rejections among
        the inconsistent ones, and ray-gap statistics (metres) of the matched dots."""
        g = self.gap[self.matched]
        out = {STATUS_NAMES[k]: int(np.sum(self.status == k)) for k in STATUS_NAMES}
        out["off surface"] = 0 if self.off_surface is None else int(self.off_surface.sum())
        out["small group"] = 0 if self.small_group is None else int(self.small_group.sum())
        out["off epipolar line"] = 0 if self.off_line is None else int(self.off_line.sum())
        out["ambiguous group"] = 0 if self.ambiguous is None else int(self.ambiguous.sum())
        out["ambiguous groups"] = list(self.groups)
        out["found"] = int(len(self.status))
        out["rejected"] = out["found"] - out["matched"]
        stats = {
            "mean": np.mean,
            "median": np.median,
            "p95": lambda a: np.percentile(a, 95),
            "max": np.max,
        }
        out["gap_m"] = {k: float(f(g)) if len(g) else None for k, f in stats.items()}
        return out


def _segment_distance(p: F64, a: F64, b: F64) -> F64:
    """Distances of points p (Mx2) from segments a->b (Nx2 each): NxM."""
    ab = b - a
    L2 = np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-30)
    ap = p[None, :, :] - a[:, None, :]
    s = np.clip(np.einsum("nmk,nk->nm", ap, ab) / L2[:, None], 0.0, 1.0)
    q = a[:, None, :] + s[..., None] * ab[:, None, :]
    return np.linalg.norm(p[None, :, :] - q, axis=2)


def _project_normalised(rig: ActiveRig, rays_c: F64, z: npt.ArrayLike) -> F64:
    """Projector normalised coordinates of camera rays [x, y, 1] scaled to depths z."""
    X = rays_c * np.asarray(z, float).reshape(-1, 1)
    xp = X @ rig.R.T + np.ravel(rig.T)
    return xp[:, :2] / xp[:, 2:]


def _grid_basis(rig: ActiveRig) -> F64:
    """Inverse local grid bases (Nx2x2): normalised projector offset -> (col, row) steps."""
    g = rig.dot_normalised.reshape(rig.dot_rows, rig.dot_cols, 2)
    dc = np.gradient(g, axis=1)
    dr = np.gradient(g, axis=0)
    B = np.stack([dc, dr], axis=-1).reshape(-1, 2, 2)  # columns: one col step, one row step
    return np.linalg.inv(B)


def _groups(
    nb: npt.NDArray[np.int64], link: npt.NDArray[np.bool_], ok: npt.NDArray[np.bool_]
) -> tuple[npt.NDArray[np.int64], F64]:
    """Groups of accepted matches: (N group label, each label's count of accepted matches).
    Two accepted matches are joined where one finds the other a consistent neighbour
    (link[i, j]: dot i's neighbour nb[i, j] sits at the grid offset i's depth predicts); groups
    are the connected components."""
    n = len(ok)
    i, j = np.nonzero(link & (nb >= 0) & ok[:, None])
    b = nb[i, j]
    keep = ok[b]
    A = coo_matrix((np.ones(int(keep.sum())), (i[keep], b[keep])), shape=(n, n)).tocsr()
    _, lab = connected_components(A, directed=False)
    return lab, np.bincount(lab, weights=ok.astype(float))


def _pair_segment_distance(p: F64, a: F64, b: F64) -> F64:
    """Distances of points p (...x2) from segments a->b (...x2, broadcast with p)."""
    ab = b - a
    L2 = np.maximum(np.sum(ab * ab, axis=-1), 1e-30)
    s = np.clip(np.sum((p - a) * ab, axis=-1) / L2, 0.0, 1.0)
    return np.linalg.norm(p - (a + s[..., None] * ab), axis=-1)


def _ambiguous_groups(
    rig: ActiveRig,
    ok: npt.NDArray[np.bool_],
    lab: npt.NDArray[np.int64],
    proj: npt.NDArray[np.int64],
    a: F64,
    b: F64,
    d0: F64,
    cfg: MatchConfig,
    noise: F64,
) -> tuple[npt.NDArray[np.bool_], tuple[dict, ...]]:
    """The accepted matches whose group the epipolar lines do not tell from a grid-step shift
    of it (N mask), and a record of each such group (MatchConfig.group_k).

    Each group's assigned dots are moved by every shift (dc, dr); the growth of the group's
    squared distances (pixels) from its dots' epipolar segments, over the residual scale
    squared, must exceed group_k^2 for every shift that keeps half the group on the matrix. The
    scale is each dot's own: the rig's calibrated residual (None: unknown, not used) and the
    dot's centre noise, in quadrature. noise (N): each dot's relative centre noise (its
    background noise over its peak); the scan's robust spread of its matches' signed distances
    across their lines, each over its dot's noise, sets its unit. A dim dot's centre is several
    times noisier than a bright one's: one scale for all would count a dim group's scatter as
    evidence against a shift that runs almost along its lines (a grid turned a few degrees) and
    keep a group one column off."""
    fp, cols, rows = rig.projector.fx, rig.dot_cols, rig.dot_rows
    idx = np.flatnonzero(ok)
    ab = b[idx] - a[idx]
    q = rig.dot_normalised[proj[idx]] - a[idx]
    signed = (ab[:, 0] * q[:, 1] - ab[:, 1] * q[:, 0]) / np.linalg.norm(ab, axis=1) * fp
    cal = rig.calib_sigma_px or 0.0
    w = noise[idx] / max(float(np.median(noise[idx])), 1e-12)
    scale = np.hypot(cal, robust_sigma(signed / w) * w)  # M: each dot's own, px
    dc, dr = np.meshgrid(
        np.arange(-cfg.shift_cols, cfg.shift_cols + 1),
        np.arange(-cfg.shift_rows, cfg.shift_rows + 1),
    )
    shifts = np.column_stack([dc.ravel(), dr.ravel()])
    shifts = shifts[np.any(shifts != 0, axis=1)]
    c, r = proj[idx] % cols, proj[idx] // cols
    sc, sr = c[:, None] + shifts[:, 0], r[:, None] + shifts[:, 1]  # M x S shifted dots
    inside = (sc >= 0) & (sc < cols) & (sr >= 0) & (sr < rows)
    alt = np.where(inside, sr * cols + sc, 0)
    dist = _pair_segment_distance(rig.dot_normalised[alt], a[idx, None], b[idx, None]) * fp
    grow = (
        np.where(inside, dist**2 - d0[idx, None] ** 2, 0.0) / np.maximum(scale, 1e-9)[:, None] ** 2
    )
    g = lab[idx]
    ug, gi = np.unique(g, return_inverse=True)
    total = np.zeros((len(ug), len(shifts)))
    count = np.zeros((len(ug), len(shifts)))
    np.add.at(total, gi, grow)
    np.add.at(count, gi, inside)
    size = np.bincount(gi, minlength=len(ug))
    total = np.where(count >= 0.5 * size[:, None], total, np.inf)
    worst = np.argmin(total, axis=1)
    margin = total[np.arange(len(ug)), worst]
    bad = margin <= cfg.group_k**2
    out = np.zeros(len(ok), bool)
    out[idx] = bad[gi]
    groups = tuple(
        {
            "dots": int(size[k]),
            "shift": [int(v) for v in shifts[worst[k]]],
            "margin": round(float(margin[k]), 2),
        }
        for k in np.flatnonzero(bad)
    )
    if groups:
        log.debug(
            "match_dots: %d ambiguous groups (scale %.3f px median)", len(groups), np.median(scale)
        )
    return out, groups


def match_dots(
    rig: ActiveRig,
    cam_uv: npt.ArrayLike,
    cfg: MatchConfig | None = None,
    noise: npt.ArrayLike | None = None,
) -> DotMatches:
    """Match camera dots to projector dots and triangulate them.

    Args:
        rig: the calibrated active rig. cam_uv: Nx2 camera dot centres (pixels).
        cfg: correspondence parameters.
        noise: N relative centre noise of each dot (`dot_noise`: background noise over peak),
            for the group test's per-dot scale; None: all dots alike.

    Returns:
        The DotMatches, one entry per camera dot.
    """
    cfg = cfg or MatchConfig()
    uv = np.asarray(cam_uv, float).reshape(-1, 2)
    n, m = len(uv), len(rig.dots)
    noise = np.ones(n) if noise is None else np.asarray(noise, float).reshape(-1)
    if len(noise) != n or not np.all(np.isfinite(noise) & (noise > 0)):
        raise FrameError(f"dot noise: expected {n} positive finite values, got {noise.shape}")
    cols = rig.dot_cols
    grid = np.column_stack([np.arange(m) % cols, np.arange(m) // cols])
    xc = undistort_points(rig.camera, uv) if n else np.zeros((0, 2))
    rc = np.column_stack([xc, np.ones(n)])  # camera rays [x, y, 1]
    # Epipolar segments between the working depths, and the projector dots near them.
    a = _project_normalised(rig, rc, np.full(n, cfg.z_min))
    b = _project_normalised(rig, rc, np.full(n, cfg.z_max))
    fp = rig.projector.fx
    K = cfg.max_candidates
    cand = np.full((n, K), -1, np.int64)
    cdist = np.full((n, K), np.inf)
    if n:
        dist = _segment_distance(rig.dot_normalised, a, b) * fp
        order = np.argsort(dist, axis=1)[:, :K]
        dd = np.take_along_axis(dist, order, axis=1)
        ok = dd <= cfg.epipolar_tol_px
        cand[ok] = order[ok]
        cdist[ok] = dd[ok]
    # Triangulate every (dot, candidate) pair: its depth predicts the neighbours' offsets.
    o_p, d_all = projector_rays(rig)
    d_c = normalised_to_rays(xc)
    valid = cand >= 0
    ia, ik = np.nonzero(valid)
    zc = np.full((n, K), np.nan)
    if len(ia):
        X, _, _, _ = triangulate(np.zeros(3), d_c[ia], o_p, d_all[cand[ia, ik]])
        zc[ia, ik] = X[:, 2]
    # Camera neighbours: the nearest dots within reach of each dot.
    nb = np.full((n, cfg.neighbours), -1, np.int64)
    if n > 1:
        kq = min(cfg.neighbours + 1, n)
        dnb, inb = cKDTree(uv).query(uv, k=kq)
        reach = cfg.neighbour_reach * dnb[:, 1:2]
        inb = np.where(dnb <= reach, inb, -1)[:, 1:]
        nb[:, : inb.shape[1]] = inb
    # Predicted grid offset of each neighbour for each candidate of each dot: NxKxNBx2.
    Binv = _grid_basis(rig)
    pred = np.full((n, K, cfg.neighbours, 2), np.nan)
    for j in range(cfg.neighbours):
        nj = nb[:, j]
        sel = valid & (nj >= 0)[:, None]
        ia, ik = np.nonzero(sel)
        if not len(ia):
            continue
        qb = _project_normalised(rig, rc[nj[ia]], zc[ia, ik])
        c = cand[ia, ik]
        off = qb - rig.dot_normalised[c]
        pred[ia, ik, j] = np.einsum("nij,nj->ni", Binv[c], off)
    choice = np.where(valid[:, 0], 0, -1)

    def consistency(ch: npt.NDArray[np.int64]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Consistent and inconsistent neighbour counts of every candidate, given choices ch,
        and which neighbours agree (NxKxNB)."""
        assigned = np.where(ch >= 0, cand[np.arange(n), np.maximum(ch, 0)], -1)
        g_nb = np.where((nb >= 0)[..., None], grid[np.maximum(assigned[np.maximum(nb, 0)], 0)], 0)
        has = (nb >= 0) & (assigned[np.maximum(nb, 0)] >= 0)
        dg = g_nb[:, None, :, :] - grid[np.maximum(cand, 0)][:, :, None, :]
        err = np.max(np.abs(pred - dg), axis=3)
        nonzero = np.any(dg != 0, axis=3)
        good = has[:, None, :] & nonzero & (err <= cfg.grid_tol)
        bad = has[:, None, :] & ~good
        return good.sum(axis=2) * valid, bad.sum(axis=2) * valid, good

    def accepted(good: np.ndarray, bad: np.ndarray) -> np.ndarray:
        return valid & (good >= cfg.min_consistent) & (good >= bad)

    # Relabel: dots whose current candidate is not accepted take their first accepted one.
    rows = np.arange(n)
    rounds = 0
    for rounds in range(1, cfg.iterations + 1):  # noqa: B007 (logged below)
        good, bad, _ = consistency(choice)
        acc = accepted(good, bad)
        cur_ok = (choice >= 0) & acc[rows, np.maximum(choice, 0)]
        first = np.where(acc.any(axis=1), np.argmax(acc, axis=1), -1)
        change = ~cur_ok & (first >= 0) & (first != choice)
        if not change.any():
            break
        choice = np.where(change, first, choice)
    log.debug("match_dots: relabelling stopped after %d rounds", rounds)
    good, bad, links = consistency(choice)
    acc = accepted(good, bad)
    ch = np.maximum(choice, 0)
    status = np.full(n, INCONSISTENT, np.int64)
    status[~valid[:, 0]] = NO_CANDIDATE
    ok = (choice >= 0) & acc[rows, ch]
    small = np.zeros(n, bool)
    ambiguous, groups = np.zeros(n, bool), ()
    if ok.any():
        lab, size = _groups(nb, links[rows, ch], ok)
        if cfg.min_island > 1:
            small = ok & (size[lab] < cfg.min_island)
            ok &= ~small
        # A group shifted by a grid step stays self-consistent: only its lines tell.
        if cfg.group_k > 0 and ok.sum() >= 10:
            ambiguous, groups = _ambiguous_groups(
                rig, ok, lab, np.where(ok, cand[rows, ch], -1), a, b, cdist[rows, ch], cfg, noise
            )
            ok &= ~ambiguous
    off_line = np.zeros(n, bool)
    if cfg.line_k > 0 and ok.sum() >= 10:
        e = cdist[rows, ch]
        off_line = ok & (e > float(np.median(e[ok])) + cfg.line_k * robust_sigma(e[ok]))
        ok &= ~off_line
    status[ok] = MATCHED
    proj = np.where(ok, cand[rows, ch], -1)
    n_good = good[rows, ch]
    # One camera dot per projector dot: keep the most consistent, then the nearest to its line.
    for p in np.unique(proj[proj >= 0]):
        claim = np.flatnonzero(proj == p)
        if len(claim) > 1:
            best = claim[np.lexsort((cdist[claim, ch[claim]], -n_good[claim]))[0]]
            lose = claim[claim != best]
            status[lose] = DUPLICATE
            proj[lose] = -1
    # Triangulate the matches: closest point between camera and projector rays.
    pts = np.full((n, 3), np.nan)
    gap = np.full(n, np.nan)
    mk = proj >= 0
    if mk.any():
        X, g, _, _ = triangulate(np.zeros(3), d_c[mk], o_p, d_all[proj[mk]])
        pts[mk], gap[mk] = X, g
    epi = np.where(mk, cdist[rows, ch], np.nan)
    zs = np.geomspace(cfg.z_min, cfg.z_max, 8)
    seg = np.stack([_project_normalised(rig, rc, np.full(n, z)) for z in zs], axis=1)
    epi_uv = _distort(rig, seg.reshape(-1, 2)).reshape(n, len(zs), 2)
    return DotMatches(
        cam_uv=uv,
        proj_index=proj,
        status=status,
        points=pts,
        gap=gap,
        epipolar_px=epi,
        n_consistent=np.where(mk, n_good, 0),
        candidates=cand,
        cam_rays=d_c,
        epipolar_uv=epi_uv,
        small_group=small,
        off_line=off_line,
        ambiguous=ambiguous,
        groups=groups,
    )


def _distort(rig: ActiveRig, xy: F64) -> F64:
    """Projector pixels of normalised projector coordinates (its distortion model)."""
    X = np.column_stack([xy, np.ones(len(xy))])
    uv, _ = cv2.projectPoints(
        X.reshape(-1, 1, 3),
        np.zeros(3),
        np.zeros(3),
        rig.projector.K,
        np.asarray(rig.projector.D, float),
    )
    return uv.reshape(-1, 2)


def average_frames(frames: list[npt.ArrayLike], names: list[str] | None = None) -> np.ndarray:
    """The mean of a burst of frames of a still scene, for `scan`: the dot centres' noise falls
    as 1/sqrt(frames), and dots too dim to find in one frame come out of the noise.

    Args:
        frames: one or more HxW grey or HxWx3 BGR images of one size (uint8 or float).
        names: what the errors call each frame (e.g. its file; default "frame i").

    Returns:
        HxW float32 grey mean image (for one frame, that frame as float32 grey).

    Raises:
        FrameError: no frames, or a frame whose size or kind differs from the first.
    """
    if len(frames) == 0:
        raise FrameError("no frames to average")
    names = names or [f"frame {i}" for i in range(len(frames))]
    acc = None
    for name, f in zip(names, frames, strict=True):
        a = np.asarray(f)
        if a.ndim == 3 and a.shape[2] == 3:
            a = to_grey(a)
        if a.ndim != 2 or a.size == 0:
            raise FrameError(f"{name}: expected a grey or BGR image, got shape {np.shape(f)}")
        if acc is None:
            acc = a.astype(np.float64)
        elif a.shape != acc.shape:
            raise FrameError(
                f"a burst's frames must have one size: {name} is {a.shape[1]}x{a.shape[0]}, "
                f"{names[0]} is {acc.shape[1]}x{acc.shape[0]}"
            )
        else:
            acc += a
    return (acc / len(frames)).astype(np.float32)


BURST_SURFACE_TOL = 0.45e-3  # metres at one frame, over sqrt(frames); never under 0.1 mm
BURST_CREASE_TOL = 2.5  # a crease dot's tolerance, in units of the burst's surface tolerance


def dot_noise(det: DotDetections) -> F64:
    """Each blob's relative centre noise: the background noise over its peak (N). A centre's
    error grows as the dot dims (read-noise-limited: as 1/peak); match_dots scales it."""
    return max(float(det.noise), 1e-6) / np.maximum(np.asarray(det.peak, float), 1e-6)


def burst_refine(frames: int, base: RefineConfig | None = None) -> RefineConfig:
    """The second pass for the mean of a burst of `frames` frames. With the noise down by
    sqrt(frames), a dot more than BURST_SURFACE_TOL / sqrt(frames) (0.16 mm at 8 frames, at
    least 0.1 mm) off its own neighbours' surface is a spot cut by an edge or a crease, not
    noise, and is rejected; a crease dot only beyond BURST_CREASE_TOL times that from its
    quadric and from every clean face beside it (RefineConfig.surface_tol, strict_smooth,
    crease_tol). One frame keeps the default (no such check).

    Args:
        frames: frames in the burst.
        base: the configured second pass (the config's [dots.refine]); the values it sets
            itself are kept, the others follow the burst (None: the defaults).
    """
    base = base or RefineConfig()
    if frames <= 1:
        return base
    tol = max(0.1e-3, BURST_SURFACE_TOL / np.sqrt(frames))
    burst = {"surface_tol": tol, "strict_smooth": True, "crease_tol": BURST_CREASE_TOL * tol}
    return base.model_copy(
        update={k: v for k, v in burst.items() if k not in base.model_fields_set}
    )


def scan(
    image: npt.ArrayLike,
    rig: ActiveRig,
    extract: ExtractConfig | None = None,
    match: MatchConfig | None = None,
    min_dots: int = 8,
    refine: RefineConfig | None = None,
) -> tuple[DotDetections, DotMatches, npt.NDArray[np.bool_]]:
    """Extract, match, triangulate and refine the dots of one image.

    After matching, each matched dot is corrected for its expected shape on its local surface and
    re-triangulated, and points off their neighbours' surface are rejected as inconsistent and
    flagged off_surface (engine.active.refine).

    Args:
        image: the camera image (grey or BGR uint8, or a burst's float mean from
            `average_frames`) of the projected dots.
        rig: the calibrated active rig (its camera size must match the image).
        extract/match/refine: stage parameters. min_dots: fewest dots to attempt matching.

    Returns:
        (detections, matches of the regular blobs, irregular mask over the detections): the
        matches index the detections where the mask is False.

    Raises:
        FrameError: wrong image size, or fewer than min_dots dots found.
    """
    extract = extract or ExtractConfig()
    img = np.asarray(image)
    if img.shape[:2] != (rig.camera.height, rig.camera.width):
        raise FrameError(
            f"image is {img.shape[1]}x{img.shape[0]}; the rig's camera is "
            f"{rig.camera.width}x{rig.camera.height}"
        )
    det = extract_dots(img, extract)
    if len(det.uv) < min_dots:
        raise FrameError(
            f"only {len(det.uv)} dots found; need at least {min_dots} "
            "(is the projector on and the target in view?)"
        )
    irregular = irregular_blobs(det)
    m = match_dots(rig, det.uv[~irregular], match, dot_noise(det)[~irregular])
    # Second pass over the matched dots: shape correction, re-triangulation, surface check.
    mk = np.flatnonzero(m.matched)
    cov = None if det.cov is None else det.cov[~irregular][mk]
    ref = refine_points(
        rig, m.cam_uv[mk], m.proj_index[mk], m.points[mk], cov, extract.window_sigma, refine
    )
    points, gap, status, proj = m.points.copy(), m.gap.copy(), m.status.copy(), m.proj_index.copy()
    points[mk], gap[mk] = ref.points, ref.gap
    cam_rays = m.cam_rays.copy()
    cam_rays[mk] = ref.cam_rays
    off = mk[ref.rejected]
    crease = np.zeros(len(status), bool)
    crease[mk[ref.creased & ~ref.rejected]] = True
    off_surface = np.zeros(len(status), bool)
    off_surface[off] = True
    status[off], proj[off] = INCONSISTENT, -1
    points[off], gap[off] = np.nan, np.nan
    m = replace(
        m,
        points=points,
        gap=gap,
        status=status,
        proj_index=proj,
        cam_rays=cam_rays,
        epipolar_px=np.where(proj >= 0, m.epipolar_px, np.nan),
        n_consistent=np.where(proj >= 0, m.n_consistent, 0),
        creased=crease,
        off_surface=off_surface,
        spot_sigma_px=float(ref.spot_sigma_px),
    )
    return det, m, irregular


SPOT_REACH = 2.5  # spot sigmas: the reach of a spot, for the crease test of the plane fits


def spots(rig: ActiveRig, m: DotMatches, reach: float = SPOT_REACH) -> Spots | None:
    """The projector spots of a scan's matched points (their rows in m.points[m.matched]), for
    fitting.fit_planes: the projector centre, each dot's ray, and the cone of `reach` spot
    sigmas (the sigma the scan estimated, over the projector's focal length). None when the
    scan could not estimate the spot size (too few dots on smooth surfaces)."""
    sigma = m.spot_sigma_px
    if sigma is None or not np.isfinite(sigma):
        return None
    o, d = projector_rays(rig, m.proj_index[m.matched])
    return Spots(o, d, float(np.arctan(reach * sigma / rig.projector.K[0, 0])))
