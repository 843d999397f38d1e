"""Local seam levelling: Poisson blending of a strip along region borders in the atlas.

Two checks against independent truth: (1) the strip solver on a rectangle, where the correction
of a harmonic blend with a constant seam offset is the linear ramp between the seam and the
strip's inner border; (2) a plane textured from two views whose images differ by a known BGR
offset (left half of the mesh from view 0, right half from view 1): after blending, both sides
meet at the mean of the two true colours on the seam, the jump there drops by at least 5x, the
texture's own gradients survive inside the strip and nothing changes beyond it.
"""

from __future__ import annotations

import numpy as np
import pytest

from tests.texture.test_color import K, _albedo, _ray_plane, _scene
from texture import atlas as atlas_mod
from texture.color import poisson_strip
from texture.render import model_border_jump
from texture.views import make_views

OFFSET = np.array([12.0, -8.0, 5.0])  # view 1 = view 0's colours + OFFSET (BGR)
TPM = 5600.0  # texels per metre (about the images' 280 px / 5 cm)
STRIP = 12.0  # strip width, texels
N = 41  # grid vertices per side
HALF = 0.012  # grid half size (m)


def test_poisson_strip_is_a_linear_ramp_on_a_rectangle():
    rng = np.random.default_rng(1)
    h, w, L = 20, 40, 15
    img = rng.uniform(50, 200, (h, w + 5, 3)).astype(np.float32)
    region = np.zeros((h, w + 5), np.int64)
    region[:, w:] = 1  # another chart to the right: must neither change nor be used
    img[:, w:] = 250.0
    c = np.array([9.0, -6.0, 3.0], np.float32)
    seam = np.zeros((h, w + 5), bool)
    seam[:, 0] = True
    value = img + c
    free = np.zeros_like(seam)
    free[:, 1 : L + 1] = True
    out = poisson_strip(img, region, seam, value, free)
    # Harmonic correction, c on the seam column, 0 from column L + 1 on, no flux top/bottom.
    x = np.arange(w + 5, dtype=np.float64)
    ramp = np.clip(1.0 - x / (L + 1), 0.0, 1.0)
    expected = np.broadcast_to(ramp[None, :, None] * c, img.shape)
    np.testing.assert_allclose(out - img, expected, atol=1e-3)


def _plane_setup():
    """The two-view plane (view 1 brighter by OFFSET), its grid mesh labelled by half, the atlas."""
    views, _ = _scene(n_views=2)
    imgs = []
    for v in range(2):
        X, Y = _ray_plane(views.T_world_image[v])
        img = 200.0 * _albedo(X, Y) + (OFFSET if v == 1 else 0.0)
        imgs.append(np.clip(np.round(img), 0, 255).astype(np.uint8))
    views = make_views(imgs, K, views.T_world_image)
    g = np.linspace(-HALF, HALF, N)
    X, Y = np.meshgrid(g, g)
    verts = np.stack([X.ravel(), Y.ravel(), np.zeros(X.size)], axis=1)
    i, j = np.meshgrid(np.arange(N - 1), np.arange(N - 1), indexing="ij")
    a = (i * N + j).ravel()
    faces = np.concatenate([np.stack([a, a + 1, a + N + 1], 1), np.stack([a, a + N + 1, a + N], 1)])
    labels = (verts[faces].mean(axis=1)[:, 0] > 0).astype(np.int64)
    at = atlas_mod.make_atlas(verts, faces, labels, views, TPM)
    return views, verts, faces, labels, at


def _plane_model(seam_strip):
    """The two-view plane, its grid mesh labelled by half, the atlas and the baked page."""
    views, verts, faces, labels, at = _plane_setup()
    page = atlas_mod.bake(verts, faces, labels, at, views, seam_strip=seam_strip)[0]
    return verts, faces, labels, at, page


def _atlas_at(verts, faces, at, page, X, Y, side):
    """Atlas colour (n, 3) at plane points, read in the face of the given side (0: x < 0)."""
    step = 2 * HALF / (N - 1)
    xs = X + (-1e-9 if side == 0 else 1e-9)
    # Grid cell (row i along y, column j along x) and the triangle of the cell holding the point.
    j = np.clip(np.floor((xs + HALF) / step).astype(int), 0, N - 2)
    i = np.clip(np.floor((Y + HALF) / step).astype(int), 0, N - 2)
    fx, fy = (xs + HALF) / step - j, (Y + HALF) / step - i
    n_cells = (N - 1) ** 2
    f = i * (N - 1) + j + np.where(fx >= fy, 0, n_cells)
    tri = verts[faces[f]][:, :, :2]
    A = np.concatenate([tri.transpose(0, 2, 1), np.ones((len(f), 1, 3))], axis=1)
    b = np.linalg.solve(A, np.stack([xs, Y, np.ones_like(X)], 1)[..., None])[..., 0]
    uv = np.einsum("nk,nkc->nc", b, at.uv[f])
    mx = uv[:, 0] * at.width - 0.5
    my = (1.0 - uv[:, 1]) * at.height - 0.5
    # Bilinear lookup (the renderer's).
    x0, y0 = np.floor(mx).astype(int), np.floor(my).astype(int)
    ax, ay = (mx - x0)[:, None], (my - y0)[:, None]
    p = page.astype(np.float64)

    def px(yy, xx):
        return p[np.clip(yy, 0, at.height - 1), np.clip(xx, 0, at.width - 1)]

    return (
        (1 - ay) * ((1 - ax) * px(y0, x0) + ax * px(y0, x0 + 1))
        + ay * ((1 - ax) * px(y0 + 1, x0) + ax * px(y0 + 1, x0 + 1))
    )  # fmt: skip


