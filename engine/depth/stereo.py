"""Dense stereo depth for keyframes on rectified pairs.

The default matcher ("lrfill") runs OpenCV's semi-global matcher in both directions on images
padded by the search range (so the left border gets disparities too), keeps only the
left-right consistent pixels, fills the holes from the background side along each scanline
(occlusions belong to the farther surface) and cleans the result with a colour-guided weighted
median that keeps the sub-pixel value wherever the median agrees with it. The OpenCV baseline
(SGBM + WLS, `peer_sgbm_wls`) is kept for comparison and as the "sgbm_wls" method.

Disparity is in pixels of the rectified left image (left reference view), NaN where unknown.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from engine.camera import Rectification
from engine.config import StereoDepthConfig
from engine.errors import FrameError
from engine.types import DepthMap

log = logging.getLogger(__name__)

F32 = npt.NDArray[np.float32]

# confidence given to pixels the left-right check rejected and the fill supplied
_FILLED_CONFIDENCE = 0.3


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


def _sgbm(num_disp: int, block: int, channels: int, cfg: StereoDepthConfig) -> cv2.StereoSGBM:
    area = channels * block * block
    return cv2.StereoSGBM_create(
        minDisparity=0,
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
    d[d < 0] = np.nan
    return d


def _lr_consistent(disp_l: F32, disp_r: F32, max_diff: float) -> npt.NDArray[np.bool_]:
    """True where the left disparity lands on a right pixel whose disparity agrees."""
    h, w = disp_l.shape
    x = np.arange(w, dtype=np.float32)[None, :]
    xr = np.floor(x - np.nan_to_num(disp_l, nan=0.0) + 0.5).astype(np.int64)
    inside = np.isfinite(disp_l) & (xr >= 0)
    dr = np.take_along_axis(disp_r, np.clip(xr, 0, w - 1), axis=1)
    with np.errstate(invalid="ignore"):
        return inside & (np.abs(dr - disp_l) <= max_diff)


def _fill_background(disp: F32) -> F32:
    """Fill NaN runs of each row with the smaller (farther) of the nearest valid values to the
    left and right; a row without any valid pixel stays NaN."""
    h, w = disp.shape
    ok = np.isfinite(disp)
    cols = np.arange(w)[None, :]
    rows = np.arange(h)[:, None]
    # index of the nearest valid pixel at or left of each pixel (-1 if none)
    left = np.maximum.accumulate(np.where(ok, cols, -1), axis=1)
    # index of the nearest valid pixel at or right of each pixel (w if none)
    right = np.minimum.accumulate(np.where(ok, cols, w)[:, ::-1], axis=1)[:, ::-1]
    lv = np.where(left >= 0, disp[rows, np.clip(left, 0, w - 1)], np.inf)
    rv = np.where(right < w, disp[rows, np.clip(right, 0, w - 1)], np.inf)
    filled = np.where(ok, disp, np.minimum(lv, rv)).astype(np.float32)
    filled[~np.isfinite(filled)] = np.nan
    return filled


def _weighted_median(guide: np.ndarray, disp: F32, num_disp: int, radius: int, sigma: float) -> F32:
    """Colour-guided weighted median on a uint8-quantised copy of `disp`; where the median is
    within one quantum of the input the sub-pixel input value is kept."""
    scale = 255.0 / num_disp
    q = np.clip(np.round(np.nan_to_num(disp, nan=0.0) * scale), 0, 255).astype(np.uint8)
    med = cv2.ximgproc.weightedMedianFilter(guide, q, radius, sigma).astype(np.float32) / scale
    with np.errstate(invalid="ignore"):
        keep = np.abs(med - disp) <= 1.0 / scale
    out = np.where(keep, disp, med).astype(np.float32)
    out[~np.isfinite(disp)] = np.nan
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
        grey = left if left.ndim == 2 else cv2.cvtColor(left, cv2.COLOR_BGR2GRAY)
        if self.cfg.method == "sgbm_wls":
            disp = peer_sgbm_wls(left, right, num_disp)
            disp[disp < 0] = np.nan
            conf = np.where(np.isfinite(disp), 0.5 + 0.5 * _texture(grey), 0.0)
            return disp, conf.astype(np.float32)
        channels = 1 if left.ndim == 2 else 3
        sgbm = _sgbm(num_disp, self.cfg.lrfill_block_size, channels, self.cfg)
        # match left->right and right->left (mirrored so the right view is the reference)
        disp_l = _padded_disparity(sgbm, left, right, num_disp)
        disp_r = _padded_disparity(sgbm, cv2.flip(right, 1), cv2.flip(left, 1), num_disp)
        disp_r = np.ascontiguousarray(disp_r[:, ::-1])
        # keep only left-right consistent pixels
        consistent = _lr_consistent(disp_l, disp_r, self.cfg.lr_max_diff)
        sparse = np.where(consistent, disp_l, np.nan).astype(np.float32)
        # fill holes from the background side, then a colour-guided weighted median
        filled = _fill_background(sparse)
        disp = _weighted_median(
            left, filled, num_disp, self.cfg.median_radius, self.cfg.median_sigma
        )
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
