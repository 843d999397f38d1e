"""Real data: texture coverage of the view and photometric error against a held-out real image;
the share of a fused surface's faces the texture covers (sinus-35, 7-Scenes, the default
recording)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
import trimesh

from tests.conftest import endofuse_cli, require_data

ROOT = Path(__file__).resolve().parents[2]


def _cli(*args: str) -> None:
    endofuse_cli(*args, *(["--no-progress"] if args[0] == "run" else []), timeout=900)


@pytest.fixture(scope="module")
def sinus_run(tmp_path_factory) -> Path:
    """sinus-35 in mono mode, first 20 frames."""
    sinus = require_data("mono-endo", "sinus-35")
    run = tmp_path_factory.mktemp("sinus") / "run"
    _cli("run", str(sinus), "--mode", "mono", "--max-frames", "20", "--out", str(run))
    return run


def _first_hits(vertices: np.ndarray, faces: np.ndarray, cams: dict) -> list[np.ndarray]:
    """(H, W) index of the face each keyframe pixel ray meets first (-1: none), by open3d."""
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(vertices.astype(np.float32), faces.astype(np.uint32))
    K, w, h = np.asarray(cams["K"]), cams["width"], cams["height"]
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    d = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones((h, w))], -1)
    out = []
    for kf in cams["keyframes"]:
        T = np.asarray(kf["T_world_image"])
        dw = d.reshape(-1, 3) @ T[:3, :3].T
        rays = np.concatenate([np.broadcast_to(T[:3, 3], dw.shape), dw], 1).astype(np.float32)
        hit = scene.cast_rays(o3d.core.Tensor(rays))["primitive_ids"].numpy().astype(np.int64)
        out.append(np.where(hit < len(faces), hit, -1).reshape(h, w))
    return out


def _check_texture_share(run: Path, lit: np.ndarray | None = None) -> dict:
    """The textured model of a run against its fused mesh, read back independently: at least
    95 % of regions.ply's faces (trimesh) took a view (not grey) and texture.json says the
    same; the faces removed as hidden are hidden indeed: cast from every keyframe (open3d),
    the model covers at least 97 % of the pixels the run's mesh.ply covers in the lit region
    (`lit`, default the whole image), and at most 3 % of its pixels are grey."""
    fig = json.loads((run / "textured" / "texture.json").read_text())
    reg = trimesh.load(run / "textured" / "regions.ply", process=False)
    grey = (reg.visual.face_colors[:, :3] == 128).all(axis=1)
    share = 1.0 - grey.mean()
    assert share >= 0.95, (share, fig)
    np.testing.assert_allclose(grey.sum(), fig["faces_without_view"])
    assert len(reg.faces) == fig["faces"]
    mesh = o3d.io.read_triangle_mesh(str(run / "mesh.ply"))
    assert fig["faces"] + fig["faces_hidden_removed"] <= len(mesh.triangles)
    cams = json.loads((run / "keyframes" / "cameras.json").read_text())
    model = _first_hits(np.asarray(reg.vertices), np.asarray(reg.faces), cams)
    fused = _first_hits(np.asarray(mesh.vertices), np.asarray(mesh.triangles), cams)
    if lit is None:
        lit = np.ones((cams["height"], cams["width"]), bool)
    covered = [((m >= 0) & lit).sum() / max(((f >= 0) & lit).sum(), 1)
               for m, f in zip(model, fused, strict=True)]  # fmt: skip
    grey_px = [grey[m[(m >= 0) & lit]].mean() for m in model]
    assert min(covered) >= 0.97, covered
    assert max(grey_px) <= 0.03, grey_px
    return fig


def test_hamlyn_texture_covers_view_and_beats_vertex_colours(tmp_path):
    """Hamlyn heart, one stereo frame: the textured model covers most of the lit keyframe view,
    and rendered into the right camera (a real image the texture never saw) its masked error
    after a global gain is no worse than the TSDF mesh's vertex colours."""
    import cv2

    from engine.camera import pose_inverse
    from engine.io.trajectory import read_tum
    from engine.masks import valid_region_mask
    from frontends.calib_io import load_calibration
    from texture import run as trun
    from texture.evaluate import keyframe_view, read_textured_obj, render_models, view_figures

    folder = require_data("stereo-endo", "hamlyn-f7-heart")
    right_image = sorted(folder.glob("*_R_*.png"))[0]
    run = tmp_path / "run"
    _cli("run", str(folder), "--out", str(run))
    # One frame leaves stereo holes in the TSDF mesh; the Poisson surface bridges them.
    tex = trun.main(run, surface="poisson")
    models = {"c_full": read_textured_obj(tex / "model.obj")}
    rig = load_calibration(run / "calibration.yaml")
    _, poses = read_tum(run / "trajectory.tum")
    T_world_right = poses[0] @ pose_inverse(rig.T_right_left)
    right = cv2.imread(str(right_image))
    kcam, kT, kimg, kvalid, _ = keyframe_view(run)
    kf = view_figures(kimg, kvalid, render_models(run, models, kcam, kT))
    held = view_figures(
        right, valid_region_mask(right) > 0, render_models(run, models, rig.right, T_world_right)
    )
    assert kf["coverage"]["c_full"] >= 0.6, kf["coverage"]
    assert held["coverage"]["c_full"] >= 0.6, held["coverage"]
    assert held["pixels_compared"] > 10000
    mae = held["photometric_mae_gain"]
    assert mae["c_full"] <= mae["a_vertex_colours"], mae


