"""Projection, unprojection, distortion and stereo rectification.

OpenCV camera frame: x right, y down, z forward. Pixel centres are at integer coordinates.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from engine.errors import CalibrationError
from engine.types import F64, CameraModel, StereoRig


def project(K: F64, points_cam: npt.ArrayLike) -> F64:
    """Project Nx3 camera-frame points with an undistorted pinhole K.

    Returns:
        Nx2 pixel coordinates (NaN for points with z <= 0).
    """
    P = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)
    z = P[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (P[:, :2] / z[:, None]) @ K[:2, :2].T + K[:2, 2]
    uv[z <= 0] = np.nan
    return uv


def unproject(K: F64, uv: npt.ArrayLike, depth: npt.ArrayLike) -> F64:
    """Back-project Nx2 pixels at z-depths (metres) through an undistorted pinhole K.

    Returns:
        Nx3 camera-frame points.
    """
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    z = np.asarray(depth, dtype=np.float64).reshape(-1)
    x = (uv[:, 0] - K[0, 2]) / K[0, 0]
    y = (uv[:, 1] - K[1, 2]) / K[1, 1]
    return np.stack([x * z, y * z, z], axis=1)


def project_distorted(cam: CameraModel, points_cam: npt.ArrayLike) -> F64:
    """Project Nx3 camera-frame points through the camera's full distortion model."""
    P = np.asarray(points_cam, dtype=np.float64).reshape(-1, 1, 3)
    rvec = np.zeros(3)
    tvec = np.zeros(3)
    if cam.model == "fisheye":
        uv, _ = cv2.fisheye.projectPoints(P, rvec, tvec, cam.K, cam.D[:4])
    else:
        uv, _ = cv2.projectPoints(P, rvec, tvec, cam.K, cam.D)
    return uv.reshape(-1, 2)


def undistort_points(cam: CameraModel, uv: npt.ArrayLike) -> F64:
    """Map distorted pixels to normalised undistorted image coordinates (x/z, y/z), Nx2."""
    pts = np.asarray(uv, dtype=np.float64).reshape(-1, 1, 2)
    # Iterate to convergence: OpenCV's default 5 iterations leave ~0.3 px in wide-angle corners.
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-10)
    if cam.model == "fisheye":
        out = cv2.fisheye.undistortPoints(pts, cam.K, cam.D[:4], criteria=crit)
    else:
        out = cv2.undistortPoints(pts, cam.K, cam.D, criteria=crit)
    return out.reshape(-1, 2)


def depth_to_points(depth: npt.ArrayLike, K: F64, stride: int = 1) -> F64:
    """Back-project a depth image (metres, NaN/0 invalid) into Nx3 points of its own frame."""
    d = np.asarray(depth, dtype=np.float64)[::stride, ::stride]
    h, w = d.shape
    u, v = np.meshgrid(np.arange(w) * stride, np.arange(h) * stride)
    ok = np.isfinite(d) & (d > 0)
    return unproject(K, np.stack([u[ok], v[ok]], axis=1), d[ok])