@pytest.fixture(scope="module")
def models():
    return _plane_model(0.0), _plane_model(STRIP)


def test_blend_meets_the_mean_of_both_sides_on_the_seam(models):
    (v, f, lab, at0, p0), (_, _, _, at1, p1) = models
    Y = np.linspace(-0.9 * HALF, 0.9 * HALF, 400)
    X = np.zeros_like(Y)
    truth = 200.0 * _albedo(X, Y) + 0.5 * OFFSET  # the mean of the two true colours
    before = [_atlas_at(v, f, at0, p0, X, Y, s) for s in range(2)]
    after = [_atlas_at(v, f, at1, p1, X, Y, s) for s in range(2)]
    jump_before = np.linalg.norm(before[0] - before[1], axis=1).mean()
    jump_after = np.linalg.norm(after[0] - after[1], axis=1).mean()
    assert jump_before > 0.8 * np.linalg.norm(OFFSET)  # the injected offset is there
    assert jump_after < 0.2 * jump_before  # the jump on the seam shrinks at least 5x
    # Both sides show the true mean colour on the seam (within 2.5 grey levels on average).
    for s in range(2):
        assert np.abs(after[s] - truth).mean() < 2.5
    # The rendered-model figure agrees (same definition, on the model's own region borders).
    j0 = model_border_jump(v, f, lab, at0.uv, p0)
    j1 = model_border_jump(v, f, lab, at1.uv, p1)
    np.testing.assert_allclose(j0, jump_before, rtol=0.2)
    assert j1 < 0.2 * j0


def test_strip_keeps_the_texture_gradients_and_the_interior(models):
    (v, f, _, at0, p0), (_, _, _, at1, p1) = models
    t = 1.0 / TPM  # one texel (m)
    Y = np.linspace(-0.8 * HALF, 0.8 * HALF, 300)
    for side, sign in ((0, -1.0), (1, 1.0)):
        # Inside the strip: finite differences of one texel along and across the seam.
        dg, tg = [], []
        for d in np.arange(2.0, STRIP - 1.0):
            X = np.full_like(Y, sign * d * t)
            for dx, dy in ((sign * t, 0.0), (0.0, t)):
                o = [_atlas_at(v, f, at0, p0, X + a * dx, Y + a * dy, side) for a in (0, 1)]
                n = [_atlas_at(v, f, at1, p1, X + a * dx, Y + a * dy, side) for a in (0, 1)]
                dg.append(np.abs((n[1] - n[0]) - (o[1] - o[0])))
                tg.append(np.abs(o[1] - o[0]))
        # The correction's own slope (half the offset over the strip, ~0.5 grey levels per
        # texel) stays well below the texture's gradients.
        assert np.mean(dg) < 0.25 * np.mean(tg)

        # The correction decays into the strip, and beyond the strip nothing changes.
        def corr(d, side=side, sign=sign):
            X = np.full_like(Y, sign * d * t)
            return np.abs(
                _atlas_at(v, f, at1, p1, X, Y, side) - _atlas_at(v, f, at0, p0, X, Y, side)
            ).mean()

        assert corr(2.0) > corr(8.0) > corr(STRIP + 4.0)
        assert corr(STRIP + 4.0) == 0.0


def test_blended_bake_is_the_weighted_mean_of_the_views():
    """The same plane and views, every face blended with weights (1, 0.25) (view_weights): the
    atlas read back at plane points equals 0.8 x view 0 + 0.2 x view 1, i.e. the albedo colours
    plus 0.2 OFFSET, on both halves and across the former seam (no seam left)."""
    views, verts, faces, labels, at = _plane_setup()
    w = np.tile([1.0, 0.25], (len(faces), 1))
    page = atlas_mod.bake(verts, faces, labels, at, views, view_weights=w)[0]
    rng = np.random.default_rng(3)
    px, py = rng.uniform(-0.8 * HALF, 0.8 * HALF, (2, 400))
    truth = 200.0 * _albedo(px, py) + 0.2 * OFFSET
    for side in (0, 1):
        got = _atlas_at(verts, faces, at, page, px, py, side)
        sel = (px < 0) if side == 0 else (px >= 0)
        err = np.abs(got[sel] - truth[sel])
        assert np.median(err) <= 1.5 and np.percentile(err, 95) <= 4.0, np.percentile(err, 95)
    # Across x = 0, both faces' texels agree (within rounding and bilinear texel spacing).
    y0 = rng.uniform(-0.8 * HALF, 0.8 * HALF, 100)
    x0 = np.zeros_like(y0)
    jump = np.abs(
        _atlas_at(verts, faces, at, page, x0, y0, 0) - _atlas_at(verts, faces, at, page, x0, y0, 1)
    )
    assert np.median(jump) <= 1.5, np.median(jump)