def test_sinus_mono_surface_covers_keyframe_views(sinus_run):
    """sinus-35 in mono mode (first 20 frames): the fused TSDF mesh, ray cast into each keyframe,
    covers at least 60 % of the scope's lit region (the textureless walls included)."""
    import cv2

    from engine.types import CameraModel
    from texture import run as trun
    from texture.render import MeshRaycaster
    from texture.run import load_surface

    sinus = require_data("mono-endo", "sinus-35")
    run = sinus_run
    views = trun.load_views(run)
    s = load_surface(run, "tsdf", views.centers)
    cams = json.loads((run / "keyframes" / "cameras.json").read_text())
    mask = cv2.imread(str(sorted(sinus.glob("undistorted_mask.*"))[0]), cv2.IMREAD_GRAYSCALE)
    lit = cv2.resize(mask, (cams["width"], cams["height"]), interpolation=cv2.INTER_NEAREST) > 127
    cam = CameraModel(K=views.K, D=np.zeros(5), width=views.width, height=views.height)
    rc = MeshRaycaster(s.vertices, s.faces)
    cover = [float(rc.cast(cam, T).mask[lit].mean()) for T in views.T_world_image]
    assert len(cover) >= 3
    assert min(cover) >= 0.6, cover


@pytest.mark.slow
def test_sinus_texture_covers_the_fused_surface(sinus_run):
    """sinus-35 mono (20 frames), `endofuse texture`: >= 95 % of the surface's faces textured
    (half were grey: faces behind the observed surface, and visibility tests that took the
    mesh's roughness for occlusion)."""
    import cv2

    sinus = require_data("mono-endo", "sinus-35")
    _cli("texture", str(sinus_run))
    cams = json.loads((sinus_run / "keyframes" / "cameras.json").read_text())
    mask = cv2.imread(str(sorted(sinus.glob("undistorted_mask.*"))[0]), cv2.IMREAD_GRAYSCALE)
    lit = cv2.resize(mask, (cams["width"], cams["height"]), interpolation=cv2.INTER_NEAREST) > 127
    _check_texture_share(sinus_run, lit)


@pytest.mark.slow
def test_7scenes_texture_covers_the_fused_surface(tmp_path):
    """7-Scenes redkitchen RGB-D (first 60 frames), `endofuse texture --faces 100000`: >= 95 %
    of the surface's faces textured."""
    kitchen = require_data("rgbd", "7scenes-redkitchen-150")
    run = tmp_path / "run"
    _cli("run", str(kitchen), "--mode", "rgbd", "--max-frames", "60", "--out", str(run))
    _cli("texture", str(run), "--faces", "100000")
    _check_texture_share(run)


@pytest.mark.slow
def test_default_recording_texture_covers_the_fused_surface(tmp_path):
    """The default recording (`endofuse run` with no source, first 120 frames), textured: >= 95 %
    of the surface's faces."""
    run = tmp_path / "run"
    _cli("run", "--max-frames", "120", "--out", str(run))
    _cli("texture", str(run))
    _check_texture_share(run)


