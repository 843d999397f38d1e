"""Real data: texture coverage of the view and photometric error against a held-out real image."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from tests.conftest import require_data

ROOT = Path(__file__).resolve().parents[2]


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


def test_sinus_mono_surface_covers_keyframe_views(tmp_path):
    """sinus-35 in mono mode (first 20 frames): the fused TSDF mesh, ray cast into each keyframe,
    covers at least 60 % of the scope's lit region (the textureless walls included)."""
    import cv2

    from engine.types import CameraModel
    from texture import run as trun
    from texture.render import MeshRaycaster
    from texture.run import load_surface

    sinus = require_data("mono-endo", "sinus-35")
    run = tmp_path / "run"
    cmd = [sys.executable, "-m", "frontends.cli", "run", str(sinus), "--mode", "mono",
           "--max-frames", "20", "--out", str(run)]  # fmt: skip
    subprocess.run(cmd, cwd=ROOT, check=True, capture_output=True)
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
