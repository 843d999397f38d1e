"""Windowed monocular bundle adjustment (GTSAM) and the Sim(3) pose graph of loop closure.

Like engine/slam/pose_graph.py (see there why not iSAM2): a fresh factor graph per call over a
window of keyframes, solved by Levenberg-Marquardt from the current estimates. Variables: X(k)
keyframe poses T_world_cam, L(j) landmarks (world, map units). Projection factors with a Huber
kernel; the fixed keyframes (at least two: a monocular window has a 7-dof gauge including scale) are
held by tight priors. Poses leave as 4x4 float64 arrays.
"""

from __future__ import annotations

from collections.abc import Sequence

import gtsam
import numpy as np
from gtsam.symbol_shorthand import L, X

from engine.slam.pose_graph import levenberg_marquardt
from engine.types import F64

Observation = tuple[int, int, float, float]  # (keyframe id, landmark id, u, v) in pixels


def windowed_ba(
    poses: dict[int, F64],
    points: dict[int, np.ndarray],
    obs: Sequence[Observation],
    K: F64,
    fixed: set[int],
    iterations: int = 10,
    pixel_sigma: float = 1.0,
    huber_k: float = 1.345,
    outlier_px: float = 4.0,
) -> tuple[dict[int, F64], dict[int, np.ndarray], np.ndarray]:
    """Bundle-adjust keyframe poses and landmarks from their projections.

    Args:
        poses: keyframe id -> T_world_cam initial estimate (every keyframe that observes).
        points: landmark id -> initial world position.
        obs: (keyframe id, landmark id, u, v) observations (undistorted pixels).
        K: 3x3 pinhole intrinsics. fixed: keyframe ids held at their estimate (the gauge; give at
            least two, or one plus landmarks seen by fixed keyframes only).
        iterations: LM iterations. pixel_sigma: measurement std (px). huber_k: Huber threshold
            (in sigmas). outlier_px: reprojection error above which an observation is an outlier
            after the optimisation.

    Returns:
        (optimised poses of all keyframes in `poses`, optimised points, bool per observation:
        inlier after the optimisation).
    """
    cal = gtsam.Cal3_S2(K[0, 0], K[1, 1], 0.0, K[0, 2], K[1, 2])
    noise = gtsam.noiseModel.Robust.Create(
        gtsam.noiseModel.mEstimator.Huber.Create(huber_k),
        gtsam.noiseModel.Isotropic.Sigma(2, pixel_sigma),
    )
    hold = gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)
    # 1. Landmarks need two observations to be constrained.
    count: dict[int, int] = {}
    for k, j, _, _ in obs:
        if k in poses and j in points:
            count[j] = count.get(j, 0) + 1
    use = [i for i, (k, j, _, _) in enumerate(obs) if k in poses and j in points and count[j] >= 2]
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    # 2. Poses (the fixed ones under tight priors), landmarks and projection factors.
    for k, T in poses.items():
        values.insert(X(k), gtsam.Pose3(T))
        if k in fixed:
            graph.add(gtsam.PriorFactorPose3(X(k), gtsam.Pose3(T), hold))
    used_pts = {obs[i][1] for i in use}
    for j in used_pts:
        values.insert(L(j), gtsam.Point3(*points[j]))
    for i in use:
        k, j, u, v = obs[i]
        graph.add(
            gtsam.GenericProjectionFactorCal3_S2(
                gtsam.Point2(float(u), float(v)), noise, X(k), L(j), cal
            )
        )
    # 3. Levenberg-Marquardt; a failure keeps the estimates.
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(iterations)
    params.setRelativeErrorTol(1e-5)
    est, _ = levenberg_marquardt(graph, values, params, "bundle adjustment")
    out_poses = {k: est.atPose3(X(k)).matrix() for k in poses}
    out_pts = dict(points)
    for j in used_pts:
        out_pts[j] = np.asarray(est.atPoint3(L(j)), dtype=np.float64)
    # 4. Outliers: observations that reproject far or behind the camera after the optimisation.
    inlier = np.zeros(len(obs), bool)
    if use:
        o = np.array([obs[i] for i in use], dtype=np.float64)
        kk, jj = o[:, 0].astype(np.int64), o[:, 1].astype(np.int64)
        kf_ids = np.array(list(out_poses))
        Ts = np.array([out_poses[k] for k in kf_ids])
        order = np.argsort(kf_ids)
        row = order[np.searchsorted(kf_ids, kk, sorter=order)]
        P = np.array([out_pts[j] for j in jj])
        R, t = Ts[row, :3, :3], Ts[row, :3, 3]
        c = np.einsum("nji,nj->ni", R, P - t)  # R^T (P - t)
        z = c[:, 2]
        front = z > 1e-9
        q = c[:, :2] / np.where(front, z, 1.0)[:, None]
        u = K[0, 0] * q[:, 0] + K[0, 2]
        v = K[1, 1] * q[:, 1] + K[1, 2]
        inlier[np.asarray(use)] = front & (np.hypot(u - o[:, 2], v - o[:, 3]) < outlier_px)
    return out_poses, out_pts, inlier