@dataclass(frozen=True)
class Rectification:
    """Rectification of a stereo rig, computed once per rig.

    K: 3x3 intrinsics shared by both rectified images. baseline: metres (positive).
    R1/R2: rotations from the unrectified left/right camera frames to the rectified ones
    (x_rect_left = R1 @ x_left). map1x/map1y, map2x/map2y: remap tables for left/right.
    Q: OpenCV 4x4 disparity-to-depth matrix. size: (width, height) of the rectified images.
    """

    K: F64
    baseline: float
    R1: F64
    R2: F64
    P1: F64
    P2: F64
    Q: F64
    map1x: npt.NDArray[np.float32]
    map1y: npt.NDArray[np.float32]
    map2x: npt.NDArray[np.float32]
    map2y: npt.NDArray[np.float32]
    size: tuple[int, int]
    fixed1: tuple[np.ndarray, np.ndarray] | None = None  # fixed-point maps (2x faster remap)
    fixed2: tuple[np.ndarray, np.ndarray] | None = None

    @property
    def focal(self) -> float:
        return float(self.K[0, 0])

    def rectify(self, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Remap a raw left/right pair into the rectified frame (bilinear)."""
        m1 = self.fixed1 or (self.map1x, self.map1y)
        m2 = self.fixed2 or (self.map2x, self.map2y)
        rl = cv2.remap(left, m1[0], m1[1], cv2.INTER_LINEAR)
        rr = cv2.remap(right, m2[0], m2[1], cv2.INTER_LINEAR)
        return rl, rr

    def disparity_to_depth(self, disparity: np.ndarray) -> np.ndarray:
        """Depth in metres (rectified left frame) from disparity in pixels; NaN where d <= 0."""
        d = np.asarray(disparity, dtype=np.float32)
        with np.errstate(divide="ignore", invalid="ignore"):
            z = np.float32(self.focal * self.baseline) / d
        z[~(d > 0)] = np.nan
        return z


def rectify_rig(rig: StereoRig, alpha: float = 0.0) -> Rectification:
    """Compute the rectification of a rig (OpenCV stereoRectify, zero disparity at infinity).

    Args:
        rig: the calibrated rig (T in metres).
        alpha: 0 keeps only valid pixels, 1 keeps all source pixels.

    Returns:
        The Rectification with remap tables for both cameras.
    """
    L, Rc = rig.left, rig.right
    if (L.width, L.height) != (Rc.width, Rc.height):
        raise CalibrationError(
            f"left and right image sizes differ ({L.width}x{L.height} vs {Rc.width}x{Rc.height})"
        )
    size = (L.width, L.height)
    T = np.asarray(rig.T, dtype=np.float64).reshape(3, 1)
    if L.model == "fisheye":
        R1, R2, P1, P2, Q = cv2.fisheye.stereoRectify(
            L.K,
            L.D[:4],
            Rc.K,
            Rc.D[:4],
            size,
            rig.R,
            T,
            flags=cv2.CALIB_ZERO_DISPARITY,
            balance=alpha,
        )
        m1 = cv2.fisheye.initUndistortRectifyMap(L.K, L.D[:4], R1, P1, size, cv2.CV_32FC1)
        m2 = cv2.fisheye.initUndistortRectifyMap(Rc.K, Rc.D[:4], R2, P2, size, cv2.CV_32FC1)
    else:
        R1, R2, P1, P2, Q, _, _ = cv2.stereoRectify(
            L.K, L.D, Rc.K, Rc.D, size, rig.R, T, flags=cv2.CALIB_ZERO_DISPARITY, alpha=alpha
        )
        m1 = cv2.initUndistortRectifyMap(L.K, L.D, R1, P1, size, cv2.CV_32FC1)
        m2 = cv2.initUndistortRectifyMap(Rc.K, Rc.D, R2, P2, size, cv2.CV_32FC1)
    if abs(P2[1, 3]) > abs(P2[0, 3]):
        raise CalibrationError(
            "vertical stereo rigs are not supported (rectified baseline is along y)"
        )
    baseline = float(abs(P2[0, 3] / P2[0, 0]))
    K = P1[:3, :3].copy()
    return Rectification(
        K=K,
        baseline=baseline,
        R1=R1,
        R2=R2,
        P1=P1,
        P2=P2,
        Q=Q,
        map1x=m1[0],
        map1y=m1[1],
        map2x=m2[0],
        map2y=m2[1],
        size=size,
        fixed1=cv2.convertMaps(m1[0], m1[1], cv2.CV_16SC2),
        fixed2=cv2.convertMaps(m2[0], m2[1], cv2.CV_16SC2),
    )


def check_camera(cam: CameraModel, path: object = None, name: str = "K") -> None:
    """Raise unless a camera model is usable: finite K and D, positive focal lengths, K's last
    row (0, 0, 1), a positive image size.

    Args:
        cam: the camera. path: the calibration file, named in the message.
        name: what the camera's K is called in that file (K1, K2, cam0.intrinsics ...).

    Raises:
        CalibrationError: naming the value and what was expected.
    """
    K = np.asarray(cam.K, dtype=np.float64)
    D = np.asarray(cam.D, dtype=np.float64)
    if K.shape != (3, 3) or not np.isfinite(K).all():
        raise CalibrationError(
            f"{name} is not a finite 3x3 matrix ({np.asarray(cam.K).tolist()}): expected "
            "[[fx, 0, cx], [0, fy, cy], [0, 0, 1]] in pixels",
            path=path,
        )
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise CalibrationError(
            f"{name} has focal lengths fx = {K[0, 0]:g}, fy = {K[1, 1]:g}: expected both > 0 "
            "(pixels)",
            path=path,
        )
    if K[2].tolist() != [0.0, 0.0, 1.0]:
        raise CalibrationError(
            f"{name} has last row {K[2].tolist()}: expected [0, 0, 1] (an intrinsic matrix)",
            path=path,
        )
    if not np.isfinite(D).all():
        raise CalibrationError(
            f"the distortion coefficients of {name} are not finite ({D.tolist()})", path=path
        )
    if not (int(cam.width) > 0 and int(cam.height) > 0):
        raise CalibrationError(
            f"image size {cam.width}x{cam.height}: expected a positive width and height",
            path=path,
        )


def check_rig(rig: StereoRig, path: object = None) -> None:
    """Raise unless a stereo rig is usable: both cameras (check_camera), a finite rotation R and
    a finite, non-zero baseline T.

    Args:
        rig: the rig. path: the calibration file, named in the message.

    Raises:
        CalibrationError: naming the value and what was expected.
    """
    check_camera(rig.left, path, "K1")
    check_camera(rig.right, path, "K2")
    R = np.asarray(rig.R, dtype=np.float64)
    T = np.ravel(np.asarray(rig.T, dtype=np.float64))
    if not np.isfinite(R).all() or not np.isfinite(T).all():
        raise CalibrationError(
            f"R or T is not finite (R = {R.tolist()}, T = {T.tolist()})", path=path
        )
    if R.shape != (3, 3) or not np.allclose(R @ R.T, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0:
        raise CalibrationError(f"R is not a rotation matrix: {R.tolist()}", path=path)
    if not np.linalg.norm(T) > 0:
        raise CalibrationError("T is zero: no stereo baseline", path=path)


def pose_inverse(T: F64) -> F64:
    """Inverse of a 4x4 rigid transform."""
    R = T[:3, :3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ T[:3, 3]
    return out


def transform_points(T: F64, points: npt.ArrayLike) -> F64:
    """Apply a 4x4 transform to Nx3 points."""
    P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    return P @ T[:3, :3].T + T[:3, 3]
