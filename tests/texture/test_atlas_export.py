"""Atlas charts and bake against the known albedo; OBJ/GLB/PLY round trips; bad input."""

from __future__ import annotations

import dataclasses
import json
import logging
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import pytest
import trimesh
from scipy.ndimage import map_coordinates

from engine.errors import InputError
from engine.types import CameraModel
from tests.conftest import ROOT, require_data
from tests.texture.test_views import H, K, W, albedo, grid_plane, look_at, render, views_of
from texture import atlas as atlas_mod
from texture import export
from texture.render import MeshRaycaster, render_atlas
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


def _albedo_rgb(v: np.ndarray) -> np.ndarray:
    """The albedo at the vertices as uint8 RGB (vertex colours of the faces no view sees)."""
    return np.clip(albedo(v)[:, ::-1] + 0.5, 0, 255).astype(np.uint8)


def _sample(images, at: atlas_mod.Atlas, faces: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Bilinear BGR colours of the atlas at barycentric points b (n, 3) of faces (n,)."""
    uv = np.einsum("nk,nkc->nc", b, at.uv[faces])
    yx = np.stack([(1 - uv[:, 1]) * at.height - 0.5, uv[:, 0] * at.width - 0.5])
    col = np.zeros((len(faces), 3))
    for k, im in enumerate(images):
        sel = at.atlas_index[faces] == k
        for c in range(3):
            col[sel, c] = map_coordinates(im[..., c].astype(float), yx[:, sel], order=1)
    return col


@pytest.fixture(scope="module")
def baked_lattice(tmp_path_factory):
    """The plane of `baked` with a third of it seen by no view (vertex colours: the lattice
    chart, whose texture coordinates are shared by unrelated faces), textured and exported."""
    v, f = grid_plane(24, 0.02, 0.05)
    poses = [look_at((0.0, 0, 0.015), (0.0, 0, 0.05))]
    views = views_of(v, f, poses)
    labels = np.where(v[f].mean(axis=1)[:, 0] > 0.003, -1, 0)
    at = atlas_mod.make_atlas(v, f, labels, views, 5000.0)
    images = atlas_mod.bake(v, f, labels, at, views, vertex_colors=_albedo_rgb(v))
    out = tmp_path_factory.mktemp("export_lattice")
    export.write_obj(out, v, f, at, images)
    export.write_glb(out / "model.glb", v, f, at, images)
    return dict(v=v, f=f, labels=labels, atlas=at, images=images, out=out, pose=poses[0])


def _glb_against_obj(out: Path, cam: CameraModel, pose: np.ndarray) -> tuple:
    """out/model.glb (read by trimesh) against out/model.obj (read by open3d), one atlas: the
    same corner positions and texture coordinates face by face, no edge of the GLB longer than
    the OBJ's longest, and the same image rendered at a camera (pose: world-from-camera).

    Returns:
        The GLB's corners (F, 3, 3), its edge lengths, its render and the render's mask.
    """
    (glb,) = trimesh.load(out / "model.glb", force="scene").geometry.values()
    obj = o3d.io.read_triangle_mesh(str(out / "model.obj"), True)
    obj_v, obj_f = np.asarray(obj.vertices), np.asarray(obj.triangles)
    obj_uv = np.asarray(obj.triangle_uvs).reshape(-1, 3, 2)
    # Face by face (both list the faces of an atlas in mesh order); the OBJ's coordinates are
    # rounded to 7 digits, the GLB's to float32.
    corners, obj_corners = glb.vertices[glb.faces], obj_v[obj_f]
    np.testing.assert_allclose(corners, obj_corners, atol=1e-6 * np.abs(obj_v).max())
    np.testing.assert_allclose(glb.visual.uv[glb.faces], obj_uv, atol=1e-6)
    obj_edges = np.linalg.norm(obj_corners - np.roll(obj_corners, 1, axis=1), axis=2)
    assert glb.edges_unique_length.max() <= obj_edges.max() * (1 + 1e-5)
    # Rendered: the GLB with its own texture, the OBJ with its atlas PNG.
    glb_tex = np.asarray(glb.visual.material.baseColorTexture.convert("RGB"))[..., ::-1]
    obj_tex = np.asarray(obj.textures[0])[::-1, :, ::-1]  # open3d: bottom row first
    glb_hits = MeshRaycaster(glb.vertices, glb.faces).cast(cam, pose)
    obj_hits = MeshRaycaster(obj_v, obj_f).cast(cam, pose)
    glb_img, glb_mask = render_atlas(glb_hits, glb.visual.uv[glb.faces], glb_tex.copy())
    obj_img, obj_mask = render_atlas(obj_hits, obj_uv, obj_tex.copy())
    # The same wherever both rays hit the same face (all but the odd ray on an edge: a few
    # of them miss one model and hit the other, through a hole or at the silhouette).
    assert glb_mask.mean() > 0.3 and (glb_mask != obj_mask).sum() < 1e-3 * glb_mask.sum()
    same = glb_mask & (glb_hits.face == obj_hits.face)
    assert same.sum() > 0.99 * glb_mask.sum()
    assert np.abs(glb_img.astype(float) - obj_img.astype(float))[same].max() <= 1.0
    return corners, glb.edges_unique_length, glb_img, glb_mask


def test_glb_matches_obj(baked_lattice):
    """The GLB against the OBJ (_glb_against_obj) and the model: the grid's corners and edges,
    rendered as the albedo."""
    b = baked_lattice
    v, f = b["v"], b["f"]
    assert (b["labels"] < 0).mean() > 0.25
    cam = CameraModel(K, np.zeros(5), W, H)
    corners, edges, img, mask = _glb_against_obj(b["out"], cam, b["pose"])
    np.testing.assert_allclose(corners, v[f], atol=1e-7)
    # Edge lengths: the grid's (0.83 mm sides, 1.18 mm diagonals), none stretched.
    side = 0.02 / 24
    np.testing.assert_allclose([edges.min(), edges.max()], [side, np.sqrt(2) * side], rtol=1e-5)
    # The albedo, the unseen third too (its vertex colours, linearly interpolated; measured:
    # mean 2.3, p99 20 grey levels; 3.1 and 31 before the lattice triangles were shrunk apart,
    # when bilinear lookups at their corners read their neighbours).
    err = np.abs(img.astype(float) - render(v, f, b["pose"]))[mask]
    assert err.mean() < 3.0 and np.percentile(err, 99) < 25.0


@pytest.mark.slow
@pytest.mark.realdata
def test_real_glb_is_the_obj(tmp_path):
    """sinus-35 (mono, 20 frames) run and textured through the CLI: model.glb is model.obj
    (_glb_against_obj, rendered at the middle keyframe). It was a burst of slivers."""
    sinus = require_data("mono-endo", "sinus-35")
    run = tmp_path / "run"
    for args in (
        ["run", str(sinus), "--mode", "mono", "--max-frames", "20", "--out", str(run)],
        ["texture", str(run)],
    ):
        p = subprocess.run([sys.executable, "-m", "frontends.cli", *args], cwd=ROOT,
                           capture_output=True, text=True, timeout=900)  # fmt: skip
        assert p.returncode == 0, p.stderr
    cams = json.loads((run / "keyframes" / "cameras.json").read_text())
    cam = CameraModel(np.asarray(cams["K"]), np.zeros(5), cams["width"], cams["height"])
    pose = np.asarray(cams["keyframes"][len(cams["keyframes"]) // 2]["T_world_image"])
    _glb_against_obj(run / "textured", cam, pose)


def _with_slivers(v, f, n, rng):
    """The mesh with n zero-area faces added, each on a new vertex in the middle of an edge
    of a face (corner 0, so xatlas has nothing else to place it by): marching-cubes slivers."""
    pick = rng.choice(len(f), n, replace=False)
    a, b = f[pick, 0], f[pick, 1]
    p = np.arange(len(v), len(v) + n)
    return np.concatenate([v, 0.5 * (v[a] + v[b])]), np.concatenate([f, np.stack([p, a, b], 1)])


def _check_placed(v, f, labels, at, images, tpm):
    """Every face on a page, its corners its own vertices, no chart triangle blown up, and the
    atlas showing the albedo at the faces' centres (slivers included)."""
    assert at.atlas_index.min() >= 0 and at.atlas_index.max() < at.n_atlases
    np.testing.assert_array_equal(at.vmap[at.wedge_faces], f)
    px = at.uv * [at.width, at.height]
    area = 0.5 * np.abs(atlas_mod._cross2(px[:, 1] - px[:, 0], px[:, 2] - px[:, 0]))
    tri = v[f]
    a3 = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    # A chart triangle is its face at the density, or in a lattice half cell (4.5 texels), as
    # xatlas scaled them (by 1.001 here; an uncharted face's corners were 100s of texels apart).
    assert np.all(area <= 1.5 * np.maximum(a3 * tpm**2, 0.5 * atlas_mod.FREE_CELL**2))
    # The albedo at the centres of the seen faces (the pixels within 0.3 mm of the plane's
    # border mix in the background).
    centre = tri.mean(axis=1)
    seen = np.nonzero((labels >= 0) & (np.abs(centre[:, :2]).max(axis=1) < 0.0097))[0]
    col = _sample(images, at, seen, np.full((len(seen), 3), 1 / 3))
    err = np.abs(col - albedo(centre[seen]))
    assert err.mean() < 3.0 and np.percentile(err, 99) < 15.0
    return seen, err


def test_large_mesh_with_degenerate_faces_bakes():
    """About 205k faces with 300 zero-area slivers among them (7-Scenes: xatlas left them out
    of every chart, their pages read 2^32 - 1, and the baker wrote out of bounds: SIGSEGV)."""
    rng = np.random.default_rng(3)
    v, f = grid_plane(320, 0.02, 0.05)
    v, f = _with_slivers(v, f, 300, rng)
    pose = look_at((0.0, 0, 0.015), (0.0, 0, 0.05))
    views = views_of(v, f, [pose])
    labels = np.where(v[f].mean(axis=1)[:, 0] > 0.006, -1, 0)
    tpm = 40000.0  # 5 texels per face, as on the 7-Scenes model
    at = atlas_mod.make_atlas(v, f, labels, views, tpm)
    assert len(f) > 200_000 and at.n_atlases == 1
    images = atlas_mod.bake(v, f, labels, at, views, vertex_colors=_albedo_rgb(v))
    seen, err = _check_placed(v, f, labels, at, images, tpm)
    # The slivers (the last 300 faces, in the lattice chart) too: baked from the view.
    sliver = seen >= len(f) - 300
    assert sliver.sum() > 200 and err[sliver].mean() < 3.0


def test_faces_xatlas_leaves_out_are_packed_again(monkeypatch, caplog):
    """With no degeneracy test of ours, xatlas leaves the slivers out; they are found (their
    corners in no chart) and packed again in the lattice chart."""
    monkeypatch.setattr(atlas_mod, "MIN_CHART_AREA", -1.0)
    v, f = grid_plane(24, 0.02, 0.05)
    v, f = _with_slivers(v, f, 20, np.random.default_rng(4))
    pose = look_at((0.0, 0, 0.015), (0.0, 0, 0.05))
    views = views_of(v, f, [pose])
    labels = np.zeros(len(f), np.int64)
    with caplog.at_level(logging.WARNING, logger="texture.atlas"):
        at = atlas_mod.make_atlas(v, f, labels, views, 5000.0)
    assert "faces uncharted; packing again" in caplog.text  # 8 of the 20 slivers here
    images = atlas_mod.bake(v, f, labels, at, views)
    _check_placed(v, f, labels, at, images, 5000.0)


def test_rasteriser_never_writes_out_of_bounds(baked):
    """Faces on no page (2^32 - 1 or -1, as xatlas reports uncharted vertices) or with
    non-finite corners get no texels; the others are rasterised as before. The baker refuses
    an atlas whose faces lie on no page."""
    tex = np.array([[[1.0, 1.0], [9.0, 1.0], [1.0, 9.0]]] * 4)
    tex[3, 1, 0] = np.nan
    page = np.array([0, 2**32 - 1, -1, 0], np.int64)
    face_map = np.full((1, 12, 12), -1, np.int32)
    bary = np.zeros((1, 12, 12, 2), np.float32)
    best = np.full((1, 12, 12), -np.inf, np.float32)
    atlas_mod._rasterise(tex, page, face_map, bary, best, 0.0)
    # Face 0 alone: the texels of its triangle (x + y <= 10 from (1, 1)), nothing else.
    y, x = np.mgrid[:12, :12]
    inside = (x >= 1) & (y >= 1) & (x + y <= 10)
    np.testing.assert_array_equal(face_map[0], np.where(inside, 0, -1))
    at = dataclasses.replace(baked["atlas"], atlas_index=baked["atlas"].atlas_index + 2**32 - 1)
    with pytest.raises(InputError, match="on none of its 1 pages"):
        atlas_mod.bake(baked["v"], baked["f"], baked["labels"], at, baked["views"])


def test_face_seen_edge_on_goes_to_the_lattice(baked):
    """A face seen at a grazing 0.04 degrees, alone in its region, scaled to the texel density
    would be a needle (and the atlas as wide): it goes to the lattice chart, and the atlas
    stays the plane's size."""
    v, f, views = baked["v"], baked["f"], baked["views"]
    labels = np.zeros(len(f), np.int64)
    plain = atlas_mod.make_atlas(v, f, labels, views, 5000.0)
    # In the plane y = 0.02 mm, 0.02 mm from view 0's optical centre (0.04 degrees at 31 mm).
    tri = np.array([[-0.004, 2e-5, 0.045], [-0.004, 2e-5, 0.047], [-0.003, 2e-5, 0.046]])
    v2 = np.concatenate([v, tri])
    f2 = np.concatenate([f, [[len(v), len(v) + 1, len(v) + 2]]])
    at = atlas_mod.make_atlas(v2, f2, np.zeros(len(f2), np.int64), views, 5000.0)
    # The chart it would get: its projection, scaled to its 3D area.
    px = atlas_mod.project(views, 0, tri)
    a2 = 0.5 * abs(atlas_mod._cross2(px[1] - px[0], px[2] - px[0]))
    a3 = 0.5 * np.linalg.norm(np.cross(tri[1] - tri[0], tri[2] - tri[0]))
    chart = px * np.sqrt(a3 / a2)
    side = np.linalg.norm(chart - np.roll(chart, 1, axis=0), axis=1).max()
    side3 = np.linalg.norm(tri - np.roll(tri, 1, axis=0), axis=1).max()
    assert side / side3 > 16  # the needle it would be: 21 times the face's side
    uv = at.uv[-1] * [at.width, at.height]
    np.testing.assert_allclose(
        0.5 * abs(atlas_mod._cross2(uv[1] - uv[0], uv[2] - uv[0])),
        0.5 * (atlas_mod.FREE_CELL * atlas_mod.LATTICE_SHRINK) ** 2,
        rtol=0.05,
    )
    assert at.width * at.height < 1.2 * plain.width * plain.height
