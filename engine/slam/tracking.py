"""Feature tracking: detection, KLT, stereo matching, PnP, the keyframe decision (pure functions),
and the LocalMap that holds landmark positions and the current tracks.

All pixel coordinates here are in the tracking image (the rectified left image for stereo, the raw
image for RGB-D); K is that image's undistorted pinhole matrix. World = the first frame's camera
frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from engine.camera import pose_inverse, project, transform_points
from engine.config import KeyframeConfig, TrackingConfig
from engine.errors import TrackingError
from engine.geometry.colour import to_grey as to_grey  # re-exported: trk.to_grey
from engine.types import F64

F32 = npt.NDArray[np.float32]
I64 = npt.NDArray[np.int64]


def no_features_error(frames: int, frame_index: int) -> TrackingError:
    """The error of a source that showed no trackable features in its first `frames` frames
    (TrackingConfig.max_black_frames; both engines refuse such a source the same way)."""
    return TrackingError(
        f"no trackable features in {frames} frames (black, blank or textureless images; check "
        "the source and the mask)",
        frame=frame_index,
    )


def detect_features(
    grey: np.ndarray, mask: np.ndarray | None, existing: F32, n_max: int, cfg: TrackingConfig
) -> F32:
    """Detect up to n_max Shi-Tomasi corners away from existing features and outside the mask.

    Args:
        grey: uint8 image. mask: uint8, 255 where features may be (None: everywhere).
        existing: Mx2 features already tracked (new ones keep min_distance_px from them).

    Returns:
        Nx2 float32 pixel positions.
    """
    if n_max <= 0:
        return np.zeros((0, 2), np.float32)
    m = np.full(grey.shape, 255, np.uint8) if mask is None else mask.copy()
    r = max(1, cfg.min_distance_px)
    for x, y in np.round(existing).astype(int):
        cv2.circle(m, (int(x), int(y)), r, 0, -1)
    pts = cv2.goodFeaturesToTrack(
        grey, maxCorners=n_max, qualityLevel=cfg.quality_level, minDistance=r, mask=m, blockSize=5
    )
    if pts is None:
        return np.zeros((0, 2), np.float32)
    pts = pts.reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 20, 0.03)
    cv2.cornerSubPix(grey, pts, (3, 3), (-1, -1), crit)
    return pts.reshape(-1, 2).astype(np.float32)


def track_klt(
    prev: np.ndarray,
    curr: np.ndarray,
    pts: F32,
    cfg: TrackingConfig,
    guess: F32 | None = None,
    window: int | None = None,
) -> tuple[F32, npt.NDArray[np.bool_]]:
    """Track points from grey image prev to curr: pyramidal KLT, forward-backward check.

    Returns:
        (Nx2 tracked positions, N bool ok).
    """
    n = len(pts)
    if n == 0:
        return pts.copy(), np.zeros(0, bool)
    win = (window or cfg.klt_window,) * 2
    p0 = pts.reshape(-1, 1, 2).astype(np.float32)
    flags = 0
    p1 = None
    if guess is not None:
        p1 = guess.reshape(-1, 1, 2).astype(np.float32).copy()
        flags = cv2.OPTFLOW_USE_INITIAL_FLOW
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 30, 0.01)
    p1, st, _ = cv2.calcOpticalFlowPyrLK(
        prev, curr, p0, p1, winSize=win, maxLevel=cfg.klt_levels, criteria=crit, flags=flags
    )
    pb, stb, _ = cv2.calcOpticalFlowPyrLK(
        curr,
        prev,
        p1,
        p0.copy(),
        winSize=win,
        maxLevel=1,
        criteria=crit,
        flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
    )
    fb = np.linalg.norm((pb - p0).reshape(-1, 2), axis=1)
    h, w = curr.shape[:2]
    q = p1.reshape(-1, 2)
    inside = (q[:, 0] >= 0) & (q[:, 1] >= 0) & (q[:, 0] < w - 1) & (q[:, 1] < h - 1)
    ok = (st.ravel() == 1) & (stb.ravel() == 1) & (fb < cfg.klt_fb_max_px) & inside
    return q.astype(np.float32), ok


def stereo_match(
    left: np.ndarray, right: np.ndarray, pts: F32, disp_guess: F32, cfg: TrackingConfig
) -> tuple[F32, npt.NDArray[np.bool_]]:
    """Find each left feature in the rectified right grey image (KLT seeded by a disparity guess).

    Returns:
        (N disparities in pixels, N bool ok: same row within stereo_max_dy_px, disparity >= min).
    """
    if len(pts) == 0:
        return np.zeros(0, np.float32), np.zeros(0, bool)
    guess = pts.copy()
    guess[:, 0] -= disp_guess
    q, ok = track_klt(left, right, pts, cfg, guess=guess, window=cfg.stereo_klt_window)
    disp = pts[:, 0] - q[:, 0]
    ok &= np.abs(q[:, 1] - pts[:, 1]) < cfg.stereo_max_dy_px
    ok &= disp >= cfg.min_disparity_px
    return disp.astype(np.float32), ok


def coarse_disparity_at(
    left: np.ndarray, right: np.ndarray, pts: F32, max_disparity: int, scale: int = 4
) -> F32:
    """Disparity seeds (px, full resolution) for features from a coarse SGBM on a downscaled pair.

    Lets stereo KLT start near the answer at any scene scale (endoscope or room). NaN where the
    coarse matcher found nothing.
    """
    h, w = left.shape[:2]
    ls = cv2.resize(left, (w // scale, h // scale), interpolation=cv2.INTER_AREA)
    rs = cv2.resize(right, (w // scale, h // scale), interpolation=cv2.INTER_AREA)
    nd = max(16, int(np.ceil(max_disparity / scale / 16)) * 16)
    sgbm = cv2.StereoSGBM_create(
        0, nd, 5, P1=8 * 25, P2=32 * 25, uniquenessRatio=5, mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY
    )
    d = sgbm.compute(ls, rs).astype(np.float32) / 16.0
    d[d <= 0] = np.nan
    ij = np.clip((pts / scale).astype(int), 0, [ls.shape[1] - 1, ls.shape[0] - 1])
    return (d[ij[:, 1], ij[:, 0]] * scale).astype(np.float32)


def solve_pnp(
    points_world: F64, uv: F32, K: F64, T_world_cam_guess: F64, cfg: TrackingConfig
) -> tuple[F64 | None, npt.NDArray[np.bool_]]:
    """Camera pose from 3-D/2-D matches: RANSAC PnP seeded by a guess, LM refinement on inliers.

    Returns:
        (T_world_cam or None when fewer than pnp_min_inliers inliers, N bool inlier mask).
    """
    n = len(uv)
    inl = np.zeros(n, bool)
    if n < max(6, cfg.pnp_min_inliers):
        return None, inl
    T_cam_world = pose_inverse(T_world_cam_guess)
    rvec, _ = cv2.Rodrigues(T_cam_world[:3, :3])
    tvec = T_cam_world[:3, 3].reshape(3, 1).copy()
    obj = points_world.reshape(-1, 1, 3).astype(np.float64)
    img = uv.reshape(-1, 1, 2).astype(np.float64)
    ok, rvec, tvec, idx = cv2.solvePnPRansac(
        obj,
        img,
        K,
        None,
        rvec=rvec,
        tvec=tvec,
        useExtrinsicGuess=True,
        iterationsCount=100,
        reprojectionError=cfg.pnp_reprojection_px,
        confidence=0.999,
        flags=cv2.SOLVEPNP_ITERATIVE,
    )
    if not ok or idx is None or len(idx) < cfg.pnp_min_inliers:
        return None, inl
    inl[idx.ravel()] = True
    rvec, tvec = cv2.solvePnPRefineLM(obj[inl], img[inl], K, None, rvec, tvec)
    # Re-score every match under the refined pose.
    proj, _ = cv2.projectPoints(obj, rvec, tvec, K, None)
    err = np.linalg.norm(proj.reshape(-1, 2) - uv, axis=1)
    inl = err < cfg.pnp_reprojection_px
    if inl.sum() < cfg.pnp_min_inliers:
        return None, inl
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(rvec)[0]
    T[:3, 3] = tvec.ravel()
    return pose_inverse(T), inl


def rotation_angle_deg(R: F64) -> float:
    """Angle of a rotation matrix in degrees."""
    c = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.degrees(np.arccos(c)))


def need_keyframe(
    T_kf_cam: F64,
    n_tracked: int,
    n_at_keyframe: int,
    frames_since: int,
    cfg: KeyframeConfig,
    scene_depth: float = 0.05,
) -> bool:
    """Keyframe decision by overlap (tracked landmark ratio), parallax (motion) and interval.

    The translation limit is cfg.max_translation_m, or max_translation_ratio x scene_depth (the
    median feature depth, metres) when that is None: parallax scales with the scene.
    """
    if n_at_keyframe == 0:
        return True
    if n_tracked < cfg.min_tracked_ratio * n_at_keyframe:
        return True
    max_t = cfg.max_translation_m or cfg.max_translation_ratio * scene_depth
    if np.linalg.norm(T_kf_cam[:3, 3]) > max_t:
        return True
    if rotation_angle_deg(T_kf_cam[:3, :3]) > cfg.max_rotation_deg:
        return True
    return frames_since >= cfg.max_interval_frames


@dataclass
class LocalMap:
    """Landmarks (id -> world position, metres) and the features tracked in the last image."""

    positions: dict[int, np.ndarray]
    track_uv: F32
    track_ids: I64
    next_id: int = 0

    @classmethod
    def empty(cls) -> LocalMap:
        return cls({}, np.zeros((0, 2), np.float32), np.zeros(0, np.int64))

    def add(self, points_world: F64, uv: F32) -> I64:
        """Create landmarks for new features and start tracking them; returns their ids."""
        ids = np.arange(self.next_id, self.next_id + len(uv), dtype=np.int64)
        self.next_id += len(uv)
        for i, p in zip(ids, points_world, strict=True):
            self.positions[int(i)] = p
        self.track_uv = np.vstack([self.track_uv, uv]).astype(np.float32)
        self.track_ids = np.concatenate([self.track_ids, ids])
        return ids

    def keep_tracks(self, uv: F32, ok: npt.NDArray[np.bool_]) -> None:
        """Replace the tracked positions by their new ones and drop the lost tracks."""
        self.track_uv = uv[ok].astype(np.float32)
        self.track_ids = self.track_ids[ok]

    def world_points(self, ids: I64) -> F64:
        return np.array([self.positions[int(i)] for i in ids], dtype=np.float64).reshape(-1, 3)

    def prune(self, keep: set[int]) -> None:
        """Forget landmarks that are neither tracked nor in `keep` (bounds memory)."""
        live = keep | {int(i) for i in self.track_ids}
        for k in [k for k in self.positions if k not in live]:
            del self.positions[k]


def predicted_disparity(points_world: F64, T_world_cam: F64, focal: float, baseline: float) -> F32:
    """Disparity (px) each world point would have in the rectified pair at the given pose."""
    z = transform_points(pose_inverse(T_world_cam), points_world)[:, 2]
    with np.errstate(divide="ignore"):
        return np.where(z > 0, focal * baseline / z, 0.0).astype(np.float32)


def reprojection_errors(points_world: F64, uv: F32, K: F64, T_world_cam: F64) -> F64:
    """Pixel distance between observed features and their landmarks projected at a pose."""
    proj = project(K, transform_points(pose_inverse(T_world_cam), points_world))
    return np.linalg.norm(proj - uv, axis=1)
