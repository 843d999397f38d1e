"""engine.camera against closed-form models and synthetic rigs with known geometry."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from engine.camera import (
    depth_to_points,
    pose_inverse,
    project,
    project_distorted,
    rectify_rig,
    transform_points,
    undistort_points,
    unproject,
)
from engine.types import CameraModel, StereoRig

K = np.array([[800.0, 0.0, 330.0], [0.0, 790.0, 235.0], [0.0, 0.0, 1.0]])
W, H = 640, 480
D5 = np.array([-0.27, 0.12, 0.0015, -0.0008, -0.02])
D8 = np.array([0.4, -0.3, 0.001, 0.0005, 0.05, 0.6, -0.25, 0.1])
D_FISHEYE = np.array([0.05, -0.02, 0.004, -0.001])


def _points_in_view(n: int, seed: int = 0, zmin: float = 0.03, zmax: float = 0.12) -> np.ndarray:
    """Random camera-frame points whose undistorted projection lies inside the image."""
    rng = np.random.default_rng(seed)
    uv = rng.uniform([20, 20], [W - 20, H - 20], size=(n, 2))
    z = rng.uniform(zmin, zmax, n)
    x = (uv[:, 0] - K[0, 2]) / K[0, 0] * z
    y = (uv[:, 1] - K[1, 2]) / K[1, 1] * z
    return np.stack([x, y, z], axis=1)


def _brown_conrady(D: np.ndarray, xn: np.ndarray) -> np.ndarray:
    """OpenCV's radial-tangential (rational) distortion written out from its documentation."""
    k = np.zeros(8)
    k[: len(D)] = D
    k1, k2, p1, p2, k3, k4, k5, k6 = k
    x, y = xn[:, 0], xn[:, 1]
    r2 = x * x + y * y
    radial = (1 + k1 * r2 + k2 * r2**2 + k3 * r2**3) / (1 + k4 * r2 + k5 * r2**2 + k6 * r2**3)
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return np.stack([xd, yd], axis=1)


def _equidistant(D: np.ndarray, xn: np.ndarray) -> np.ndarray:
    """Kannala-Brandt / OpenCV fisheye distortion written out from its documentation."""
    r = np.linalg.norm(xn, axis=1)
    theta = np.arctan(r)
    k1, k2, k3, k4 = D
    theta_d = theta * (1 + k1 * theta**2 + k2 * theta**4 + k3 * theta**6 + k4 * theta**8)
    return xn * (theta_d / r)[:, None]


def test_project_matches_pinhole_formula_and_unproject_inverts_it():
    P = _points_in_view(500)
    uv = project(K, P)
    np.testing.assert_allclose(uv[:, 0], K[0, 0] * P[:, 0] / P[:, 2] + K[0, 2], rtol=1e-12)
    np.testing.assert_allclose(uv[:, 1], K[1, 1] * P[:, 1] / P[:, 2] + K[1, 2], rtol=1e-12)
    np.testing.assert_allclose(unproject(K, uv, P[:, 2]), P, rtol=1e-10, atol=1e-15)


def test_project_behind_camera_is_nan():
    uv = project(K, [[0.0, 0.0, -1.0], [0.1, 0.0, 0.0], [0.0, 0.0, 1.0]])
    assert np.isnan(uv[:2]).all() and np.isfinite(uv[2]).all()


@pytest.mark.parametrize(
    ("D", "model", "law"),
    [
        (D5, "pinhole", _brown_conrady),
        (D8, "pinhole", _brown_conrady),
        (D_FISHEYE, "fisheye", _equidistant),
    ],
    ids=["pinhole5", "pinhole8", "fisheye"],
)
def test_distorted_projection_and_undistortion_round_trip(D, model, law):
    cam = CameraModel(K=K, D=D, width=W, height=H, model=model)
    P = _points_in_view(400, seed=1)
    xn = P[:, :2] / P[:, 2:]
    uv = project_distorted(cam, P)
    # Against the model written out independently (pixels).
    xd = law(D, xn)
    np.testing.assert_allclose(uv, xd @ K[:2, :2].T + K[:2, 2], atol=1e-6)
    # Undistortion returns the normalised coordinates (1e-6 ~ 0.001 px at f = 800).
    np.testing.assert_allclose(undistort_points(cam, uv), xn, atol=1e-6)


def _synthetic_rig(model: str) -> tuple[StereoRig, np.ndarray, np.ndarray]:
    """A 5 mm rig with a small known rotation, offsets and distortion."""
    R, _ = cv2.Rodrigues(np.array([0.01, -0.02, 0.015]))
    T = np.array([-5.0e-3, 0.1e-3, 0.2e-3])
    if model == "fisheye":
        d_left, d_right = D_FISHEYE, D_FISHEYE * 0.8
    else:
        d_left, d_right = D5, D5 * 0.9
    K2 = K + np.array([[4.0, 0, -6.0], [0, 3.0, 5.0], [0, 0, 0]])
    left = CameraModel(K=K, D=d_left, width=W, height=H, model=model)
    right = CameraModel(K=K2, D=d_right, width=W, height=H, model=model)
    return StereoRig(left=left, right=right, R=R, T=T), R, T


_CRIT = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-14)


