"""Dense stereo depth for keyframes on rectified pairs.

The default matcher ("lrfill") first matches a quarter-size copy of the pair to find the
disparity range the scene really spans, then runs OpenCV's semi-global matcher over that range
in both directions on images padded by the search range (so the left border gets disparities
too), keeps only the left-right consistent pixels, fills the holes from the background side
along each scanline (occlusions belong to the farther surface) and cleans the filled pixels and
the disparity edges with a colour-guided weighted median (a numba kernel over a sparse window)
that keeps the sub-pixel value wherever the median agrees with it. The OpenCV baseline
(SGBM + WLS, `peer_sgbm_wls`) is kept for comparison and as the "sgbm_wls" method.

Disparity is in pixels of the rectified left image (left reference view), NaN where unknown.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numba
import numpy as np
import numpy.typing as npt

from engine.camera import Rectification
from engine.config import StereoDepthConfig
from engine.errors import FrameError
from engine.geometry.colour import to_grey
from engine.types import DepthMap

log = logging.getLogger(__name__)

F32 = npt.NDArray[np.float32]

# confidence given to pixels the left-right check rejected and the fill supplied
_FILLED_CONFIDENCE = 0.3
# the range preview: downscale factor, share of its pixels that must be matched, percentiles kept
_PREVIEW_SCALE = 4
_PREVIEW_MIN_VALID = 0.2
_PREVIEW_PERCENTILES = (1.0, 99.5)
# margin in full-resolution pixels added on both sides of the previewed range
_PREVIEW_MARGIN = 8.0
# preview columns at the right border left out of the range
_PREVIEW_RIGHT_BORDER = 4
# disparity quantum of the weighted median's histogram, as a share of the search range
_MEDIAN_BINS = 256


def peer_sgbm_wls(left: np.ndarray, right: np.ndarray, num_disp: int) -> F32:
    """The OpenCV baseline: SGBM (3-way) + ximgproc WLS filter, exactly as benchmarked.

    Args:
        left: rectified left image, uint8 BGR or grey.
        right: rectified right image, same size and type.
        num_disp: disparity search range in pixels (multiple of 16).

    Returns:
        HxW float32 disparity in pixels as the WLS filter returns it (the left border where
        SGBM found nothing holds -1, i.e. is a hole for `disparity_metrics`).
    """
    left_matcher = cv2.StereoSGBM_create(
        minDisparity=0,
        numDisparities=num_disp,
        blockSize=5,
        P1=8 * 3 * 25,
        P2=32 * 3 * 25,
        uniquenessRatio=10,
        speckleWindowSize=100,
        speckleRange=2,
        disp12MaxDiff=1,
        mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    )
    right_matcher = cv2.ximgproc.createRightMatcher(left_matcher)
    disp_l = left_matcher.compute(left, right)
    disp_r = right_matcher.compute(right, left)
    wls = cv2.ximgproc.createDisparityWLSFilter(left_matcher)
    wls.setLambda(8000.0)
    wls.setSigmaColor(1.5)
    out = wls.filter(disp_l, left, disparity_map_right=disp_r)
    return out.astype(np.float32) / 16.0


def _sgbm(
    min_disp: int, num_disp: int, block: int, channels: int, cfg: StereoDepthConfig
) -> cv2.StereoSGBM:
    area = channels * block * block
    return cv2.StereoSGBM_create(
        minDisparity=min_disp,
        numDisparities=num_disp,
        blockSize=block,
        P1=cfg.p1_per_px * area,
        P2=cfg.p2_per_px * area,
        uniquenessRatio=cfg.uniqueness_ratio,
        speckleWindowSize=0,
        disp12MaxDiff=-1,
        mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    )


def _padded_disparity(sgbm: cv2.StereoSGBM, ref: np.ndarray, other: np.ndarray, pad: int) -> F32:
    """Disparity of `ref` against `other` (other lies to the right), with `pad` columns of
    replicated border on the left so the first columns are matched too; NaN where SGBM failed."""
    ref_p = cv2.copyMakeBorder(ref, 0, 0, pad, 0, cv2.BORDER_REPLICATE)
    oth_p = cv2.copyMakeBorder(other, 0, 0, pad, 0, cv2.BORDER_REPLICATE)
    d = sgbm.compute(ref_p, oth_p)[:, pad:].astype(np.float32) / 16.0
    d[d < sgbm.getMinDisparity()] = np.nan
    return d


def _search_range(
    left: np.ndarray, right: np.ndarray, num_disp: int, cfg: StereoDepthConfig
) -> tuple[int, int]:
    """(min disparity, number of disparities) the pair needs, from SGBM on a quarter-size copy:
    the previewed 1st..99.5th percentile widened by a margin, within [0, num_disp); the full
    range when the preview matched too few pixels or the range would not shrink."""
    f = _PREVIEW_SCALE
    small = [
        cv2.resize(im, None, fx=1 / f, fy=1 / f, interpolation=cv2.INTER_AREA)
        for im in (left, right)
    ]
    pd = max(16, int(np.ceil(num_disp / f / 16.0)) * 16)
    channels = 1 if left.ndim == 2 else 3
    d = _padded_disparity(_sgbm(0, pd, 3, channels, cfg), small[0], small[1], pd)
    # the left border columns see only the replicated padding and SGBM zeroes the last
    # columns: leave both out
    d = d[:, min(pd, d.shape[1] // 2) : -_PREVIEW_RIGHT_BORDER]
    v = d[np.isfinite(d)]
    if v.size < _PREVIEW_MIN_VALID * d.size:
        return 0, num_disp
    lo_p, hi_p = np.percentile(v, _PREVIEW_PERCENTILES) * f
    lo = max(0, int(np.floor(lo_p - _PREVIEW_MARGIN)))
    hi = min(num_disp, int(np.ceil(hi_p + _PREVIEW_MARGIN)))
    n = int(np.ceil(max(hi - lo, 1) / 16.0)) * 16
    if n >= num_disp:
        return 0, num_disp
    # a preview beyond the range (lo over hi) keeps the search inside [0, num_disp) too
    return min(lo, num_disp - n), n


def _lr_consistent(disp_l: F32, disp_r: F32, max_diff: float) -> npt.NDArray[np.bool_]:
    """True where the left disparity lands on a right pixel whose disparity agrees."""
    h, w = disp_l.shape
    x = np.arange(w, dtype=np.float32)[None, :]
    xr = np.floor(x - np.nan_to_num(disp_l, nan=0.0) + 0.5).astype(np.int64)
    inside = np.isfinite(disp_l) & (xr >= 0)
    dr = np.take_along_axis(disp_r, np.clip(xr, 0, w - 1), axis=1)
    with np.errstate(invalid="ignore"):
        return inside & (np.abs(dr - disp_l) <= max_diff)


@numba.njit(parallel=True, cache=True)
def _fill_background(disp: F32) -> F32:
    """Fill NaN runs of each row with the smaller (farther) of the nearest valid values to the
    left and right; a row without any valid pixel stays NaN."""
    h, w = disp.shape
    out = disp.copy()
    for y in numba.prange(h):
        # nearest valid value at or left of each pixel (inf if none)
        left = np.full(w, np.inf, np.float32)
        last = np.float32(np.inf)
        for x in range(w):
            if np.isfinite(disp[y, x]):
                last = disp[y, x]
            left[x] = last
        # sweep back from the right, taking the smaller of the two sides
        last = np.float32(np.inf)
        for x in range(w - 1, -1, -1):
            if np.isfinite(disp[y, x]):
                last = disp[y, x]
            else:
                v = min(last, left[x])
                out[y, x] = v if np.isfinite(v) else np.nan
    return out


@numba.njit(parallel=True, fastmath=True, cache=True)
def _median_kernel(guide, disp, ys, xs, radius, step, lut, lo, quantum, nbins):
    """Weighted median of `disp` around each (ys[k], xs[k]) over every `step`-th pixel of a
    (2 radius + 1)^2 window, weights lut[dB] lut[dG] lut[dR] of the guide's colour difference;
    the result is the weighted mean of the values in the median's histogram bin."""
    h, w = disp.shape
    out = np.empty(ys.shape[0], np.float32)
    inv_q = np.float32(1.0 / quantum)
    for k in numba.prange(ys.shape[0]):
        y = ys[k]
        x = xs[k]
        y0, y1 = max(0, y - radius), min(h, y + radius + 1)
        x0, x1 = max(0, x - radius), min(w, x + radius + 1)
        hist = np.zeros(nbins, np.float32)
        vsum = np.zeros(nbins, np.float32)
        c0 = np.int32(guide[y, x, 0]) - 255
        c1 = np.int32(guide[y, x, 1]) - 255
        c2 = np.int32(guide[y, x, 2]) - 255
        total = np.float32(0.0)
        # weighted histogram of the window's disparities
        for yy in range(y0, y1, step):
            for xx in range(x0, x1, step):
                d = disp[yy, xx]
                if not d >= lo:
                    continue
                wt = (
                    lut[np.int32(guide[yy, xx, 0]) - c0]
                    * lut[np.int32(guide[yy, xx, 1]) - c1]
                    * lut[np.int32(guide[yy, xx, 2]) - c2]
                )
                b = min(np.int32((d - lo) * inv_q + np.float32(0.5)), nbins - 1)
                hist[b] += wt
                vsum[b] += wt * d
                total += wt
        out[k] = disp[y, x]
        # the bin where the cumulative weight passes half the total
        acc = np.float32(0.0)
        for b in range(nbins):
            acc += hist[b]
            if total > 0 and acc >= 0.5 * total:
                out[k] = vsum[b] / hist[b]
                break
    return out


