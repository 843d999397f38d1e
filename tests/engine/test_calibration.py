"""engine.calib.calibrate: synthetic boards rendered by known cameras, and the real calibration
sets."""

from __future__ import annotations

import glob
from pathlib import Path

import cv2
import numpy as np
import pytest

from engine.calib.calibrate import (
    Board,
    Detection,
    calibrate_camera,
    calibrate_stereo,
    detect_board,
    outlier_mask,
    parse_board,
    render_board,
)
from engine.errors import CalibrationError, InputError
from engine.types import CameraModel, StereoRig
from tests.conftest import require_data

RNG_SEED = 7


def _pose(rvec, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.asarray(rvec, float))[0]
    T[:3, 3] = t
    return T


def _views(board: Board, n: int, dist: float, seed: int = RNG_SEED) -> list[np.ndarray]:
    """n camera-from-board poses: the board centre near the optical axis, tilted up to ~30°."""
    rng = np.random.default_rng(seed)
    c = board.object_points().mean(axis=0)
    poses = []
    for _ in range(n):
        T = _pose(rng.uniform(-0.5, 0.5, 3) * [1, 1, 0.4], np.zeros(3))
        offset = np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.08, 0.08), 1.0]) * dist
        T[:3, 3] = offset - T[:3, :3] @ c
        poses.append(T)
    return poses


def _project(cam: CameraModel, obj: np.ndarray, T: np.ndarray) -> np.ndarray:
    r = cv2.Rodrigues(T[:3, :3])[0]
    t = np.ascontiguousarray(T[:3, 3])
    if cam.model == "fisheye":
        uv = cv2.fisheye.projectPoints(obj.reshape(-1, 1, 3), r, t, cam.K, cam.D)[0]
    else:
        uv = cv2.projectPoints(obj, r, t, cam.K, cam.D)[0]
    return uv.reshape(-1, 2)


def _distortion_gap(a: CameraModel, b: CameraModel, uv: np.ndarray) -> float:
    """Largest pixel distance between camera b's image and camera a's of the rays that a sees
    at the pixels uv (the image region the calibration views covered), after the best small
    rotation of b's frame (a principal-point shift trades against a turn of every board pose)."""
    from engine.camera import project_distorted, undistort_points

    ra = np.column_stack([undistort_points(a, uv), np.ones(len(uv))])
    rb = np.column_stack([undistort_points(b, uv), np.ones(len(uv))])
    ra /= np.linalg.norm(ra, axis=1, keepdims=True)
    rb /= np.linalg.norm(rb, axis=1, keepdims=True)
    U, _, Vt = np.linalg.svd(rb.T @ ra)  # Kabsch: R @ ra ~ rb
    R = U @ np.diag([1, 1, np.linalg.det(U @ Vt)]) @ Vt
    assert np.degrees(np.linalg.norm(cv2.Rodrigues(R)[0])) < 0.3
    uv_b = project_distorted(b, ra @ R.T)
    return float(np.abs(uv_b - uv).max())


def _seen(cam: CameraModel, board: Board, poses: list[np.ndarray]) -> np.ndarray:
    """The true image positions of every board point in every view."""
    return np.concatenate([_project(cam, board.object_points(), T) for T in poses])


CAM = CameraModel(
    K=np.array([[600.0, 0, 330.5], [0, 604.0, 236.0], [0, 0, 1]]),
    D=np.array([-0.28, 0.1, 0.001, -0.0008, -0.01]),
    width=640,
    height=480,
)


@pytest.fixture(scope="module")
def chess_views():
    board = Board(9, 6, 0.02)
    poses = _views(board, 8, 0.32)
    imgs = [render_board(board, CAM, T, supersample=2) for T in poses]
    return board, poses, imgs


def test_parse_board_and_bad_board():
    assert parse_board("9x6") == (9, 6)
    assert parse_board(" 14X10 ") == (14, 10)
    with pytest.raises(InputError, match="COLSxROWS"):
        parse_board("9-6")
    with pytest.raises(InputError, match="board type"):
        Board(9, 6, 0.02, kind="dots")


def test_chessboard_corners_match_projection(chess_views):
    board, poses, imgs = chess_views
    for T, img in zip(poses, imgs, strict=True):
        d = detect_board(img, board)
        assert d is not None
        truth = _project(CAM, board.object_points(), T)
        # The detector's start corner is free (180° turn): match each truth point to its nearest.
        dist = np.linalg.norm(truth[:, None] - d.image_points[None], axis=2).min(axis=1)
        assert dist.mean() < 0.08 and dist.max() < 0.3, (dist.mean(), dist.max())


