"""Per-pixel ray grids: the camera-frame direction through every pixel (or sub-pixel sample).

OpenCV camera frame (x right, y down, z forward), pixel centres at integer coordinates. A ray is
(x, y, 1): its parameter along the ray is the z-depth.
"""

from __future__ import annotations

import functools

import numpy as np

from engine.camera import undistort_points
from engine.types import F64, CameraModel


def pixel_rays(cam: CameraModel, supersample: int = 1) -> F64:
    """Rays (x, y, 1) through s x s samples of every pixel of a camera (cached and read-only:
    poses change, the camera does not).

    Sample (i, j) of the grid lies at pixel ((j + 0.5) / s - 0.5, (i + 0.5) / s - 0.5): with
    s = 1 the pixel centres, else the centres of an s x s split of each pixel. The distortion
    (pinhole rational/tangential or fisheye) is inverted per sample; a camera without distortion
    gets the closed form ((u - cx) / fx, (v - cy) / fy, 1).

    Args:
        cam: the camera. supersample: samples per pixel along each axis.

    Returns:
        (H * s, W * s, 3) float64, row-major over the sample grid.
    """
    D = np.asarray(cam.D, np.float64).ravel()
    return _rays(
        np.asarray(cam.K, np.float64).tobytes(), D.tobytes(), cam.width, cam.height, cam.model,
        int(supersample),
    )  # fmt: skip


def subsample_rays(cam: CameraModel, supersample: int) -> F64:
    """Unit rays of every pixel's s x s samples, pixel by pixel: (H * W * s * s, 3), the s * s
    samples of a pixel consecutive (row-major pixels, then row-major samples), so that
    ``values.reshape(H, W, s * s).mean(axis=2)`` is the pixel's area average."""
    s = int(supersample)
    r = pixel_rays(cam, s).reshape(cam.height, s, cam.width, s, 3).transpose(0, 2, 1, 3, 4)
    r = r.reshape(-1, 3)
    return r / np.linalg.norm(r, axis=1, keepdims=True)


@functools.lru_cache(maxsize=4)
def _rays(K: bytes, D: bytes, w: int, h: int, model: str, s: int) -> F64:
    Km = np.frombuffer(K).reshape(3, 3)
    Dv = np.frombuffer(D)
    us = (np.arange(w * s) + 0.5) / s - 0.5
    vs = (np.arange(h * s) + 0.5) / s - 0.5
    u, v = np.meshgrid(us, vs)
    if Dv.size == 0 or not np.any(Dv):
        xy = np.stack([(u - Km[0, 2]) / Km[0, 0], (v - Km[1, 2]) / Km[1, 1]], axis=-1)
    else:
        cam = CameraModel(K=Km, D=Dv, width=w, height=h, model=model)
        uv = np.stack([u.ravel(), v.ravel()], axis=1)
        xy = undistort_points(cam, uv).reshape(h * s, w * s, 2)
    rays = np.concatenate([xy, np.ones((h * s, w * s, 1))], axis=-1)
    rays.flags.writeable = False
    return rays
