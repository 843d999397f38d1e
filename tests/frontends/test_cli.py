"""End-to-end smoke test of `endofuse run` (and the other commands) as a user calls them."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
import rerun as rr

from engine.eval.trajectory import evaluate
from engine.io.trajectory import read_tum
from frontends.sources.sim.synthetic import render_recording
from tests.conftest import endofuse_cli

ROOT = Path(__file__).resolve().parents[2]
N = 40


def _cli(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return endofuse_cli(*args, check=check, timeout=600)


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    # A short cut of the default scene (other seed), rendered with its ground truth.
    return render_recording(
        tmp_path_factory.mktemp("rec") / "rec", seed=3, n_frames=N, depth_every=20
    )


@pytest.fixture(scope="module")
def run_dir(recording: Path, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("run") / "out"
    _cli("run", str(recording), "--out", str(out), "--rerun", str(out / "run.rrd"), "--no-progress")
    return out


def test_run_writes_every_output(run_dir: Path, recording: Path):
    for name in (
        "trajectory.tum",
        "keyframes.tum",
        "mesh.ply",
        "points.ply",
        "run.json",
        "config.toml",
        "calibration.yaml",
        "run.rrd",
        "keyframes/cameras.json",
    ):
        assert (run_dir / name).is_file(), name
    run = json.loads((run_dir / "run.json").read_text())
    assert run["status"] == "complete" and run["frames"] == N
    assert run["keyframes"] >= 2 and run["tracking_losses"] == 0
    for stage in ("prepare", "track", "pose_graph", "depth", "fusion"):
        assert run["stages"][stage]["mean_ms"] > 0
    assert run["units"]["length"] == "m" and run["peak_rss_mb"] > 0
    assert len(list((run_dir / "keyframes").glob("*.png"))) == run["keyframes"]
    cams = json.loads((run_dir / "keyframes" / "cameras.json").read_text())
    assert len(cams["keyframes"]) == run["keyframes"]
    assert all((run_dir / "keyframes" / k["file"]).is_file() for k in cams["keyframes"])


def test_run_cameras_state_the_rectifying_rotation(run_dir: Path, recording: Path):
    """Stereo keyframe images are rectified: cameras.json states T_image_cam, the rotation R1 of
    OpenCV's stereoRectify for the rig, and each keyframe's T_world_image @ T_image_cam is its
    pose in keyframes.tum (numpy and scipy read the files here)."""
    import cv2
    from scipy.spatial.transform import Rotation

    from frontends.calib_io import load_calibration

    rig = load_calibration(run_dir / "calibration.yaml")
    L, R = rig.left, rig.right
    R1 = cv2.stereoRectify(L.K, L.D, R.K, R.D, (L.width, L.height), rig.R, rig.T.reshape(3, 1))[0]
    cams = json.loads((run_dir / "keyframes" / "cameras.json").read_text())
    T_image_cam = np.asarray(cams["T_image_cam"])
    np.testing.assert_allclose(T_image_cam[:3, :3], R1, atol=1e-9)
    np.testing.assert_allclose(T_image_cam[:3, 3], 0.0, atol=0.0)
    assert Rotation.from_matrix(R1).magnitude() > np.radians(0.05)  # not the identity
    rows = np.loadtxt(run_dir / "keyframes.tum", ndmin=2)
    assert len(rows) == len(cams["keyframes"]) >= 2
    for e, row in zip(cams["keyframes"], rows, strict=True):
        T_cam = np.asarray(e["T_world_image"]) @ T_image_cam
        np.testing.assert_allclose(row[0], e["timestamp"], atol=1e-9)
        np.testing.assert_allclose(T_cam[:3, 3], row[1:4], atol=1e-12)
        np.testing.assert_allclose(Rotation.from_quat(row[4:]).as_matrix(), T_cam[:3, :3],
                                   atol=1e-12)  # fmt: skip


def test_run_trajectory_matches_ground_truth(run_dir: Path, recording: Path):
    t, P = read_tum(run_dir / "trajectory.tum")
    tg, Pg = read_tum(recording / "groundtruth.tum")
    assert len(t) == N
    ev = evaluate(t, P, tg, Pg, align="se3")
    assert ev["n_matched"] == N
    assert ev["ate"]["rmse"] < 0.005 * max(ev["path_length_ref_m"], 0.002)
    # World = the first camera: the first pose is the identity.
    np.testing.assert_allclose(P[0], np.eye(4), atol=1e-9)


def test_run_mesh_lies_on_the_true_surface(run_dir: Path, recording: Path):
    """Every vertex of mesh.ply (read by Open3D) against the rendered scene's own surface
    (render_recording seed 3): measured median 0.258 mm, 90th percentile 0.92 mm over 12367
    vertices; bounds with a 35-40 % margin."""
    mesh = o3d.io.read_triangle_mesh(str(run_dir / "mesh.ply"))
    V = np.asarray(mesh.vertices)
    assert len(V) > 1000 and len(mesh.triangles) > 1000
    assert b"unit metres" in (run_dir / "mesh.ply").read_bytes()[:300]
    # The run's world is camera 0; the scene's world is the ground truth's.
    from frontends.sources.sim.synthetic import SyntheticStereoSource

    T0 = read_tum(recording / "groundtruth.tum")[1][0]
    scene = SyntheticStereoSource(seed=3, n_frames=N, atlas_width=256)
    np.testing.assert_allclose(scene.ground_truth()[1][0], T0, atol=1e-6)  # the same scene
    d = scene.renderer.surface_distance(V @ T0[:3, :3].T + T0[:3, 3])
    assert np.median(d) < 0.00035 and np.percentile(d, 90) < 0.0013, np.percentile(d, [50, 90])


def test_rrd_loads_back_with_the_rerun_sdk(run_dir: Path):
    entities = set()
    frames = set()
    for chunk in rr.chunk.RrdReader(run_dir / "run.rrd").stream():
        entities.add(chunk.entity_path)
        table = chunk.to_record_batch().to_pydict()
        if chunk.entity_path == "/world/camera" and "frame" in table:
            frames.update(table["frame"])
    for e in (
        "/world/camera",
        "/world/camera/image",
        "/world/map",
        "/world/mesh",
        "/world/keyframes",
    ):
        assert e in entities, (e, sorted(entities))
    assert len(frames) == N


def test_run_bad_inputs_give_one_line_errors(tmp_path: Path, recording: Path):
    p = _cli("run", str(tmp_path / "missing"), "--out", str(tmp_path / "o"), check=False)
    assert p.returncode != 0 and "missing" in p.stderr and "Traceback" not in p.stderr
    empty = tmp_path / "empty"
    empty.mkdir()
    p = _cli("run", str(empty), "--out", str(tmp_path / "o2"), check=False)
    assert p.returncode != 0 and "empty" in p.stderr and "Traceback" not in p.stderr
    # A calibration of the wrong image size.
    bad = tmp_path / "bad_calib.yaml"
    text = (recording / "calib.yaml").read_text()
    bad.write_text(text.replace("image_width: 640", "image_width: 1280"))
    p = _cli("run", str(recording), "--calib", str(bad), "--out", str(tmp_path / "o3"), check=False)
    assert p.returncode != 0 and "1280" in p.stderr and "Traceback" not in p.stderr
    # A stereo recording asked for as RGB-D: the mode mismatch is named.
    p = _cli("run", str(recording), "--mode", "rgbd", "--out", str(tmp_path / "o4"), check=False)
    assert p.returncode != 0 and "rgbd" in p.stderr and "Traceback" not in p.stderr


def test_run_truncated_video_keeps_what_was_written(tmp_path: Path, recording: Path):
    rec = tmp_path / "trunc"
    shutil.copytree(recording, rec)
    for side in ("left.mp4", "right.mp4"):
        data = (rec / side).read_bytes()
        (rec / side).write_bytes(data[: len(data) // 2])
    out = tmp_path / "out"
    p = _cli("run", str(rec), "--out", str(out), "--no-progress", check=False)
    assert p.returncode != 0 and "Traceback" not in p.stderr
    run = json.loads((out / "run.json").read_text())
    assert run["status"] == "error" and 0 < run["frames"] < N
    t, _ = read_tum(out / "trajectory.tum")
    assert len(t) == run["frames"]


def test_stereo_command_and_disparity_eval(tmp_path: Path, recording: Path):
    import cv2

    cap_l = cv2.VideoCapture(str(recording / "left.mp4"))
    cap_r = cv2.VideoCapture(str(recording / "right.mp4"))
    ok_l, left = cap_l.read()
    ok_r, right = cap_r.read()
    assert ok_l and ok_r
    cv2.imwrite(str(tmp_path / "l.png"), left)
    cv2.imwrite(str(tmp_path / "r.png"), right)
    out = tmp_path / "st"
    _cli(
        "stereo",
        str(tmp_path / "l.png"),
        str(tmp_path / "r.png"),
        "--calib",
        str(recording / "calib.yaml"),
        "--out",
        str(out),
    )
    depth = np.load(out / "depth.npy")
    assert depth.shape == (480, 640) and np.isfinite(depth).mean() > 0.5
    pcd = o3d.io.read_point_cloud(str(out / "points.ply"))
    P = np.asarray(pcd.points)
    # Points are in the unrectified left camera frame: compare z with the GT depth of frame 0.
    from frontends.sources.recording import RecordingSource

    src = RecordingSource(recording)
    from engine.camera import project_distorted

    uv = np.round(project_distorted(src.calibration.left, P[::50])).astype(int)
    gt = src.gt_depth()[0]
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < 640) & (uv[:, 1] >= 0) & (uv[:, 1] < 480)
    g = gt[uv[inside, 1], uv[inside, 0]]
    rel = np.abs(P[::50][inside, 2] - g) / g
    assert np.nanmedian(rel) < 0.01
    p = _cli("eval", "disparity", str(out / "disparity.pfm"), str(out / "disparity.pfm"))
    assert "bad2.0 0.000" in p.stdout


def test_ctrl_c_keeps_the_outputs_so_far(tmp_path: Path):
    import signal
    import time

    out = tmp_path / "int"
    p = subprocess.Popen(
        [sys.executable, "-m", "frontends.cli", "run", "--out", str(out), "--no-progress"],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        # Ctrl-C's default disposition, as under a terminal (a background test run has it ignored)
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    # Wait until the run has made its second keyframe (frames were processed), then press Ctrl-C.
    deadline = time.monotonic() + 300
    while not (out / "keyframes" / "kf_000001.png").exists() and time.monotonic() < deadline:
        time.sleep(0.05)
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=120)
    assert p.returncode == 130, err
    run = json.loads((out / "run.json").read_text())
    assert run["status"] == "interrupted" and 0 < run["frames"] < 250
    t, _ = read_tum(out / "trajectory.tum")
    assert len(t) == run["frames"]
    assert (out / "mesh.ply").is_file()


def test_reused_out_is_refused_and_overwrite_clears_it(tmp_path: Path, run_dir: Path, recording):
    # The folder of an earlier, longer run: its keyframes, run.rrd and a textured/ of it.
    out = tmp_path / "reused"
    shutil.copytree(run_dir, out)
    (out / "textured").mkdir()
    (out / "textured" / "model.obj").write_text("stale")
    before = (out / "run.json").read_bytes()
    args = ("run", str(recording), "--max-frames", "1", "--out", str(out), "--no-progress")
    p = _cli(*args, check=False)
    lines = p.stderr.strip().splitlines()
    assert p.returncode == 2 and len(lines) == 1 and "Traceback" not in p.stderr, p.stderr
    assert lines[0].startswith(f"endofuse: error: {out}: ") and "--overwrite" in lines[0]
    assert (out / "run.json").read_bytes() == before
    p = _cli(*args, "--overwrite")
    run = json.loads((out / "run.json").read_text())
    assert run["status"] == "complete" and run["frames"] == 1 and run["keyframes"] == 1
    assert [f.name for f in (out / "keyframes").glob("*.png")] == ["kf_000000.png"]
    cams = json.loads((out / "keyframes" / "cameras.json").read_text())
    assert [k["file"] for k in cams["keyframes"]] == ["kf_000000.png"]
    assert not (out / "textured").exists() and not (out / "run.rrd").exists()
    t, _ = read_tum(out / "trajectory.tum")
    assert len(t) == 1
    # fps is over the whole run: the one keyframe's depth and fusion (on the one back-end worker)
    # are inside wall_s; the frame loop (stream_s) holds the engine's step; each stage's fps is
    # frames over its own total time.
    st = run["stages"]
    assert run["wall_s"] * 1e3 >= st["depth"]["total_ms"] + st["fusion"]["total_ms"]
    assert st["total"]["total_ms"] <= run["stream_s"] * 1e3 + 1 and run["stream_s"] <= run["wall_s"]

    # Within the roundings: fps to 0.01, wall_s to 1 ms, total_ms to 1 us.
    def within(fps: float, seconds: float, step: float) -> bool:
        return 1 / (seconds + step) - 0.0051 <= fps <= 1 / max(seconds - step, 1e-9) + 0.0051

    assert within(run["fps"], run["wall_s"], 5e-4), run
    for name, v in st.items():
        assert within(v["fps"], v["total_ms"] / 1e3, 5e-7), (name, v)
    printed = float(p.stdout.split(" fps over the whole run")[0].rsplit(" ", 1)[1])
    assert abs(printed - run["fps"]) <= 0.051, p.stdout


def test_mono_on_one_image_is_a_one_line_error(tmp_path: Path, recording: Path):
    import cv2

    from frontends.calib_io import save_calibration
    from frontends.sources.recording import RecordingSource

    src = RecordingSource(recording)
    image = tmp_path / "frame.png"
    cv2.imwrite(str(image), next(iter(src)).image)
    save_calibration(src.calibration.left, tmp_path / "cam.yaml")
    out = tmp_path / "one"
    p = _cli("run", str(image), "--mode", "mono", "--calib", str(tmp_path / "cam.yaml"),
             "--out", str(out), "--no-progress", check=False)  # fmt: skip
    lines = p.stderr.strip().splitlines()
    assert p.returncode == 2 and len(lines) == 1 and "Traceback" not in p.stderr, p.stderr
    assert lines[0].startswith(f"endofuse: error: {image}: ") and "no pose" in lines[0]
    run = json.loads((out / "run.json").read_text())
    assert run["status"] == "error" and run["frames"] == 1 and "never initialised" in run["error"]
    assert not (out / "trajectory.tum").exists()