def test_pinhole_calibration_recovers_camera(chess_views):
    board, poses, imgs = chess_views
    dets = [detect_board(im, board) for im in imgs]
    res = calibrate_camera(dets, board, [f"v{i}.png" for i in range(len(dets))])
    np.testing.assert_allclose(res.camera.K[[0, 1], [0, 1]], CAM.K[[0, 1], [0, 1]], rtol=3e-3)
    np.testing.assert_allclose(res.camera.K[[0, 1], [2, 2]], CAM.K[[0, 1], [2, 2]], atol=1.5)
    assert _distortion_gap(CAM, res.camera, _seen(CAM, board, poses)) < 0.2
    assert res.rms < 0.15 and res.rejected == ()
    assert len(res.view_rms) == len(dets) and np.all(res.view_rms < 0.2)
    # Each view's board pose matches the rendered one (translation within 1 % of the distance,
    # up to the detector's free 180° turn of a 9x6 board).
    for T_est, T in zip(res.T_cam_board, poses, strict=True):
        c = board.object_points().mean(axis=0)
        centre_est = T_est[:3, :3] @ c + T_est[:3, 3]
        centre = T[:3, :3] @ c + T[:3, 3]
        np.testing.assert_allclose(centre_est, centre, atol=0.01 * np.linalg.norm(centre))


def test_outlier_view_is_rejected_and_named(chess_views):
    board, _, imgs = chess_views
    dets = [detect_board(im, board) for im in imgs]
    rng = np.random.default_rng(3)
    bad = dets[2]
    dets[2] = Detection(
        bad.image_points + rng.normal(0, 1.5, bad.image_points.shape), bad.ids, bad.size
    )
    names = [f"v{i}.png" for i in range(len(dets))]
    res = calibrate_camera(dets, board, names)
    assert res.rejected == ("v2.png",)
    assert "v2.png" not in res.names and len(res.rejected_rms) == 1
    assert res.rejected_rms[0] > 1.0
    np.testing.assert_allclose(res.camera.K[[0, 1], [0, 1]], CAM.K[[0, 1], [0, 1]], rtol=3e-3)


def test_outlier_mask_rule():
    r = np.array([0.2, 0.21, 0.19, 0.2, 0.22, 0.9])
    np.testing.assert_array_equal(outlier_mask(r), [False] * 5 + [True])
    # Never below twice the median, even when the spread is tiny.
    np.testing.assert_array_equal(outlier_mask([0.1, 0.1, 0.1, 0.15]), [False] * 4)
    np.testing.assert_array_equal(outlier_mask([0.1, 0.1, 0.3], max_rms=0.25), [0, 0, 1])


@pytest.mark.parametrize("model", ["rational", "fisheye"])
def test_rational_and_fisheye_models(model):
    if model == "fisheye":
        truth = CameraModel(
            K=np.array([[420.0, 0, 322.0], [0, 421.0, 238.0], [0, 0, 1]]),
            D=np.array([-0.02, 0.01, -0.004, 0.001]),
            width=640,
            height=480,
            model="fisheye",
        )
    else:
        truth = CameraModel(
            K=np.array([[520.0, 0, 318.0], [0, 522.0, 242.0], [0, 0, 1]]),
            D=np.array([-0.35, 0.12, 0.0, 0.0, -0.01, 0.05, 0.0, 0.0]),
            width=640,
            height=480,
        )
    board = Board(9, 6, 0.02)
    poses = _views(board, 8, 0.3, seed=11)
    dets = [detect_board(render_board(board, truth, T, supersample=2), board) for T in poses]
    res = calibrate_camera(dets, board, model=model)
    assert res.camera.model == truth.model and len(res.camera.D) == len(truth.D)
    np.testing.assert_allclose(res.camera.K[[0, 1], [0, 1]], truth.K[[0, 1], [0, 1]], rtol=4e-3)
    np.testing.assert_allclose(res.camera.K[[0, 1], [2, 2]], truth.K[[0, 1], [2, 2]], atol=2.0)
    assert _distortion_gap(truth, res.camera, _seen(truth, board, poses)) < 0.3
    assert res.rms < 0.2


