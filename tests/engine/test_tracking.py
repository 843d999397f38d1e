"""Tracking primitives on synthetic images and points with known truth."""

from __future__ import annotations

import cv2
import numpy as np

from engine.camera import pose_inverse, project, transform_points
from engine.config import KeyframeConfig, TrackingConfig
from engine.slam import tracking as trk

K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])


def _texture(seed: int = 0, shape=(480, 640)) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = rng.uniform(0, 255, (shape[0] // 4, shape[1] // 4)).astype(np.float32)
    img = cv2.resize(img, (shape[1], shape[0]), interpolation=cv2.INTER_CUBIC)
    return np.clip(cv2.GaussianBlur(img, (0, 0), 1.5), 0, 255).astype(np.uint8)


def _shift(img: np.ndarray, dx: float, dy: float) -> np.ndarray:
    M = np.float32([[1, 0, dx], [0, 1, dy]])
    return cv2.warpAffine(
        img, M, (img.shape[1], img.shape[0]), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT
    )


def test_klt_recovers_a_known_shift():
    cfg = TrackingConfig()
    a = _texture()
    b = _shift(a, 3.4, -2.2)
    pts = trk.detect_features(a, None, np.zeros((0, 2), np.float32), 300, cfg)
    assert len(pts) > 150
    inner = (pts[:, 0] > 30) & (pts[:, 0] < 610) & (pts[:, 1] > 30) & (pts[:, 1] < 450)
    q, ok = trk.track_klt(a, b, pts[inner], cfg)
    assert ok.mean() > 0.95
    np.testing.assert_allclose(q[ok] - pts[inner][ok], [[3.4, -2.2]] * int(ok.sum()), atol=0.1)


def test_detect_respects_mask_and_existing_features():
    cfg = TrackingConfig(min_distance_px=10)
    a = _texture(1)
    mask = np.zeros_like(a)
    mask[:, :320] = 255
    existing = np.array([[100.0, 100.0]], np.float32)
    pts = trk.detect_features(a, mask, existing, 500, cfg)
    assert len(pts) > 50
    assert pts[:, 0].max() < 320
    assert np.linalg.norm(pts - existing, axis=1).min() >= 9.5


def test_stereo_match_recovers_disparity_with_a_rough_guess():
    cfg = TrackingConfig()
    left = _texture(2)
    right = _shift(left, -37.25, 0.0)  # every pixel has disparity 37.25 px
    pts = trk.detect_features(left, None, np.zeros((0, 2), np.float32), 300, cfg)
    pts = pts[(pts[:, 0] > 80) & (pts[:, 0] < 600) & (pts[:, 1] > 30) & (pts[:, 1] < 450)]
    d, ok = trk.stereo_match(left, right, pts, np.full(len(pts), 30.0, np.float32), cfg)
    assert ok.mean() > 0.9
    np.testing.assert_allclose(d[ok], 37.25, atol=0.1)


def _pose(rx: float, ty: float, tz: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.array([rx, 0.02, -0.01]))[0]
    T[:3, 3] = [0.002, ty, tz]
    return T


def test_pnp_recovers_pose_with_outliers():
    rng = np.random.default_rng(3)
    P = rng.uniform([-0.03, -0.02, 0.03], [0.03, 0.02, 0.08], (300, 3))
    T_true = _pose(0.05, -0.003, 0.004)
    uv = project(K, transform_points(pose_inverse(T_true), P)).astype(np.float32)
    uv += rng.normal(0, 0.3, uv.shape).astype(np.float32)
    uv[:40] += rng.uniform(20, 60, (40, 2)).astype(np.float32)  # 13 % gross outliers
    T, inl = trk.solve_pnp(P, uv, K, np.eye(4), TrackingConfig())
    assert T is not None
    assert not inl[:40].any() and inl[40:].mean() > 0.95
    np.testing.assert_allclose(T[:3, 3], T_true[:3, 3], atol=2e-4)
    assert trk.rotation_angle_deg(T[:3, :3].T @ T_true[:3, :3]) < 0.1


def test_pnp_refuses_too_few_points():
    P = np.random.default_rng(4).uniform(0.02, 0.05, (5, 3))
    T, inl = trk.solve_pnp(P, np.zeros((5, 2), np.float32), K, np.eye(4), TrackingConfig())
    assert T is None and not inl.any()


def test_keyframe_decision():
    cfg = KeyframeConfig(
        min_tracked_ratio=0.6, max_translation_m=0.004, max_rotation_deg=5, max_interval_frames=15
    )
    still = np.eye(4)
    assert trk.need_keyframe(still, 0, 0, 1, cfg)  # no keyframe yet
    assert not trk.need_keyframe(still, 90, 100, 3, cfg)
    assert trk.need_keyframe(still, 50, 100, 3, cfg)  # overlap lost
    moved = np.eye(4)
    moved[0, 3] = 0.005
    assert trk.need_keyframe(moved, 90, 100, 3, cfg)  # parallax
    turned = np.eye(4)
    turned[:3, :3] = cv2.Rodrigues(np.array([0.0, np.radians(6), 0]))[0]
    assert trk.need_keyframe(turned, 90, 100, 3, cfg)
    assert trk.need_keyframe(still, 90, 100, 15, cfg)  # interval


def test_local_map_bookkeeping():
    m = trk.LocalMap.empty()
    ids = m.add(np.ones((3, 3)), np.zeros((3, 2), np.float32))
    np.testing.assert_array_equal(ids, [0, 1, 2])
    m.keep_tracks(m.track_uv + 1, np.array([True, False, True]))
    np.testing.assert_array_equal(m.track_ids, [0, 2])
    m.prune(set())
    assert set(m.positions) == {0, 2}
    np.testing.assert_allclose(m.world_points(np.array([2])), [[1, 1, 1]])
