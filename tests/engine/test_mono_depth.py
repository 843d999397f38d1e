"""Monocular dense depth: exact triangulation, and synthetic keyframes against GT depth."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from engine.config import MonoDepthConfig
from engine.depth.mono import Undistorter, depth_from_views, triangulate_on_rays
from engine.errors import FrameError, InputError
from frontends.sources.sim.synthetic import SyntheticStereoSource

REF = 120  # keyframe index in the synthetic sequence (mid-trajectory, the scope moving fastest)
OFFSETS = (-60, -40, -20, 20, 40, 60)  # neighbour frames: baselines about 2-6 mm at 58 mm depth


@pytest.fixture(scope="module")
def synthetic_views():
    """Undistorted keyframe, neighbours (with GT poses), K and the keyframe's GT depth."""
    src = SyntheticStereoSource(seed=0, n_frames=250, mono=True, width=320, height=240,
                                atlas_width=1024)  # fmt: skip
    und = Undistorter(src.calibration)
    _, poses = src.ground_truth()
    ref = und(src.render(REF)[0])
    views = [(und(src.render(REF + o)[0]), poses[REF + o]) for o in OFFSETS]
    gt = und(src.depth(REF), nearest=True)
    return ref, poses[REF], views, und.K, gt


def _errors(depth: np.ndarray, gt: np.ndarray) -> tuple[float, float, float, float]:
    """(density, unaligned AbsRel, median-scale-aligned MAE / mean GT depth, scale)."""
    ok = np.isfinite(depth) & np.isfinite(gt)
    e, g = depth[ok].astype(np.float64), gt[ok].astype(np.float64)
    s = float(np.median(g / e))
    return (
        ok.mean(),
        float(np.mean(np.abs(e - g) / g)),
        float(np.mean(np.abs(s * e - g)) / g.mean()),
        s,
    )


def test_triangulate_on_rays_exact():
    """Depths of random points seen from a known neighbour pose come back exactly."""
    rng = np.random.default_rng(1)
    K = np.array([[500.0, 0, 320], [0, 510.0, 240], [0, 0, 1]])
    X = np.column_stack([rng.uniform(-0.02, 0.02, 200), rng.uniform(-0.02, 0.02, 200),
                         rng.uniform(0.03, 0.08, 200)])  # fmt: skip
    T_nbr_ref = np.eye(4)
    T_nbr_ref[:3, :3] = Rotation.from_rotvec([0.05, -0.08, 0.02]).as_matrix()
    T_nbr_ref[:3, 3] = [-0.004, 0.001, 0.002]
    Xn = X @ T_nbr_ref[:3, :3].T + T_nbr_ref[:3, 3]
    uv_nbr = Xn[:, :2] / Xn[:, 2:] * [K[0, 0], K[1, 1]] + K[:2, 2]
    rays = X / X[:, 2:]
    z, sens, parallax = triangulate_on_rays(rays, uv_nbr, K, T_nbr_ref)
    np.testing.assert_allclose(z, X[:, 2], rtol=1e-9)
    # Sensitivity = |d pixel / d ln z|: compare with a finite difference of the projection.
    Xp = rays * (X[:, 2:] * 1.0001)
    Xpn = Xp @ T_nbr_ref[:3, :3].T + T_nbr_ref[:3, 3]
    uvp = Xpn[:, :2] / Xpn[:, 2:] * [K[0, 0], K[1, 1]] + K[:2, 2]
    np.testing.assert_allclose(sens, np.linalg.norm(uvp - uv_nbr, axis=1) / 1e-4, rtol=1e-3)
    c = -T_nbr_ref[:3, :3].T @ T_nbr_ref[:3, 3]
    d = X - c
    ang = np.arccos(np.sum(X * d, 1) / np.linalg.norm(X, axis=1) / np.linalg.norm(d, axis=1))
    np.testing.assert_allclose(parallax, ang, rtol=1e-6)


