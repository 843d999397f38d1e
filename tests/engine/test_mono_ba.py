"""Windowed monocular BA: convergence from perturbed poses and points to the true scene, in the
caller and in the child-process worker (the same solution through the pipe), and the worker's
failure path."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from engine.slam.mono.ba import windowed_ba
from engine.slam.mono.ba_worker import BAWorker


def _problem(seed: int = 0, n_kf: int = 6, n_pts: int = 400):
    """A camera moving sideways past points 1-2 m away; exact observations, then the
    non-fixed poses and every point perturbed."""
    rng = np.random.default_rng(seed)
    K = np.array([[400.0, 0, 320], [0, 400.0, 240], [0, 0, 1]])
    P = rng.uniform([-0.8, -0.6, 1.0], [0.8, 0.6, 2.0], (n_pts, 3))
    truth, obs = {}, []
    for k in range(n_kf):
        T = np.eye(4)
        T[:3, :3] = Rotation.from_euler("xyz", rng.normal(0, 2, 3), degrees=True).as_matrix()
        T[:3, 3] = [0.05 * k, 0.01 * np.sin(k), 0.0]
        truth[k] = T
        c = (P - T[:3, 3]) @ T[:3, :3]
        q = c @ K.T
        uv = q[:, :2] / q[:, 2:3]
        for j in np.flatnonzero((uv[:, 0] > 0) & (uv[:, 0] < 640) & (uv[:, 1] > 0)):
            obs.append((k, int(j), float(uv[j, 0]), float(uv[j, 1])))
    fixed = {0, 1}
    poses = {}
    for k, T in truth.items():
        T = T.copy()
        if k not in fixed:
            T[:3, :3] = Rotation.from_rotvec(rng.normal(0, 0.01, 3)).as_matrix() @ T[:3, :3]
            T[:3, 3] += rng.normal(0, 0.005, 3)
        poses[k] = T
    points = {j: P[j] + rng.normal(0, 0.02, 3) for j in range(n_pts)}
    return dict(poses=poses, points=points, obs=obs, K=K, fixed=fixed, iterations=15), truth, P


def _pose_errors(poses, truth):
    dt = max(np.linalg.norm(poses[k][:3, 3] - truth[k][:3, 3]) for k in truth)
    dr = max(
        np.degrees(Rotation.from_matrix(poses[k][:3, :3].T @ truth[k][:3, :3]).magnitude())
        for k in truth
    )
    return dt, dr


def test_ba_converges_from_perturbed_poses():
    problem, truth, P = _problem()
    dt0, dr0 = _pose_errors(problem["poses"], truth)
    poses, points, inlier = windowed_ba(**problem)
    dt, dr = _pose_errors(poses, truth)
    assert dt0 > 3e-3 and dr0 > 0.3  # the start really is off
    assert dt < 1e-4 and dr < 0.01, f"pose error after BA {dt:.2e} m, {dr:.4f} deg"
    err = max(np.linalg.norm(points[j] - P[j]) for j in points)
    assert err < 1e-3, f"point error after BA {err:.2e} m"
    assert inlier.all()


def test_worker_process_returns_the_same_solution():
    problem, truth, _ = _problem(seed=3)
    local = windowed_ba(**problem)
    worker = BAWorker()
    try:
        fut = worker.submit(problem)
        # The child is still starting (importing gtsam): a second problem is refused.
        assert worker.busy
        with pytest.raises(RuntimeError, match="already in flight"):
            worker.submit(problem)
        poses, points, inlier = fut.result(timeout=120)
        assert not worker.in_process  # it really ran in the child
        # A second problem on the same process.
        poses2, _, _ = worker.submit(problem).result(timeout=120)
    finally:
        worker.close()
    for k in truth:
        np.testing.assert_allclose(poses[k], local[0][k], atol=1e-9)
        np.testing.assert_allclose(poses2[k], local[0][k], atol=1e-9)
    for j in local[1]:
        np.testing.assert_allclose(points[j], local[1][j], atol=1e-9)
    np.testing.assert_array_equal(inlier, local[2])


def test_problem_packing_for_the_pipe_is_exact():
    from engine.slam.mono.ba_worker import pack_problem, unpack_problem

    problem, _, _ = _problem(seed=4)
    back = unpack_problem(pack_problem(problem))
    assert back.keys() == problem.keys()
    assert back["obs"] == list(problem["obs"])  # same ids (int) and pixels, same order
    assert all(type(k) is int and type(j) is int for k, j, _, _ in back["obs"])
    for key in ("poses", "points"):
        assert list(back[key]) == list(problem[key])
        for i, v in problem[key].items():
            np.testing.assert_array_equal(back[key][i], v)


def test_worker_death_is_reported_and_the_next_problem_solved():
    problem, truth, _ = _problem(seed=5, n_kf=4, n_pts=100)
    worker = BAWorker()
    try:
        fut = worker.submit(problem)
        worker._proc.kill()
        # The pending problem fails loudly (the engine keeps its estimates) ...
        with pytest.raises(RuntimeError, match="BA worker process ended"):
            fut.result(timeout=60)
        # ... and the next one is solved by a new child, even when the OS has not reaped the
        # dead one yet (its poll() still says running: a race seen under load).
        worker._proc.poll = lambda: None
        poses, _, _ = worker.submit(problem).result(timeout=120)
    finally:
        worker.close()
    dt, _ = _pose_errors(poses, truth)
    assert dt < 1e-4


def test_outlier_observations_are_flagged():
    problem, truth, _ = _problem(seed=9)
    obs = list(problem["obs"])
    bad = [5, 50, 500]
    for i in bad:
        k, j, u, v = obs[i]
        obs[i] = (k, j, u + 25.0, v - 20.0)  # 32 px off
    problem["obs"] = obs
    _, _, inlier = windowed_ba(**problem)
    assert not inlier[bad].any()
    assert inlier.sum() >= len(obs) - len(bad) - 5  # the rest (nearly all) stay inliers
