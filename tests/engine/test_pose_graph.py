"""The sliding-window bundle adjustment on a synthetic stereo scene with known poses/landmarks."""

from __future__ import annotations

import numpy as np

from engine.camera import pose_inverse, transform_points
from engine.config import PoseGraphConfig
from engine.slam.pose_graph import PoseGraph, StereoObservation

FX = FY = 500.0
CX, CY, B = 320.0, 240.0, 0.005


def _pose(k: int) -> np.ndarray:
    a = 0.015 * k
    T = np.eye(4)
    T[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
    T[:3, 3] = [0.0008 * k, 0.0003 * k, 0.0006 * k]
    return T


def _observe(T, pts, rng, noise_px):
    Pc = transform_points(pose_inverse(T), pts)
    z = Pc[:, 2]
    ul = FX * Pc[:, 0] / z + CX
    ur = FX * (Pc[:, 0] - B) / z + CX
    v = FY * Pc[:, 1] / z + CY
    vis = (z > 0.01) & (ul > 0) & (ul < 640) & (ur > 0) & (v > 0) & (v < 480)
    ids = np.nonzero(vis)[0]
    n = rng.normal(0, noise_px, (len(ids), 3))
    return StereoObservation(ids, ul[ids] + n[:, 0], ur[ids] + n[:, 1], v[ids] + n[:, 2])


def test_window_recovers_poses_from_perturbed_guesses():
    rng = np.random.default_rng(1)
    pts = rng.uniform([-0.04, -0.03, 0.03], [0.06, 0.03, 0.09], (1500, 3))
    cfg = PoseGraphConfig(window_keyframes=6)
    pg = PoseGraph(cfg, FX, FY, CX, CY, B)
    guess_err, final_err, sizes = [], [], []
    for k in range(30):
        T = _pose(k)
        obs = _observe(T, pts, rng, 0.3)
        guess = T.copy()
        if k:
            guess[:3, 3] += rng.normal(0, 0.001, 3)  # 1 mm perturbation of the tracking guess
        new = {
            int(j): pts[j] + rng.normal(0, 0.0005, 3)
            for j in obs.landmark_ids
            if int(j) not in pg.landmarks
        }
        poses, _ = pg.add_keyframe(k, guess, obs, new)
        sizes.append(len(pg.window))
        guess_err.append(np.linalg.norm(guess[:3, 3] - T[:3, 3]))
        final_err.append(np.linalg.norm(poses[k][:3, 3] - T[:3, 3]))
    assert pg.failures == 0
    # The stereo factors pull each keyframe far closer to the truth than its 1 mm guess.
    assert np.mean(final_err[1:]) < 0.25 * np.mean(guess_err[1:])
    assert max(final_err) < 0.0006
    # The window stays bounded, and so do the landmarks it holds.
    assert max(sizes) == cfg.window_keyframes
    assert len(pg.records) == cfg.window_keyframes
    cov = pg.marginal_covariance(pg.window[-1])
    assert cov.shape == (6, 6) and np.all(np.linalg.eigvalsh(cov) > 0)


def test_landmarks_behind_the_camera_are_skipped():
    rng = np.random.default_rng(2)
    pts = rng.uniform([-0.02, -0.02, 0.04], [0.02, 0.02, 0.06], (300, 3))
    pg = PoseGraph(PoseGraphConfig(), FX, FY, CX, CY, B)
    obs = _observe(np.eye(4), pts, rng, 0.2)
    pg.add_keyframe(0, np.eye(4), obs, {int(j): pts[j] for j in obs.landmark_ids})
    # A second keyframe turned around: the old landmarks are behind it and must not break the
    # optimisation.
    T = np.eye(4)
    T[:3, :3] = np.diag([-1.0, 1.0, -1.0])
    bad = StereoObservation(obs.landmark_ids[:50], obs.u_left[:50], obs.u_right[:50], obs.v[:50])
    poses, _ = pg.add_keyframe(1, T, bad, {}, T_prev_curr=T)
    assert pg.failures == 0
    np.testing.assert_allclose(poses[1], T, atol=1e-6)
