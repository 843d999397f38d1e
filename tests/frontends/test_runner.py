"""The run directory contract of frontends/runner.py: a mono run without a known scale says so in
every output, its cameras, keyframe trajectory and mesh agree on the final poses, and a reused run
folder is refused (or cleared, safely, when asked)."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
from scipy.spatial import cKDTree

from engine import units
from engine.camera import project_distorted
from engine.config import Config
from engine.errors import InputError
from engine.eval.trajectory import align_trajectory
from engine.fusion.tsdf import TsdfVolume
from engine.slam.mapper import resolve_fusion_scale
from engine.slam.mono.engine import MonoEngine
from engine.types import CameraModel
from frontends.runner import PROJECT_ROOT, Runner, check_run_dir, clear_run_dir
from frontends.sources.sim.synthetic import SyntheticStereoSource


def _ply_header(path: Path) -> list[str]:
    data = path.read_bytes()
    return data[: data.index(b"end_header")].decode("ascii").splitlines()


@pytest.fixture(scope="module")
def mono_run(tmp_path_factory):
    """A mono run (no known_scale_m) of a rendered scene with ground truth, through the Runner:
    (source, run folder, engine). 80 frames: 5 keyframes, the last BA still pending at the end."""
    src = SyntheticStereoSource(
        seed=1, n_frames=80, mono=True, width=320, height=240, atlas_width=1024
    )
    cfg = Config.load(None, "mono")
    out = tmp_path_factory.mktemp("mono") / "run"
    engine = MonoEngine(cfg, src.calibration)
    s = Runner(engine, src, out, cfg, progress=False).run()
    assert s.status == "complete" and s.keyframes >= 4 and s.mesh_vertices > 500
    return src, out, engine


def test_mono_run_states_an_arbitrary_scale_everywhere(mono_run):
    from evo.tools import file_interface

    src, out, _ = mono_run
    run = json.loads((out / "run.json").read_text())
    assert run["units"]["length"] == units.ARBITRARY
    assert "known_scale_m" in run["units"]["scale"] and "not metres" in run["units"]["scale"]
    cams = json.loads((out / "keyframes" / "cameras.json").read_text())
    assert cams["unit"] == units.ARBITRARY
    for name in ("trajectory.tum", "keyframes.tum"):
        head = (out / name).read_text().splitlines()[:2]
        assert "translation in arbitrary units (not metres)" in head[0], head
        assert "metres" not in head[0].replace("not metres", ""), head
        assert "known_scale_m" in head[1], head
    for name in ("mesh.ply", "points.ply"):
        comments = [h for h in _ply_header(out / name) if h.startswith("comment unit")]
        assert comments == [f"comment {units.unit_comment(units.ARBITRARY)}"], comments
    # The values are what the labels say: the unit is the first keyframe baseline (evo reads it)...
    kf = file_interface.read_tum_trajectory_file(str(out / "keyframes.tum"))
    np.testing.assert_allclose(np.linalg.norm(kf.positions_xyz[1]), 1.0, atol=1e-6)
    np.testing.assert_allclose(np.array(kf.poses_se3[0]), np.eye(4), atol=1e-6)
    # ... far from a metre: the Sim(3) that fits the trajectory to the truth scales it by ~2 mm.
    traj = file_interface.read_tum_trajectory_file(str(out / "trajectory.tum"))
    tg, G = src.ground_truth()
    idx = np.round(traj.timestamps * src.fps).astype(int)
    G_rel = np.linalg.inv(G[idx[0]]) @ G[idx]  # world = the first frame's camera, as the run's
    _, _, _, s = align_trajectory(np.array(traj.poses_se3), G_rel, "sim3")
    assert 1e-4 < s < 1e-2, s
    # The mesh and points are in the trajectory's unit: scaled by the same s they lie at the
    # true depth of the first frame (within a factor 1.5: a 40-frame mono map, not a metric one).
    assert idx[0] == 0 and round(cams["keyframes"][0]["timestamp"] * src.fps) == 0
    gt = src.depth(0)
    for geo in (
        np.asarray(o3d.io.read_triangle_mesh(str(out / "mesh.ply")).vertices),
        np.asarray(o3d.io.read_point_cloud(str(out / "points.ply")).points),
    ):
        uv = np.round(project_distorted(src.calibration, geo)).astype(int)
        size = (src.calibration.width, src.calibration.height)
        ok = (geo[:, 2] > 0) & np.all((uv >= 0) & (uv < size), axis=1)
        ratio = np.nanmedian(geo[ok, 2] * s / gt[uv[ok, 1], uv[ok, 0]])
        assert ok.sum() > 300 and 1 / 1.5 < ratio < 1.5, (ok.sum(), ratio)


def test_mono_cameras_keyframes_and_mesh_agree_on_the_final_poses(mono_run):
    """MonoEngine.finish applies the last bundle adjustment: cameras.json, keyframes.tum and the
    mesh are all written after it, with the same poses. Measured on this run with the old order
    (files written before finish): keyframes 2-4 of cameras.json were off the final poses by
    0.06-0.26 units and the re-fused mesh below off the run's by 0.073 units mean, 0.45 p99."""
    from evo.tools import file_interface

    _, out, engine = mono_run
    cams = json.loads((out / "keyframes" / "cameras.json").read_text())
    T_image_cam = np.asarray(cams.get("T_image_cam", np.eye(4)))  # identity when not stated
    np.testing.assert_allclose(T_image_cam, np.eye(4))  # mono: the camera itself, no rectifying
    kf = file_interface.read_tum_trajectory_file(str(out / "keyframes.tum"))
    assert len(kf.timestamps) == len(cams["keyframes"]) >= 4
    poses = {}
    for e, t, T_tum in zip(cams["keyframes"], kf.timestamps, kf.poses_se3, strict=True):
        T_image = np.asarray(e["T_world_image"])
        np.testing.assert_allclose(t, e["timestamp"], atol=1e-9)
        np.testing.assert_allclose(T_image @ T_image_cam, T_tum, atol=1e-9)
        poses[e["id"]] = T_image
    # The mesh was fused with those poses: fusing the keyframes' depth again with the poses of
    # cameras.json gives the run's mesh (float16 kept depth: a few hundredths of a voxel).
    vol, n_fused = None, 0
    for k in sorted(poses):
        try:
            d = engine.mapper.kept_depth(k)
        except KeyError:  # no dense depth (the first keyframe: no earlier view)
            continue
        if vol is None:  # the voxel size from the first fused keyframe, as the run's
            vol = TsdfVolume(resolve_fusion_scale(Config.load(None, "mono").fusion, d))
        vol.integrate(d, poses[k] @ T_image_cam)
        n_fused += 1
    assert n_fused >= 3, n_fused
    V = vol.extract_mesh()[0]
    M = np.asarray(o3d.io.read_triangle_mesh(str(out / "mesh.ply")).vertices)
    near = np.concatenate([cKDTree(M).query(V)[0], cKDTree(V).query(M)[0]])
    voxel = vol.cfg.voxel_size_m
    assert near.mean() < 0.08 * voxel and np.percentile(near, 99) < 0.6 * voxel, (
        near.mean() / voxel,
        np.percentile(near, 99) / voxel,
    )