@pytest.mark.parametrize(
    "kind,cols,rows,square",
    [("circles", 7, 6, 0.02), ("acircles", 4, 11, 0.012), ("charuco", 8, 6, 0.02)],
)
def test_other_boards_detect_and_calibrate(kind, cols, rows, square):
    board = Board(cols, rows, square, kind=kind)
    poses = _views(board, 8, 0.3, seed=5)
    imgs = [render_board(board, CAM, T, supersample=2) for T in poses]
    dets = [detect_board(im, board) for im in imgs]
    assert sum(d is not None for d in dets) >= 7
    for d, T in zip(dets, poses, strict=True):
        if d is None:
            continue
        truth = _project(CAM, board.object_points()[d.ids], T)
        if kind == "charuco":  # ids name the corners: compare one to one
            dist = np.linalg.norm(truth - d.image_points, axis=1)
        else:
            dist = np.linalg.norm(truth[:, None] - d.image_points[None], axis=2).min(axis=1)
        assert dist.mean() < 0.15, dist.mean()
    res = calibrate_camera(dets, board)
    np.testing.assert_allclose(res.camera.K[[0, 1], [0, 1]], CAM.K[[0, 1], [0, 1]], rtol=5e-3)
    # ChArUco corners are less precise than chessboard ones (about 0.1 px here, see above).
    assert _distortion_gap(CAM, res.camera, _seen(CAM, board, poses)) < 0.5


# The dot-matrix endoscope's imaging channel: 768x576, 50° full view, strong barrel distortion.
ENDO = CameraModel(
    K=np.array([[823.5, 0, 380.0], [0, 825.1, 292.0], [0, 0, 1]]),
    D=np.array([-0.38, 0.18, 0.0005, -0.0003, -0.04]),
    width=768,
    height=576,
)


@pytest.mark.parametrize("tilt", [(0.35, -0.25, 0.05), (0.0, 0.0, 0.0)])
def test_stage_calibration_recovers_camera_and_stage_pose(tilt):
    board = Board(11, 8, 0.0015)
    zs = [0.01975, 0.02475]
    # T_cam_stage: the board at z = 0 of the stage would sit 19.75 mm in front of the camera.
    T_cs = _pose(tilt, np.zeros(3))
    c = board.object_points().mean(axis=0)
    T_cs[:3, 3] = -T_cs[:3, :3] @ (c + [0, 0, zs[0]]) + [0.0005, -0.0003, zs[0]]
    rng = np.random.default_rng(1)
    imgs = []
    for z in zs:
        img = render_board(board, ENDO, T_cs @ _pose(np.zeros(3), [0, 0, z]), supersample=2)
        imgs.append(np.clip(img + rng.normal(0, 2.0, img.shape), 0, 255).astype(np.uint8))
    dets = [detect_board(im, board) for im in imgs]
    res = calibrate_camera(dets, board, ["z1.png", "z2.png"], stage_z=zs)
    seen = _seen(ENDO, board, [T_cs @ _pose(np.zeros(3), [0, 0, z]) for z in zs])
    np.testing.assert_allclose(res.camera.K[[0, 1], [0, 1]], ENDO.K[[0, 1], [0, 1]], rtol=2e-3)
    np.testing.assert_allclose(res.camera.K[[0, 1], [2, 2]], ENDO.K[[0, 1], [2, 2]], atol=1.5)
    assert _distortion_gap(ENDO, res.camera, seen) < 0.2
    T_sc = np.linalg.inv(T_cs)
    np.testing.assert_allclose(res.T_stage_camera[:3, 3], T_sc[:3, 3], atol=2e-5)  # 20 µm
    dR = res.T_stage_camera[:3, :3].T @ T_sc[:3, :3]
    assert np.degrees(np.linalg.norm(cv2.Rodrigues(dR)[0])) < 0.1
    assert res.rms < 0.15 and len(res.view_rms) == 2


def test_stage_needs_two_distances_and_one_z_per_image(chess_views):
    board, _, imgs = chess_views
    dets = [detect_board(im, board) for im in imgs[:3]]
    with pytest.raises(CalibrationError, match="one per image"):
        calibrate_camera(dets, board, stage_z=[0.02, 0.03])
    with pytest.raises(CalibrationError, match="distinct distances"):
        calibrate_camera(dets, board, stage_z=[0.02, 0.02, 0.02])


def test_stereo_recovers_rig():
    board = Board(9, 6, 0.004)
    right = CameraModel(
        K=np.array([[610.0, 0, 318.0], [0, 612.0, 244.0], [0, 0, 1]]),
        D=np.array([-0.25, 0.08, -0.0005, 0.0006, 0.0]),
        width=640,
        height=480,
    )
    R = cv2.Rodrigues(np.array([0.01, -0.03, 0.005]))[0]
    T = np.array([-0.005, 0.0002, 0.0003])  # 5 mm baseline
    rig = StereoRig(left=CAM, right=right, R=R, T=T)
    poses = _views(board, 7, 0.07, seed=9)
    left = [detect_board(render_board(board, CAM, P, supersample=2), board) for P in poses]
    rgt = [
        detect_board(render_board(board, right, rig.T_right_left @ P, supersample=2), board)
        for P in poses
    ]
    res = calibrate_stereo(left, rgt, board, [f"l{i}.png" for i in range(len(poses))])
    np.testing.assert_allclose(res.rig.T, T, atol=5e-5)
    np.testing.assert_allclose(res.rig.baseline, np.linalg.norm(T), rtol=5e-3)
    dR = res.rig.R.T @ R
    assert np.degrees(np.linalg.norm(cv2.Rodrigues(dR)[0])) < 0.1
    np.testing.assert_allclose(res.rig.right.K[[0, 1], [0, 1]], right.K[[0, 1], [0, 1]], rtol=3e-3)
    assert res.rms < 0.15
    np.testing.assert_allclose(res.rectification.baseline, np.linalg.norm(T), rtol=5e-3)


