"""View scoring and selection on synthetic scenes whose best view is known by construction.

The helpers here (scene meshes, look-at cameras, ray-cast rendering of a known albedo) are also
used by test_atlas_export.py and test_run.py.
"""

from __future__ import annotations

import cv2
import numpy as np
import open3d as o3d
import pytest

from engine.errors import InputError
from texture.views import (
    Samples,
    face_adjacency,
    label_regions,
    make_views,
    score_views,
    select_views,
)

W, H, FOCAL = 160, 120, 200.0
K = np.array([[FOCAL, 0, (W - 1) / 2], [0, FOCAL, (H - 1) / 2], [0, 0, 1.0]])


def grid_plane(n: int, size: float, z: float) -> tuple[np.ndarray, np.ndarray]:
    """An n x n quad grid (2 n^2 triangles) in the plane z, normals towards -z."""
    s = np.linspace(-size / 2, size / 2, n + 1)
    x, y = np.meshgrid(s, s)
    v = np.stack([x.ravel(), y.ravel(), np.full(x.size, z)], axis=1)
    i = np.arange(n)[:, None] * (n + 1) + np.arange(n)[None, :]
    a, b, c, d = i, i + 1, i + n + 1, i + n + 2
    f = np.concatenate(
        [np.stack([a, c, b], -1).reshape(-1, 3), np.stack([b, c, d], -1).reshape(-1, 3)]
    )
    n_ = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    assert (n_[:, 2] < 0).all()
    return v, f


def look_at(center, target, up=(0.0, -1.0, 0.0)) -> np.ndarray:
    """World-from-camera pose (OpenCV axes: z towards the target, y down)."""
    c, t = np.asarray(center, float), np.asarray(target, float)
    z = (t - c) / np.linalg.norm(t - c)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], axis=1)
    T[:3, 3] = c
    return T


def albedo(p: np.ndarray) -> np.ndarray:
    """A smooth known colour pattern on world points (metres) -> BGR float 0..255."""
    k = 2 * np.pi / 0.004
    b = 128 + 60 * np.sin(k * p[:, 0]) * np.cos(0.7 * k * p[:, 1])
    g = 110 + 50 * np.cos(k * (p[:, 0] + p[:, 2]))
    r = 150 + 40 * np.sin(0.8 * k * p[:, 1] + 1.0)
    return np.stack([b, g, r], axis=1)


def render(v: np.ndarray, f: np.ndarray, T: np.ndarray, fn=albedo, ss: int = 3) -> np.ndarray:
    """Ray-cast a BGR uint8 image of the mesh coloured by fn, ss x ss rays per pixel averaged
    (a camera integrates over its pixels); grey 90 where the rays miss, so that the whole image
    is the scope's lit region."""
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(v.astype(np.float32), f.astype(np.uint32))
    off = (np.arange(ss) + 0.5) / ss - 0.5
    u, w = np.meshgrid(np.arange(W * ss) / ss + off[0], np.arange(H * ss) / ss + off[0])
    d = np.stack([(u - K[0, 2]) / FOCAL, (w - K[1, 2]) / FOCAL, np.ones_like(u)], -1).reshape(-1, 3)
    d = d @ T[:3, :3].T
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    rays = np.concatenate([np.broadcast_to(T[:3, 3], d.shape), d], axis=1).astype(np.float32)
    t = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    hit = np.isfinite(t)
    img = np.full((len(d), 3), 90.0)
    img[hit] = fn(T[:3, 3] + d[hit] * t[hit, None])
    img = img.reshape(H, ss, W, ss, 3).mean(axis=(1, 3))
    return np.clip(img + 0.5, 0, 255).astype(np.uint8)


def views_of(v, f, poses, images=None):
    """Views of the mesh rendered from the poses (or the given images)."""
    imgs = images if images is not None else [render(v, f, T) for T in poses]
    return make_views(imgs, K, poses)