def _rectify_points(cam: CameraModel, uv: np.ndarray, R: np.ndarray, P: np.ndarray) -> np.ndarray:
    """Raw pixels -> rectified pixels with OpenCV's iterative undistortion run to convergence."""
    pts = uv[:, None].astype(np.float64)
    if cam.model == "fisheye":
        out = cv2.fisheye.undistortPoints(pts, cam.K, cam.D, R=R, P=P, criteria=_CRIT)
    else:
        out = cv2.undistortPoints(pts, cam.K, cam.D, R=R, P=P, criteria=_CRIT)
    return out[:, 0]


def _bilinear(img: np.ndarray, uv: np.ndarray) -> np.ndarray:
    return cv2.remap(
        img,
        uv[:, 0].astype(np.float32)[None],
        uv[:, 1].astype(np.float32)[None],
        cv2.INTER_LINEAR,
    )[0]


@pytest.mark.parametrize("model", ["pinhole", "fisheye"])
def test_rectify_rig_rows_depth_baseline(model):
    rig, R, T = _synthetic_rig(model)
    rect = rectify_rig(rig)
    # Ground truth: points 4-10 cm in front of the left camera, seen by both raw cameras.
    P_left = _points_in_view(300, seed=2, zmin=0.04, zmax=0.10)
    P_right = P_left @ R.T + T
    uv_l = project_distorted(rig.left, P_left)
    uv_r = project_distorted(rig.right, P_right)
    rl = _rectify_points(rig.left, uv_l, rect.R1, rect.P1)
    rr = _rectify_points(rig.right, uv_r, rect.R2, rect.P2)
    inside = (rl[:, 0] > 2) & (rl[:, 0] < W - 3) & (rl[:, 1] > 2) & (rl[:, 1] < H - 3)
    inside &= (rr[:, 0] > 2) & (rr[:, 0] < W - 3) & (rr[:, 1] > 2) & (rr[:, 1] < H - 3)
    assert inside.sum() > 100
    rl, rr, uv_l, uv_r, P_left = rl[inside], rr[inside], uv_l[inside], uv_r[inside], P_left[inside]
    # Rectified corresponding points share a row.
    np.testing.assert_allclose(rl[:, 1], rr[:, 1], atol=0.05)
    # Disparity -> depth equals the true depth along the rectified left z axis.
    z_true = (P_left @ rect.R1.T)[:, 2]
    z = rect.disparity_to_depth((rl[:, 0] - rr[:, 0]).astype(np.float32))
    np.testing.assert_allclose(z, z_true, rtol=1e-3)
    # The baseline equals |T|.
    np.testing.assert_allclose(rect.baseline, np.linalg.norm(T), rtol=1e-9)
    # The remap tables send each rectified point back to its raw pixel.
    np.testing.assert_allclose(
        np.stack([_bilinear(rect.map1x, rl), _bilinear(rect.map1y, rl)], axis=1), uv_l, atol=0.05
    )
    np.testing.assert_allclose(
        np.stack([_bilinear(rect.map2x, rr), _bilinear(rect.map2y, rr)], axis=1), uv_r, atol=0.05
    )


def test_rectify_rejects_vertical_rig():
    rig, _, _ = _synthetic_rig("pinhole")
    vertical = StereoRig(left=rig.left, right=rig.right, R=np.eye(3), T=np.array([0, -5e-3, 0]))
    with pytest.raises(Exception, match="vertical"):
        rectify_rig(vertical)


def test_pose_inverse_and_transform_points():
    R, _ = cv2.Rodrigues(np.array([0.3, -0.2, 0.5]))
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, [0.1, -0.2, 0.3]
    np.testing.assert_allclose(pose_inverse(T) @ T, np.eye(4), atol=1e-12)
    P = _points_in_view(10)
    np.testing.assert_allclose(
        transform_points(pose_inverse(T), transform_points(T, P)), P, atol=1e-12
    )


def test_depth_to_points_back_projects_a_plane():
    depth = np.full((H, W), 0.05, dtype=np.float32)
    depth[:10] = np.nan
    pts = depth_to_points(depth, K, stride=4)
    assert len(pts) == (H // 4 - 3) * (W // 4)  # rows 0, 4, 8 are NaN
    np.testing.assert_allclose(pts[:, 2], 0.05, rtol=1e-6)
    np.testing.assert_allclose(project(K, pts)[0], [0.0, 12.0], atol=1e-4)


@pytest.mark.parametrize("model", ["pinhole", "fisheye"])
def test_undistort_points_converges_in_the_corners(model):
    """Strong wide-angle distortion (EuRoC-like numbers), every pixel up to the image corners:
    undistort then re-distort must come back to the same pixel (OpenCV's fixed 5 iterations
    leave up to 0.3 px here)."""
    Kw = np.array([[458.654, 0.0, 367.215], [0.0, 457.296, 248.375], [0.0, 0.0, 1.0]])
    D = np.array([-0.2834, 0.0740, 0.0002, 0.00002]) if model == "pinhole" else D_FISHEYE
    cam = CameraModel(K=Kw, D=D, width=752, height=480, model=model)
    u, v = np.meshgrid(np.linspace(0, 751, 48), np.linspace(0, 479, 32))
    uv = np.stack([u.ravel(), v.ravel()], axis=1)
    xn = undistort_points(cam, uv)
    back = project_distorted(cam, np.column_stack([xn, np.ones(len(xn))]))
    np.testing.assert_allclose(back, uv, atol=1e-3)