def test_a_known_scale_makes_a_mono_run_metric():
    K = np.array([[300.0, 0.0, 160.0], [0.0, 300.0, 120.0], [0.0, 0.0, 1.0]])
    cam = CameraModel(K=K, D=np.zeros(5), width=320, height=240)
    cfg = Config.load(None, "mono")
    assert MonoEngine(cfg, cam).length_unit == units.ARBITRARY
    cfg.mono.known_scale_m = 0.002
    eng = MonoEngine(cfg, cam)
    assert eng.length_unit == units.METRES and eng.keyframe_cameras().unit == "m"


def _run_folder(path: Path, *names: str) -> Path:
    path.mkdir(parents=True)
    (path / "keyframes").mkdir()
    (path / "keyframes" / "kf_000000.png").write_bytes(b"old")
    for n in names:
        (path / n).write_text("old")
    return path


def test_check_run_dir_refuses_a_reused_folder(tmp_path):
    assert check_run_dir(tmp_path / "new") is False
    (tmp_path / "empty").mkdir()
    assert check_run_dir(tmp_path / "empty") is False
    old = _run_folder(tmp_path / "old", "run.json")
    with pytest.raises(InputError, match="not empty.*--overwrite"):
        check_run_dir(old)
    assert check_run_dir(old, overwrite=True) is True
    (tmp_path / "file").write_text("x")
    with pytest.raises(InputError, match="is a file"):
        check_run_dir(tmp_path / "file", overwrite=True)


