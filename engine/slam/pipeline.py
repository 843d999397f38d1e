"""The stereo / RGB-D engine: Engine.step(frame) -> StepResult, finish() -> Reconstruction (the
SlamEngine interface of engine/slam/api.py).

Per frame: prepare (rectify) -> track (KLT) -> pose (PnP against the local map) -> keyframe? ->
stereo landmarks -> pose graph (iSAM2 window) -> loop closure (engine.slam.loop: place recognition,
a global SE(3) pose graph) -> dense depth -> fuse keyframes whose pose has settled (all again at
finish, with the corrected poses, after a loop). It is composed of parts: the tracker
(engine.slam.tracking), the back end (engine.slam.pose_graph.PoseGraph), the loop closer
(engine.slam.loop.StereoLoopCloser) and the mapper (engine.slam.mapper.KeyframeMapper: depth and
fusion).
The Runner in frontends/runner.py drives a source through it and writes the outputs.

Frames: tracking runs in the rectified left camera ("rect"); poses that leave the engine are of the
unrectified left camera ("cam"), world = the first frame's camera: T_world_cam = T_world_rect @
T_rect_cam.
"""

from __future__ import annotations

import logging
import time

import cv2
import numpy as np

from engine import units
from engine.camera import Rectification, pose_inverse, rectify_rig, unproject
from engine.config import Config
from engine.depth.stereo import depth_from_stereo, make_stereo_matcher
from engine.errors import FrameError, InputError
from engine.masks import specular_mask, valid_region_mask
from engine.run_dir import Cameras
from engine.slam import tracking as trk
from engine.slam.api import StepReport, keyframe_cameras
from engine.slam.loop import StereoLoopCloser
from engine.slam.mapper import KeyframeMapper
from engine.slam.odometry_kiss import KissOdometry
from engine.slam.pose_graph import PoseGraph, StereoObservation, relative_pose
from engine.types import (
    CameraModel,
    DepthMap,
    Frame,
    Keyframe,
    Reconstruction,
    StepResult,
    StereoRig,
)

log = logging.getLogger(__name__)

