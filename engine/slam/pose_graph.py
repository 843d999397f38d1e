"""The keyframe pose graph: a GTSAM sliding-window stereo bundle adjustment.

The only module that imports gtsam. Variables: X(k) keyframe poses (world-from-camera of the
rectified left camera), L(j) landmarks (world points, metres). Factors: GenericStereoFactor3D with
a Huber kernel per stereo observation, a weak between-factor from tracking between consecutive
keyframes, and a prior that holds the oldest keyframe of the window at its current estimate (the
gauge). Poses leave this module as 4x4 float64 arrays.

Why not iSAM2: measured on this machine (2 cores) with ~950 landmarks seen by every keyframe, one
ISAM2.update took ~1.1 s per keyframe (QR factorisation: 10-40 s), and gtsam's fixed-lag smoothers
(Incremental and Batch) failed while marginalising landmarks (IndeterminantLinearSystem, "key has
no clique in the Bayes tree"). A fresh factor graph over the newest `window_keyframes` keyframes
solved by Levenberg-Marquardt from the current estimates takes ~100 ms for 12 keyframes and 10k
factors, and keeps the problem bounded. Keyframes that leave the window keep their last estimate.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass

import gtsam
import numpy as np
from gtsam.symbol_shorthand import L, X

from engine.camera import pose_inverse
from engine.config import PoseGraphConfig
from engine.types import F64

log = logging.getLogger(__name__)


def levenberg_marquardt(
    graph: gtsam.NonlinearFactorGraph,
    values: gtsam.Values,
    params: gtsam.LevenbergMarquardtParams,
    what: str,
) -> tuple[gtsam.Values, bool]:
    """Levenberg-Marquardt from the current estimates; a failure (an indeterminant system) is
    logged with `what` and keeps them.

    Returns:
        (the estimate, whether the optimisation succeeded).
    """
    try:
        return gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize(), True
    except RuntimeError as e:
        log.warning("%s failed: %s", what, str(e).strip().splitlines()[0])
        return values, False


@dataclass(frozen=True)
class StereoObservation:
    """Stereo observations of landmarks in one keyframe (rectified pixels)."""

    landmark_ids: np.ndarray  # (N,) int64
    u_left: np.ndarray  # (N,)
    u_right: np.ndarray  # (N,)
    v: np.ndarray  # (N,)

    def subset(self, keep: np.ndarray) -> StereoObservation:
        return StereoObservation(
            self.landmark_ids[keep], self.u_left[keep], self.u_right[keep], self.v[keep]
        )


@dataclass
class _KeyframeRecord:
    obs: StereoObservation
    T_prev_curr: F64 | None
    prev: int | None


class PoseGraph:
    """A sliding-window stereo bundle adjustment over the newest keyframes.

    Args:
        cfg: the pose-graph stage config.
        fx, fy, cx, cy: rectified intrinsics (pixels). baseline: metres.
    """

    def __init__(
        self, cfg: PoseGraphConfig, fx: float, fy: float, cx: float, cy: float, baseline: float
    ):
        self.cfg = cfg
        self.K = gtsam.Cal3_S2Stereo(fx, fy, 0.0, cx, cy, baseline)
        # Noise models are built once from the config.
        self.stereo_noise = gtsam.noiseModel.Robust.Create(
            gtsam.noiseModel.mEstimator.Huber.Create(cfg.huber_k),
            gtsam.noiseModel.Isotropic.Sigma(3, cfg.pixel_sigma),
        )
        self.prior_noise = gtsam.noiseModel.Diagonal.Sigmas(
            np.array([cfg.prior_rot_sigma] * 3 + [cfg.prior_trans_sigma] * 3)
        )
        self.odom_noise = gtsam.noiseModel.Diagonal.Sigmas(
            np.array([cfg.odom_rot_sigma] * 3 + [cfg.odom_trans_sigma] * 3)
        )
        self.lm_params = gtsam.LevenbergMarquardtParams()
        self.lm_params.setMaxIterations(cfg.max_iterations)
        self.lm_params.setRelativeErrorTol(1e-4)
        self.records: dict[int, _KeyframeRecord] = {}
        self.poses: dict[int, F64] = {}  # keyframe id -> latest estimate (also of older ones)
        self.landmarks: dict[int, np.ndarray] = {}  # landmarks seen in the window
        self.order: list[int] = []  # keyframes in the window, oldest first
        self.failures = 0
        self._last: tuple[gtsam.NonlinearFactorGraph, gtsam.Values] | None = None

    @property
    def window(self) -> list[int]:
        """Keyframe ids currently optimised, oldest first."""
        return list(self.order)

    def add_keyframe(
        self,
        kf_id: int,
        T_world_cam: F64,
        obs: StereoObservation,
        new_landmarks: dict[int, np.ndarray],
        T_prev_curr: F64 | None = None,
    ) -> tuple[dict[int, F64], dict[int, np.ndarray]]:
        """Add a keyframe with its stereo observations and re-optimise the window.

        Args:
            kf_id: keyframe id. T_world_cam: initial pose (from tracking).
            obs: stereo observations; landmarks must be in the window or listed in new_landmarks.
            new_landmarks: landmark id -> initial world position for landmarks first seen here.
            T_prev_curr: relative pose from tracking w.r.t. the previous keyframe (weak factor).

        Returns:
            (keyframe id -> optimised T_world_cam for the keyframes in the window,
             landmark id -> optimised world position for the landmarks in the window).
        """
        prev = self.order[-1] if self.order else None
        # 1. Keep observations of known landmarks in front of the camera, or of new ones.
        T_cam_world = pose_inverse(T_world_cam)
        keep = np.zeros(len(obs.landmark_ids), bool)
        for i, j in enumerate(obs.landmark_ids):
            j = int(j)
            if j in self.landmarks:
                keep[i] = (T_cam_world[2, :3] @ self.landmarks[j] + T_cam_world[2, 3]) > 1e-4
            else:
                keep[i] = j in new_landmarks
        self.records[kf_id] = _KeyframeRecord(obs.subset(keep), T_prev_curr, prev)
        self.poses[kf_id] = T_world_cam
        for j, p in new_landmarks.items():
            self.landmarks.setdefault(j, np.asarray(p, dtype=np.float64))
        # 2. Slide the window; forget records and landmarks that left it.
        self.order.append(kf_id)
        for k in self.order[: -self.cfg.window_keyframes]:
            del self.records[k]
        self.order = self.order[-self.cfg.window_keyframes :]
        seen = set()
        for k in self.order:
            seen.update(int(j) for j in self.records[k].obs.landmark_ids)
        self.landmarks = {j: p for j, p in self.landmarks.items() if j in seen}
        # 3. A fresh factor graph and values over the window.
        graph, values = self._build()
        self._last = (graph, values)
        # 4. Levenberg-Marquardt from the current estimates; a failure keeps them.
        est, ok = levenberg_marquardt(
            graph, values, self.lm_params, f"pose graph optimisation at keyframe {kf_id}"
        )
        self.failures += not ok
        # 5. Optimised poses and landmarks flow back.
        for k in self.order:
            self.poses[k] = est.atPose3(X(k)).matrix()
        for j in self.landmarks:
            self.landmarks[j] = np.asarray(est.atPoint3(L(j)), dtype=np.float64)
        self._last = (graph, est)
        return {k: self.poses[k] for k in self.order}, dict(self.landmarks)

    def _build(self) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values]:
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        oldest = self.order[0]
        graph.add(
            gtsam.PriorFactorPose3(X(oldest), gtsam.Pose3(self.poses[oldest]), self.prior_noise)
        )
        for k in self.order:
            values.insert(X(k), gtsam.Pose3(self.poses[k]))
        for j, p in self.landmarks.items():
            values.insert(L(j), gtsam.Point3(*p))
        for k in self.order:
            rec = self.records[k]
            if rec.prev is not None and rec.T_prev_curr is not None and rec.prev in self.records:
                graph.add(
                    gtsam.BetweenFactorPose3(
                        X(rec.prev), X(k), gtsam.Pose3(rec.T_prev_curr), self.odom_noise
                    )
                )
            o = rec.obs
            for j, ul, ur, v in zip(o.landmark_ids, o.u_left, o.u_right, o.v, strict=True):
                graph.add(
                    gtsam.GenericStereoFactor3D(
                        gtsam.StereoPoint2(float(ul), float(ur), float(v)),
                        self.stereo_noise,
                        X(k),
                        L(int(j)),
                        self.K,
                    )
                )
        return graph, values

    def apply_correction(self, new_poses: dict[int, F64]) -> dict[int, np.ndarray]:
        """Move keyframes to corrected poses (a loop closure); each window landmark moves with
        the oldest window keyframe that observes it, so the next window optimisation starts
        consistent.

        Args:
            new_poses: keyframe id -> corrected T_world_cam (any subset of the keyframes).

        Returns:
            landmark id -> corrected world position for the landmarks in the window.
        """
        owner: dict[int, int] = {}
        for k in self.order:  # oldest first: the first keyframe seen owns the landmark
            for j in self.records[k].obs.landmark_ids:
                owner.setdefault(int(j), k)
        for j, k in owner.items():
            if j in self.landmarks and k in new_poses:
                C = new_poses[k] @ pose_inverse(self.poses[k])
                self.landmarks[j] = C[:3, :3] @ self.landmarks[j] + C[:3, 3]
        for k, T in new_poses.items():
            self.poses[k] = np.asarray(T, dtype=np.float64).copy()
        self._last = None
        return dict(self.landmarks)

    def marginal_covariance(self, kf_id: int) -> F64 | None:
        """6x6 marginal covariance (rotation, translation) of a keyframe in the window."""
        if kf_id not in self.order or self._last is None:
            return None
        graph, est = self._last
        return np.asarray(gtsam.Marginals(graph, est).marginalCovariance(X(kf_id)))


def relative_pose(T_world_a: F64, T_world_b: F64) -> F64:
    """T_a_b from two world-from-camera poses."""
    return pose_inverse(T_world_a) @ T_world_b


def optimise_pose_graph(
    poses: dict[int, F64],
    edges: Sequence[tuple[int, int, F64]],
    loops: Sequence[tuple[int, int, F64]],
    fixed: int,
    sigmas: tuple[float, float] = (0.01, 0.0005),
    loop_sigmas: tuple[float, float] | None = None,
    huber_k: float = 1.345,
    iterations: int = 30,
) -> dict[int, F64]:
    """Global SE(3) pose-graph optimisation over every keyframe (after a loop closure).

    Nodes are the keyframes' world-from-camera poses; odometry/covisibility edges hold relative
    poses taken from the current estimates, loop edges the relative poses measured by place
    recognition. Every edge has a Huber kernel (a wrong loop cannot drag the whole graph).

    Args:
        poses: keyframe id -> 4x4 T_world_cam current estimates (metres).
        edges: (a, b, T_a_b) odometry/covisibility constraints.
        loops: (a, b, T_a_b) loop constraints (maps b coordinates to a coordinates).
        fixed: keyframe id held at its current pose (the gauge).
        sigmas: (rotation rad, translation m) std of an odometry edge.
        loop_sigmas: the same for the loop edges (None: as the odometry edges).
        huber_k: Huber threshold in sigmas. iterations: Levenberg-Marquardt iterations.

    Returns:
        keyframe id -> corrected 4x4 T_world_cam (the input poses when the optimisation fails).
    """

    def noise(rot: float, trans: float) -> gtsam.noiseModel.Base:
        # Pose3 tangent order: rotation (3), translation (3).
        return gtsam.noiseModel.Robust.Create(
            gtsam.noiseModel.mEstimator.Huber.Create(huber_k),
            gtsam.noiseModel.Diagonal.Sigmas(np.array([rot] * 3 + [trans] * 3)),
        )

    odo = noise(*sigmas)
    lp = noise(*(loop_sigmas or sigmas))
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    for k, T in poses.items():
        values.insert(X(k), gtsam.Pose3(T))
    graph.add(
        gtsam.PriorFactorPose3(
            X(fixed), gtsam.Pose3(poses[fixed]), gtsam.noiseModel.Isotropic.Sigma(6, 1e-9)
        )
    )
    for (a, b, T), model in [(e, odo) for e in edges] + [(lo, lp) for lo in loops]:
        graph.add(gtsam.BetweenFactorPose3(X(a), X(b), gtsam.Pose3(T), model))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(iterations)
    est, _ = levenberg_marquardt(graph, values, params, "SE(3) pose graph")
    return {k: est.atPose3(X(k)).matrix() for k in poses}
