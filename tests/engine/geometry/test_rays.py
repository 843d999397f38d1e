"""Ray grids against OpenCV's forward models: every ray projects back onto its own sample
position (cv2.projectPoints, cv2.fisheye.projectPoints); without distortion: K^-1 [u v 1]."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from engine.geometry.rays import pixel_rays, subsample_rays
from engine.types import CameraModel

K = np.array([[420.0, 0.0, 161.3], [0.0, 410.0, 118.7], [0.0, 0.0, 1.0]])
CAMS = {
    "pinhole": CameraModel(K, np.array([-0.28, 0.09, 1e-3, -5e-4, -0.01]), 320, 240),
    "fisheye": CameraModel(K, np.array([0.05, -0.01, 0.002, -0.001]), 320, 240, "fisheye"),
}


def _project(cam: CameraModel, rays: np.ndarray) -> np.ndarray:
    P = rays.reshape(-1, 1, 3).astype(np.float64)
    zero = np.zeros(3)
    if cam.model == "fisheye":
        return cv2.fisheye.projectPoints(P, zero, zero, cam.K, cam.D)[0].reshape(-1, 2)
    return cv2.projectPoints(P, zero, zero, cam.K, cam.D)[0].reshape(-1, 2)


@pytest.mark.parametrize("model", ["pinhole", "fisheye"])
@pytest.mark.parametrize("s", [1, 3])
def test_rays_project_back_onto_their_samples(model, s):
    cam = CAMS[model]
    rays = pixel_rays(cam, s)
    assert rays.shape == (cam.height * s, cam.width * s, 3) and not rays.flags.writeable
    np.testing.assert_array_equal(rays[..., 2], 1.0)
    i, j = np.mgrid[0 : cam.height * s, 0 : cam.width * s]
    samples = np.stack([(j + 0.5) / s - 0.5, (i + 0.5) / s - 0.5], axis=-1).reshape(-1, 2)
    np.testing.assert_allclose(_project(cam, rays), samples, atol=1e-6)
    # The distortion is real: the corner rays differ from the undistorted pinhole ones by pixels.
    pin = np.linalg.solve(cam.K, np.array([samples[0, 0], samples[0, 1], 1.0]))
    assert np.linalg.norm((rays[0, 0] - pin)[:2]) * cam.fx > 2.0


def test_undistorted_rays_are_the_inverse_intrinsics():
    cam = CameraModel(K, np.zeros(5), 64, 48)
    rays = pixel_rays(cam)
    v, u = np.mgrid[0:48, 0:64]
    ref = np.linalg.solve(K, np.stack([u.ravel(), v.ravel(), np.ones(u.size)])).T
    np.testing.assert_allclose(rays.reshape(-1, 3), ref, atol=1e-14)


def test_subsample_rays_are_unit_and_grouped_by_pixel():
    cam = CAMS["pinhole"]
    r = subsample_rays(cam, 2)
    assert r.shape == (cam.height * cam.width * 4, 3)
    np.testing.assert_allclose(np.linalg.norm(r, axis=1), 1.0, atol=1e-12)
    uv = _project(cam, r).reshape(cam.height, cam.width, 4, 2)
    # Pixel (row 7, column 11): its four samples are the quarter-pixel offsets, row-major.
    off = np.array([[-0.25, -0.25], [0.25, -0.25], [-0.25, 0.25], [0.25, 0.25]])
    np.testing.assert_allclose(uv[7, 11], np.array([11.0, 7.0]) + off, atol=1e-6)