def _render_obj(obj: Path, K: np.ndarray, w: int, h: int, T: np.ndarray) -> tuple:
    """The textured OBJ read by trimesh (atlas from its material), ray cast by open3d and its
    atlas sampled bilinearly by OpenCV: (H, W, 3) float BGR and the hit mask."""
    import cv2

    scene = trimesh.load(obj, process=False)
    geoms = list(scene.geometry.values()) if isinstance(scene, trimesh.Scene) else [scene]
    verts, faces, uvs, pages, page = [], [], [], [], []
    n = 0
    for k, g in enumerate(geoms):
        verts.append(np.asarray(g.vertices))
        faces.append(np.asarray(g.faces) + n)
        uvs.append(np.asarray(g.visual.uv))
        pages.append(np.asarray(g.visual.material.image.convert("RGB"))[..., ::-1])
        page.append(np.full(len(g.faces), k))
        n += len(g.vertices)
    V, F, UV, P = map(np.concatenate, (verts, faces, uvs, page))
    hit, bary = _cast(V, F, K, w, h, T)
    out = np.zeros((h, w, 3), np.float64)
    m = hit >= 0
    uv = np.einsum("nk,nkc->nc", bary[m], UV[F[hit[m]]])
    for k, img in enumerate(pages):
        sel = P[hit[m]] == k
        ih, iw = img.shape[:2]
        mx = (uv[sel, 0] * iw - 0.5).astype(np.float32)
        my = ((1.0 - uv[sel, 1]) * ih - 0.5).astype(np.float32)
        # cv2.remap maps are narrower than 32767: sample in chunks.
        col = np.concatenate([
            cv2.remap(img, mx[None, i:i + 30000], my[None, i:i + 30000], cv2.INTER_LINEAR,
                      borderMode=cv2.BORDER_REPLICATE)[0]
            for i in range(0, len(mx), 30000)
        ]) if len(mx) else np.zeros((0, 3))  # fmt: skip
        rows = np.nonzero(m.ravel())[0][sel]
        out.reshape(-1, 3)[rows] = col
    return out, m


def _cast(V, F, K, w, h, T) -> tuple[np.ndarray, np.ndarray]:
    """open3d ray cast of a pinhole camera: (H, W) face hit (-1: none), (H, W, 3) barycentrics
    of the face's corners."""
    sc = o3d.t.geometry.RaycastingScene()
    sc.add_triangles(V.astype(np.float32), F.astype(np.uint32))
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    d = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones((h, w))], -1)
    dw = d.reshape(-1, 3) @ T[:3, :3].T
    rays = np.concatenate([np.broadcast_to(T[:3, 3], dw.shape), dw], 1).astype(np.float32)
    r = sc.cast_rays(o3d.core.Tensor(rays))
    hit = r["primitive_ids"].numpy().astype(np.int64)
    hit = np.where(hit < len(F), hit, -1).reshape(h, w)
    b = r["primitive_uvs"].numpy().reshape(h, w, 2).astype(np.float64)
    return hit, np.stack([1.0 - b[..., 0] - b[..., 1], b[..., 0], b[..., 1]], -1)


def _render_ply(ply: Path, K, w, h, T) -> tuple:
    """The run's vertex-coloured mesh.ply (open3d), ray cast: float BGR and the hit mask."""
    mesh = o3d.io.read_triangle_mesh(str(ply))
    V, F = np.asarray(mesh.vertices), np.asarray(mesh.triangles, np.int64)
    C = np.asarray(mesh.vertex_colors)[:, ::-1] * 255.0
    hit, bary = _cast(V, F, K, w, h, T)
    out = np.zeros((h, w, 3))
    m = hit >= 0
    out[m] = np.einsum("nk,nkc->nc", bary[m], C[F[hit[m]]])
    return out, m


def _mae_best_gain(real: np.ndarray, render: np.ndarray, mask: np.ndarray) -> float:
    """Mean |g R - A| over the masked pixels and channels, g the R-weighted median of A / R
    (the gain minimising it)."""
    A, R = real[mask].astype(np.float64).ravel(), render[mask].ravel()
    ok = R > 1.0
    r, wt = A[ok] / R[ok], R[ok]
    o = np.argsort(r)
    g = r[o][np.searchsorted(np.cumsum(wt[o]), 0.5 * wt.sum())]
    return float(np.mean(np.abs(g * R - A)))