RGBD_VIRTUAL_BASELINE_M = 0.08  # RGB-D depth enters the stereo factors as a virtual rectified pair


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
        self.scene_depth = 0.05  # median feature depth at the last keyframe, metres
        self.map = trk.LocalMap.empty()
        self.odometry: KissOdometry | None = None  # None: the frame pose from KLT features + PnP
        self.prev_grey: np.ndarray | None = None
        self.T_world_rect = pose_inverse(self.T_rect_cam)  # world = first camera frame
        self.velocity = np.eye(4)  # T_prev_curr of the last step (constant-velocity guess)
        self.kf_times: dict[int, float] = {}  # keyframe id -> timestamp (images are not kept)
        self.kf_rect_poses: dict[int, np.ndarray] = {}  # keyframe id -> T_world_rect
        self.frame_refs: list[tuple[float, int, np.ndarray]] = []  # (t, kf id, T_kf_rect_frame)
        # Deterministic: the workers' results are taken at fixed frames (waiting when late), so
        # a recording gives the same outputs whatever the load; else when ready (live sources).
        self.deterministic = cfg.run.deterministic
        self.steps = 0  # frames stepped so far (the clock of those fixed frames)
        self.last_kf: int | None = None
        self.n_at_kf = 0
        self.frames_since_kf = 0
        self.tracking_losses = 0
        self.featureless = 0  # consecutive frames with no map to track and none to start one
        self.loops: list[dict] = []  # accepted loop closures
        self.report = StepReport(self)  # builds the StepResults and Reconstructions
        self.loop_closer: StereoLoopCloser | None = None
        if cfg.loop.enabled:
            self.loop_closer = StereoLoopCloser(
                cfg.loop, self.K, cfg.run.async_backend, cfg.run.deterministic
            )
        # Dense depth and fusion beside tracking; compact keyframe depth maps are kept for
        # re-fusion with corrected poses after a loop.
        self.mapper = KeyframeMapper(
            cfg.fusion,
            threaded=cfg.run.async_backend,
            deterministic=self.deterministic,
            pose=self._keyframe_pose,
            keep=cfg.loop.enabled and cfg.loop.reintegrate,
            keep_max_mb=cfg.loop.reintegrate_max_mb,
        )
        # The frame pose: KLT features + PnP (step 2-3), or kiss-icp on the RGB-D depth.
        if cfg.tracking.odometry == "kiss-icp":
            if self.mode != "rgbd":
                raise InputError("--odometry kiss-icp needs depth: use it with --mode rgbd")
            threads = 1 if cfg.run.deterministic else 0  # one thread: the same poses every run
            self.odometry = KissOdometry(
                cam, cfg.tracking.max_depth_m, cfg.tracking.max_black_frames, threads
            )

    def _prepare_mask(self, mask: np.ndarray | None) -> np.ndarray | None:
        if mask is None:
            return None
        if self.rect is None:
            return mask
        return cv2.remap(mask, self.rect.map1x, self.rect.map1y, cv2.INTER_NEAREST)

    def T_world_cam(self, T_world_rect: np.ndarray) -> np.ndarray:
        """Pose of the unrectified camera from the pose of the rectified one."""
        return T_world_rect @ self.T_rect_cam

    def _keyframe_pose(self, kf: int) -> np.ndarray:
        """Keyframe kf's T_world_cam now (the camera its depth's R_cam_depth refers to)."""
        return self.T_world_cam(self.kf_rect_poses[kf])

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
        if self.odometry is not None:
            # 2-3. Pose by kiss-icp: the frame's depth registered to its voxel map. No features
            # are followed (a keyframe's own features serve loop closure only).
            self.map.keep_tracks(self.map.track_uv, np.zeros(len(self.map.track_ids), bool))
            T_prev_curr = self.odometry.track(frame)
            if T_prev_curr is None:
                tracked = False
                self.tracking_losses += 1
                T_prev_curr = self.velocity
            self.velocity = T_prev_curr
            self.T_world_rect = self.T_world_rect @ T_prev_curr
        elif self.prev_grey is not None and len(self.map.track_ids):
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
        # 4b. No map to track and too few features to start one (a black or blank frame): lost
        # (kiss-icp follows no features: only before its first keyframe).
        featureless = keyframe is None and not len(self.map.track_ids)
        if featureless and (self.odometry is None or self.last_kf is None):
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
        depth, interval), and its pose relative to the last keyframe."""
        T_kf_curr = (
            relative_pose(self.kf_rect_poses[self.last_kf], self.T_world_rect)
            if self.last_kf is not None
            else np.eye(4)
        )
        n_tracked, n_at_kf = len(self.map.track_ids), self.n_at_kf
        if self.odometry is not None and self.last_kf is not None:
            n_tracked = n_at_kf = 1  # kiss-icp follows no features: by parallax and interval
        due = trk.need_keyframe(
            T_kf_curr,
            n_tracked,
            n_at_kf,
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
        """The end of a step: remember the frame's pose relative to its keyframe (unless record
        is False), keep its grey image, report finished depth, build the StepResult."""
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
        return self.report.step_result(
            frame,
            T_world_cam=self.T_world_cam(self.T_world_rect),
            T_world_image=self.T_world_rect.copy(),
            tracked=tracked,
            keyframe=keyframe,
            image=image,
            n_inliers=n_inliers,
            keyframe_poses=kf_poses,
            timings=timings,
            t0=t0,
        )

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
        obs = StereoObservation(obs_ids, obs_uv[:, 0], obs_uv[:, 0] - obs_d, obs_uv[:, 1])
        new_points = {int(j): p for j, p in zip(new_ids, P_world, strict=True)}
        if self.odometry is not None:  # kiss-icp: the graph chains its motion (a landmark seen
            obs, new_points = obs.subset(np.zeros(len(obs_ids), bool)), {}  # once adds nothing)
        poses, points = self.graph.add_keyframe(
            kf_id, self.T_world_rect, obs, new_points, T_prev_curr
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
        depth = self.mapper.submit("depth", self._dense_depth, frame, left, right)
        # 5f. Fuse the keyframes whose poses have left the optimisation window (worker, in order).
        self.mapper.add(keyframe, depth, left, len(self.kf_times))
        self.mapper.fuse_settled(set(self.graph.window))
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

    def finish(self) -> Reconstruction:
        """Fuse every keyframe still waiting and wait for the worker (once, at the end of a run);
        after a loop closure, fuse every keyframe again with its corrected pose.

        Returns:
            The final Reconstruction (poses, cameras, mesh and points).
        """
        self.mapper.finish(refuse=bool(self.loops))
        return self._reconstruction(final=True)

    def snapshot(self) -> Reconstruction:
        """The Reconstruction so far (latest estimates; no mesh): for checkpoint writes."""
        return self._reconstruction(final=False)

    def _reconstruction(self, final: bool) -> Reconstruction:
        return self.report.reconstruction(final, featureless=self.featureless)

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