def test_overwrite_clears_only_an_earlier_run(tmp_path, monkeypatch):
    # Not a run folder (no run.json / config.toml): never cleared.
    mine = _run_folder(tmp_path / "thesis", "chapter1.tex")
    with pytest.raises(InputError, match="not a run folder"):
        check_run_dir(mine, overwrite=True)
    # The project itself, the working folder and their parents, even holding a run's files.
    monkeypatch.chdir(tmp_path)
    with pytest.raises(InputError, match="the project"):
        check_run_dir(PROJECT_ROOT, overwrite=True)
    run = _run_folder(tmp_path / "work" / "run", "config.toml")
    monkeypatch.chdir(run)
    for d in (run, run.parent):
        (d / "config.toml").write_text("old")
        with pytest.raises(InputError, match="the working folder"):
            check_run_dir(d, overwrite=True)
    monkeypatch.chdir(tmp_path)
    # A folder holding an input of the run (here the source images).
    (run / "frames").mkdir()
    with pytest.raises(InputError, match="an input of this run"):
        check_run_dir(run, overwrite=True, inputs=(str(run / "frames"), None, "0"))
    # A symbolic link to a run folder is not followed.
    os.symlink(run, tmp_path / "link")
    with pytest.raises(InputError, match="symbolic link"):
        check_run_dir(tmp_path / "link", overwrite=True)


def test_clear_run_dir_removes_links_not_their_targets(tmp_path):
    keep = tmp_path / "keep"
    keep.mkdir()
    (keep / "data.txt").write_text("precious")
    run = _run_folder(tmp_path / "run", "run.json", "run.rrd")
    os.symlink(keep, run / "linked_dir")
    os.symlink(keep / "data.txt", run / "linked_file")
    assert check_run_dir(run, overwrite=True)
    clear_run_dir(run)
    assert run.is_dir() and list(run.iterdir()) == []
    assert (keep / "data.txt").read_text() == "precious"


