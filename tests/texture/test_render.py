"""Ray-cast rendering of a textured plane against its analytic image."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from engine.errors import InputError
from engine.types import CameraModel
from texture.render import MeshRaycaster, render_atlas, render_face_values, render_vertex_colors

W, H = 160, 120
K = np.array([[150.0, 0, 79.5], [0, 150.0, 59.5], [0, 0, 1]])
Z = 0.05  # plane depth (m)


def _plane(n=11, half=0.04):
    """A grid mesh of the plane z = Z in the camera frame (the camera is the world)."""
    g = np.linspace(-half, half, n)
    X, Y = np.meshgrid(g, g)
    verts = np.stack([X.ravel(), Y.ravel(), np.full(X.size, Z)], axis=1)
    i, j = np.meshgrid(np.arange(n - 1), np.arange(n - 1), indexing="ij")
    a = (i * n + j).ravel()
    faces = np.concatenate([np.stack([a, a + 1, a + n + 1], 1), np.stack([a, a + n + 1, a + n], 1)])
    return verts, faces, half


def _pixel_xy():
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    return (u - K[0, 2]) / K[0, 0] * Z, (v - K[1, 2]) / K[1, 1] * Z


def test_atlas_render_matches_analytic_texture():
    verts, faces, half = _plane()
    # Texture coordinates: u = (x + half) / 2 half, v = 1 - (y + half) / 2 half (v up, y down).
    u = (verts[:, 0] + half) / (2 * half)
    v = 1.0 - (verts[:, 1] + half) / (2 * half)
    face_uv = np.stack([u, v], axis=1)[faces]
    # A smooth atlas so bilinear sampling is exact to a grey level: texel colour = f(col, row).
    s = 256
    cc, rr = np.meshgrid(np.arange(s, dtype=np.float64), np.arange(s, dtype=np.float64))
    atlas = np.stack([cc * 200 / s + 20, rr * 200 / s + 20, 0.5 * (cc + rr) * 200 / s], -1)
    atlas_u8 = np.round(atlas).astype(np.uint8)
    hits = MeshRaycaster(verts, faces).cast(CameraModel(K, np.zeros(5), W, H), np.eye(4))
    img, mask = render_atlas(hits, face_uv, atlas_u8)
    assert mask.all()
    np.testing.assert_allclose(hits.depth, Z, atol=1e-6)
    x, y = _pixel_xy()
    col = (x + half) / (2 * half) * s - 0.5
    row = (y + half) / (2 * half) * s - 0.5
    expected = np.stack([col * 200 / s + 20, row * 200 / s + 20, 0.5 * (col + row) * 200 / s], -1)
    np.testing.assert_allclose(img.astype(np.float64), expected, atol=1.01)
    # Two atlas pages: faces on the right half read a constant page.
    page = (verts[faces].mean(axis=1)[:, 0] > 0).astype(np.int64)
    grey = np.full((8, 8, 3), 77, np.uint8)
    img2, _ = render_atlas(hits, face_uv, [atlas_u8, grey], face_page=page)
    right = render_face_values(hits, page) == 1
    assert right.any() and (~right).any()
    assert np.all(img2[right] == 77)
    np.testing.assert_array_equal(img2[~right], img[~right])


def test_vertex_colours_and_distorted_rays():
    verts, faces, _ = _plane()
    # Linear colours are reproduced exactly by barycentric interpolation.
    colors = np.stack(
        [2000 * verts[:, 0] + 100, 1500 * verts[:, 1] + 120, np.full(len(verts), 60)], 1
    )
    D = np.array([-0.2, 0.05, 0.001, -0.001, 0.0])
    cam = CameraModel(K, D, W, H)
    hits = MeshRaycaster(verts, faces).cast(cam, np.eye(4))
    img, mask = render_vertex_colors(hits, faces, colors)
    assert mask.all()
    # Each pixel's hit point projects back onto that pixel through the distortion model.
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    und = cv2.undistortPoints(
        np.stack([u.ravel(), v.ravel()], 1).reshape(-1, 1, 2), K, D, None, None, None,
        (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12),
    ).reshape(H, W, 2)  # fmt: skip
    P = np.concatenate([und * hits.depth[..., None], hits.depth[..., None]], -1).reshape(-1, 3)
    back, _ = cv2.projectPoints(P, np.zeros(3), np.zeros(3), K, D)
    np.testing.assert_allclose(back.reshape(H, W, 2), np.stack([u, v], -1), atol=1e-3)
    expected = np.stack([2000 * P[:, 0] + 100, 1500 * P[:, 1] + 120, np.full(len(P), 60)], 1)
    np.testing.assert_allclose(img.reshape(-1, 3), expected, atol=0.51)


def test_misses_and_bad_input():
    verts, faces, _ = _plane(half=0.005)
    rc = MeshRaycaster(verts, faces)
    hits = rc.cast(CameraModel(K, np.zeros(5), W, H), np.eye(4))
    assert hits.mask.any() and not hits.mask.all()
    assert np.all(np.isnan(hits.depth[~hits.mask]))
    img, mask = render_vertex_colors(hits, faces, np.full((len(verts), 3), 200.0), background=9)
    assert np.all(img[~mask] == 9) and np.all(img[mask] == 200)
    with pytest.raises(InputError, match="F > 0"):
        MeshRaycaster(verts, np.zeros((0, 3), np.int64))
    with pytest.raises(InputError, match="out of range"):
        MeshRaycaster(verts, np.array([[0, 1, 999]]))
    with pytest.raises(InputError, match="4x4"):
        rc.cast(CameraModel(K, np.zeros(5), W, H), np.eye(3))
    with pytest.raises(InputError, match="face_uv"):
        render_atlas(hits, np.zeros((len(faces), 2)), np.zeros((4, 4, 3), np.uint8))
    with pytest.raises(InputError, match="uint8"):
        render_atlas(hits, np.zeros((len(faces), 3, 2)), np.zeros((4, 4), np.uint8))
    with pytest.raises(InputError, match="colours"):
        render_vertex_colors(hits, faces, np.zeros((3, 3)))