def _held_out_maes(run: Path, real: np.ndarray, lit: np.ndarray, T: np.ndarray) -> dict:
    """Textured model.obj and the vertex-coloured mesh.ply against a real held-out image, over
    the lit pixels both render, highlights (near-white, dilated) left out."""
    import cv2

    cams = json.loads((run / "keyframes" / "cameras.json").read_text())
    K, w, h = np.asarray(cams["K"]), cams["width"], cams["height"]
    tex, mt = _render_obj(run / "textured" / "model.obj", K, w, h, T)
    vc, mv = _render_ply(run / "mesh.ply", K, w, h, T)
    spec = cv2.dilate((real.min(axis=2) >= 235).astype(np.uint8), np.ones((7, 7), np.uint8)) > 0
    common = mt & mv & lit & ~spec
    # No black pinholes: a hit of the textured model is not black where the real image is lit.
    pin = ((tex.max(axis=2) < 8) & mt & lit & (real.max(axis=2) > 40)).sum()
    return {
        "pixels": int(common.sum()),
        "textured": _mae_best_gain(real, tex, common),
        "vertex": _mae_best_gain(real, vc, common),
        "pinholes": int(pin),
        "lit_textured_px": int((mt & lit).sum()),
    }


def _held_out_pose(run: Path) -> tuple[int, np.ndarray]:
    """(index, world-from-camera pose) of the tracked non-keyframe frame nearest the middle."""
    from engine.io.trajectory import read_tum

    cams = json.loads((run / "keyframes" / "cameras.json").read_text())
    kf_t = {round(k["timestamp"], 6) for k in cams["keyframes"]}
    ts, poses = read_tum(run / "trajectory.tum")
    cand = [j for j, t in enumerate(ts) if round(float(t), 6) not in kf_t]
    j = min(cand, key=lambda k: abs(k - len(ts) // 2))
    return int(round(float(ts[j]) * 30)), poses[j]


def test_sinus_texture_matches_a_held_out_frame_as_well_as_vertex_colours(sinus_run):
    """sinus-35 mono (20 frames), `endofuse texture` defaults, model.obj read by trimesh: at a
    tracked frame that is no keyframe, the textured model's MAE against the real frame (best
    gain) is at most 3 % above the vertex-coloured mesh's, with no black pinholes."""
    import cv2

    from frontends.sources.datasets_mono import SinusSource

    sinus = require_data("mono-endo", "sinus-35")
    _cli("texture", str(sinus_run))
    held, T = _held_out_pose(sinus_run)
    src = SinusSource(sinus)
    frame = next(fr for i, fr in enumerate(src) if i == held)
    cams = json.loads((sinus_run / "keyframes" / "cameras.json").read_text())
    K, w, h = np.asarray(cams["K"]), cams["width"], cams["height"]
    maps = cv2.initUndistortRectifyMap(src.calibration.K, src.calibration.D, None, K, (w, h),
                                       cv2.CV_32FC1)  # fmt: skip
    real = cv2.remap(frame.image, *maps, cv2.INTER_LINEAR)
    lit = cv2.remap(src.mask, *maps, cv2.INTER_NEAREST) > 0
    lit = cv2.erode(lit.astype(np.uint8), np.ones((9, 9), np.uint8)) > 0
    r = _held_out_maes(sinus_run, real, lit, T)
    assert r["pixels"] > 0.5 * lit.sum(), r
    assert r["textured"] <= 1.03 * r["vertex"], r
    assert r["pinholes"] <= 1e-4 * r["lit_textured_px"], r


@pytest.mark.slow
def test_7scenes_texture_matches_a_held_out_frame_as_well_as_vertex_colours(tmp_path):
    """7-Scenes redkitchen RGB-D (30 frames, room light), `endofuse texture --faces 100000`: at
    a tracked non-keyframe frame its own colour image is matched by the textured model at most
    3 % worse than by the vertex-coloured mesh (MAE after best gain), no black pinholes."""
    import cv2

    kitchen = require_data("rgbd", "7scenes-redkitchen-150")
    run = tmp_path / "run"
    _cli("run", str(kitchen), "--mode", "rgbd", "--max-frames", "30", "--out", str(run))
    _cli("texture", str(run), "--faces", "100000")
    held, T = _held_out_pose(run)
    real = cv2.imread(str(kitchen / f"frame-{held:06d}.color.jpg"))
    lit = np.ones(real.shape[:2], bool)
    r = _held_out_maes(run, real, lit, T)
    assert r["pixels"] > 0.3 * lit.sum(), r
    assert r["textured"] <= 1.03 * r["vertex"], r
    assert r["pinholes"] <= 1e-4 * r["lit_textured_px"], r
