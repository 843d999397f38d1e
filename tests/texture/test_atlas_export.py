"""Atlas charts and bake against the known albedo; OBJ/GLB/PLY round trips; bad input."""

from __future__ import annotations

import cv2
import numpy as np
import open3d as o3d
import pytest
import trimesh

from engine.errors import InputError
from tests.texture.test_views import albedo, grid_plane, look_at, views_of
from texture import atlas as atlas_mod
from texture import export
from texture.surface import Surface, check_surface
from texture.views import face_adjacency, score_views, select_views


@pytest.fixture(scope="module")
def baked(tmp_path_factory):
    """A plane seen by two frontal cameras (left and right half), textured and exported."""
    v, f = grid_plane(24, 0.02, 0.05)
    poses = [
        look_at((-0.006, 0, 0.015), (-0.006, 0, 0.05)),
        look_at((0.006, 0, 0.015), (0.006, 0, 0.05)),
    ]
    views = views_of(v, f, poses)
    s = score_views(v, f, views)
    labels = select_views(s, len(f), face_adjacency(f)[0])
    tpm = 5000.0  # 5 texels/mm, about the images' resolution (200 px / 3.5 cm)
    at = atlas_mod.make_atlas(v, f, labels, views, tpm)
    images = atlas_mod.bake(v, f, labels, at, views)
    out = tmp_path_factory.mktemp("export")
    export.write_obj(out, v, f, at, images)
    export.write_glb(out / "model.glb", v, f, at, images)
    rgb = export.vertex_colors_from_atlas(len(v), f, at, images)
    export.write_vertex_ply(out / "model_vertex_colors.ply", v, f, rgb)
    return dict(v=v, f=f, labels=labels, atlas=at, images=images, out=out, tpm=tpm, views=views)


def test_both_views_are_used(baked):
    share = np.bincount(baked["labels"], minlength=2) / len(baked["f"])
    assert share.min() > 0.2


def test_uvs_inside_unit_square_and_density(baked):
    at = baked["atlas"]
    assert at.uv.min() >= 0.0 and at.uv.max() <= 1.0
    v, f = baked["v"], baked["f"]
    px = at.uv * [at.width, at.height]
    e1, e2 = px[:, 1] - px[:, 0], px[:, 2] - px[:, 0]
    a2 = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    tri = v[f]
    a3 = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    density = np.sqrt(a2 / a3)
    np.testing.assert_allclose(np.median(density), baked["tpm"], rtol=0.1)


def test_obj_texels_match_the_albedo(baked):
    """Reload the OBJ, sample its atlas at random surface points, compare with the albedo."""
    m = trimesh.load(baked["out"] / "model.obj", process=False, force="mesh")
    assert len(m.faces) == len(baked["f"])
    tex = cv2.imread(str(baked["out"] / "model_atlas_0.png"))
    assert tex.shape[:2] == (baked["atlas"].height, baked["atlas"].width)
    rng = np.random.default_rng(1)
    b = rng.dirichlet([1, 1, 1], size=len(m.faces))
    pts = np.einsum("nk,nkc->nc", b, m.vertices[m.faces])
    uv = np.einsum("nk,nkc->nc", b, m.visual.uv[m.faces])
    x = (uv[:, 0] * tex.shape[1] - 0.5).astype(np.float32)
    y = ((1 - uv[:, 1]) * tex.shape[0] - 0.5).astype(np.float32)
    col = cv2.remap(tex, x[None], y[None], cv2.INTER_LINEAR)[0].astype(float)
    err = np.abs(col - albedo(pts))
    assert err.mean() < 3.0
    assert np.percentile(err, 99) < 15.0


def test_glb_round_trip(baked):
    scene = trimesh.load(baked["out"] / "model.glb", force="scene")
    meshes = list(scene.geometry.values())
    assert sum(len(m.faces) for m in meshes) == len(baked["f"])
    allv = np.concatenate([m.vertices for m in meshes])
    np.testing.assert_allclose(allv.min(0), baked["v"].min(0), atol=1e-6)
    np.testing.assert_allclose(allv.max(0), baked["v"].max(0), atol=1e-6)
    img = meshes[0].visual.material.baseColorTexture
    assert img.size == (baked["atlas"].width, baked["atlas"].height)


def test_vertex_color_ply_round_trip(baked):
    m = o3d.io.read_triangle_mesh(str(baked["out"] / "model_vertex_colors.ply"))
    assert len(m.triangles) == len(baked["f"])
    v = np.asarray(m.vertices)
    rgb = np.asarray(m.vertex_colors) * 255
    err = np.abs(rgb[:, ::-1] - albedo(v))
    assert np.median(err) < 4.0


def test_empty_mesh_and_bad_density_are_refused(baked):
    with pytest.raises(InputError, match="0 faces"):
        check_surface(Surface(np.zeros((4, 3)), np.zeros((0, 3), np.int64)), path="mesh.ply")
    with pytest.raises(InputError, match="out of range"):
        check_surface(Surface(np.zeros((3, 3)), np.array([[0, 1, 5]])))
    v, f = baked["v"], baked["f"]
    with pytest.raises(InputError, match="texel density"):
        atlas_mod.make_atlas(v, f, baked["labels"], None, 0.0)
    with pytest.raises(InputError, match="no faces"):
        atlas_mod.make_atlas(v, f[:0], baked["labels"][:0], None, 5000.0)


def test_chart_borders_match_the_albedo(baked):
    """Bilinear lookups ON the region borders read the face's own image (the baker's gutter
    continues each chart beyond its edges): as close to the albedo as the interior."""
    v, f, labels, at = baked["v"], baked["f"], baked["labels"], baked["atlas"]
    pairs, edges = face_adjacency(f)
    border = labels[pairs[:, 0]] != labels[pairs[:, 1]]
    assert border.sum() > 10

    def border_error(images):
        errs = []
        for side in range(2):
            fa = pairs[border, side]
            fv = f[fa]
            for t in (0.25, 0.5, 0.75):
                w = (1 - t) * (fv == edges[border, :1]) + t * (fv == edges[border, 1:])
                pts = np.einsum("nk,nkc->nc", w, v[fv])
                uv = np.einsum("nk,nkc->nc", w, at.uv[fa])
                x = (uv[:, 0] * at.width - 0.5).astype(np.float32)
                y = ((1 - uv[:, 1]) * at.height - 0.5).astype(np.float32)
                col = cv2.remap(images[0], x[None], y[None], cv2.INTER_LINEAR)[0].astype(float)
                errs.append(np.abs(col - albedo(pts)))
        return np.concatenate(errs)

    err = border_error(baked["images"])
    assert err.mean() < 3.0 and np.percentile(err, 99) < 15.0  # the interior's tolerances
    no_gutter = atlas_mod.bake(v, f, labels, at, baked["views"], gutter=0.0)
    # Without the gutter the lookups mix in the padding (measured: mean 2.6, p99 18 here).
    assert err.mean() < 0.5 * border_error(no_gutter).mean()
