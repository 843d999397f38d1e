"""Real data: texture coverage of the view and photometric error against a held-out real image;
the share of a fused surface's faces the texture covers (sinus-35, 7-Scenes, the default
recording)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
import trimesh

from tests.conftest import require_data

ROOT = Path(__file__).resolve().parents[2]


def _cli(*args: str) -> None:
    quiet = ["--no-progress"] if args[0] == "run" else []
    cmd = [sys.executable, "-m", "frontends.cli", *args, *quiet]
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert p.returncode == 0, f"endofuse {' '.join(args)} failed:\n{p.stdout}\n{p.stderr}"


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
    from bench import bench_texture_real as btr

    folder = require_data("stereo-endo", "hamlyn-f7-heart")
    right = sorted(folder.glob("*_R_*.png"))[0]
    res = btr._set_stereo(tmp_path, tmp_path, "hamlyn", folder, right, None)
    kf = next(v for k, v in res["views"].items() if "_kf" in k)
    held = res["views"]["hamlyn_heldout_right"]
    assert kf["coverage"]["c_full"] >= 0.6, kf["coverage"]
    assert held["coverage"]["c_full"] >= 0.6, held["coverage"]
    assert held["pixels_compared"] > 10000
    mae = held["photometric_mae_gain"]
    assert mae["c_full"] <= mae["a_vertex_colours"], mae
    assert (tmp_path / "texture_hamlyn_heldout_right.png").is_file()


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
