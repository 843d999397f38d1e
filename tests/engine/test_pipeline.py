"""Engine.step on the embedded recording (real decoder, known truth): landmarks, poses, depth."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from engine.camera import pose_inverse, project_distorted, transform_points
from engine.config import Config
from engine.errors import FrameError, InputError, TrackingError
from engine.eval.trajectory import evaluate
from engine.slam.mapper import resolve_fusion_scale
from engine.slam.pipeline import Engine
from engine.types import DepthMap, Frame
from frontends.sources.recording import RecordingSource
from frontends.sources.registry import DEFAULT_RECORDING
from frontends.sources.sim.synthetic import SyntheticStereoSource

N = 60


@pytest.fixture(scope="module")
def run():
    src = RecordingSource(DEFAULT_RECORDING)
    cfg = Config.load(None, "stereo")
    cfg.run.async_backend = False  # deterministic: depth and fusion in the caller
    eng = Engine(cfg, src.calibration)
    results = [eng.step(f) for f in itertools.islice(src, N)]
    rec = eng.finish()
    return src, eng, results, rec


def test_landmarks_lie_on_the_true_surface(run):
    src, eng, _, _ = run
    gt = src.gt_depth()[0]
    cam = src.calibration.left
    ids = np.array(sorted(eng.map.positions))
    P = eng.map.world_points(ids)
    # World = camera 0, so project with the true left camera and compare depths.
    uv = np.round(project_distorted(cam, P)).astype(int)
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cam.height)
    inside &= P[:, 2] > 0
    z_gt = gt[uv[inside, 1], uv[inside, 0]]
    ok = np.isfinite(z_gt)
    assert ok.sum() > 100
    rel = np.abs(P[inside][ok, 2] - z_gt[ok]) / z_gt[ok]
    assert np.median(rel) < 0.005 and np.percentile(rel, 90) < 0.03


def test_poses_follow_the_ground_truth(run):
    src, eng, results, _ = run
    t, P = eng.trajectory()
    tg, Pg = src.ground_truth()
    ev = evaluate(t, P, tg[:N], Pg[:N], align="se3")
    assert ev["n_matched"] == N
    assert ev["ate_percent"] < 0.5
    assert all(r.tracked for r in results)
    assert sum(r.keyframe is not None for r in results) >= 3
    # Without alignment too: world = the first camera (GT expressed relative to its frame 0).
    T0 = pose_inverse(Pg[0])
    err = [np.linalg.norm(P[i][:3, 3] - (T0 @ Pg[i])[:3, 3]) for i in range(N)]
    assert max(err) < 0.0005


def test_keyframe_depth_matches_gt_depth(run):
    src, eng, results, _ = run
    gt = src.gt_depth()
    kf = next(r for r in results if r.keyframe is not None and r.keyframe.frame_index in gt)
    dm = next(
        r.depth for r in results if r.depth is not None and r.depth_keyframe.id == kf.keyframe.id
    )
    h, w = dm.depth.shape
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    ok = np.isfinite(dm.depth)
    z = dm.depth[ok].astype(np.float64)
    Pd = np.stack(
        [(u[ok] - dm.K[0, 2]) / dm.K[0, 0] * z, (v[ok] - dm.K[1, 2]) / dm.K[1, 1] * z, z], 1
    )
    Pc = transform_points(np.eye(4), Pd @ dm.R_cam_depth.T)
    uv = np.round(project_distorted(src.calibration.left, Pc)).astype(int)
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    g = gt[kf.keyframe.frame_index][uv[inside, 1], uv[inside, 0]]
    good = np.isfinite(g)
    rel = np.abs(Pc[inside][good, 2] - g[good]) / g[good]
    assert ok.mean() > 0.8  # dense
    assert rel.mean() < 0.01  # the target: MAE at most 1 % of depth


def test_fused_mesh_lies_on_the_true_surface_and_memory_is_bounded(run):
    """Every vertex of the fused mesh against the rendered scene's own surface (the recording is
    SyntheticStereoSource seed 0): measured median 0.114 mm, 90th percentile 0.359 mm over
    12659 vertices; bounds with a 30-40 % margin."""
    src, eng, _, rec = run
    V, F, _ = rec.mesh
    assert len(F) > 1000
    # The engine's world is camera 0; the scene's world is the ground truth's.
    T0 = src.ground_truth()[1][0]
    scene = SyntheticStereoSource(seed=0, n_frames=250, scene="tube", atlas_width=256)
    np.testing.assert_allclose(scene.ground_truth()[1][0], T0, atol=1e-6)  # the same scene
    d = scene.renderer.surface_distance(V @ T0[:3, :3].T + T0[:3, 3])
    assert np.median(d) < 0.00015 and np.percentile(d, 90) < 0.0005, np.percentile(d, [50, 90])
    assert len(eng.graph.window) <= eng.cfg.pose_graph.window_keyframes
    assert not eng.mapper.pending  # finish() fused every keyframe


def test_bad_frames_are_named():
    src = RecordingSource(DEFAULT_RECORDING)
    eng = Engine(Config.load(None, "stereo"), src.calibration)
    img = np.zeros((240, 320, 3), np.uint8)
    with pytest.raises(FrameError, match="frame 7.*320x240.*640x480"):
        eng.step(Frame(index=7, timestamp=0.0, image=img, right=img))
    good = np.zeros((480, 640, 3), np.uint8)
    with pytest.raises(FrameError, match="right image"):
        eng.step(Frame(index=8, timestamp=0.0, image=good))
    with pytest.raises(InputError, match="stereo calibration"):
        Engine(Config.load(None, "stereo"), src.calibration.left)


def _black(index: int, t: float) -> Frame:
    z = np.zeros((480, 640, 3), np.uint8)
    return Frame(index=index, timestamp=t, image=z, right=z)


def test_black_frames_are_lost_not_a_crash():
    """Black frames before the scene: lost, no keyframe, no pose; the auto mask waits for the
    first lit frame; world = the first tracked camera. Black frames mid-run: lost, then the
    engine tracks again."""
    src = RecordingSource(DEFAULT_RECORDING)
    cfg = Config.load(None, "stereo")
    cfg.run.async_backend = False
    eng = Engine(cfg, src.calibration)
    real = list(itertools.islice(src, 40))
    dt = real[1].timestamp - real[0].timestamp
    head = [eng.step(_black(i, real[0].timestamp - (6 - i) * dt)) for i in range(6)]
    assert not any(r.tracked or r.keyframe is not None for r in head)
    assert eng.tracking_losses == 6 and not eng.kf_times and not eng.frame_refs
    body = [eng.step(f) for f in real[:30]]
    assert all(r.tracked for r in body) and body[0].keyframe is not None
    t, P = eng.trajectory()
    tg, Pg = src.ground_truth()
    np.testing.assert_allclose(t, tg[:30])  # the black frames have no pose
    T0 = pose_inverse(Pg[0])  # world = camera of the first lit frame
    err = [np.linalg.norm(P[i][:3, 3] - (T0 @ Pg[i])[:3, 3]) for i in range(30)]
    assert max(err) < 0.0005
    # A black gap mid-run: every black frame is lost and makes no keyframe; tracking resumes.
    gap = [eng.step(_black(100 + i, real[29].timestamp + (i + 1) * dt / 8)) for i in range(4)]
    assert not any(r.tracked or r.keyframe is not None for r in gap)
    tail = [eng.step(f) for f in real[30:]]
    assert tail[0].keyframe is not None and all(r.tracked for r in tail[1:])
    assert eng.tracking_losses == 10


def test_a_source_that_never_shows_features_is_refused():
    src = RecordingSource(DEFAULT_RECORDING)
    cfg = Config.load(None, "stereo")
    cfg.run.async_backend = False
    eng = Engine(cfg, src.calibration)
    n = cfg.tracking.max_black_frames
    for i in range(n - 1):
        assert not eng.step(_black(i, i / 25)).tracked
    with pytest.raises(TrackingError, match=f"frame {n - 1}: no trackable features in {n} frames"):
        eng.step(_black(n - 1, (n - 1) / 25))


def test_fusion_depth_limit_takes_the_surface_not_the_far_outliers() -> None:
    """The automatic depth limit reaches a keyframe's own far surface (99.9 % of its depth) but
    not the long tail of far outliers small disparities give (a chessboard pair: 99th
    percentile 31 m at a 1 m median made a Poisson surface of nothing)."""
    rng = np.random.default_rng(0)
    K = np.array([[500.0, 0, 160], [0, 500, 120], [0, 0, 1]])
    near = rng.uniform(0.05, 0.19, (240, 320)).astype(np.float32)  # median 0.12, far end 1.6 x
    cfg = Config().fusion
    limit = resolve_fusion_scale(cfg, DepthMap(near, np.ones_like(near), K)).max_depth_m
    assert limit >= np.percentile(near, 99.9) and limit == pytest.approx(2.5 * np.median(near))
    wide = near.copy()
    wide[:, :8] = np.linspace(0.2, 0.4, 240)[:, None]  # 2.5 % of the map at 1.7-3.3 x the median
    limit = resolve_fusion_scale(cfg, DepthMap(wide, np.ones_like(wide), K)).max_depth_m
    assert limit == pytest.approx(np.percentile(wide, 99.9))
    tail = near.copy()
    tail.ravel()[rng.choice(tail.size, tail.size // 50, replace=False)] = 40.0  # 2 % at 40 m
    limit = resolve_fusion_scale(cfg, DepthMap(tail, np.ones_like(tail), K)).max_depth_m
    assert limit == pytest.approx(4.0 * np.median(tail))
