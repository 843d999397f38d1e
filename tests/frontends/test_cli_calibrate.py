"""`endofuse calibrate camera|stereo` end to end: images on disk -> YAML of record -> readers."""

from __future__ import annotations

import shutil

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from engine.calib.calibrate import Board, render_board
from engine.types import CameraModel
from frontends.calib_io import load_calibration, load_stage_pose
from frontends.cli_calibrate import app, split_right, split_stage_z
from tests.conftest import require_data

runner = CliRunner()

CAM = CameraModel(
    K=np.array([[600.0, 0, 330.5], [0, 604.0, 236.0], [0, 0, 1]]),
    D=np.array([-0.28, 0.1, 0.001, -0.0008, -0.01]),
    width=640,
    height=480,
)


def _pose(rvec, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.asarray(rvec, float))[0]
    T[:3, 3] = t
    return T


def _read(path, key):
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    node = fs.getNode(key)
    value = node.mat() if node.isMap() else (node.string() if node.isString() else node.real())
    if node.isSeq():
        value = [node.at(i).string() for i in range(node.size())]
    fs.release()
    return value


@pytest.fixture(scope="module")
def board_images(tmp_path_factory):
    """Seven views of a 9x6 board (20 mm squares) by CAM, and one by a camera with a 10 %
    longer focal length (an outlier for CAM's calibration)."""
    d = tmp_path_factory.mktemp("boards")
    board = Board(9, 6, 0.02)
    rng = np.random.default_rng(4)
    c = board.object_points().mean(axis=0)
    other = CameraModel(K=CAM.K * [[1.1], [1.1], [1]], D=CAM.D, width=640, height=480)
    files = []
    for i in range(8):
        T = _pose(rng.uniform(-0.5, 0.5, 3) * [1, 1, 0.4], np.zeros(3))
        T[:3, 3] = np.array([rng.uniform(-0.03, 0.03), rng.uniform(-0.02, 0.02), 0.32])
        T[:3, 3] -= T[:3, :3] @ c
        img = render_board(board, other if i == 5 else CAM, T, supersample=2)
        files.append(d / f"view{i}.png")
        cv2.imwrite(str(files[-1]), img)
    return files


def test_split_helpers():
    assert split_stage_z(["a.png", "2", "b.png", "3.5"], ["1"]) == (
        ["a.png", "b.png"],
        [1.0, 2.0, 3.5],
    )
    assert split_stage_z(["a.png"], ["1,2", "3"]) == (["a.png"], [1.0, 2.0, 3.0])
    assert split_stage_z(["a.png", "2"], None) == (["a.png", "2"], None)


def test_camera_writes_cam_yaml_and_names_the_outlier(board_images, tmp_path):
    out = tmp_path / "CAM.yaml"
    args = [
        "camera",
        *map(str, board_images),
        "--board",
        "9x6",
        "--square",
        "20",
        "--out",
        str(out),
        "--no-progress",
    ]
    r = runner.invoke(app, args)
    assert r.exit_code == 0, r.output
    assert "rejected outlier views: view5.png" in r.output
    assert "RMS" in r.output
    cam = load_calibration(out)
    np.testing.assert_allclose(cam.K[[0, 1], [0, 1]], CAM.K[[0, 1], [0, 1]], rtol=4e-3)
    np.testing.assert_allclose(_read(out, "camera_K"), cam.K)
    np.testing.assert_allclose(_read(out, "camera_D").ravel(), cam.D)
    assert (_read(out, "camera_width"), _read(out, "camera_height")) == (640, 480)
    assert _read(out, "unit") == "mm"
    assert _read(out, "rejected") == ["view5.png"]
    assert "view5.png" not in _read(out, "views") and len(_read(out, "views")) == 7
    assert load_stage_pose(out) is None


def test_camera_stage_z_literal_syntax(tmp_path):
    endo = CameraModel(
        K=np.array([[823.5, 0, 380.0], [0, 825.1, 292.0], [0, 0, 1]]),
        D=np.array([-0.38, 0.18, 0.0005, -0.0003, -0.04]),
        width=768,
        height=576,
    )
    board = Board(11, 8, 0.0015)
    T_cs = _pose([0.3, -0.2, 0.05], np.zeros(3))
    c = board.object_points().mean(axis=0)
    T_cs[:3, 3] = -T_cs[:3, :3] @ (c + [0, 0, 0.01975]) + [0.0004, 0.0002, 0.01975]
    files = []
    for z in (19.75, 24.75):
        files.append(tmp_path / f"z{z}.png")
        img = render_board(board, endo, T_cs @ _pose(np.zeros(3), [0, 0, z * 1e-3]), supersample=2)
        cv2.imwrite(str(files[-1]), img)
    out = tmp_path / "CAM.yaml"
    r = runner.invoke(
        app,
        [
            "camera",
            str(files[0]),
            str(files[1]),
            "--board",
            "11x8",
            "--square",
            "1.5",
            "--stage-z",
            "19.75",
            "24.75",
            "--out",
            str(out),
            "--no-progress",
        ],
    )
    assert r.exit_code == 0, r.output
    assert "t_stage_camera" in r.output
    T_sc = load_stage_pose(out)
    np.testing.assert_allclose(T_sc[:3, 3], np.linalg.inv(T_cs)[:3, 3], atol=3e-5)
    np.testing.assert_allclose(T_sc[:3, :3], np.linalg.inv(T_cs)[:3, :3], atol=2e-3)
    # t_stage_camera is written in the file's unit (mm).
    np.testing.assert_allclose(_read(out, "t_stage_camera").ravel() * 1e-3, T_sc[:3, 3])
    np.testing.assert_allclose(load_calibration(out).K[0, 0], 823.5, rtol=3e-3)