def _median_targets(filled: F32, consistent: npt.NDArray[np.bool_]) -> npt.NDArray[np.bool_]:
    """Pixels the weighted median revisits: those the fill supplied and those next to a jump of
    more than 1 px, dilated by 2 px (elsewhere the median agrees with SGBM anyway)."""
    kernel = np.ones((3, 3), np.uint8)
    jump = cv2.morphologyEx(np.nan_to_num(filled), cv2.MORPH_GRADIENT, kernel) > 1.0
    targets = (~consistent | jump).astype(np.uint8)
    return cv2.dilate(targets, np.ones((5, 5), np.uint8)) > 0


def _weighted_median(
    guide: np.ndarray,
    disp: F32,
    targets: npt.NDArray[np.bool_],
    lo: float,
    num_disp: int,
    cfg: StereoDepthConfig,
) -> F32:
    """Colour-guided weighted median of `disp` at the `targets` pixels (disparities in
    [lo, lo + num_disp)); where the median is within one histogram bin of the input the
    sub-pixel input value is kept."""
    if guide.ndim == 2:
        guide = cv2.cvtColor(guide, cv2.COLOR_GRAY2BGR)
    ys, xs = np.nonzero(targets)
    quantum = num_disp / (_MEDIAN_BINS - 1)
    diff = np.arange(-255, 256, dtype=np.float32)
    lut = np.exp(-diff * diff / (2.0 * cfg.median_sigma**2)).astype(np.float32)
    med = _median_kernel(
        guide,
        disp,
        ys.astype(np.int32),
        xs.astype(np.int32),
        cfg.median_radius,
        cfg.median_step,
        lut,
        np.float32(lo),
        quantum,
        _MEDIAN_BINS + 1,
    )
    cur = disp[ys, xs]
    out = disp.copy()
    out[ys, xs] = np.where(np.abs(med - cur) <= quantum, cur, med)
    return out


