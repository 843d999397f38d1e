"""One real stereo pair through `endofuse run`: its fused mesh covers `endofuse stereo`'s depth.

A single keyframe is the one view its voxels get, so its confident depth alone must give the
surface. Both commands run as a user calls them; the mesh is read back by trimesh and ray cast
by Open3D from the keyframe's camera (the rectified left one, as `endofuse stereo`'s depth.npy).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import open3d as o3d
import open3d.core as o3c
import pytest
import trimesh

from engine.types import CameraModel, StereoRig
from frontends.calib_io import save_calibration
from tests.conftest import endofuse_cli, require_data

ROOT = Path(__file__).resolve().parents[2]

pytestmark = [pytest.mark.realdata, pytest.mark.slow]


def _cli(*args: object) -> None:
    endofuse_cli(*args, timeout=600)


def _mesh_over_stereo(run: Path, pair: Path) -> tuple[float, float, float]:
    """Share of the stereo depth's valid pixels the mesh covers, the median |mesh z - stereo z|
    there (m) and the median stereo depth (m)."""
    cams = json.loads((run / "keyframes" / "cameras.json").read_text())
    K = np.array(cams["K"])
    T_world_image = np.array(cams["keyframes"][0]["T_world_image"])
    depth = np.load(pair / "depth.npy")
    h, w = depth.shape
    assert (cams["width"], cams["height"]) == (w, h)
    mesh = trimesh.load(run / "mesh.ply", process=False)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3c.Tensor(np.asarray(mesh.vertices, np.float32)),
        o3c.Tensor(np.asarray(mesh.faces, np.uint32)),
    )
    # a ray per pixel, its camera-frame z 1, so the hit distance is the mesh's z-depth
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    r = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones((h, w))], -1)
    dirs = r @ T_world_image[:3, :3].T
    rays = np.concatenate([np.broadcast_to(T_world_image[:3, 3], dirs.shape), dirs], -1)
    z = scene.cast_rays(o3c.Tensor(rays.reshape(-1, 6).astype(np.float32)))["t_hit"].numpy()
    z = z.reshape(h, w)
    valid = np.isfinite(depth)
    hit = valid & np.isfinite(z)
    return (
        hit.sum() / valid.sum(),
        float(np.median(np.abs(z - depth)[hit])),
        float(np.median(depth[valid])),
    )


def _check(run: Path, pair: Path) -> None:
    covered, diff, med = _mesh_over_stereo(run, pair)
    # the target: the mesh covers >= 90 % of the stereo depth (before: 0.7 % Hamlyn,
    # 18 % SCARED; measured 90.4 % and 92.3 %), and lies on it: median within 0.5 % of depth
    # (measured 0.28 % on both)
    assert covered >= 0.9, covered
    assert diff < 0.005 * med, (diff, med)


def test_hamlyn_pair_fuses_its_whole_depth(tmp_path: Path) -> None:
    folder = require_data("stereo-endo", "hamlyn-f7-heart")
    run, pair = tmp_path / "run", tmp_path / "pair"
    _cli("run", folder, "--out", run, "--no-progress")
    left, right = (folder / f"f7_dynamic_deint_{s}_0100.png" for s in "LR")
    _cli("stereo", left, right, "--calib", run / "calibration.yaml", "--out", pair)
    _check(run, pair)


def test_scared_pair_fuses_its_whole_depth(tmp_path: Path) -> None:
    train = require_data("stereo-endo", "scared-sample", "SCARED", "train")
    # the sample ships no calibration: a nominal rectified rig (f 520 px, 4.2 mm baseline)
    cam = CameraModel(
        K=np.array([[520.0, 0, 295], [0, 520, 256], [0, 0, 1]]),
        D=np.zeros(5),
        width=590,
        height=512,
    )
    rig = save_calibration(
        StereoRig(left=cam, right=cam, R=np.eye(3), T=np.array([-0.0042, 0, 0])),
        tmp_path / "rig.yaml",
    )
    run, pair = tmp_path / "run", tmp_path / "pair"
    _cli("run", train, "--calib", rig, "--out", run, "--no-progress")
    (left,) = sorted((train / "left").glob("*.png"))
    _cli("stereo", left, train / "right" / left.name, "--calib", rig, "--out", pair)
    _check(run, pair)
