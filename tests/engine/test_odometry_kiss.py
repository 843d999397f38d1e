"""RGB-D odometry by kiss-icp (engine/slam/odometry_kiss.py) through the engine: a rendered
cavity with known poses, the 7-Scenes recording against its poses, and depth that is not there."""

from __future__ import annotations

import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from engine.config import Config
from engine.eval.trajectory import evaluate
from engine.slam.pipeline import Engine
from engine.types import Frame
from frontends.sources.sim.synthetic import StereoRenderer, make_rig, make_scene
from tests.conftest import require_data

ROOT = Path(__file__).resolve().parents[2]


def _quad(c: np.ndarray, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A rectangle from corner c spanned by edges a and b: 4 vertices and (row, col) texture
    coordinates in metres (its own plane's coordinates, inside the atlas)."""
    V = np.array([c, c + a, c + a + b, c + b])
    la, lb = np.linalg.norm(a), np.linalg.norm(b)
    tex = 0.06 + np.array([[0, 0], [0, la], [lb, la], [lb, 0]])
    return V, tex


def _box(lo: tuple, hi: tuple) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    d = hi - lo
    ex, ey, ez = np.diag(d)
    return [
        (lo, ex, ey), (lo + ez, ex, ey), (lo, ey, ez), (lo + ex, ey, ez), (lo, ex, ez),
        (lo + ey, ex, ez),
    ]  # fmt: skip


def cavity_scene(seed: int = 0):
    """A box-shaped cavity 60 mm deep (back wall, floor, side wall) with three blocks in it, the
    synthetic tissue texture on every face: geometry that pins all six degrees of freedom of an
    ICP (a smooth lumen leaves it free to slide and roll). Camera axes: y down, looking along +z."""
    faces = [
        (np.array([-0.05, -0.05, 0.06]), np.array([0.1, 0, 0]), np.array([0, 0.08, 0])),
        (np.array([-0.05, 0.022, -0.03]), np.array([0.1, 0, 0]), np.array([0, 0, 0.09])),
        (np.array([-0.03, -0.05, -0.03]), np.array([0, 0.08, 0]), np.array([0, 0, 0.09])),
        (np.array([0.035, -0.05, -0.03]), np.array([0, 0.08, 0]), np.array([0, 0, 0.09])),
    ]
    faces += _box((-0.012, 0.008, 0.032), (0.008, 0.022, 0.048))
    faces += _box((0.012, -0.025, 0.048), (0.03, -0.004, 0.06))
    faces += _box((-0.03, -0.03, 0.02), (-0.018, -0.012, 0.04))
    V, T, N, tris = [], [], [], []
    for c, a, b in faces:
        v, t = _quad(c, a, b)
        n = np.cross(a, b)
        tris += [[len(V) * 4 + i for i in (0, 1, 2)], [len(V) * 4 + i for i in (0, 2, 3)]]
        V.append(v)
        T.append(t)
        N.append(np.tile(n / np.linalg.norm(n), (4, 1)))
    base = make_scene("plane", seed)
    tex = np.concatenate(T).astype(np.float32)
    return replace(
        base,
        kind="cavity",
        vertices=np.concatenate(V).astype(np.float32),
        triangles=np.asarray(tris, np.uint32),
        normals=np.concatenate(N).astype(np.float32),
        tex_a=tex,
        tex_b=tex,
        tex_w=np.zeros(len(tex), np.float32),
    )


def cavity_poses(n: int) -> np.ndarray:
    """A scope moving 12 mm in and across the cavity while it turns by a few degrees."""
    s = np.linspace(0.0, 1.0, n)
    poses = np.tile(np.eye(4), (n, 1, 1))
    rv = np.stack([0.06 * np.sin(np.pi * s), 0.08 * s, 0.04 * np.sin(2 * np.pi * s)], 1)
    poses[:, :3, :3] = Rotation.from_rotvec(rv).as_matrix()
    poses[:, :3, 3] = np.stack([0.006 * s - 0.002, -0.003 * np.sin(np.pi * s), 0.008 * s - 0.02], 1)
    return poses


def rgbd_frames(n: int, blank: tuple[int, ...] = (), width: int = 320):
    """The cavity as RGB-D frames (the left camera's image and true z-depth, NaN where no
    surface); the frames in blank come with an empty (all-zero) depth image. Returns (frames,
    camera, true poses T_world_cam, timestamps)."""
    rig = make_rig(width, width * 3 // 4)
    poses = cavity_poses(n)
    renderer = StereoRenderer(cavity_scene(), rig, seed=1)
    frames = []
    for i, T in enumerate(poses):
        image, _, depth = renderer.render(T, i, right=False)
        if i in blank:
            depth = np.zeros_like(depth)
        frames.append(Frame(i, i / 25.0, image, depth=depth))
    return frames, rig.left, poses, np.arange(n) / 25.0


def run_kiss(frames, cam, **overrides) -> tuple[Engine, object]:
    """Step frames through an RGB-D engine with kiss-icp odometry (worker jobs in line);
    returns (engine, its final Reconstruction)."""
    cfg = Config.load(
        None,
        "stereo",  # endoscope-scale defaults (the fusion voxel from the depth) ...
        overrides={"tracking": {"odometry": "kiss-icp"}, "run": {"async_backend": False}},
    )
    cfg.run.mode = "rgbd"  # ... for RGB-D frames
    engine = Engine(cfg, cam)
    for f in frames:
        engine.step(f)
    return engine, engine.finish()


def test_kiss_icp_follows_the_true_poses_of_a_rendered_cavity():
    """60 frames, 12 mm of motion, two frames without depth on the way: every frame posed, the
    two counted as lost, ATE (SE(3)-aligned) under 1 mm (measured 0.66 mm; the feature path
    on the same frames: see docs/method.md)."""
    frames, cam, poses, t = rgbd_frames(60, blank=(30, 31))
    engine, rec = run_kiss(frames, cam)
    ev = evaluate(rec.trajectory.timestamps, rec.trajectory.poses, t, poses, align="se3")
    assert len(rec.trajectory) == 60 and engine.tracking_losses == 2
    assert len(rec.keyframes) >= 3
    assert ev["ate"]["rmse"] < 1.0e-3, ev["ate"]
    # Far from standing still, which is off by the spread of the true positions (3.9 mm).
    p = poses[:, :3, 3]
    assert ev["ate"]["rmse"] < 0.3 * np.sqrt(np.mean(np.sum((p - p.mean(0)) ** 2, 1)))


@pytest.mark.realdata
@pytest.mark.slow
def test_kiss_icp_on_7scenes_against_its_poses():
    """7-Scenes redkitchen, 150 Kinect frames, the whole engine with kiss-icp odometry: ATE
    (SE(3)-aligned) against the dataset's KinectFusion poses under 25 mm (measured 17.4 mm over
    1.07 m; the feature path 17.9 mm in the same bench run, bench/bench_kiss.py)."""
    from frontends.sources.registry import open_source

    src = open_source(require_data("rgbd", "7scenes-redkitchen-150"), mode="rgbd")
    cfg = Config.load(None, "rgbd", overrides={"tracking": {"odometry": "kiss-icp"}})
    cfg.run.async_backend = False
    engine = Engine(cfg, src.calibration)
    for f in src:
        engine.step(f)
    rec = engine.finish()
    tg, Pg = src.ground_truth()
    ev = evaluate(rec.trajectory.timestamps, rec.trajectory.poses, tg, Pg, max_diff=0.005)
    assert ev["n_matched"] == 150 and engine.tracking_losses == 0
    assert ev["ate"]["rmse"] < 0.025, ev["ate"]
    assert rec.mesh is not None and len(rec.mesh[0]) > 10000  # the kitchen was fused


def test_depth_of_another_size_is_named():
    """A depth image of another size than the camera: a FrameError naming frame and sizes."""
    from engine.errors import FrameError

    frames, cam, _, _ = rgbd_frames(1, width=160)
    f = frames[0]
    bad = Frame(0, 0.0, f.image, depth=cv2.resize(f.depth, (80, 60)))
    with pytest.raises(FrameError, match=r"frame 0: depth image is 80x60; .* expects 160x120"):
        run_kiss([bad], cam)


def test_kiss_icp_needs_depth():
    """kiss-icp on a stereo run: refused with the fix."""
    from engine.errors import InputError
    from frontends.sources.sim.synthetic import make_rig

    cfg = Config.load(None, "stereo", overrides={"tracking": {"odometry": "kiss-icp"}})
    with pytest.raises(InputError, match="--mode rgbd"):
        Engine(cfg, make_rig(160, 120))


def test_empty_depth_is_one_line_error(tmp_path):
    """A 7-Scenes folder whose depth images are all zero, run with --odometry kiss-icp: one line
    naming the frame and what is missing, exit 2, no traceback, nothing half-written."""
    frames, cam, _, _ = rgbd_frames(30, width=160)
    seq = tmp_path / "seq"
    seq.mkdir()
    np.savetxt(seq / "camera-intrinsics.txt", cam.K)
    for f in frames:
        cv2.imwrite(str(seq / f"frame-{f.index:06d}.color.png"), f.image)
        cv2.imwrite(str(seq / f"frame-{f.index:06d}.depth.png"), np.zeros((120, 160), np.uint16))
    out = tmp_path / "run"
    args = ["run", str(seq), "--odometry", "kiss-icp", "--out", str(out), "--no-progress"]
    p = subprocess.run(
        [sys.executable, "-m", "frontends.cli", *args], cwd=ROOT, capture_output=True, text=True
    )
    assert p.returncode == 2, p.stderr
    assert "Traceback" not in p.stderr
    last = p.stderr.strip().splitlines()[-1]
    assert last.startswith(f"endofuse: error: {seq}: frame 24: no usable depth in the first 25")
    assert not (out / "trajectory.tum").exists()