def _texture(grey: np.ndarray) -> F32:
    """Local texture in 0..1: 5x5 standard deviation of grey levels over 8."""
    g = grey.astype(np.float32)
    mean = cv2.blur(g, (5, 5))
    var = np.maximum(cv2.blur(g * g, (5, 5)) - mean * mean, 0.0)
    return np.clip(np.sqrt(var) / 8.0, 0.0, 1.0).astype(np.float32)


@dataclass
class StereoMatcher:
    """A configured dense matcher; build it with `make_stereo_matcher`."""

    cfg: StereoDepthConfig

    def compute(self, left_rect: np.ndarray, right_rect: np.ndarray) -> tuple[F32, F32]:
        """Dense disparity of the left view.

        Args:
            left_rect: rectified left image, uint8 BGR (HxWx3) or grey (HxW).
            right_rect: rectified right image of the same size and type.

        Returns:
            (disparity, confidence): HxW float32 disparity in pixels (NaN unknown) and HxW
            float32 confidence in [0, 1] (0 where disparity is NaN).
        """
        left, right = _check_pair(left_rect, right_rect)
        num_disp = int(np.ceil(self.cfg.max_disparity / 16.0) * 16)
        grey = to_grey(left)
        if self.cfg.method == "sgbm_wls":
            disp = peer_sgbm_wls(left, right, num_disp)
            disp[disp < 0] = np.nan
            conf = np.where(np.isfinite(disp), 0.5 + 0.5 * _texture(grey), 0.0)
            return disp, conf.astype(np.float32)
        channels = 1 if left.ndim == 2 else 3
        # the disparity range the scene needs, from a quarter-size preview
        lo, n = (
            _search_range(left, right, num_disp, self.cfg)
            if self.cfg.range_preview
            else (0, num_disp)
        )
        sgbm = _sgbm(lo, n, self.cfg.lrfill_block_size, channels, self.cfg)
        # match left->right and right->left (mirrored so the right view is the reference)
        disp_l = _padded_disparity(sgbm, left, right, lo + n)
        disp_r = _padded_disparity(sgbm, cv2.flip(right, 1), cv2.flip(left, 1), lo + n)
        disp_r = np.ascontiguousarray(disp_r[:, ::-1])
        # keep only left-right consistent pixels
        consistent = _lr_consistent(disp_l, disp_r, self.cfg.lr_max_diff)
        sparse = np.where(consistent, disp_l, np.nan).astype(np.float32)
        # fill holes from the background side, then a colour-guided weighted median at the
        # filled pixels and the disparity edges
        filled = _fill_background(sparse)
        targets = _median_targets(filled, consistent)
        disp = _weighted_median(left, filled, targets, lo, n, self.cfg)
        # confidence: LR consistency (kept by the median) times texture
        with np.errstate(invalid="ignore"):
            agrees = consistent & (np.abs(disp - disp_l) <= self.cfg.lr_max_diff)
        conf = np.where(agrees, 1.0, _FILLED_CONFIDENCE) * (0.5 + 0.5 * _texture(grey))
        conf[~np.isfinite(disp)] = 0.0
        return disp, conf.astype(np.float32)