class _ProtocolOnlyEngine:
    """A SLAM engine with nothing but the engine interface (engine/slam/api.py): the Runner must
    drive it and write the run from its StepResults and Reconstruction alone."""

    mode = "rgbd"
    length_unit = units.METRES
    deterministic = True

    def __init__(self, n: int) -> None:
        self.poses = [np.eye(4) for _ in range(n)]
        for i, T in enumerate(self.poses):
            T[:3, 3] = [0.01 * i, -0.002 * i, 0.001 * i * i]
        self.stepped: list[int] = []
        self.finished = False

    def step(self, frame):
        from engine.types import Keyframe, StepResult

        self.stepped.append(frame.index)
        T = self.poses[frame.index]
        kf = None
        if frame.index % 2 == 0:
            kf = Keyframe(frame.index // 2, frame.index, frame.timestamp, T, frame.image, T)
        return StepResult(frame.index, frame.timestamp, T, True, keyframe=kf,
                          map_points=np.zeros((3, 3)) if kf else None)  # fmt: skip

    def _rec(self, final: bool):
        from engine.slam.api import keyframe_cameras
        from engine.types import Reconstruction, Trajectory

        n = len(self.stepped)
        t = np.array([0.1 * i for i in range(n)])
        P = np.stack(self.poses[:n])
        kf = {i // 2: 0.1 * i for i in range(0, n, 2)}
        K = np.array([[50.0, 0, 16], [0, 50, 12], [0, 0, 1]])
        V = np.array([[0, 0, 1.0], [0.1, 0, 1], [0, 0.1, 1]])
        return Reconstruction(
            trajectory=Trajectory(t, P),
            keyframes=Trajectory(t[::2], P[::2]),
            cameras=keyframe_cameras(K, (32, 24), units.METRES, kf, {k: P[2 * k] for k in kf}),
            length_unit=units.METRES,
            mesh=(V, np.array([[0, 1, 2]]), None) if final else None,
            points=(V, None) if final else None,
            stage_ms={"fusion": [1.0, 2.0]},
            final=final,
        )

    def snapshot(self):
        return self._rec(final=False)

    def finish(self):
        self.finished = True
        return self._rec(final=True)


def test_the_runner_uses_only_the_engine_interface(tmp_path):
    """The Runner drives an engine that has only step / snapshot / finish and writes the run
    from what they return: trajectories (read back by evo), cameras.json, the mesh (trimesh)."""
    import trimesh
    from evo.tools import file_interface

    from engine.types import Frame

    n = 7
    img = np.zeros((24, 32, 3), np.uint8)
    frames = [Frame(i, 0.1 * i, img, depth=np.ones((24, 32), np.float32)) for i in range(n)]

    class _Source(list):
        calibration = None

    cfg = Config.load(None, "rgbd")
    eng = _ProtocolOnlyEngine(n)
    s = Runner(eng, _Source(frames), tmp_path, cfg, progress=False).run()
    assert eng.finished and eng.stepped == list(range(n))
    assert s.status == "complete" and s.keyframes == 4 and s.frames == n
    traj = file_interface.read_tum_trajectory_file(str(tmp_path / "trajectory.tum"))
    np.testing.assert_allclose(traj.timestamps, [0.1 * i for i in range(n)])
    np.testing.assert_allclose(traj.positions_xyz, np.stack(eng.poses)[:, :3, 3], atol=1e-9)
    kft = file_interface.read_tum_trajectory_file(str(tmp_path / "keyframes.tum"))
    np.testing.assert_allclose(kft.positions_xyz, np.stack(eng.poses)[::2, :3, 3], atol=1e-9)
    cams = json.loads((tmp_path / "keyframes" / "cameras.json").read_text())
    assert [c["id"] for c in cams["keyframes"]] == [0, 1, 2, 3]
    np.testing.assert_allclose(cams["keyframes"][3]["T_world_image"], eng.poses[6])
    mesh = trimesh.load(tmp_path / "mesh.ply", process=False)
    np.testing.assert_allclose(mesh.vertices, [[0, 0, 1], [0.1, 0, 1], [0, 0.1, 1]], atol=1e-6)
    run = json.loads((tmp_path / "run.json").read_text())
    assert run["stages"]["fusion"]["count"] == 2 and run["mesh"]["triangles"] == 1


def test_ctrl_c_in_a_finaliser_still_stops_the_run(tmp_path):
    """Ctrl-C lands while Python runs a finaliser (where a KeyboardInterrupt would be swallowed
    as "Exception ignored"): the run still stops after that frame, as interrupted, with the
    outputs of the frames done."""
    import os
    import signal

    from engine.types import Frame

    n = 9
    img = np.zeros((24, 32, 3), np.uint8)

    class _Finaliser:
        def __del__(self):
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.05)  # the handler runs here, inside __del__

    class _Source(list):
        calibration = None

        def __iter__(self):
            for i in range(n):
                if i == 3:
                    _Finaliser()  # dropped at once: __del__ runs now
                yield Frame(i, 0.1 * i, img, depth=np.ones((24, 32), np.float32))

    cfg = Config.load(None, "rgbd")
    eng = _ProtocolOnlyEngine(n)
    # Ctrl-C as in a terminal (a test run in the background inherits SIGINT ignored)
    before = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        s = Runner(eng, _Source(), tmp_path, cfg, progress=False).run()
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # put back
    finally:
        signal.signal(signal.SIGINT, before)
    assert s.status == "interrupted" and s.frames == 4 and eng.finished
    run = json.loads((tmp_path / "run.json").read_text())
    assert run["status"] == "interrupted" and run["frames"] == 4
