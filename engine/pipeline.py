"""The streaming core: Engine.step(frame) -> StepResult.

Per frame: prepare (rectify) -> track (KLT) -> pose (PnP against the local map) -> keyframe? ->
stereo landmarks -> pose graph (iSAM2 window) -> loop closure (engine.loop: place recognition,
a global SE(3) pose graph) -> dense depth -> fuse keyframes whose pose has settled (all again at
finish, with the corrected poses, after a loop). The Runner in frontends/runner.py drives a
source through it and writes the outputs.

Frames: tracking runs in the rectified left camera ("rect"); poses that leave the engine are of the
unrectified left camera ("cam"), world = the first frame's camera: T_world_cam = T_world_rect @
T_rect_cam.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import defaultdict
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from engine import tracking as trk
from engine import units
from engine.camera import Rectification, pose_inverse, rectify_rig, unproject
from engine.config import Config, FusionConfig
from engine.depth.stereo import depth_from_stereo, make_stereo_matcher
from engine.errors import FrameError, InputError
from engine.fusion.tsdf import TsdfVolume
from engine.loop import StereoLoopCloser
from engine.masks import specular_mask, valid_region_mask
from engine.pose_graph import PoseGraph, StereoObservation, relative_pose
from engine.run_dir import Cameras
from engine.slam_api import keyframe_cameras
from engine.types import (
    CameraModel,
    DepthMap,
    Frame,
    Keyframe,
    Reconstruction,
    StepResult,
    StereoRig,
    Trajectory,
)

log = logging.getLogger(__name__)

RGBD_VIRTUAL_BASELINE_M = 0.08  # RGB-D depth enters the stereo factors as a virtual rectified pair
DEPTH_REPORT_KEYFRAMES = 2  # a deterministic run reports a keyframe's depth this many later


@dataclass
class _Pending:
    """A keyframe whose depth is being computed and whose pose has not settled for fusion yet."""

    keyframe: Keyframe
    depth: Future
    color: np.ndarray
    reported: bool = False
    fused: Future | None = None
    units: float = 1.0  # the keyframe's map scale when its depth was posed (see Engine._units)
    report_at: int = 0  # keyframes made when a deterministic run reports its depth (waiting)


@dataclass
class _Backend:
    """Dense depth and fusion, run in order on one worker thread beside tracking (OpenCV, numba
    and Open3D release the GIL, so on 2 cores they overlap with the next frames' tracking).
    With `threaded=False` every job runs at once in the caller (deterministic, for tests)."""

    threaded: bool
    max_in_flight: int = 3
    ms: dict[str, list[float]] = field(default_factory=lambda: defaultdict(list))
    _pool: ThreadPoolExecutor | None = None
    _jobs: list[Future] = field(default_factory=list)
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def submit(self, name: str, fn, *args) -> Future:
        def timed():
            t0 = time.perf_counter()
            out = fn(*args)
            with self._lock:
                self.ms[name].append(1e3 * (time.perf_counter() - t0))
            return out

        if not self.threaded:
            f: Future = Future()
            f.set_result(timed())
            return f
        if self._pool is None:
            self._pool = ThreadPoolExecutor(1, thread_name_prefix="endofuse-backend")
        # Back-pressure: never more than max_in_flight jobs queued (bounded memory and latency).
        self._jobs = [j for j in self._jobs if not j.done()]
        while len(self._jobs) >= self.max_in_flight:
            self._jobs.pop(0).result()
        f = self._pool.submit(timed)
        self._jobs.append(f)
        return f

    def drain(self) -> None:
        for j in self._jobs:
            j.result()
        self._jobs = []
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None


def resolve_fusion_scale(cfg: FusionConfig, depth: DepthMap) -> FusionConfig:
    """Fill an automatic voxel size / depth limit from a depth map: the voxel from its median
    depth, the limit 2.5 x that median, or farther to take in 99.9 % of the map (a keyframe's
    own surface is fused whole, even the far background of a single stereo pair), but at most
    4 x the median (beyond it lie the small disparities' long tail of far outliers)."""
    upd: dict[str, float] = {}
    z = depth.depth[np.isfinite(depth.depth)]
    med = float(np.median(z)) if len(z) else 0.05
    if cfg.voxel_size_m is None:
        upd["voxel_size_m"] = med / 70.0
    if cfg.max_depth_m is None:
        far = float(np.percentile(z, 99.9)) if len(z) else 0.0
        upd["max_depth_m"] = max(2.5 * med, min(far, 4.0 * med))
    if upd:
        log.info("fusion scale from the first keyframe (median depth %.4f m): %s", med, upd)
    return cfg.model_copy(update=upd)


class Engine:
    """Tracks frames, builds keyframes, runs the pose graph, dense depth and TSDF fusion.

    Args:
        cfg: the whole config (each stage's factory takes its own section).
        calibration: a StereoRig for stereo, a CameraModel for RGB-D.
        mask: optional uint8 valid-region mask (255 valid) in the raw left image.
    """

    # Stereo (the rig's baseline) and RGB-D (the sensor's depth) are metric; see engine/units.py.
    length_unit: str = units.METRES

    def __init__(
        self, cfg: Config, calibration: StereoRig | CameraModel, mask: np.ndarray | None = None
    ):
        self.cfg = cfg
        self.mode = cfg.run.mode
        if self.mode == "mono":
            raise InputError("--mode mono is not implemented yet (the monocular issue adds it)")
        if self.mode == "stereo":
            if not isinstance(calibration, StereoRig):
                raise InputError("stereo mode needs a stereo calibration (K1, D1, K2, D2, R, T)")
            self.rect: Rectification | None = rectify_rig(calibration)
            self.K = self.rect.K
            self.baseline = self.rect.baseline
            self.size = self.rect.size
            self.T_rect_cam = np.eye(4)
            self.T_rect_cam[:3, :3] = self.rect.R1
            self.matcher = make_stereo_matcher(cfg.depth)
        else:
            cam = calibration.left if isinstance(calibration, StereoRig) else calibration
            self.rect = None
            self.K = cam.K
            self.baseline = RGBD_VIRTUAL_BASELINE_M
            self.size = cam.size
            self.T_rect_cam = np.eye(4)
            self.matcher = None
        self.mask = self._prepare_mask(mask)
        self.rect_valid = None
        if self.rect is not None:
            # Rectification leaves black borders: keep features off them (computed once).
            w, h = self.size
            valid = cv2.remap(
                np.full((h, w), 255, np.uint8), self.rect.map1x, self.rect.map1y, cv2.INTER_NEAREST
            )
            self.rect_valid = cv2.erode(valid, np.ones((9, 9), np.uint8))
        self.graph = PoseGraph(
            cfg.pose_graph, self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2], self.baseline
        )
        self._init_state(scene_depth=0.05)
        if cfg.loop.enabled:
            self.loop_closer = StereoLoopCloser(
                cfg.loop, self.K, cfg.run.async_backend, cfg.run.deterministic
            )
            # Compact keyframe depth maps for re-fusion with corrected poses after a loop.
            self._kept = {} if cfg.loop.reintegrate else None

    def _init_state(self, scene_depth: float) -> None:
        """The per-run state (map, poses, keyframes, back-end), shared with MonoEngine."""
        self.tsdf: TsdfVolume | None = None  # made at the first fusion (its scale from the depth)
        self.scene_depth = scene_depth  # median feature depth at the last keyframe, metres
        self.map = trk.LocalMap.empty()
        self.prev_grey: np.ndarray | None = None
        self.T_world_rect = pose_inverse(self.T_rect_cam)  # world = first camera frame
        self.velocity = np.eye(4)  # T_prev_curr of the last step (constant-velocity guess)
        self.kf_times: dict[int, float] = {}  # keyframe id -> timestamp (images are not kept)
        self.kf_rect_poses: dict[int, np.ndarray] = {}  # keyframe id -> T_world_rect
        self.frame_refs: list[tuple[float, int, np.ndarray]] = []  # (t, kf id, T_kf_rect_frame)
        self.pending: list[_Pending] = []
        self.backend = _Backend(threaded=self.cfg.run.async_backend)
        # Deterministic: the workers' results are taken at fixed frames (waiting when late), so
        # a recording gives the same outputs whatever the load; else when ready (live sources).
        self.deterministic = self.cfg.run.deterministic
        self.steps = 0  # frames stepped so far (the clock of those fixed frames)
        self._fused_unreported: list[_Pending] = []
        self.last_kf: int | None = None
        self.n_at_kf = 0
        self.frames_since_kf = 0
        self.tracking_losses = 0
        self.featureless = 0  # consecutive frames with no map to track and none to start one
        self.fused_keyframes = 0
        self.loop_closer: StereoLoopCloser | None = None  # stereo/RGB-D loop closure (Engine)
        self.loops: list[dict] = []  # accepted loop closures
        self._kept: dict[int, tuple] | None = None  # keyframe id -> compact depth for re-fusion
        self._kept_bytes = 0
        self._loops_reported = 0  # loops already reported in a StepResult

    def _prepare_mask(self, mask: np.ndarray | None) -> np.ndarray | None:
        if mask is None:
            return None
        if self.rect is None:
            return mask
        return cv2.remap(mask, self.rect.map1x, self.rect.map1y, cv2.INTER_NEAREST)

    def T_world_cam(self, T_world_rect: np.ndarray) -> np.ndarray:
        """Pose of the unrectified camera from the pose of the rectified one."""
        return T_world_rect @ self.T_rect_cam

    def step(self, frame: Frame) -> StepResult:
        """Process one frame. Returns the pose and what this step produced."""
        timings: dict[str, float] = {}
        t0 = time.perf_counter()
        # 1. Prepare: rectify the pair (stereo) and take the grey image.
        left, right = self._prepare(frame)
        if self.mask is None and self.cfg.tracking.auto_mask:
            lit = valid_region_mask(frame.image)
            if lit.any():  # a black frame shows no aperture: the next lit one is asked
                self.mask = self._prepare_mask(lit)
        grey = trk.to_grey(left)
        t1 = time.perf_counter()
        timings["prepare"] = 1e3 * (t1 - t0)
        # 2. Track the local map's features from the previous image.
        guess = self.T_world_rect @ self.velocity
        tracked = True
        n_inliers = 0
        if self.prev_grey is not None and len(self.map.track_ids):
            uv, ok = trk.track_klt(self.prev_grey, grey, self.map.track_uv, self.cfg.tracking)
            self.map.keep_tracks(uv, ok)
            # 3. Pose by PnP against the tracked landmarks (constant-velocity guess).
            T, inl = trk.solve_pnp(
                self.map.world_points(self.map.track_ids),
                self.map.track_uv,
                self.K,
                guess,
                self.cfg.tracking,
            )
            if T is None:
                tracked = False
                self.tracking_losses += 1
                log.warning(
                    "tracking lost at frame %d (%d tracks)", frame.index, len(self.map.track_ids)
                )
                T = guess
                self.map.keep_tracks(self.map.track_uv, np.zeros(len(self.map.track_ids), bool))
            else:
                self.map.keep_tracks(self.map.track_uv, inl)
                n_inliers = int(inl.sum())
            self.velocity = pose_inverse(self.T_world_rect) @ T
            self.T_world_rect = T
        t2 = time.perf_counter()
        timings["track"] = 1e3 * (t2 - t1)
        # 4. Keyframe decision by overlap, parallax and interval.
        self.frames_since_kf += 1
        keyframe = None
        kf_poses = None
        due, T_kf_curr = self._keyframe_due()
        if due:
            keyframe, kf_poses = self._make_keyframe(frame, left, right, grey, T_kf_curr, timings)
        # 4b. No map to track and too few features to start one (a black or blank frame): lost.
        if keyframe is None and not len(self.map.track_ids):
            self._featureless_frame(frame, tracked)
            tracked = False
        else:
            self.featureless = 0
        return self._end_step(
            frame,
            grey,
            left,
            tracked,
            keyframe,
            kf_poses,
            n_inliers,
            timings,
            t0,
            record=self.last_kf is not None,  # before a first keyframe a frame has no pose
        )

    def _featureless_frame(self, frame: Frame, tracked: bool) -> None:
        """Count a lost frame without features; refuse a source that starts with too many."""
        if tracked:
            self.tracking_losses += 1
        self.featureless += 1
        if self.featureless == 1 and self.kf_times:  # before a map: the error below, or none
            log.warning(
                "frame %d: no trackable features (frames are lost until one has)", frame.index
            )
        if not self.kf_times and self.featureless >= self.cfg.tracking.max_black_frames:
            raise trk.no_features_error(self.featureless, frame.index)

    def _keyframe_due(self) -> tuple[bool, np.ndarray]:
        """Whether the current frame becomes a keyframe (overlap, parallax relative to the scene
        depth, interval), and its pose relative to the last keyframe (shared with MonoEngine)."""
        T_kf_curr = (
            relative_pose(self.kf_rect_poses[self.last_kf], self.T_world_rect)
            if self.last_kf is not None
            else np.eye(4)
        )
        due = trk.need_keyframe(
            T_kf_curr,
            len(self.map.track_ids),
            self.n_at_kf,
            self.frames_since_kf,
            self.cfg.keyframes,
            self.scene_depth,
        )
        return due, T_kf_curr

    def _end_step(
        self,
        frame: Frame,
        grey: np.ndarray,
        image: np.ndarray,
        tracked: bool,
        keyframe: Keyframe | None,
        kf_poses: dict | None,
        n_inliers: int,
        timings: dict[str, float],
        t0: float,
        record: bool = True,
    ) -> StepResult:
        """The common end of a step: remember the frame's pose relative to its keyframe (unless
        record is False), keep its grey image, report finished depth, build the StepResult."""
        self.steps += 1
        if record:
            self.frame_refs.append(
                (
                    frame.timestamp,
                    self.last_kf,
                    relative_pose(self.kf_rect_poses[self.last_kf], self.T_world_rect),
                )
            )
        self.prev_grey = grey
        # Report the oldest keyframe whose dense depth has finished (on the worker thread).
        depth_kf, depth = self._finished_depth()
        loop = self.loops[-1] if len(self.loops) > self._loops_reported else None
        self._loops_reported = len(self.loops)
        map_points = None
        if keyframe is not None:
            map_points = self.map.world_points(np.array(sorted(self.map.positions)))
        timings["total"] = 1e3 * (time.perf_counter() - t0)
        return StepResult(
            frame_index=frame.index,
            timestamp=frame.timestamp,
            T_world_cam=self.T_world_cam(self.T_world_rect),
            T_world_image=self.T_world_rect.copy(),
            tracked=tracked,
            keyframe=keyframe,
            depth=depth,
            depth_keyframe=depth_kf,
            features=self.map.track_uv.copy(),
            track_ids=self.map.track_ids.copy(),
            timings_ms=timings,
            rectified=image,
            n_inliers=n_inliers,
            keyframe_poses=kf_poses,
            map_points=map_points,
            loop=loop,
        )

    def _finished_depth(self) -> tuple[Keyframe | None, DepthMap | None]:
        """The oldest keyframe depth not reported yet that is due: finished (live), or whose
        report keyframe has come (deterministic, waiting for it). A failed (None) depth is
        passed over."""
        waiting = sorted(
            (p for p in self.pending + self._fused_unreported if not p.reported),
            key=lambda p: p.keyframe.id,
        )
        for p in waiting:
            due = len(self.kf_times) >= p.report_at if self.deterministic else p.depth.done()
            if due:
                p.reported = True
                if p.depth.result() is not None:
                    return p.keyframe, p.depth.result()
        return None, None

    def _report_at(self) -> int:
        """When the depth posed now is reported in a deterministic run: at the second keyframe
        from now (back-pressure waits about as long already)."""
        return len(self.kf_times) + DEPTH_REPORT_KEYFRAMES

    def _prepare(self, frame: Frame) -> tuple[np.ndarray, np.ndarray | None]:
        w, h = self.size
        if frame.image.shape[1] != w or frame.image.shape[0] != h:
            raise FrameError(
                f"image is {frame.image.shape[1]}x{frame.image.shape[0]}, the calibration expects "
                f"{w}x{h}",
                frame=frame.index,
            )
        if self.mode == "stereo":
            if frame.right is None:
                raise FrameError("stereo mode needs a right image", frame=frame.index)
            return self.rect.rectify(frame.image, frame.right)
        if frame.depth is None:
            raise FrameError("rgbd mode needs a depth image", frame=frame.index)
        return frame.image, None

    def _feature_mask(self, image: np.ndarray) -> np.ndarray:
        m = 255 - specular_mask(image, threshold=self.cfg.tracking.specular_threshold)
        if self.mask is not None:
            m = cv2.bitwise_and(m, self.mask)
        if self.rect_valid is not None:
            m = cv2.bitwise_and(m, self.rect_valid)
        return m

    def _feature_depths(
        self,
        frame: Frame,
        grey: np.ndarray,
        right: np.ndarray | None,
        uv: np.ndarray,
        disp_guess: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Disparity of features in the (virtual) rectified pair: stereo KLT, or sensor depth."""
        if self.mode == "stereo":
            return trk.stereo_match(grey, trk.to_grey(right), uv, disp_guess, self.cfg.tracking)
        d = frame.depth
        ij = np.round(uv).astype(int)
        z = d[np.clip(ij[:, 1], 0, d.shape[0] - 1), np.clip(ij[:, 0], 0, d.shape[1] - 1)]
        ok = np.isfinite(z) & (z > 0)
        with np.errstate(divide="ignore", invalid="ignore"):
            disp = np.where(ok, self.K[0, 0] * self.baseline / z, 0).astype(np.float32)
        return disp, ok

    def _make_keyframe(
        self,
        frame: Frame,
        left: np.ndarray,
        right: np.ndarray | None,
        grey: np.ndarray,
        T_kf_curr: np.ndarray,
        timings: dict[str, float],
    ):
        t0 = time.perf_counter()
        cfg = self.cfg.tracking
        f = float(self.K[0, 0])
        # 5a. Stereo-match the tracked features (seeded by their landmarks) and new detections.
        ids = self.map.track_ids
        pred = trk.predicted_disparity(
            self.map.world_points(ids), self.T_world_rect, f, self.baseline
        )
        new_uv = trk.detect_features(
            grey, self._feature_mask(left), self.map.track_uv, cfg.max_features - len(ids), cfg
        )
        # New features are seeded by a coarse dense disparity (any scene scale), tracked ones by
        # their landmarks.
        seeds = np.zeros(len(new_uv), np.float32)
        if self.mode == "stereo" and len(new_uv):
            seeds = trk.coarse_disparity_at(
                grey, trk.to_grey(right), new_uv, self.cfg.depth.max_disparity
            )
            fallback = (
                float(np.nanmedian(seeds))
                if np.isfinite(seeds).any()
                else (float(np.median(pred)) if len(pred) else 0.0)
            )
            seeds = np.where(np.isfinite(seeds), seeds, fallback).astype(np.float32)
        uv_all = np.vstack([self.map.track_uv, new_uv]).astype(np.float32)
        guess = np.concatenate([pred, seeds])
        disp, ok = self._feature_depths(frame, grey, right, uv_all, guess)
        z = np.where(ok, f * self.baseline / np.maximum(disp, 1e-6), 0)
        ok &= z > 0
        if cfg.max_depth_m is not None:
            ok &= z < cfg.max_depth_m
        if not len(ids) and int(ok.sum()) < cfg.pnp_min_inliers:
            return None, None  # too few landmarks to start a map on (no frame could be posed)
        if ok.any():
            self.scene_depth = float(np.median(z[ok]))
        # 5b. New landmarks from the matched new features.
        n_old = len(ids)
        new_ok = ok[n_old:]
        P_rect = unproject(self.K, new_uv[new_ok], z[n_old:][new_ok])
        P_world = P_rect @ self.T_world_rect[:3, :3].T + self.T_world_rect[:3, 3]
        new_ids = self.map.add(P_world, new_uv[new_ok])
        obs_ids = np.concatenate([ids[ok[:n_old]], new_ids])
        obs_uv = np.vstack([uv_all[:n_old][ok[:n_old]], new_uv[new_ok]])
        obs_d = np.concatenate([disp[:n_old][ok[:n_old]], disp[n_old:][new_ok]])
        obs_z = np.concatenate([z[:n_old][ok[:n_old]], z[n_old:][new_ok]])
        t1 = time.perf_counter()
        timings["stereo_features"] = 1e3 * (t1 - t0)
        # 5c. Pose graph: one iSAM2 step; optimised poses and landmarks flow back into the map.
        kf_id = len(self.kf_times)
        T_prev_curr = T_kf_curr if self.last_kf is not None else None
        poses, points = self.graph.add_keyframe(
            kf_id,
            self.T_world_rect,
            StereoObservation(obs_ids, obs_uv[:, 0], obs_uv[:, 0] - obs_d, obs_uv[:, 1]),
            {int(j): p for j, p in zip(new_ids, P_world, strict=True)},
            T_prev_curr,
        )
        for j, p in points.items():
            if j in self.map.positions:
                self.map.positions[j] = p
        self.kf_rect_poses.update(poses)
        self.T_world_rect = poses[kf_id]
        self.map.prune(set(points))
        keyframe = self._keyframe(kf_id, frame, left)
        self.kf_times[kf_id] = frame.timestamp
        self.last_kf = kf_id
        self.n_at_kf = len(self.map.track_ids)
        self.frames_since_kf = 0
        t2 = time.perf_counter()
        timings["pose_graph"] = 1e3 * (t2 - t1)
        # 5d. Place recognition on the keyframe's stereo landmarks; a loop corrects every pose.
        if self.loop_closer is not None:
            P_kf = unproject(self.K, obs_uv, obs_z)
            found = self.loop_closer.add_keyframe(
                kf_id, grey, obs_uv, P_kf, obs_ids, self.kf_rect_poses
            )
            if found is not None:
                self._apply_loop(kf_id)
                poses = dict(self.kf_rect_poses)
                keyframe = self._keyframe(kf_id, frame, left)
            t3 = time.perf_counter()
            timings["loop"] = 1e3 * (t3 - t2)
            t2 = t3
        # 5e. Dense depth of the keyframe (on the back-end worker).
        depth = self.backend.submit("depth", self._dense_depth, frame, left, right)
        # 5f. Fuse the keyframes whose poses have left the optimisation window (worker, in order).
        self.pending.append(_Pending(keyframe, depth, left, report_at=self._report_at()))
        self._fuse_settled(set(self.graph.window))
        timings["backend_submit"] = 1e3 * (time.perf_counter() - t2)
        return keyframe, {k: T.copy() for k, T in poses.items()}

    def _keyframe(self, kf_id: int, frame: Frame, left: np.ndarray) -> Keyframe:
        """The keyframe at the current pose: its image is the rectified left image, taken by the
        rectified camera (T_world_image = T_world_rect)."""
        T = self.T_world_rect.copy()
        return Keyframe(kf_id, frame.index, frame.timestamp, self.T_world_cam(T), left, T)

    def _apply_loop(self, kf_id: int) -> None:
        """Global SE(3) pose graph with every loop so far; every keyframe, the window's
        landmarks (so the sliding BA continues consistently) and the current pose follow. Frames
        keep their pose relative to their keyframe, so the whole trajectory follows too."""
        new = self.loop_closer.correct(self.kf_rect_poses, self.scene_depth)
        for j, p in self.graph.apply_correction(new).items():
            if j in self.map.positions:
                self.map.positions[j] = p
        self.kf_rect_poses.update(new)
        self.T_world_rect = new[kf_id].copy()
        self.loops = self.loop_closer.loops

    def _dense_depth(self, frame: Frame, left: np.ndarray, right: np.ndarray | None) -> DepthMap:
        if self.mode == "stereo":
            return depth_from_stereo(left, right, self.rect, self.matcher)
        d = np.where(np.isfinite(frame.depth) & (frame.depth > 0), frame.depth, np.nan)
        d = d.astype(np.float32)
        conf = np.isfinite(d).astype(np.float32)
        return DepthMap(depth=d, confidence=conf, K=self.K)

    def _units(self, kf: int) -> float:
        """The scale of keyframe kf's map now relative to when it was made (MonoEngine: loop
        corrections and map merges rescale a monocular map; stereo is metric: 1)."""
        return 1.0

    def _in_units(
        self, depth: DepthMap, units: float, kf: int, now: float | None = None
    ) -> DepthMap:
        """A depth map of keyframe kf computed when its map's scale was `units`, in the scale
        `now` (default: today's, self._units(kf))."""
        f = (self._units(kf) if now is None else now) / units
        return depth if f == 1.0 else replace(depth, depth=depth.depth * np.float32(f))

    def _integrate(self, p: _Pending, T_world_cam: np.ndarray, fusable: bool, units: float) -> None:
        """Fuse a settled keyframe (if fusable: it belongs in the volume) and keep its depth for
        re-fusion. Its pose, fusable and units (its map's scale) are read on the tracking thread
        when the job is posed, not when the worker gets to it (a loop may have moved the map
        since: the volume would depend on the worker's timing)."""
        if p.depth.result() is None:
            return
        k = p.keyframe.id
        depth = self._in_units(p.depth.result(), p.units, k, now=units)
        if fusable:
            self._fuse(depth, T_world_cam, p.color)
        if self._kept is not None:
            self._keep(k, depth, p.color, units)

    def _fuse(self, depth: DepthMap, T_world_cam: np.ndarray, color: np.ndarray) -> None:
        if self.tsdf is None:
            self.tsdf = TsdfVolume(resolve_fusion_scale(self.cfg.fusion, depth))
        self.tsdf.integrate(depth, T_world_cam, color)
        self.fused_keyframes += 1

    def _keep(self, kf_id: int, depth: DepthMap, color: np.ndarray, units: float) -> None:
        """Keep a compact copy of a keyframe's depth (float16 depth, uint8 confidence, colour;
        depth in the map scale `units`) within the memory budget; beyond it re-fusion is given
        up (warned once)."""
        item = (
            depth.depth.astype(np.float16),
            np.round(255 * np.clip(depth.confidence, 0, 1)).astype(np.uint8),
            color,
            depth.K,
            depth.R_cam_depth,
            units,
        )
        self._kept_bytes += sum(a.nbytes for a in item[:3])
        if self._kept_bytes > 2**20 * self.cfg.loop.reintegrate_max_mb:
            log.warning(
                "kept keyframe depth exceeds %.0f MB: no re-fusion after loop closures",
                self.cfg.loop.reintegrate_max_mb,
            )
            self._kept = None
            return
        self._kept[kf_id] = item

    def _fusable(self, kf: int) -> bool:
        """Whether keyframe kf belongs in the volume now (MonoEngine: its map is the first one,
        or merged into it; the others' depth is only kept)."""
        return True

    def kept_depth(self, kf: int) -> DepthMap:
        """A kept keyframe's depth (see _keep), in its map's scale now."""
        d, c, _, K, R, units = self._kept[kf]
        dm = DepthMap(depth=d.astype(np.float32), confidence=c / np.float32(255), K=K,
                      R_cam_depth=R)  # fmt: skip
        return self._in_units(dm, units, kf)

    def _refuse(self) -> None:
        """Fuse every kept keyframe again, from an empty volume, with its corrected pose."""
        t0 = time.perf_counter()
        if self.tsdf is not None:
            self.tsdf.reset()
        self.fused_keyframes = 0
        for k in sorted(self._kept):
            if self._fusable(k):
                self._fuse(self.kept_depth(k), self.T_world_cam(self.kf_rect_poses[k]),
                           self._kept[k][2])  # fmt: skip
        self.backend.ms["refusion"].append(1e3 * (time.perf_counter() - t0))
        log.info(
            "re-fused %d keyframes with loop-corrected poses (%.1f MB kept)",
            self.fused_keyframes, self._kept_bytes / 2**20,
        )  # fmt: skip

    def _fuse_settled(self, window: set[int], everything: bool = False) -> None:
        keep = []
        self._fused_unreported = [p for p in self._fused_unreported if not p.reported]
        for p in self.pending:
            if everything or p.keyframe.id not in window:
                k = p.keyframe.id
                T = self.T_world_cam(self.kf_rect_poses[k])
                args = (p, T, self._fusable(k), self._units(k))
                p.fused = self.backend.submit("fusion", self._integrate, *args)
                if not p.reported:
                    self._fused_unreported.append(p)
            else:
                keep.append(p)
        self.pending = keep

    def finish(self) -> Reconstruction:
        """Fuse every keyframe still waiting and wait for the worker (once, at the end of a run);
        after a loop closure, fuse every keyframe again with its corrected pose.

        Returns:
            The final Reconstruction (poses, cameras, mesh and points).
        """
        # 1. The keyframes still in the window.
        self._fuse_settled(set(), everything=True)
        self.backend.drain()
        # 2. After a loop closure the keyframes fused earlier are stale: fuse all again.
        if self.loops and self._kept:
            self._refuse()
        return self._reconstruction(final=True)

    def snapshot(self) -> Reconstruction:
        """The Reconstruction so far (latest estimates; no mesh): for checkpoint writes."""
        return self._reconstruction(final=False)

    def _reconstruction(self, final: bool) -> Reconstruction:
        return Reconstruction(
            trajectory=Trajectory(*self.trajectory()),
            keyframes=Trajectory(*self.keyframe_trajectory()),
            cameras=self.keyframe_cameras(),
            length_unit=self.length_unit,
            mesh=self.extract_mesh() if final else None,
            points=self.extract_points() if final else None,
            loops=list(self.loops),
            stage_ms={k: list(v) for k, v in self.backend.ms.items()},
            featureless=self.featureless,
            final=final,
        )

    def extract_mesh(self) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """The fused mesh so far: (vertices Nx3 world metres, triangles Mx3, RGB colours or
        None)."""
        if self.tsdf is None:
            return np.zeros((0, 3)), np.zeros((0, 3), np.int64), None
        return canonical_mesh(*self.tsdf.extract_mesh())

    def extract_points(self) -> tuple[np.ndarray, np.ndarray | None]:
        """Fused surface points so far: (Nx3 world metres, Nx3 RGB uint8 or None)."""
        if self.tsdf is None:
            return np.zeros((0, 3)), None
        P, C = self.tsdf.extract_points()
        order = _canonical_order(P, C)
        return P[order], None if C is None else C[order]

    def keyframe_cameras(self) -> Cameras:
        """The cameras of the keyframe images (rectified left for stereo).

        K is the images' undistorted pinhole; T_world_image maps image-camera coordinates to world
        (latest estimates); in length_unit (metres, or a mono run's arbitrary unit); T_image_cam
        is T_rect_cam (identity for RGB-D and mono).
        """
        return keyframe_cameras(self.K, self.size, self.length_unit, self.kf_times,
                                self.kf_rect_poses, self.T_rect_cam)  # fmt: skip

    def trajectory(self) -> tuple[np.ndarray, np.ndarray]:
        """Every frame's pose with the latest keyframe estimates.

        Returns:
            (timestamps (N,) s, poses (N,4,4) T_world_cam, metres).
        """
        ts = np.array([t for t, _, _ in self.frame_refs], dtype=np.float64)
        poses = np.array(
            [self.T_world_cam(self.kf_rect_poses[k] @ T) for _, k, T in self.frame_refs]
        ).reshape(-1, 4, 4)
        return ts, poses

    def keyframe_trajectory(self) -> tuple[np.ndarray, np.ndarray]:
        """Keyframe timestamps (s) and T_world_cam poses (latest estimates)."""
        ids = sorted(self.kf_times)
        ts = np.array([self.kf_times[k] for k in ids], dtype=np.float64)
        poses = np.array([self.T_world_cam(self.kf_rect_poses[k]) for k in ids]).reshape(-1, 4, 4)
        return ts, poses


def _canonical_order(P: np.ndarray, C: np.ndarray | None) -> np.ndarray:
    """The order sorting points by x, then y, then z (then colour)."""
    keys = [P[:, 2], P[:, 1], P[:, 0]]
    return np.lexsort(keys if C is None else [*C.T[::-1], *keys])


def canonical_mesh(
    V: np.ndarray, F: np.ndarray, C: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """The same mesh in an order that depends only on its geometry: vertices sorted by position
    (see _canonical_order), each triangle started at its lowest vertex (orientation kept), the
    triangles sorted. Open3D's hash map numbers the TSDF blocks in an order that depends on its
    threads' timing, so the same volume is meshed in another order each run.

    Args:
        V: Nx3 vertices. F: Mx3 triangles (indices into V). C: Nx3 vertex colours or None.

    Returns:
        (V, F, C) reordered.
    """
    order = _canonical_order(V, C)
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    G = rank[np.asarray(F, np.int64)].reshape(-1, 3)
    G = np.take_along_axis(G, (np.argmin(G, axis=1)[:, None] + np.arange(3)) % 3, axis=1)
    G = G[np.lexsort(G.T[::-1])]
    return V[order], G, None if C is None else C[order]
