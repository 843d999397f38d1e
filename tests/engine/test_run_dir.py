"""The run directory contract of engine/run_dir.py: what RunDir writes, other readers (json,
evo, open3d, OpenCV) read back with the same values; bad files are refused naming file and frame."""

from __future__ import annotations

import json

import cv2
import numpy as np
import open3d as o3d
import pytest
from scipy.spatial.transform import Rotation

from engine import units
from engine.errors import InputError
from engine.io.ply import ply_comments
from engine.run_dir import Cameras, KeyframeCamera, RunDir, keyframe_file


def _pose(rotvec, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = t
    return T


def _cameras(unit: str = units.METRES) -> Cameras:
    K = np.array([[300.0, 0.0, 160.0], [0.0, 300.0, 120.0], [0.0, 0.0, 1.0]])
    T_image_cam = _pose([0.01, -0.02, 0.005], [0.0, 0.0, 0.0])  # a rectifying rotation
    kfs = [
        KeyframeCamera(k, 0.1 * k, keyframe_file(k), _pose([0.0, 0.1 * k, 0.0], [0.01 * k, 0, 0]))
        for k in (0, 3, 7)
    ]
    return Cameras(K, 320, 240, unit, kfs, T_image_cam)


def test_cameras_and_trajectories_read_back_with_one_pose_convention(tmp_path):
    from evo.tools import file_interface

    rd = RunDir(tmp_path / "run")
    cams = _cameras(units.ARBITRARY)
    rd.write_cameras(cams)
    # The poses of keyframes.tum are T_world_cam = T_world_image @ T_image_cam.
    tk = np.array([k.timestamp for k in cams.keyframes])
    Pk = np.array([cams.T_world_cam(k) for k in cams.keyframes])
    t = np.linspace(0.0, 0.7, 8)
    P = np.array([_pose([0.0, 0.01 * i, 0.0], [0.001 * i, 0.0, 0.0]) for i in range(8)])
    rd.write_trajectories(t, P, tk, Pk, units.ARBITRARY, other_maps={2: (t[:3], P[:3])})
    # Plain JSON: the documented fields and values.
    meta = json.loads((tmp_path / "run" / "keyframes" / "cameras.json").read_text())
    assert meta["unit"] == units.ARBITRARY and (meta["width"], meta["height"]) == (320, 240)
    assert [k["file"] for k in meta["keyframes"]] == ["kf_000000.png", "kf_000003.png",
                                                      "kf_000007.png"]  # fmt: skip
    # evo reads the TUM files; each keyframe's pose there is its image's pose times T_image_cam.
    kf = file_interface.read_tum_trajectory_file(str(tmp_path / "run" / "keyframes.tum"))
    np.testing.assert_allclose(kf.timestamps, tk)
    for e, T_tum in zip(meta["keyframes"], kf.poses_se3, strict=True):
        T_image = np.array(e["T_world_image"])
        np.testing.assert_allclose(T_image @ np.array(meta["T_image_cam"]), T_tum, atol=1e-12)
    traj = file_interface.read_tum_trajectory_file(str(tmp_path / "run" / "trajectory.tum"))
    np.testing.assert_allclose(np.array(traj.poses_se3), P, atol=1e-12)
    other = file_interface.read_tum_trajectory_file(str(tmp_path / "run" / "trajectory_map2.tum"))
    np.testing.assert_allclose(np.array(other.poses_se3), P[:3], atol=1e-12)
    assert "arbitrary" in (tmp_path / "run" / "keyframes.tum").read_text().splitlines()[0]
    # RunDir reads back what it wrote.
    back = rd.read_cameras()
    np.testing.assert_allclose(back.T_image_cam, cams.T_image_cam)
    assert [k.id for k in back.keyframes] == [0, 3, 7] and rd.length_unit() == units.ARBITRARY
    np.testing.assert_allclose(rd.read_keyframe_trajectory()[1], Pk, atol=1e-12)


def test_images_mesh_and_points_read_back(tmp_path):
    rd = RunDir(tmp_path)
    cams = _cameras()
    rng = np.random.default_rng(0)
    imgs = [rng.integers(0, 256, (240, 320, 3), dtype=np.uint8) for _ in cams.keyframes]
    for k, img in zip(cams.keyframes, imgs, strict=True):
        rd.write_keyframe_image(k.id, img)
        np.testing.assert_array_equal(cv2.imread(str(tmp_path / "keyframes" / k.file)), img)
    rd.write_cameras(cams)
    for a, b in zip(rd.read_keyframe_images(rd.read_cameras()), imgs, strict=True):
        np.testing.assert_array_equal(a, b)
    V = np.array([[0.0, 0.0, 0.05], [0.01, 0.0, 0.05], [0.0, 0.01, 0.05]])
    C = np.array([[255, 0, 0], [0, 255, 0], [0, 0, 255]], np.uint8)
    rd.write_mesh(V, np.array([[0, 1, 2]]), C, units.METRES)
    m = o3d.io.read_triangle_mesh(str(tmp_path / "mesh.ply"))
    np.testing.assert_allclose(np.asarray(m.vertices), V, atol=1e-8)
    np.testing.assert_array_equal(np.asarray(m.triangles), [[0, 1, 2]])
    np.testing.assert_allclose(np.asarray(m.vertex_colors) * 255, C, atol=1e-6)
    assert ply_comments(tmp_path / "mesh.ply")[0] == "unit metres"
    rd.write_points(V, None, units.ARBITRARY)
    pc = o3d.io.read_point_cloud(str(tmp_path / "points.ply"))
    np.testing.assert_allclose(np.asarray(pc.points), V, atol=1e-8)
    assert ply_comments(tmp_path / "points.ply")[0] == units.unit_comment(units.ARBITRARY)


def test_bad_run_dirs_are_refused_naming_file_and_frame(tmp_path):
    rd = RunDir(tmp_path)
    with pytest.raises(InputError, match="run directory not found"):
        RunDir(tmp_path / "none").require()
    with pytest.raises(InputError, match="no keyframes/cameras.json"):
        rd.read_cameras()
    cams = _cameras()
    meta = cams.to_json()
    meta["keyframes"][1]["T_world_image"] = [[1, 2], [3, 4]]
    rd.cameras.parent.mkdir(parents=True)
    rd.cameras.write_text(json.dumps(meta))
    with pytest.raises(InputError, match=r"cameras.json.*frame 3.*T_world_image: expected a 4x4"):
        rd.read_cameras()
    meta = cams.to_json()
    meta["unit"] = "furlong"
    rd.cameras.write_text(json.dumps(meta))
    with pytest.raises(InputError, match="unknown unit 'furlong'"):
        rd.read_cameras()
    del meta["K"]
    rd.cameras.write_text(json.dumps(meta))
    with pytest.raises(InputError, match="malformed cameras file.*expected K"):
        rd.read_cameras()
    rd.cameras.write_text("{not json")
    with pytest.raises(InputError, match="unreadable cameras file"):
        rd.read_cameras()
    # A keyframe image of another size than cameras.json states names the file and keyframe.
    rd.write_cameras(cams)
    for k in cams.keyframes:
        rd.write_keyframe_image(k.id, np.zeros((240, 320, 3), np.uint8))
    rd.write_keyframe_image(7, np.zeros((100, 320, 3), np.uint8))
    with pytest.raises(InputError, match=r"kf_000007.png.*frame 7.*320x100, cameras.json says"):
        rd.read_keyframe_images(rd.read_cameras())
