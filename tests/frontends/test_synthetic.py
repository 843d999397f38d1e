"""Synthetic stereo endoscope: GT depth vs stereo triangulation, GT poses vs photo-consistency,
determinism, and the committed default recording."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from engine.camera import pose_inverse, project_distorted, rectify_rig, undistort_points
from engine.types import CameraModel, StereoRig
from frontends.sources.base import FrameSource
from frontends.sources.sim.synthetic import SyntheticStereoSource

REC = Path(__file__).resolve().parents[2] / "recordings" / "default"


@pytest.fixture(scope="module")
def tube() -> SyntheticStereoSource:
    # Full-size images, coarser texture atlas (faster to build, still textured everywhere).
    return SyntheticStereoSource(seed=0, n_frames=40, atlas_width=1536)


@pytest.fixture(scope="module")
def diffuse_tube() -> SyntheticStereoSource:
    # The same scene without view-dependent highlights (they bias block matching, by design).
    return SyntheticStereoSource(seed=0, n_frames=40, atlas_width=1536, specular=0.0)


def _grey(img: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(img, cv2.COLOR_BGR2GRAY).astype(np.float32)


def _stereo_vs_gt(
    left: np.ndarray, right: np.ndarray, depth: np.ndarray, rig: StereoRig, n: int = 40
) -> tuple[np.ndarray, np.ndarray]:
    """Depth f*b/d from NCC block matching on the rectified pair vs GT depth at the same pixels.

    Returns (measured, expected) z-depths in the rectified left frame at textured pixels whose
    GT depth is smooth (no occlusion edge) and not saturated.
    """
    rect = rectify_rig(rig)
    rl, rr = (_grey(x) for x in rect.rectify(left, right))
    H, W = rl.shape
    h = 8
    # GT z in the left camera at the unrectified position of each rectified pixel.
    z_left = cv2.remap(depth, rect.map1x, rect.map1y, cv2.INTER_LINEAR, borderValue=np.nan)
    zmax = cv2.dilate(np.nan_to_num(z_left, nan=1.0), np.ones((2 * h + 1, 2 * h + 1)))
    zmin = -cv2.dilate(-np.nan_to_num(z_left, nan=0.0), np.ones((2 * h + 1, 2 * h + 1)))
    texture = cv2.boxFilter(np.abs(cv2.Laplacian(rl, cv2.CV_32F)), -1, (2 * h + 1, 2 * h + 1))
    sat = cv2.dilate((rl > 240).astype(np.uint8), np.ones((2 * h + 1, 2 * h + 1)))
    ok = (zmax / np.maximum(zmin, 1e-6) < 1.025) & (sat == 0)
    ok[: h + 2], ok[-h - 2 :], ok[:, : W // 3], ok[:, -h - 2 :] = False, False, False, False
    vs, us = np.nonzero(ok & (texture > np.percentile(texture[ok], 60)))
    pick = np.random.default_rng(0).choice(len(vs), size=min(n, len(vs)), replace=False)
    Kinv = np.linalg.inv(rect.K)
    meas, gt = [], []
    for v, u in zip(vs[pick], us[pick], strict=True):
        # Rectified z from the left z: the pixel's rectified ray rotated back into the left frame.
        ray_left = rect.R1.T @ (Kinv @ [u, v, 1.0])
        z_rect = z_left[v, u] / ray_left[2]
        tpl = rl[v - h : v + h + 1, u - h : u + h + 1]
        strip = rr[v - h : v + h + 1, :]
        score = cv2.matchTemplate(strip, tpl, cv2.TM_CCOEFF_NORMED)[0]
        # Search positive disparities only; parabolic sub-pixel peak.
        x0 = u - h
        lo = max(x0 - 200, 1)
        k = lo + int(np.argmax(score[lo:x0]))
        if k + 1 >= len(score) or score[k] < 0.9:
            continue
        a, b, c = score[k - 1], score[k], score[k + 1]
        sub = k + 0.5 * (a - c) / (a - 2 * b + c)
        meas.append(rect.focal * rect.baseline / (x0 - sub))
        gt.append(z_rect)
    return np.array(meas), np.array(gt)


@pytest.mark.parametrize("i", [0, 30])
def test_gt_depth_matches_stereo_triangulation(diffuse_tube: SyntheticStereoSource, i: int) -> None:
    left, right, depth = diffuse_tube.render(i)
    meas, gt = _stereo_vs_gt(left, right, depth, diffuse_tube.rig)
    assert len(meas) >= 20
    # Tolerance: 1 % of depth at every point (about 0.5 px of disparity at 50 mm).
    np.testing.assert_allclose(meas, gt, rtol=0.01)


def test_gt_depth_matches_stereo_with_highlights(tube: SyntheticStereoSource) -> None:
    left, right, depth = tube.render(0)
    meas, gt = _stereo_vs_gt(left, right, depth, tube.rig)
    assert len(meas) >= 20
    # Highlights move between the views, so only the median must agree (0.3 %).
    np.testing.assert_allclose(np.median(meas / gt), 1.0, atol=0.003)


def test_plane_depth_is_analytic() -> None:
    src = SyntheticStereoSource(scene="plane", n_frames=10, width=160, height=120, atlas_width=768)
    for i in (0, 7):
        depth = src.depth(i)
        T = src.poses[i]
        cam = src.rig.left
        u, v = np.meshgrid(np.arange(cam.width), np.arange(cam.height))
        xy = undistort_points(cam, np.stack([u.ravel(), v.ravel()], axis=1))
        rays = np.concatenate([xy, np.ones((len(xy), 1))], axis=1)
        # Ray/plane z = 0.05 m (world) intersection: t such that (o + t R ray)_z = 0.05.
        dz = rays @ T[2, :3]
        z = (0.05 - T[2, 3]) / dz
        np.testing.assert_allclose(depth.ravel(), z, rtol=1e-4)


def test_ground_truth_shapes_and_rotations(tube: SyntheticStereoSource) -> None:
    ts, poses = tube.ground_truth()
    assert ts.shape == (40,) and poses.shape == (40, 4, 4)
    np.testing.assert_allclose(np.diff(ts), 1 / 25.0, atol=1e-12)
    R = poses[:, :3, :3]
    np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape),
                               atol=1e-9)  # fmt: skip
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-9)
    np.testing.assert_allclose(poses[:, 3], np.broadcast_to([0, 0, 0, 1.0], (40, 4)))
    step = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    assert np.all(step < 0.001), "smooth motion: < 1 mm per frame"


def test_protocol_and_frames(tube: SyntheticStereoSource) -> None:
    assert isinstance(tube, FrameSource)
    assert tube.mode == "stereo" and isinstance(tube.calibration, StereoRig)
    np.testing.assert_allclose(tube.calibration.baseline, 0.005, rtol=0.01)
    fr = next(iter(tube))
    assert fr.index == 0 and fr.timestamp == 0.0
    assert fr.image.shape == (480, 640, 3) and fr.image.dtype == np.uint8
    assert fr.right is not None and fr.right.shape == (480, 640, 3)
    d = tube.depth(0)
    assert d.shape == (480, 640) and d.dtype == np.float32
    assert 0.02 < np.nanmin(d) and np.nanmax(d) < 0.12


def test_mono_mode() -> None:
    src = SyntheticStereoSource(mono=True, n_frames=3, width=160, height=120, atlas_width=768)
    assert src.mode == "mono" and isinstance(src.calibration, CameraModel)
    frames = list(src)
    assert len(frames) == len(src) == 3
    assert all(f.right is None and f.image.shape == (120, 160, 3) for f in frames)


def test_determinism_per_seed() -> None:
    kw = dict(n_frames=5, width=160, height=120, atlas_width=768)
    a, b, c = (SyntheticStereoSource(seed=s, **kw) for s in (0, 0, 1))
    la, ra, da = a.render(4)
    lb, rb, db = b.render(4)
    np.testing.assert_array_equal(la, lb)
    np.testing.assert_array_equal(ra, rb)
    np.testing.assert_array_equal(da, db)
    np.testing.assert_array_equal(a.poses, b.poses)
    lc, _, _ = c.render(4)
    assert np.mean(np.abs(la.astype(float) - lc)) > 10.0
    assert np.abs(a.poses - c.poses).max() > 1e-3


def test_loop_trajectory_returns_to_start() -> None:
    src = SyntheticStereoSource(loop=True, n_frames=50, width=160, height=120, atlas_width=768)
    np.testing.assert_allclose(src.poses[-1], src.poses[0], atol=1e-9)
    moved = np.linalg.norm(src.poses[:, :3, 3] - src.poses[0, :3, 3], axis=1).max()
    assert moved > 0.01


def _ncc(a: np.ndarray, b: np.ndarray) -> float:
    a, b = a - a.mean(), b - b.mean()
    return float((a * b).sum() / np.sqrt((a * a).sum() * (b * b).sum() + 1e-12))


def test_photo_consistency_with_gt_poses(tube: SyntheticStereoSource) -> None:
    i, j = 0, 39
    gi, gj = _grey(tube.render(i)[0]), _grey(tube.render(j)[0])
    di, dj = tube.depth(i), tube.depth(j)
    cam = tube.rig.left
    rng = np.random.default_rng(1)
    uv = np.stack([rng.uniform(40, 600, 200), rng.uniform(40, 440, 200)], axis=1)
    z = cv2.remap(di, uv[:, :1].astype(np.float32), uv[:, 1:].astype(np.float32),
                  cv2.INTER_LINEAR)[:, 0]  # fmt: skip
    xy = undistort_points(cam, uv)
    X_i = np.concatenate([xy, np.ones((len(xy), 1))], axis=1) * z[:, None]
    # Camera i -> world -> camera j with the GT poses, then through the distorted model.
    T_j_i = pose_inverse(tube.poses[j]) @ tube.poses[i]
    X_j = X_i @ T_j_i[:3, :3].T + T_j_i[:3, 3]
    uv_j = project_distorted(cam, X_j)
    good, shifted = [], []
    for (u, v), (u2, v2), zj in zip(uv, uv_j, X_j[:, 2], strict=True):
        if not (20 < u2 < 620 and 20 < v2 < 460):
            continue
        if abs(dj[int(round(v2)), int(round(u2))] - zj) > 0.002 * zj:  # occluded in frame j
            continue
        p = cv2.getRectSubPix(gi, (15, 15), (float(u), float(v)))
        if p.std() < 4:
            continue
        good.append(_ncc(p, cv2.getRectSubPix(gj, (15, 15), (float(u2), float(v2)))))
        shifted.append(_ncc(p, cv2.getRectSubPix(gj, (15, 15), (float(u2) + 4, float(v2)))))
    assert len(good) > 50
    # The same surface texture lands at the GT-projected pixel; 4 px off it decorrelates.
    assert np.median(good) > 0.85
    assert np.median(shifted) < np.median(good) - 0.3


# ---------------------------------------------------------------- the committed recording


def test_recording_files() -> None:
    names = ["left.mp4", "right.mp4", "calib.yaml", "timestamps.txt", "groundtruth.tum",
             "depth_gt.npz", "meta.json"]  # fmt: skip
    for n in names:
        assert (REC / n).is_file(), n
    total = sum((REC / n).stat().st_size for n in names)
    assert total < 20e6
    meta = json.loads((REC / "meta.json").read_text())
    N = meta["n_frames"]
    ts = np.loadtxt(REC / "timestamps.txt")
    assert ts.shape == (N,)
    np.testing.assert_allclose(np.diff(ts), 1.0 / meta["fps"], atol=1e-6)
    for n in ("left.mp4", "right.mp4"):
        cap = cv2.VideoCapture(str(REC / n))
        assert int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)) == 640
        assert int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)) == 480
        count = 0
        while cap.grab():
            count += 1
        assert count == N
    lines = (REC / "groundtruth.tum").read_text().splitlines()
    assert lines[0].startswith("#") and len(lines) == N + 1
    gt = np.array([[float(x) for x in ln.split()] for ln in lines[1:]])
    assert gt.shape == (N, 8)
    np.testing.assert_allclose(gt[:, 0], ts, atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(gt[:, 4:], axis=1), 1.0, atol=1e-6)
    dz = np.load(REC / "depth_gt.npz")
    assert dz["depth"].dtype == np.float32 and dz["depth"].shape == (len(dz["frames"]), 480, 640)
    assert dz["frames"][0] == 0 and dz["frames"].max() < N


def _read_calib(path: Path) -> StereoRig:
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    assert fs.getNode("unit").string() == "mm"
    w, h = int(fs.getNode("image_width").real()), int(fs.getNode("image_height").real())
    m = {k: fs.getNode(k).mat() for k in ("K1", "D1", "K2", "D2", "R", "T")}
    fs.release()
    return StereoRig(
        left=CameraModel(K=m["K1"], D=m["D1"].ravel(), width=w, height=h),
        right=CameraModel(K=m["K2"], D=m["D2"].ravel(), width=w, height=h),
        R=m["R"],
        T=m["T"].ravel() / 1000.0,
    )


def test_recording_depth_matches_its_video_and_calib() -> None:
    rig = _read_calib(REC / "calib.yaml")
    np.testing.assert_allclose(rig.baseline, 0.005, rtol=0.01)
    dz = np.load(REC / "depth_gt.npz")
    k = 1
    frame = int(dz["frames"][k])
    imgs = []
    for n in ("left.mp4", "right.mp4"):
        cap = cv2.VideoCapture(str(REC / n))
        for _ in range(frame + 1):  # decode sequentially (seeking in H.264 may be inexact)
            ok, img = cap.read()
            assert ok
        imgs.append(img)
    meas, gt = _stereo_vs_gt(imgs[0], imgs[1], dz["depth"][k], rig)
    assert len(meas) >= 20
    # After H.264 and with highlights: median within 0.3 %, 90 % of points within 2 %.
    err = np.abs(meas / gt - 1.0)
    np.testing.assert_allclose(np.median(meas / gt), 1.0, atol=0.003)
    assert np.mean(err < 0.02) >= 0.9


def test_recording_matches_generator() -> None:
    meta = json.loads((REC / "meta.json").read_text())
    # Geometry and trajectory do not depend on the texture resolution: a tiny atlas suffices.
    src = SyntheticStereoSource(seed=meta["seed"], n_frames=meta["n_frames"], atlas_width=256)
    gt = np.loadtxt(REC / "groundtruth.tum")
    _, poses = src.ground_truth()
    np.testing.assert_allclose(gt[:, 1:4], poses[:, :3, 3], atol=1e-8)
    dz = np.load(REC / "depth_gt.npz")
    for k in (0, len(dz["frames"]) - 1):
        np.testing.assert_allclose(src.depth(int(dz["frames"][k])), dz["depth"][k], rtol=1e-6)
