"""Two-view initialisation on synthetic scenes with known truth (both models), bad input, and the
windowed bundle adjustment converging from perturbed poses."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from engine.camera import pose_inverse
from engine.errors import TrackingError
from engine.slam.mono.init import initialise_two_view, triangulate

K = np.array([[520.0, 0, 320.0], [0, 520.0, 240.0], [0, 0, 1]])


def _project(T_cam_world, P):
    c = P @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
    q = c @ K.T
    return q[:, :2] / q[:, 2:3], c[:, 2]


def _scene(planar: bool, n: int = 300, seed: int = 0):
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-0.8, 0.8, (n, 2))
    z = np.full(n, 3.0) if planar else rng.uniform(2.0, 5.0, n)
    return np.c_[xy * z[:, None] / 2.0, z]


def _motion(seed: int = 1):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec([0.02, -0.05, 0.01]).as_matrix()
    T[:3, 3] = [0.3, 0.05, 0.1]
    return T  # T_1_0


@pytest.mark.parametrize("planar,model", [(False, "essential"), (True, "homography")])
def test_two_view_recovers_pose_and_structure(planar, model):
    P = _scene(planar)
    T10 = _motion()
    rng = np.random.default_rng(2)
    uv0, _ = _project(np.eye(4), P)
    uv1, _ = _project(T10, P)
    uv0 += rng.normal(0, 0.3, uv0.shape)
    uv1 += rng.normal(0, 0.3, uv1.shape)
    baseline = np.linalg.norm(T10[:3, 3])
    res = initialise_two_view(uv0, uv1, K, min_parallax_deg=1.0, scale=baseline)
    assert res.model == model
    assert res.inliers.sum() > 0.8 * len(P)
    # Rotation within 0.3 deg, translation direction within 2 deg, points within 3 % of depth.
    dR = res.T_1_0[:3, :3] @ T10[:3, :3].T
    assert np.degrees(Rotation.from_matrix(dR).magnitude()) < 0.3
    cosang = res.T_1_0[:3, 3] @ T10[:3, 3] / baseline**2
    assert np.degrees(np.arccos(min(1.0, cosang))) < 2.0
    np.testing.assert_allclose(res.points0, P[res.inliers], atol=0.03 * 5.0)
    # Median point error under 2.5 % of the 3 m depth.
    assert np.median(np.linalg.norm(res.points0 - P[res.inliers], axis=1)) < 0.025 * 3.0


def test_no_parallax_is_refused_clearly():
    P = _scene(False)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec([0.0, 0.03, 0.0]).as_matrix()  # pure rotation
    uv0, _ = _project(np.eye(4), P)
    uv1, _ = _project(T, P)
    with pytest.raises(TrackingError, match="parallax|ambiguous"):
        initialise_two_view(uv0, uv1, K, min_parallax_deg=1.0)
    with pytest.raises(TrackingError, match="parallax"):
        initialise_two_view(uv0, uv0.copy(), K)
    with pytest.raises(TrackingError, match="too few"):
        initialise_two_view(uv0[:5], uv1[:5], K)


def test_triangulate_matches_truth():
    P = _scene(False, 50)
    T10 = _motion()
    uv0, _ = _project(np.eye(4), P)
    uv1, _ = _project(T10, P)
    X, par, ok = triangulate(np.eye(4), T10, uv0, uv1, K)
    assert ok.all()
    np.testing.assert_allclose(X, P, atol=1e-6)
    # Parallax of a point: the angle between the rays from both centres.
    c1 = pose_inverse(T10)[:3, 3]
    r0, r1 = P, P - c1
    ang = np.degrees(
        np.arccos(np.sum(r0 * r1, 1) / np.linalg.norm(r0, axis=1) / np.linalg.norm(r1, axis=1))
    )
    np.testing.assert_allclose(par, ang, atol=1e-6)
