"""RGB-D odometry by kiss-icp (PRBonn, MIT): each frame's depth, back-projected into a point cloud
of its camera, is registered to kiss-icp's local voxel map (point-to-point ICP, robust kernel,
adaptive threshold, constant-velocity guess). The engine takes the frame-to-frame motion and
chains it onto its own pose, so its keyframe logic, pose graph, loop closure and fusion run as
with feature tracking (`tracking.odometry = "kiss-icp"`, `endofuse run --odometry kiss-icp`).

kiss-icp is built for LiDAR (100 m range, 1 m voxels, sparse scans). Its settings here come from
the depth scale of the first frame with depth (its median z): voxels of z / 40 (5 cm at a
Kinect's 2 m, 1 mm at an endoscope's 40 mm), the initial and minimum-motion thresholds of the
adaptive correspondence gate in proportion, a range limit of the tracking depth limit (or 4 x z),
the ICP's convergence test in voxels, no deskewing (a depth image is one instant) and few points
per voxel (dense depth fills every voxel at once; more points only slow the neighbour search).

Frames: kiss-icp's world is its first frame's camera; a pose from it is T_first_cam. The motion
handed to the engine is T_prev_curr = inv(T_first_prev) @ T_first_curr (OpenCV camera axes).
"""

from __future__ import annotations

import logging

import numpy as np

from engine.camera import undistort_points
from engine.errors import FrameError, TrackingError
from engine.types import F64, CameraModel, Frame

log = logging.getLogger(__name__)

VOXEL_PER_DEPTH = 1.0 / 40.0  # kiss-icp voxel size as a share of the median depth
THRESHOLD_VOXELS = 2.0  # initial adaptive threshold (correspondence sigma), in voxels
MIN_MOTION_VOXELS = 0.2  # motion below which the adaptive threshold is not updated, in voxels
RANGE_PER_DEPTH = 4.0  # range limit without tracking.max_depth_m, in median depths
POINTS_PER_VOXEL = 3  # kiss-icp's map keeps at most this many points per voxel
PIXEL_STRIDE = 4  # every n-th pixel back-projected (the ICP subsamples to 1.5 voxels anyway)
MIN_POINTS = 200  # valid depth points a frame needs to be registered
CONVERGED_VOXELS = 0.01  # ICP stops when an update moves less (kiss-icp: 1e-4, for metres)


class KissOdometry:
    """Frame-to-map odometry by kiss-icp on an RGB-D camera's depth.

    Args:
        cam: the depth (= colour) camera; its distortion is undone in the back-projection.
        max_depth_m: ignore depth beyond (None: RANGE_PER_DEPTH x the first median depth).
        max_empty_frames: frames without usable depth before a first registered one: refused.
        threads: kiss-icp worker threads (1: the same result on every run; 0: all cores).
    """

    def __init__(
        self,
        cam: CameraModel,
        max_depth_m: float | None = None,
        max_empty_frames: int = 25,
        threads: int = 1,
    ):
        self.cam = cam
        self.max_depth_m = max_depth_m
        self.max_empty_frames = max_empty_frames
        self.threads = threads
        # Undistorted viewing rays (x/z, y/z) of the sampled pixels, computed once.
        s = PIXEL_STRIDE
        v, u = np.mgrid[0 : cam.height : s, 0 : cam.width : s]
        xy = undistort_points(cam, np.stack([u.ravel(), v.ravel()], 1).astype(np.float64))
        self._rays = xy.reshape(v.shape + (2,))
        self._icp = None  # kiss_icp.kiss_icp.KissICP, made at the first frame with depth
        self.voxel_size_m: float | None = None
        self.empty_frames = 0  # consecutive frames without usable depth

    def points(self, frame: Frame) -> F64:
        """The frame's valid depth as Nx3 points of its camera (metres, OpenCV axes)."""
        d = frame.depth
        h, w = self.cam.height, self.cam.width
        if d is None or d.shape[:2] != (h, w):
            got = "none" if d is None else f"{d.shape[1]}x{d.shape[0]}"
            raise FrameError(
                f"depth image is {got}; kiss-icp odometry expects {w}x{h} metres", frame=frame.index
            )
        z = np.asarray(d, dtype=np.float64)[::PIXEL_STRIDE, ::PIXEL_STRIDE]
        ok = np.isfinite(z) & (z > 0)
        if self.max_depth_m is not None:
            ok &= z < self.max_depth_m
        xy = self._rays[ok]
        return np.column_stack([xy * z[ok, None], z[ok]])

    def track(self, frame: Frame) -> F64 | None:
        """Register one frame.

        Args:
            frame: an RGB-D frame (depth in metres, 0 or NaN invalid).

        Returns:
            T_prev_curr (4x4, metres): this frame's camera relative to the previous frame's; None
            when the frame has fewer than MIN_POINTS valid depth points (the frame is lost; the
            map keeps its points and the motion model steps on).

        Raises:
            FrameError: the depth image is missing or of another size than the camera.
            TrackingError: no usable depth in the first max_empty_frames frames.
        """
        P = self.points(frame)
        # 1. Too little depth: the frame is lost; a source that starts so is refused.
        if len(P) < MIN_POINTS:
            self.empty_frames += 1
            if self._icp is None and self.empty_frames >= self.max_empty_frames:
                raise TrackingError(
                    f"no usable depth in the first {self.empty_frames} frames (kiss-icp "
                    f"odometry needs at least {MIN_POINTS} valid depth pixels per frame; is the "
                    "depth image empty or in another unit?)",
                    frame=frame.index,
                )
            if self.empty_frames == 1:
                log.warning("frame %d: %d valid depth points, frame lost", frame.index, len(P))
            if self._icp is not None:  # kiss-icp's constant-velocity model steps over the frame
                self._icp.last_pose = self._icp.last_pose @ self._icp.last_delta
            return None
        self.empty_frames = 0
        # 2. The first frame with depth sets kiss-icp's scale.
        if self._icp is None:
            self._icp = self._make(float(np.median(P[:, 2])))
        # 3. Register to the local map (one instant per image: no deskew timestamps).
        T_first_prev = self._icp.last_pose.copy()
        self._icp.register_frame(P, np.zeros(len(P)))
        return np.linalg.inv(T_first_prev) @ self._icp.last_pose

    def _make(self, median_depth_m: float):
        """kiss-icp with its LiDAR defaults scaled to this depth."""
        from kiss_icp.config import KISSConfig
        from kiss_icp.kiss_icp import KissICP

        voxel = VOXEL_PER_DEPTH * median_depth_m
        cfg = KISSConfig()
        cfg.data.max_range = self.max_depth_m or RANGE_PER_DEPTH * median_depth_m
        cfg.data.min_range = 0.0
        cfg.data.deskew = False
        cfg.mapping.voxel_size = voxel
        cfg.mapping.max_points_per_voxel = POINTS_PER_VOXEL
        cfg.registration.max_num_threads = self.threads
        cfg.registration.convergence_criterion = CONVERGED_VOXELS * voxel
        cfg.adaptive_threshold.initial_threshold = THRESHOLD_VOXELS * voxel
        cfg.adaptive_threshold.min_motion_th = MIN_MOTION_VOXELS * voxel
        self.voxel_size_m = voxel
        log.info(
            "kiss-icp odometry: median depth %.4f m, voxel %.4f m, range %.3f m",
            median_depth_m, voxel, cfg.data.max_range,
        )  # fmt: skip
        return KissICP(cfg)
