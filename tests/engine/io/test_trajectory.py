"""Trajectory readers/writers: real files against evo's own readers and the MANIFEST facts,
round trips, and bad files that must name the file and line."""

from __future__ import annotations

import json

import numpy as np
import pytest

from engine.errors import InputError
from engine.io import trajectory as tio
from tests.conftest import require_data

EVO_TEST = ("trajectories", "evo-test")


def _rz(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def test_quaternion_helpers_match_hand_values():
    # 90 deg about z: q = (0, 0, sin 45, cos 45) scalar last.
    h = np.sqrt(0.5)
    np.testing.assert_allclose(tio.quat_xyzw_to_matrix([0, 0, h, h]), _rz(np.pi / 2), atol=1e-15)
    # A rotation of 200 deg is returned with qw >= 0 (the equivalent -q).
    q = tio.matrix_to_quat_xyzw(_rz(np.radians(200.0)))
    assert q[3] >= 0.0
    np.testing.assert_allclose(
        q, [0, 0, np.sin(np.radians(-80)), np.cos(np.radians(-80))], atol=1e-15
    )


def test_tum_round_trip_is_exact(tmp_path):
    rng = np.random.default_rng(0)
    n = 50
    t = 1305031102.0 + np.cumsum(rng.uniform(0.01, 0.05, n))
    q = rng.normal(size=(n, 4))
    P = np.tile(np.eye(4), (n, 1, 1))
    P[:, :3, :3] = tio.quat_xyzw_to_matrix(q)
    P[:, :3, 3] = rng.normal(scale=3.0, size=(n, 3))
    out = tmp_path / "sub" / "traj.txt"
    out.parent.mkdir()
    out.write_text("stale content\n")
    tio.write_tum(out, t, P, header="run 7")
    lines = out.read_text().splitlines()
    assert lines[0].startswith("# ") and "metres" in lines[0] and "world-from-camera" in lines[0]
    assert lines[1] == "# run 7"
    assert len(lines) == n + 2
    t2, P2 = tio.read_tum(out)
    np.testing.assert_array_equal(t2, t)  # repr() text reads back bit-exactly
    np.testing.assert_allclose(P2, P, atol=1e-14)
    # Atomic write: nothing but the destination remains in the folder.
    assert [p.name for p in out.parent.iterdir()] == ["traj.txt"]


def test_tum_written_file_reads_in_evo(tmp_path):
    from evo.tools import file_interface

    rng = np.random.default_rng(1)
    P = np.tile(np.eye(4), (5, 1, 1))
    P[:, :3, :3] = tio.quat_xyzw_to_matrix(rng.normal(size=(5, 4)))
    P[:, :3, 3] = rng.normal(size=(5, 3))
    t = np.arange(5) * 0.1
    tio.write_tum(tmp_path / "a.txt", t, P)
    traj = file_interface.read_tum_trajectory_file(str(tmp_path / "a.txt"))
    np.testing.assert_allclose(np.array(traj.poses_se3), P, atol=1e-12)
    np.testing.assert_allclose(traj.timestamps, t, atol=0)


def test_failed_write_keeps_old_file(tmp_path):
    out = tmp_path / "traj.txt"
    out.write_text("old\n")
    with pytest.raises(InputError, match="traj.txt"):
        tio.write_tum(out, np.zeros(3), np.zeros((2, 4, 4)))
    assert out.read_text() == "old\n"
    assert [p.name for p in tmp_path.iterdir()] == ["traj.txt"]


@pytest.mark.parametrize(
    "name", ["freiburg1_xyz-groundtruth.txt", "freiburg1_xyz-rgbdslam.txt", "fr2_desk_ORB.txt"]
)
def test_tum_real_files_match_evo_reader(name):
    from evo.tools import file_interface

    path = require_data(*EVO_TEST, name)
    t, P = tio.read_tum(path)
    ref = file_interface.read_tum_trajectory_file(str(path))
    np.testing.assert_array_equal(t, ref.timestamps)
    # evo builds rotations with its own quaternion code; both normalise the 4-digit quaternions.
    np.testing.assert_allclose(P, np.array(ref.poses_se3), atol=1e-12)


def test_euroc_csv_matches_evo_reader():
    from evo.tools import file_interface

    path = require_data(*EVO_TEST, "V102_groundtruth.csv")
    t, P = tio.read_euroc_csv(path)
    ref = file_interface.read_euroc_csv_trajectory(str(path))
    assert len(t) == 16702  # 16703 lines minus the header
    np.testing.assert_allclose(t, ref.timestamps, rtol=0, atol=1e-6)
    np.testing.assert_allclose(P, np.array(ref.poses_se3), atol=1e-12)
    # First data row by hand: p = (0.515356, 1.996773, 0.971104).
    np.testing.assert_allclose(P[0, :3, 3], [0.515356, 1.996773, 0.971104])
    np.testing.assert_allclose(t[0], 1403715524.907143168, atol=1e-6)


def test_kitti07_first160_poses_times_and_path_length():
    from evo.tools import file_interface

    from engine.eval.trajectory import path_length

    folder = require_data("trajectories", "kitti07-mono-160")
    t, P = tio.read_kitti(folder / "poses_07_first160.txt", folder / "times.txt")
    assert P.shape == (160, 4, 4) and t.shape == (160,)
    np.testing.assert_allclose(t, np.loadtxt(folder / "times.txt")[:160], atol=0)
    ref = file_interface.read_kitti_poses_file(str(folder / "poses_07_first160.txt"))
    np.testing.assert_allclose(P, np.array(ref.poses_se3), atol=0)
    # The beside file holds "time + 12 numbers" for all 1101 frames: same first 160 poses.
    full = np.loadtxt(folder / "poses_07_full1101_with_time_ouoz-egusa.txt")
    np.testing.assert_allclose(P[:, :3, :].reshape(160, 12), full[:160, 1:], rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(P[0], np.eye(4), atol=1e-9)  # world = camera of frame 0
    # MANIFEST: 90.6 m of driving in these 160 frames.
    np.testing.assert_allclose(path_length(P), 90.6, rtol=0.02)


def test_kitti_without_times_uses_rate(tmp_path):
    row = "1 0 0 0 0 1 0 0 0 0 1 {z}\n"
    f = tmp_path / "p.txt"
    f.write_text("".join(row.format(z=z) for z in (0.0, 1.0, 3.0)))
    t, P = tio.read_kitti(f, rate_hz=10.0)
    np.testing.assert_allclose(t, [0.0, 0.1, 0.2])
    np.testing.assert_allclose(P[:, 2, 3], [0.0, 1.0, 3.0])


def test_7scenes_pose_folder():
    folder = require_data("rgbd", "7scenes-redkitchen-150")
    t, P = tio.read_pose_files(folder, rate_hz=30.0)
    assert P.shape == (150, 4, 4)
    np.testing.assert_allclose(t, np.arange(150) / 30.0)
    for k in (0, 9, 10, 149):
        np.testing.assert_array_equal(P[k], np.loadtxt(folder / f"frame-{k:06d}.pose.txt"))
    # The explicit list form gives the same result; read_trajectory picks the folder reader.
    t2, P2 = tio.read_pose_files([folder / f"frame-{k:06d}.pose.txt" for k in range(150)])
    np.testing.assert_array_equal(P2, P)
    np.testing.assert_array_equal(tio.read_trajectory(folder)[1], P)


def test_read_trajectory_dispatch(tmp_path):
    tum = tmp_path / "a.txt"
    tum.write_text("# c\n1.0 1 2 3 0 0 0 1\n2.0 1 2 4 0 0 0 1\n")
    kitti = tmp_path / "b.txt"
    kitti.write_text("1 0 0 5 0 1 0 6 0 0 1 7\n")
    t, P = tio.read_trajectory(tum)
    np.testing.assert_allclose(t, [1.0, 2.0])
    np.testing.assert_allclose(P[1, :3, 3], [1, 2, 4])
    np.testing.assert_allclose(tio.read_trajectory(kitti)[1][0, :3, 3], [5, 6, 7])
    bad = tmp_path / "c.txt"
    bad.write_text("1 2 3\n")
    with pytest.raises(InputError, match="c.txt.*3 fields"):
        tio.read_trajectory(bad)


GOOD_TUM = "1.0 0 0 0 0 0 0 1\n"


@pytest.mark.parametrize(
    ("reader", "text", "pattern"),
    [
        (tio.read_tum, GOOD_TUM + "# comment\n2.0 0 0 0 0 0 1\n", r"line 3: expected 8 numbers"),
        (tio.read_tum, GOOD_TUM + "2.0 0 0 x 0 0 0 1\n", r"line 2: expected numbers"),
        (tio.read_tum, GOOD_TUM + "0.5 0 0 0 0 0 0 1\n", r"line 2: timestamp .* earlier"),
        (tio.read_tum, GOOD_TUM + "2.0 0 0 0 0 0 0 0\n", r"line 2: quaternion norm"),
        (tio.read_tum, GOOD_TUM + "2.0 0 0 nan 0 0 0 1\n", r"line 2: non-finite"),
        (tio.read_tum, "# only a comment\n", r"no poses found"),
        (tio.read_kitti, "1 0 0 0 0 1 0 0 0 0 1\n", r"line 1: expected 12 numbers"),
        (tio.read_kitti, "1 0 0 0 0 1 0 0 0 0 2 0\n", r"line 1: the 3x3 block is not a rotation"),
        (tio.read_euroc_csv, "#h\n1000,1,2,3,1,0,0\n", r"line 2: expected at least 8 numbers"),
    ],
)
def test_bad_files_name_file_and_line(tmp_path, reader, text, pattern):
    f = tmp_path / "bad_traj.txt"
    f.write_text(text)
    with pytest.raises(InputError, match=pattern) as info:
        reader(f)
    assert str(f) in str(info.value)


def test_bad_pose_file_and_times(tmp_path):
    f = tmp_path / "frame-000000.pose.txt"
    f.write_text("1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 1 1\n")
    with pytest.raises(InputError, match=r"frame-000000.pose.txt: line 4: expected the last row"):
        tio.read_pose_files([f])
    p = tmp_path / "poses.txt"
    p.write_text("1 0 0 0 0 1 0 0 0 0 1 0\n" * 3)
    times = tmp_path / "times.txt"
    times.write_text("0.0\n0.1\n")
    with pytest.raises(InputError, match=r"times.txt: 2 times for 3 poses"):
        tio.read_kitti(p, times)
    with pytest.raises(InputError, match=r"missing.txt: trajectory file not found"):
        tio.read_tum(tmp_path / "missing.txt")


def test_tum_states_an_arbitrary_unit_and_eval_asks_for_sim3(tmp_path):
    from typer.testing import CliRunner

    from engine import units
    from frontends.cli import app

    rng = np.random.default_rng(2)
    n = 30
    t = np.arange(n) * 0.04
    P = np.tile(np.eye(4), (n, 1, 1))
    P[:, :3, :3] = tio.quat_xyzw_to_matrix(rng.normal(size=(n, 4)))
    P[:, :3, 3] = np.cumsum(rng.normal(scale=0.002, size=(n, 3)), axis=0)
    gt = tio.write_tum(tmp_path / "gt.tum", t, P)
    est = P.copy()
    est[:, :3, 3] *= 400.0  # a mono run's unit: 2.5 mm
    est_file = tio.write_tum(tmp_path / "est.tum", t, est, unit=units.ARBITRARY)
    assert tio.tum_unit(gt) == units.METRES and tio.tum_unit(est_file) == units.ARBITRARY
    first = est_file.read_text().splitlines()[0]
    assert "translation in arbitrary units (not metres)" in first and "in metres" not in first
    (tmp_path / "other.txt").write_text("0 0 0 0 0 0 0 1\n")  # another tool's file: metres
    assert tio.tum_unit(tmp_path / "other.txt") == units.METRES
    t2, P2 = tio.read_tum(est_file)
    np.testing.assert_allclose(P2, est, atol=1e-12)
    # An ATE in metres of an arbitrary-scale estimate needs the Sim(3) alignment.
    r = CliRunner().invoke(app, ["eval", "traj", str(est_file), str(gt), "--align", "se3"])
    assert r.exit_code == 2 and len(r.output.strip().splitlines()) == 1, r.output
    assert "arbitrary scale" in r.output and "--align sim3" in r.output
    r = CliRunner().invoke(app, ["eval", "traj", str(est_file), str(gt), "--align", "sim3"])
    assert r.exit_code == 0, r.output
    res = json.loads((tmp_path / "est.eval.json").read_text())
    assert res["n_matched"] == n and res["ate"]["rmse"] < 1e-9