def _sim3(T: F64) -> gtsam.Similarity3:
    return gtsam.Similarity3(gtsam.Rot3(T[:3, :3]), gtsam.Point3(*T[:3, 3]), 1.0)


def sim3_matrix(S: gtsam.Similarity3) -> F64:
    """4x4 [sR t; 0 1] (p' = s R p + t) of a gtsam Similarity3 (whose matrix is [R t; 0 1/s]:
    gtsam maps p to s (R p + t))."""
    M = np.asarray(S.matrix(), dtype=np.float64)
    return M / M[3, 3]


def optimise_sim3_graph(
    poses: dict[int, F64],
    edges: Sequence[tuple[int, int, F64]],
    loops: Sequence[tuple[int, int, F64]],
    fixed: int,
    iterations: int = 20,
    loop_sigma: float = 0.01,
) -> dict[int, F64]:
    """Sim(3) pose-graph optimisation after a loop closure (Strasdat et al. 2010).

    Nodes are the keyframes' world-from-camera similarities (scale 1 at the start). Odometry edges
    hold the current relative poses (scale 1), loop edges the measured similarity between the two
    keyframes of a loop; the drift, scale drift included, is spread along the path.

    Args:
        poses: keyframe id -> T_world_cam current estimates.
        edges: (a, b, S_a_b) odometry/covisibility constraints (4x4 similarity matrices).
        loops: (a, b, S_a_b) loop constraints (4x4 [sR t; 0 1] mapping b coords to a coords).
        fixed: keyframe id held (the gauge). iterations: LM iterations.
        loop_sigma: std of the loop edges (the odometry edges have 0.01 in every coordinate);
            smaller makes the loops win over the drifted odometry.

    Returns:
        keyframe id -> 4x4 corrected world-from-camera similarity [sR t; 0 1] (scale s per
        keyframe: points in that camera's frame scale by s).
    """
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    # Tangent order of Similarity3: rotation (3), translation (3), log-scale (1).
    odo = gtsam.noiseModel.Diagonal.Sigmas(np.array([0.01] * 3 + [0.01] * 3 + [0.01]))
    lp = gtsam.noiseModel.Isotropic.Sigma(7, loop_sigma)
    for k, T in poses.items():
        values.insert(X(k), _sim3(T))
    graph.add(
        gtsam.PriorFactorSimilarity3(
            X(fixed), _sim3(poses[fixed]), gtsam.noiseModel.Isotropic.Sigma(7, 1e-6)
        )
    )
    for a, b, S in edges:
        graph.add(gtsam.BetweenFactorSimilarity3(X(a), X(b), _from_matrix(S), odo))
    for a, b, S in loops:
        graph.add(gtsam.BetweenFactorSimilarity3(X(a), X(b), _from_matrix(S), lp))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(iterations)
    est, _ = levenberg_marquardt(graph, values, params, "Sim(3) pose graph")
    return {k: sim3_matrix(est.atSimilarity3(X(k))) for k in poses}


def _from_matrix(S: F64) -> gtsam.Similarity3:
    """gtsam Similarity3 of a 4x4 [sR t; 0 1] (gtsam's translation is t / s)."""
    s = float(np.cbrt(np.linalg.det(S[:3, :3])))
    return gtsam.Similarity3(gtsam.Rot3(S[:3, :3] / s), gtsam.Point3(*(S[:3, 3] / s)), s)