def _check_pair(left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    left = np.asarray(left)
    right = np.asarray(right)
    if left.shape != right.shape:
        raise FrameError(f"stereo pair sizes differ: left {left.shape}, right {right.shape}")
    if left.dtype != np.uint8 or left.ndim not in (2, 3):
        raise FrameError(f"expected uint8 BGR or grey images, got {left.dtype} {left.shape}")
    return np.ascontiguousarray(left), np.ascontiguousarray(right)


def make_stereo_matcher(cfg: StereoDepthConfig) -> StereoMatcher:
    """Build the dense matcher of the depth stage.

    Args:
        cfg: the depth stage's config (method, max_disparity, penalties, median window).

    Returns:
        a StereoMatcher whose `compute(left_rect, right_rect)` gives (disparity, confidence).
    """
    return StereoMatcher(cfg)


def depth_from_stereo(
    left_rect: np.ndarray, right_rect: np.ndarray, rect: Rectification, matcher: StereoMatcher
) -> DepthMap:
    """Dense metric depth of a rectified pair.

    Args:
        left_rect: rectified left image (uint8 BGR or grey).
        right_rect: rectified right image.
        rect: the rig's rectification (focal length, baseline, R1).
        matcher: from `make_stereo_matcher`.

    Returns:
        DepthMap in the rectified left frame: depth = f * b / d metres (NaN where disparity is
        unknown or confidence is below the matcher's min_confidence), K = rect.K,
        R_cam_depth = rect.R1.T, the disparity kept.
    """
    disp, conf = matcher.compute(left_rect, right_rect)
    depth = rect.disparity_to_depth(disp).astype(np.float32)
    low = conf < matcher.cfg.min_confidence
    depth[low] = np.nan
    conf = np.where(np.isfinite(depth), conf, 0.0).astype(np.float32)
    log.debug("stereo depth: %.1f %% valid", 100.0 * np.isfinite(depth).mean())
    return DepthMap(
        depth=depth,
        confidence=conf,
        K=np.asarray(rect.K, dtype=np.float64),
        R_cam_depth=np.asarray(rect.R1, dtype=np.float64).T,
        disparity=disp.astype(np.float32),
    )