def test_stereo_on_opencv_set(tmp_path):
    d = require_data("calib", "opencv-stereo-chessboard")
    ids = ["01", "03", "05", "07", "09", "12", "14"]
    left = [str(d / f"left{i}.jpg") for i in ids]
    right = [str(d / f"right{i}.jpg") for i in ids]
    assert split_right(left + right[1:], right[:1]) == (left, right)
    out = tmp_path / "STEREO.yaml"
    r = runner.invoke(
        app,
        [
            "stereo",
            *left,
            "--right",
            *right,
            "--board",
            "9x6",
            "--square",
            "25",
            "--out",
            str(out),
            "--no-progress",
        ],
    )
    assert r.exit_code == 0, r.output
    rig = load_calibration(out)
    # OpenCV's sample: fx = fy = 534.8 px for both cameras (intrinsics.yml), rig about 8 cm wide.
    for cam in (rig.left, rig.right):
        np.testing.assert_allclose(cam.K[[0, 1], [0, 1]], 534.8, rtol=0.01)
    base_mm = _read(out, "baseline")
    np.testing.assert_allclose(base_mm * 1e-3, rig.baseline, rtol=1e-9)
    assert _read(out, "baseline_unit") == "mm" and f"baseline {base_mm:.4f} mm" in r.output
    # Q reprojects disparity to millimetres: Q[3, 2] = -1 / Tx with Tx in mm.
    Q, P2 = _read(out, "Q"), _read(out, "P2")
    np.testing.assert_allclose(abs(1.0 / Q[3, 2]), base_mm, rtol=1e-6)
    np.testing.assert_allclose(abs(P2[0, 3] / P2[0, 0]), base_mm, rtol=1e-6)
    for key in ("R1", "R2", "P1"):
        assert _read(out, key).shape in ((3, 3), (3, 4))


@pytest.mark.slow
def test_stereo_default_on_laparoscope_set_meets_the_authors_calibration(tmp_path):
    """The README's laparoscope row "default" is what the command's defaults give: focal lengths
    within 1 % and the baseline within 2 % of the authors' calibration (read back by OpenCV)."""
    d = require_data("calib", "laparoscope-stereo-chessboard")
    left = sorted((d / "left").glob("*.png"))
    right = [d / "right" / f.name.replace("left", "right") for f in left]
    out = tmp_path / "STEREO.yaml"
    args = ["stereo", *map(str, left), "--right", *map(str, right), "--board", "14x10"]
    r = runner.invoke(app, [*args, "--square", "3", "--out", str(out), "--no-progress"])
    assert r.exit_code == 0, r.output
    ref = load_calibration(d)
    K1, K2, T = _read(out, "K1"), _read(out, "K2"), _read(out, "T")
    assert _read(out, "unit") == "mm"
    np.testing.assert_allclose(K1[[0, 1], [0, 1]], ref.left.K[[0, 1], [0, 1]], rtol=0.01)
    np.testing.assert_allclose(K2[[0, 1], [0, 1]], ref.right.K[[0, 1], [0, 1]], rtol=0.01)
    np.testing.assert_allclose(np.linalg.norm(T) * 1e-3, ref.baseline, rtol=0.02)


def test_errors_are_one_line_and_name_files(board_images, tmp_path):
    blank = [tmp_path / "a.png", tmp_path / "b.png"]
    for f in blank:
        cv2.imwrite(str(f), np.full((480, 640), 128, np.uint8))
    out = tmp_path / "CAM.yaml"
    base = ["--board", "9x6", "--square", "20", "--out", str(out), "--no-progress"]
    r = runner.invoke(app, ["camera", *map(str, blank), *base])
    assert r.exit_code == 2
    assert "endofuse: error: no board found in any image (a.png, b.png)" in r.output
    big = tmp_path / "big.png"
    img = cv2.imread(str(board_images[0]))
    cv2.imwrite(str(big), cv2.resize(img, (800, 600)))
    shutil.copy(board_images[1], tmp_path / "v1.png")
    r = runner.invoke(
        app, ["camera", str(board_images[0]), str(big), str(tmp_path / "v1.png"), *base]
    )
    assert r.exit_code == 2 and "big.png: image size 800x600 differs" in r.output
    bad = tmp_path / "broken.png"
    bad.write_bytes(b"not an image")
    r = runner.invoke(app, ["camera", str(bad), *base])
    assert r.exit_code == 2 and "broken.png: not a readable image" in r.output
    r = runner.invoke(
        app, ["camera", str(board_images[0]), *base[:4], "--unit", "inch", "--out", str(out)]
    )
    assert r.exit_code == 2 and "--unit 'inch'" in r.output
    assert not out.exists()
