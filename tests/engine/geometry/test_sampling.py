"""Bilinear sampling and grey conversion against independent references: scipy's
map_coordinates (order 1) and the BT.601 luma weights."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy.ndimage import map_coordinates

from engine.errors import FrameError
from engine.geometry.colour import to_grey
from engine.geometry.sampling import bilinear_sample


def _reference(img: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """scipy's linear interpolation, channel by channel (rows, columns order), edges clamped."""
    rc = np.stack([np.clip(uv[:, 1], 0, img.shape[0] - 1), np.clip(uv[:, 0], 0, img.shape[1] - 1)])
    chans = img[..., None] if img.ndim == 2 else img
    return np.stack(
        [
            map_coordinates(chans[..., c].astype(np.float64), rc, order=1)
            for c in range(chans.shape[2])
        ],
        axis=1,
    )


def test_float_image_at_more_points_than_one_remap_row_takes():
    rng = np.random.default_rng(1)
    img = rng.random((50, 60, 3)).astype(np.float32)
    uv = rng.random((70000, 2)) * [59.0, 49.0]
    out = bilinear_sample(img, uv)
    assert out.shape == (70000, 3) and out.dtype == np.float32
    np.testing.assert_allclose(out, _reference(img, uv), atol=1e-4)


def test_uint8_and_grey_images_and_replicated_borders():
    rng = np.random.default_rng(2)
    img = rng.integers(0, 256, (40, 30, 3), dtype=np.uint8)
    uv = np.column_stack([rng.uniform(-5, 35, 500), rng.uniform(-5, 45, 500)])
    out = bilinear_sample(img, uv)
    # uint8 interpolation rounds (and OpenCV steps positions by 1/32 px): within a grey level
    # or two of the exact value; outside the image the edge pixel is repeated.
    np.testing.assert_allclose(out, _reference(img, uv), atol=2.0)
    outside = (uv[:, 0] < 0) & (uv[:, 1] < 0)
    np.testing.assert_array_equal(out[outside], np.broadcast_to(img[0, 0], (outside.sum(), 3)))
    grey = bilinear_sample(img[..., 1].astype(np.float32), uv)
    assert grey.shape == (500, 1)
    np.testing.assert_allclose(grey, _reference(img[..., 1].astype(np.float32), uv), atol=1e-3)
    assert bilinear_sample(img, np.zeros((0, 2))).shape == (0, 3)
    # A constant border instead of the replicated edge.
    far = bilinear_sample(img, [[-10.0, -10.0]], border=cv2.BORDER_CONSTANT)
    np.testing.assert_array_equal(far, [[0, 0, 0]])


def test_grey_is_bt601_luma_of_bgr_and_bgra():
    rng = np.random.default_rng(3)
    bgr = rng.integers(0, 256, (20, 30, 3), dtype=np.uint8)
    luma = bgr[..., 2] * 0.299 + bgr[..., 1] * 0.587 + bgr[..., 0] * 0.114
    g = to_grey(bgr)
    assert g.shape == (20, 30) and g.dtype == np.uint8
    assert np.abs(g - luma).max() <= 0.5 + 1e-6
    bgra = np.dstack([bgr, rng.integers(0, 256, (20, 30), dtype=np.uint8)])
    np.testing.assert_array_equal(to_grey(bgra), g)
    f = to_grey(bgr.astype(np.float32) / 255.0)
    assert f.dtype == np.float32
    np.testing.assert_allclose(f, luma / 255.0, atol=1e-5)
    np.testing.assert_array_equal(to_grey(bgr[..., :1]), bgr[..., 0])
    assert to_grey(g) is g
    with pytest.raises(FrameError, match="got shape"):
        to_grey(np.zeros((4, 4, 2), np.uint8))
