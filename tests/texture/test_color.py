"""Colour correction and seam levelling on a synthetic textured plane with known gain fields.

The scene: the plane z = 0 (world, metres) with an analytic colour texture, seen from above by
pinhole cameras at different positions and tilts. Every view's image is the albedo times a
smooth, known gain field of that view (a tilted vignette: what a moving light does), so the
correction that makes all views agree is known exactly: a surface point s seen in views w gets
gain_v(s) = geomean_w G_w(s) / G_v(s) in view v (the common factor of all views is not
observable; the reference is their geometric mean, as texture/color.py documents).
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from engine.errors import InputError
from engine.geometry.sampling import bilinear_sample
from texture.color import correct_colors, dense_field, gain_fields, level_seams, sample_gains

W, H = 320, 240
K = np.array([[280.0, 0, 159.5], [0, 280.0, 119.5], [0, 0, 1]])


def _albedo(X, Y):
    """Analytic BGR albedo (0..1) on the plane: smooth mottling plus fine stripes."""
    b = 0.35 + 0.10 * np.sin(310 * X) * np.cos(270 * Y) + 0.05 * np.sin(1900 * X + 700 * Y)
    g = 0.40 + 0.12 * np.cos(250 * X + 90 * Y) + 0.05 * np.sin(2300 * Y)
    r = 0.60 + 0.15 * np.sin(200 * Y - 120 * X) + 0.04 * np.cos(2100 * X)
    return np.stack([b, g, r], axis=-1)


def _pose(cx, cy, h, tilt_x, tilt_y):
    """T_world_cam of a camera at (cx, cy, h) looking down (-z) with small tilts (rad)."""
    from scipy.spatial.transform import Rotation

    R_down = np.diag([1.0, -1.0, -1.0])  # camera z -> world -z, camera y -> world -y
    R = Rotation.from_euler("xy", [tilt_x, tilt_y]).as_matrix() @ R_down
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, [cx, cy, h]
    return T


def _gain_field(v):
    """Known smooth gain field of view v (image coordinates): radial fall-off, tilted."""
    u, w = np.meshgrid(np.arange(W), np.arange(H))
    ox, oy = [(40, -20), (-30, 25), (10, 30), (-20, -35)][v]
    r2 = ((u - W / 2 - ox) ** 2 + (w - H / 2 - oy) ** 2) / (W**2 / 4 + H**2 / 4)
    return ((1.15 - 0.05 * v) * (1.0 - 0.5 * r2)).astype(np.float32)


def _ray_plane(T):
    """World (X, Y) of every pixel's ray hitting z = 0."""
    u, w = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    d = np.stack([(u - K[0, 2]) / K[0, 0], (w - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    d = d @ T[:3, :3].T
    t = -T[2, 3] / d[..., 2]
    return T[0, 3] + t * d[..., 0], T[1, 3] + t * d[..., 1]


def _scene(n_views=4, seam_offset=None):
    poses = [
        _pose(0.000, 0.000, 0.05, 0.05, -0.04),
        _pose(0.008, 0.003, 0.055, -0.06, 0.05),
        _pose(-0.004, 0.007, 0.048, 0.03, 0.07),
        _pose(0.003, -0.006, 0.052, -0.02, -0.06),
    ][:n_views]
    images, fields = [], []
    for v, T in enumerate(poses):
        X, Y = _ray_plane(T)
        G = _gain_field(v)
        img = 255.0 * _albedo(X, Y) * G[..., None]
        if seam_offset is not None and v == 1:
            img = img + np.asarray(seam_offset, np.float64)
        images.append(np.clip(np.round(img), 0, 255).astype(np.uint8))
        fields.append(G)
    views = SimpleNamespace(
        images=images, K=K, T_world_image=poses, width=W, height=H, ids=list(range(n_views))
    )
    return views, fields


def _samples(views, spacing=0.0004, margin=8):
    g = np.arange(-0.02, 0.02 + 1e-9, spacing)
    X, Y = np.meshgrid(g, g)
    P = np.stack([X.ravel(), Y.ravel(), np.zeros(X.size)], axis=1)
    V = len(views.images)
    uv = np.zeros((V, len(P), 2), np.float32)
    vis = np.zeros((V, len(P)), bool)
    for v, T in enumerate(views.T_world_image):
        Ti = np.linalg.inv(T)
        pc = P @ Ti[:3, :3].T + Ti[:3, 3]
        p = pc @ K.T
        uv[v] = p[:, :2] / p[:, 2:]
        vis[v] = (pc[:, 2] > 0) & np.all(uv[v] >= margin, axis=1)
        vis[v] &= (uv[v, :, 0] <= W - 1 - margin) & (uv[v, :, 1] <= H - 1 - margin)
    normals = np.tile([0.0, 0.0, 1.0], (len(P), 1))
    return SimpleNamespace(
        points=P, normals=normals, uv=uv, visible=vis, score=vis.astype(np.float32),
        face=np.zeros(len(P), np.int64), depth=np.ones((V, len(P)), np.float32),
    )  # fmt: skip


def _lookup(img, xy):
    x = np.clip(np.round(xy[:, 0]).astype(int), 0, img.shape[1] - 1)
    y = np.clip(np.round(xy[:, 1]).astype(int), 0, img.shape[0] - 1)
    return img[y, x]


@pytest.mark.parametrize("mode", ["rgb", "hsv"])
def test_recovers_known_gain_fields(mode):
    views, fields = _scene()
    s = _samples(views)
    gains = correct_colors(s, np.zeros(0, np.int64), views, mode=mode, light=None)
    assert len(gains) == 4 and gains[0].shape == (H, W, 3)
    # Expected gain at each sample: geometric mean of the true fields over the views that see it
    # (weighted, see below) divided by the view's own field.
    Gs = np.stack([_lookup(fields[v], s.uv[v]) for v in range(4)])
    seen = s.visible & (s.visible.sum(0) >= 2)
    # The reference weights views by their distance to the image border (0 at the border, 1 from
    # 10 % of the image size inwards) so that it does not jump where a view's footprint ends.
    d = np.minimum.reduce([s.uv[..., 0], s.uv[..., 1], W - 1 - s.uv[..., 0], H - 1 - s.uv[..., 1]])
    w = np.clip(d / (0.1 * H), 0, 1) * seen
    ref = np.exp((w * np.log(Gs)).sum(0) / np.maximum(w.sum(0), 1e-9))
    errs = []
    for v in range(4):
        ok = seen[v]
        expected = ref[ok] / Gs[v, ok]
        got = _lookup(gains[v].mean(axis=2), s.uv[v, ok])
        errs.append(got / expected - 1.0)
        # Every sample within 10 % (smoothing blurs the field where it bends fast, at the
        # corners of the footprint), 99 % of them within 3 %.
        np.testing.assert_allclose(got, expected, rtol=0.10)
        assert np.quantile(np.abs(got / expected - 1.0), 0.99) < 0.03
    err = np.concatenate(errs)
    assert np.sqrt(np.mean(err**2)) < 0.01  # RMS relative error of the recovered gain < 1 %

    # The corrected views agree: colour spread of a sample across views shrinks by 5x.
    def spread(imgs):
        cols = np.stack([_lookup(imgs[v].astype(np.float64), s.uv[v]) for v in range(4)])
        cols = np.where(seen[..., None], cols, np.nan)
        return np.nanmean(np.nanstd(cols, axis=0))

    corrected = [np.clip(views.images[v] * gains[v], 0, 255) for v in range(4)]
    assert spread(corrected) < 0.2 * spread(views.images)


def test_tip_light_is_flattened():
    """Views lit by a light at the camera centre (Lambert, 1/r^2, vignetting, gamma 1/2.2): the
    corrected views are the albedo up to one exposure, and the fitted exponent is the gamma's."""
    views, _ = _scene()
    u, w = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    rho2 = ((u - K[0, 2]) ** 2 + (w - K[1, 2]) ** 2) / (0.25 * (W**2 + H**2))
    truth = []
    for v, T in enumerate(views.T_world_image):
        X, Y = _ray_plane(T)
        d = np.stack([X - T[0, 3], Y - T[1, 3], -np.full_like(X, T[2, 3])], -1)
        r = np.linalg.norm(d, axis=-1)
        shade = 2.5e-3 * (-d[..., 2] / r) / r**2 * (1.0 - 0.4 * rho2)
        A = 255.0 * _albedo(X, Y) ** (1 / 2.2)
        views.images[v] = np.clip(np.round(A * (shade ** (1 / 2.2))[..., None]), 0, 255).astype(
            np.uint8
        )
        truth.append(A)
    s = _samples(views)
    _, _, _, lm = sample_gains(s, views)
    np.testing.assert_allclose(lm.beta, 1 / 2.2, atol=0.05)
    gains = correct_colors(s, np.zeros(0, np.int64), views)

    def rel_spread(imgs):
        ratios = [_lookup(imgs[v] / truth[v], s.uv[v, s.visible[v]]) for v in range(4)]
        q = np.concatenate(ratios).ravel()
        return q.std() / q.mean()

    raw = rel_spread([im.astype(np.float64) for im in views.images])
    corr = rel_spread([views.images[v] * gains[v].astype(np.float64) for v in range(4)])
    assert raw > 0.05
    assert corr < 0.02  # one exposure explains the corrected views within 2 % (raw: > 5 %)


def test_level_seams_removes_offset_between_regions():
    views, _ = _scene(n_views=2)
    # Same images without gain differences: view 1 = view 0's albedo field plus a BGR offset.
    views_flat, _ = _scene(n_views=2)
    offset = np.array([12.0, -8.0, 5.0])
    for v in range(2):
        X, Y = _ray_plane(views.T_world_image[v])
        img = 200.0 * _albedo(X, Y) + (offset if v == 1 else 0.0)
        views_flat.images[v] = np.clip(np.round(img), 0, 255).astype(np.uint8)
    # A grid mesh on the plane; left half labelled view 0, right half view 1.
    g = np.linspace(-0.012, 0.012, 41)
    X, Y = np.meshgrid(g, g)
    verts = np.stack([X.ravel(), Y.ravel(), np.zeros(X.size)], axis=1)
    n = len(g)
    i, j = np.meshgrid(np.arange(n - 1), np.arange(n - 1), indexing="ij")
    a = (i * n + j).ravel()
    faces = np.concatenate([np.stack([a, a + 1, a + n + 1], 1), np.stack([a, a + n + 1, a + n], 1)])
    cx = verts[faces].mean(axis=1)[:, 0]
    labels = (cx > 0).astype(np.int64)
    off = level_seams(verts, faces, labels, views_flat)
    assert off.shape == (len(faces), 3, 3)
    # Independent check at the seam vertices (x = 0): sample both images directly.
    seam_v = np.nonzero(np.abs(verts[:, 0]) < 1e-9)[0]
    cols = []
    for v in range(2):
        Ti = np.linalg.inv(views_flat.T_world_image[v])
        pc = verts[seam_v] @ Ti[:3, :3].T + Ti[:3, 3]
        p = pc @ K.T
        cols.append(_lookup(views_flat.images[v].astype(np.float64), p[:, :2] / p[:, 2:]))
    # Offsets of each side at the seam vertices (from any face of that label using the vertex).
    side = [np.zeros((len(seam_v), 3)) for _ in range(2)]
    for f in range(len(faces)):
        for c in range(3):
            k = np.searchsorted(seam_v, faces[f, c])
            if k < len(seam_v) and seam_v[k] == faces[f, c]:
                side[labels[f]][k] = off[f, c]
    before = np.abs(cols[0] - cols[1]).mean()
    after = np.abs(cols[0] + side[0] - cols[1] - side[1]).mean()
    assert before > 5.0
    assert after < 0.2 * before  # the jump across the seam shrinks by at least 5x
    # The offset difference across the seam is the injected offset (within 2 grey levels).
    np.testing.assert_allclose((side[1] - side[0]).mean(axis=0), -offset, atol=2.0)
    # Far from the seam the offsets vary smoothly (no new texture): small spread per region.
    for lab in range(2):
        assert off[labels == lab].std(axis=(0, 1)).max() < 0.25 * np.abs(offset).max()


def test_dense_field_interpolates_and_fills():
    rng = np.random.default_rng(0)
    xy = rng.uniform([0, 0], [200, 240], (400, 2))  # no samples on the right part (x > 200)
    f = lambda x, y: 0.2 * np.sin(x / 60.0) + 0.1 * np.cos(y / 50.0)  # noqa: E731
    field = dense_field(xy, f(xy[:, 0], xy[:, 1])[:, None], W, H, sigma_px=8.0)
    assert field.shape == (H, W, 1)
    yy, xx = np.mgrid[20:220:10, 20:180:10]
    np.testing.assert_allclose(field[yy, xx, 0], f(xx, yy), atol=0.02)
    assert np.all(np.isfinite(field))  # the unsampled part is filled


def test_gain_fields_images():
    imgs = gain_fields([np.ones((4, 5, 3), np.float32), np.full((4, 5, 3), 4.0, np.float32)])
    assert imgs[0].shape == (4, 5, 3) and imgs[0].dtype == np.uint8
    assert not np.array_equal(imgs[0], imgs[1])


def test_bad_input():
    views, _ = _scene(n_views=2)
    s = _samples(views)
    with pytest.raises(InputError, match="mode"):
        correct_colors(s, np.zeros(0, np.int64), views, mode="lab")
    bad = SimpleNamespace(**{**vars(s), "visible": s.visible[:1]})
    with pytest.raises(InputError, match="do not match"):
        correct_colors(bad, np.zeros(0, np.int64), views)
    with pytest.raises(InputError, match="out of range"):
        correct_colors(s, np.array([5]), views)
    broken = SimpleNamespace(**{**vars(views), "images": [views.images[0][:10]] * 2})
    with pytest.raises(InputError, match="view 0"):
        correct_colors(s, np.zeros(0, np.int64), broken)
    verts = np.zeros((3, 3))
    with pytest.raises(InputError, match="F > 0"):
        level_seams(verts, np.zeros((0, 3), np.int64), np.zeros(0, np.int64), views)
    with pytest.raises(InputError, match="labels"):
        level_seams(verts, np.array([[0, 1, 2]]), np.array([7]), views)
    with pytest.raises(InputError, match="out of range"):
        level_seams(verts, np.array([[0, 1, 9]]), np.array([0]), views)


def test_bilinear_lookup_of_many_points_matches_numpy():
    """More points than cv2.remap takes in one map row (32767) are all looked up correctly."""
    rng = np.random.default_rng(7)
    img = rng.random((50, 60, 3)).astype(np.float32)
    xy = rng.random((70000, 2)) * [58.999, 48.999]
    i = np.floor(xy).astype(int)
    f = xy - i
    x0, y0, x1, y1 = i[:, 0], i[:, 1], i[:, 0] + 1, i[:, 1] + 1
    fx, fy = f[:, :1], f[:, 1:]
    ref = (
        img[y0, x0] * (1 - fx) * (1 - fy)
        + img[y0, x1] * fx * (1 - fy)
        + img[y1, x0] * (1 - fx) * fy
        + img[y1, x1] * fx * fy
    )
    np.testing.assert_allclose(bilinear_sample(img, xy), ref, atol=1e-4)