def project_world(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    """(N, 2) pixel coords of world points in the camera T (pinhole K)."""
    pc = (p - T[:3, 3]) @ T[:3, :3]
    return np.stack(
        [FOCAL * pc[:, 0] / pc[:, 2] + K[0, 2], FOCAL * pc[:, 1] / pc[:, 2] + K[1, 2]], 1
    )


def test_plane_nearest_frontal_view_wins():
    v, f = grid_plane(20, 0.02, 0.05)
    poses = [
        look_at(
            (0.06 * np.sin(np.deg2rad(55)), 0, 0.05 - 0.06 * np.cos(np.deg2rad(55))), (0, 0, 0.05)
        ),  # 55 deg, 6 cm
        look_at((0, 0, 0.01), (0, 0, 0.05)),  # frontal, 4 cm
        look_at((0, 0, -0.03), (0, 0, 0.05)),  # frontal, 8 cm
    ]
    views = views_of(v, f, poses)
    s = score_views(v, f, views)
    assert s.seen[1:].all(), "the frontal views see the whole plane"
    np.testing.assert_array_equal(s.score.argmax(axis=0), 1)
    labels = select_views(s, len(f), face_adjacency(f)[0])
    np.testing.assert_array_equal(labels, 1)


def test_blurred_view_loses():
    v, f = grid_plane(20, 0.02, 0.05)
    T = look_at((0, 0, 0.01), (0, 0, 0.05))
    sharp = render(v, f, T)
    blurred = cv2.GaussianBlur(sharp, (0, 0), 2.0)
    views = views_of(v, f, [T, T], images=[blurred, sharp])
    s = score_views(v, f, views)
    labels = select_views(s, len(f), face_adjacency(f)[0])
    assert (labels == 1).mean() >= 0.95


def test_cylinder_each_face_takes_the_camera_it_faces():
    cyl = o3d.geometry.TriangleMesh.create_cylinder(
        radius=0.01, height=0.02, resolution=48, split=8
    )
    v, f = np.asarray(cyl.vertices), np.asarray(cyl.triangles)
    cent = v[f].mean(axis=1)
    radial = cent.copy()
    radial[:, 2] = 0
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    f = np.where((np.einsum("ij,ij->i", n, radial) < 0)[:, None], f[:, ::-1], f)  # outward
    az_cam = np.deg2rad([0, 90, 180, 270])
    poses = [
        look_at((0.05 * np.cos(a), 0.05 * np.sin(a), 0), (0, 0, 0), up=(0, 0, 1)) for a in az_cam
    ]
    views = views_of(v, f, poses)
    s = score_views(v, f, views)
    labels = select_views(s, len(f), face_adjacency(f)[0])
    side = np.abs(n[:, 2]) < 1e-9 * np.linalg.norm(n, axis=1).max() + 1e-12
    az = np.arctan2(cent[:, 1], cent[:, 0])
    diff = np.abs((az[:, None] - az_cam[None, :] + np.pi) % (2 * np.pi) - np.pi)
    truth = diff.argmin(axis=1)
    clear = side & (diff.min(axis=1) < np.deg2rad(30))
    assert clear.sum() > 100
    np.testing.assert_array_equal(s.score.argmax(axis=0)[clear], truth[clear])
    np.testing.assert_array_equal(labels[clear], truth[clear])


def test_occluded_view_never_wins():
    plane_v, plane_f = grid_plane(30, 0.02, 0.05)
    occ_v, occ_f = grid_plane(2, 0.006, 0.03)
    v = np.concatenate([plane_v, occ_v])
    f = np.concatenate([plane_f, occ_f + len(plane_v)])
    a = look_at((0, 0, 0), (0, 0, 0.05))
    b = look_at((0.03, 0, 0), (0, 0, 0.05))
    views = views_of(v, f, [a, b])
    s = score_views(v, f, views)
    labels = select_views(s, len(f), face_adjacency(f)[0])
    # Plane faces in the occluder's shadow from A: the ray from A's centre passes the square.
    cent = v[f[: len(plane_f)]].mean(axis=1)
    at_occ = cent * (0.03 / 0.05)
    shadow = (np.abs(at_occ[:, 0]) < 0.003) & (np.abs(at_occ[:, 1]) < 0.003)
    lit = (np.abs(at_occ[:, 0]) > 0.0045) | (np.abs(at_occ[:, 1]) > 0.0045)
    assert shadow.sum() >= 20
    assert not s.seen[0, : len(plane_f)][shadow].any()
    assert s.seen[1, : len(plane_f)][shadow].all()
    assert (labels[: len(plane_f)][shadow] == 1).all()
    assert (labels[: len(plane_f)][lit] == 0).mean() > 0.9


def test_specular_highlight_is_excluded():
    v, f = grid_plane(30, 0.02, 0.05)
    a = look_at((0, 0, 0.01), (0, 0, 0.05))
    b = look_at((0.02, 0, 0.01), (0, 0, 0.05))
    img_a, img_b = render(v, f, a), render(v, f, b)
    centre = (70, 60)
    cv2.circle(img_a, centre, 12, (255, 255, 255), -1)
    views = views_of(v, f, [a, b], images=[img_a, img_b])
    s = score_views(v, f, views)
    labels = select_views(s, len(f), face_adjacency(f)[0])
    px = project_world(a, v[f].mean(axis=1))
    r = np.linalg.norm(px - centre, axis=1)
    inside, outside = r < 11, r > 25
    assert inside.sum() > 10
    assert not s.visible[0][inside].any()
    assert (labels[inside] == 1).all()
    assert (labels[outside] == 0).mean() > 0.9


def test_face_adjacency_counts_grid_edges():
    for n in (1, 3, 7):
        _, f = grid_plane(n, 1.0, 0.0)
        pairs, edges = face_adjacency(f)
        assert len(pairs) == 3 * n * n - 2 * n
        for (fa, fb), (e0, e1) in zip(pairs, edges, strict=True):
            assert {e0, e1} <= set(f[fa]) and {e0, e1} <= set(f[fb])


def test_selection_removes_islands_but_keeps_forced_labels():
    _, f = grid_plane(20, 1.0, 0.0)
    nf = len(f)
    rng = np.random.default_rng(0)
    score = np.ones((2, nf), np.float32)
    islands = rng.choice(nf, 40, replace=False)
    score[1, islands] = 1.05  # view 1 slightly better on scattered single faces
    forced = islands[:5]
    score[0, forced] = 0.0  # only view 1 sees these
    z = np.zeros((2, nf))
    s = Samples(
        np.zeros((nf, 3)),
        np.zeros((nf, 3)),
        np.arange(nf),
        np.zeros((2, nf, 2), np.float32),
        z,
        score > 0,
        score > 0,
        score,
    )
    pairs = face_adjacency(f)[0]
    raw = score.argmax(axis=0)
    assert (raw == 1).sum() == 40
    labels = select_views(s, nf, pairs, min_region_faces=10)
    np.testing.assert_array_equal(labels[forced], 1)
    free = np.setdiff1d(np.arange(nf), forced)
    np.testing.assert_array_equal(labels[free], 0)
    _, size = label_regions(labels, pairs)
    assert size.max() >= nf - 5


def test_bad_views_are_refused():
    with pytest.raises(InputError, match="no keyframe images"):
        make_views([], K, [])
    img = np.zeros((H, W, 3), np.uint8)
    with pytest.raises(InputError, match="2 images but 1 poses"):
        make_views([img, img], K, [np.eye(4)])
    with pytest.raises(InputError, match="expected 160x120x3 uint8"):
        make_views([img, img[:10]], K, [np.eye(4), np.eye(4)])