def test_synthetic_depth_within_3_percent(synthetic_views):
    """GT poses: depth within 3 % of GT (unaligned and scale-aligned) over most pixels."""
    ref, T_ref, views, K, gt = synthetic_views
    dm = depth_from_views(ref, T_ref, views, K, MonoDepthConfig())
    density, absrel, mae_aligned, scale = _errors(dm.depth, gt)
    assert density >= 0.45, f"density {density:.1%}"
    assert absrel <= 0.03, f"unaligned AbsRel {absrel:.2%}"
    assert mae_aligned <= 0.03, f"aligned MAE {mae_aligned:.2%} of depth"
    np.testing.assert_allclose(scale, 1.0, atol=0.01)  # metric poses give metric depth
    np.testing.assert_allclose(dm.K, K)
    np.testing.assert_array_equal(dm.R_cam_depth, np.eye(3))
    finite = np.isfinite(dm.depth)
    assert np.all((dm.confidence[finite] > 0) & (dm.confidence[finite] <= 1))
    assert np.all(dm.confidence[~finite] == 0)


def test_consistency_rejects_a_view_with_a_wrong_pose(synthetic_views):
    """One neighbour's pose shifted by 2 mm: the multi-view vote keeps the depth right, while
    that view alone is far off."""
    ref, T_ref, views, K, gt = synthetic_views
    T_bad = views[4][1].copy()
    T_bad[:3, 3] += T_bad[:3, :3] @ np.array([0.002, 0.0, 0.0])
    bad = [*views[:4], (views[4][0], T_bad), views[5]]
    lone = depth_from_views(ref, T_ref, [bad[4]], K, MonoDepthConfig())
    _, absrel_lone, _, _ = _errors(lone.depth, gt)
    assert absrel_lone > 0.05, f"the wrong view alone should be off, AbsRel {absrel_lone:.2%}"
    dm = depth_from_views(ref, T_ref, bad, K, MonoDepthConfig())
    density, absrel, _, _ = _errors(dm.depth, gt)
    assert absrel <= 0.03, f"AbsRel {absrel:.2%} with one wrong view"
    assert density >= 0.35, f"density {density:.1%}"


def test_no_parallax_gives_no_depth(synthetic_views):
    """A neighbour rendered at the keyframe's own centre (pure rotation) triangulates nothing;
    the same image given the keyframe's exact pose neither."""
    ref, T_ref, views, K, _ = synthetic_views
    T_rot = T_ref.copy()
    T_rot[:3, :3] = T_ref[:3, :3] @ Rotation.from_rotvec([0.0, 0.03, 0.0]).as_matrix()
    src = SyntheticStereoSource(seed=0, poses=T_rot[None], mono=True, width=320, height=240,
                                atlas_width=1024)  # fmt: skip
    rotated = Undistorter(src.calibration)(src.render(0)[0])
    dm = depth_from_views(ref, T_ref, [(rotated, T_rot)], K)
    assert np.isfinite(dm.depth).mean() < 0.001
    dm = depth_from_views(ref, T_ref, [(ref, T_ref)], K)
    assert not np.isfinite(dm.depth).any()


def test_mask_and_bad_input(synthetic_views):
    ref, T_ref, views, K, _ = synthetic_views
    mask = np.zeros(ref.shape[:2], np.uint8)
    mask[:, : ref.shape[1] // 2] = 255
    dm = depth_from_views(ref, T_ref, views[:3], K, mask=mask)
    assert not np.isfinite(dm.depth[:, ref.shape[1] // 2 :]).any()
    assert np.isfinite(dm.depth[:, : ref.shape[1] // 2]).mean() > 0.2
    with pytest.raises(InputError, match="at least one neighbour"):
        depth_from_views(ref, T_ref, [], K)
    with pytest.raises(FrameError, match="view 1 is 160x120"):
        depth_from_views(ref, T_ref, [(views[0][0][::2, ::2], views[0][1])], K)
    with pytest.raises(InputError, match="pose of view 1"):
        depth_from_views(ref, T_ref, [(views[0][0], np.full((4, 4), np.nan))], K)
    with pytest.raises(FrameError, match="mask is"):
        depth_from_views(ref, T_ref, views[:1], K, mask=mask[::2])