def test_errors_name_the_images(chess_views):
    board, _, imgs = chess_views
    blank = np.full((480, 640), 128, np.uint8)
    with pytest.raises(CalibrationError, match=r"no board found in any image \(a.png, b.png\)"):
        calibrate_camera([detect_board(blank, board)] * 2, board, ["a.png", "b.png"])
    dets = [detect_board(im, board) for im in imgs[:3]]
    with pytest.raises(CalibrationError, match="too few views.*found in 2 of 3 images"):
        calibrate_camera([dets[0], dets[1], None], board, ["a.png", "b.png", "c.png"])
    big = Detection(dets[2].image_points, dets[2].ids, (800, 600))
    with pytest.raises(CalibrationError, match="c.png: image size 800x600 differs from 640x480"):
        calibrate_camera([dets[0], dets[1], big], board, ["a.png", "b.png", "c.png"])
    with pytest.raises(CalibrationError, match="model"):
        calibrate_camera(dets, board, model="tsai")


# --- real data ------------------------------------------------------------------------------


def _read_cv_matrix(path: Path, key: str) -> np.ndarray:
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    m = fs.getNode(key).mat()
    fs.release()
    return m


def test_opencv_stereo_set_matches_intrinsics_yml():
    d = require_data("calib", "opencv-stereo-chessboard")
    board = Board(9, 6, 0.025)
    for side, key in (("left", "M1"), ("right", "M2")):
        files = sorted(glob.glob(str(d / f"{side}[0-9][0-9].jpg")))[::2]  # 7 of 13 views
        dets = [detect_board(cv2.imread(f, cv2.IMREAD_GRAYSCALE), board) for f in files]
        res = calibrate_camera(dets, board, [Path(f).name for f in files])
        M = _read_cv_matrix(d / "intrinsics.yml", key)
        # OpenCV's sample fixed the aspect ratio and k3: focal lengths within 1 %,
        # principal point within 10 px.
        np.testing.assert_allclose(res.camera.K[[0, 1], [0, 1]], M[[0, 1], [0, 1]], rtol=0.01)
        np.testing.assert_allclose(res.camera.K[[0, 1], [2, 2]], M[[0, 1], [2, 2]], atol=10)
        assert res.rms < 0.3


def test_opencv_extra_reference_corners():
    d = require_data("calib", "opencv-extra-cameracalibration")
    dists = []
    for i in range(1, 8):
        ref = _read_cv_matrix(d / f"chess_corners{i}.dat", "corners")
        rows, cols = ref.shape[:2]
        det = detect_board(cv2.imread(str(d / f"chess{i}.png")), Board(cols, rows, 1.0))
        assert det is not None, f"chess{i}.png"
        r = ref.reshape(-1, 2)
        dists.append(np.linalg.norm(r[:, None] - det.image_points[None], axis=2).min(axis=1))
    dists = np.concatenate(dists)
    assert dists.mean() < 0.06 and dists.max() < 0.2, (dists.mean(), dists.max())


def test_laparoscope_set_matches_authors_calibration():
    from frontends.calib_io import load_calibration

    d = require_data("calib", "laparoscope-stereo-chessboard")
    ref = load_calibration(d)
    board = Board(14, 10, 0.003)
    files = sorted((d / "left").glob("*.png"))
    left = [detect_board(cv2.imread(str(f), 0), board, max_side=960) for f in files]
    right = [
        detect_board(
            cv2.imread(str(d / "right" / f.name.replace("left", "right")), 0), board, max_side=960
        )
        for f in files
    ]
    # The authors' procedure: k1 k2 p1 p2 per camera, then R, T with the intrinsics fixed.
    res = calibrate_stereo(
        left, right, board, [f.name for f in files], flags=cv2.CALIB_FIX_K3, fix_intrinsics=True
    )
    for ours, theirs in ((res.rig.left, ref.left), (res.rig.right, ref.right)):
        np.testing.assert_allclose(ours.K[[0, 1], [0, 1]], theirs.K[[0, 1], [0, 1]], rtol=0.01)
    np.testing.assert_allclose(res.rig.baseline, ref.baseline, rtol=0.02)
    assert res.rms < 1.2
