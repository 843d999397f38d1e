"""Trajectory evaluation: synthetic trajectories with known transforms and errors, and the
evo test trajectories evaluated by evo's own python API in the same test."""

from __future__ import annotations

import json

import numpy as np
import pytest

from engine.errors import InputError
from engine.eval import trajectory as ev
from engine.geometry.align import umeyama
from tests.conftest import require_data


def _rot(rotvec) -> np.ndarray:
    """Rodrigues' formula, written out here so the tests do not rely on the code under test."""
    w = np.asarray(rotvec, dtype=np.float64)
    a = np.linalg.norm(w)
    if a == 0.0:
        return np.eye(3)
    k = w / a
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * K @ K


def _trajectory(n: int, seed: int) -> np.ndarray:
    """A smooth wavy camera path with rotating orientation, (n, 4, 4)."""
    rng = np.random.default_rng(seed)
    s = np.linspace(0, 2 * np.pi, n)
    P = np.tile(np.eye(4), (n, 1, 1))
    P[:, :3, 3] = np.stack([np.cos(s), np.sin(2 * s) * 0.5, 0.3 * s], axis=1)
    w0 = rng.normal(size=3)
    for i in range(n):
        P[i, :3, :3] = _rot(w0 + 0.4 * np.array([np.sin(s[i]), s[i], 0.2]))
    return P


def _similarity(rotvec, t, s, P):
    out = P.copy()
    R = _rot(rotvec)
    out[:, :3, 3] = s * P[:, :3, 3] @ R.T + np.asarray(t)
    out[:, :3, :3] = R @ P[:, :3, :3]
    return out


def _noise_invisible_to_umeyama(x: np.ndarray, scale: float, seed: int) -> np.ndarray:
    """Noise e with sum(e) = 0 and sum(e x_c^T) = 0: it leaves the Umeyama optimum unchanged."""
    rng = np.random.default_rng(seed)
    A = np.hstack([np.ones((len(x), 1)), x - x.mean(axis=0)])
    e = rng.normal(scale=scale, size=x.shape)
    return e - A @ np.linalg.lstsq(A, e, rcond=None)[0]


@pytest.mark.parametrize("with_scale", [False, True])
def test_umeyama_recovers_known_transform(with_scale):
    rng = np.random.default_rng(3)
    src = rng.normal(size=(40, 3))
    R_true, t_true = _rot([0.3, -1.2, 2.0]), np.array([4.0, -2.0, 0.5])
    s_true = 2.5 if with_scale else 1.0
    dst = s_true * src @ R_true.T + t_true
    R, t, s = umeyama(src, dst, with_scale=with_scale)
    np.testing.assert_allclose(R, R_true, atol=1e-9)
    np.testing.assert_allclose(t, t_true, atol=1e-9)
    np.testing.assert_allclose(s, s_true, atol=1e-9)


def test_umeyama_returns_a_rotation_for_mirrored_points():
    rng = np.random.default_rng(4)
    src = rng.normal(size=(30, 3))
    dst = src * np.array([1.0, 1.0, -1.0])  # a reflection: no rotation maps src onto dst
    R, _, _ = umeyama(src, dst)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)


def test_umeyama_rejects_collinear_points():
    x = np.outer(np.arange(5.0), [1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="degenerate"):
        umeyama(x, x + 1.0)


@pytest.mark.parametrize(("align", "scale"), [("se3", 1.0), ("sim3", 0.37)])
def test_ate_recovers_transform_and_injected_error(align, scale):
    est = _trajectory(200, seed=5)
    # Reference = known similarity of the estimate plus noise that cannot move the alignment.
    ref = _similarity([0.5, 0.1, -2.2], [1.0, 2.0, 3.0], scale, est)
    noise = _noise_invisible_to_umeyama(ref[:, :3, 3], 0.01, seed=6)
    ref[:, :3, 3] += noise
    out = ev.ate(est, ref, align=align)
    np.testing.assert_allclose(np.array(out["R"]), _rot([0.5, 0.1, -2.2]), atol=1e-9)
    np.testing.assert_allclose(out["t"], [1.0, 2.0, 3.0], atol=1e-9)
    np.testing.assert_allclose(out["scale"], scale, atol=1e-9)
    err = np.linalg.norm(noise, axis=1)  # per-pose error by construction
    np.testing.assert_allclose(out["rmse"], np.sqrt(np.mean(err**2)), rtol=1e-9)
    np.testing.assert_allclose(out["max"], err.max(), rtol=1e-9)
    np.testing.assert_allclose(out["median"], np.median(err), rtol=1e-9)
    assert out["n"] == 200


def test_ate_without_alignment_is_plain_position_error():
    ref = _trajectory(50, seed=7)
    est = ref.copy()
    est[:, :3, 3] += np.array([0.03, -0.04, 0.0])  # 5 cm offset everywhere
    out = ev.ate(est, ref, align="none")
    np.testing.assert_allclose([out["rmse"], out["min"], out["std"]], [0.05, 0.05, 0.0], atol=1e-12)
    # Rigid alignment removes a constant offset entirely.
    assert ev.ate(est, ref, align="se3")["rmse"] < 1e-12


def test_rpe_by_hand():
    # Reference: pure translations; estimate: same positions, yaw a_i about z.
    rng = np.random.default_rng(8)
    n = 30
    q = np.cumsum(rng.normal(scale=0.1, size=(n, 3)), axis=0)
    a = np.cumsum(rng.normal(scale=0.02, size=n))
    ref = np.tile(np.eye(4), (n, 1, 1))
    ref[:, :3, 3] = q
    est = ref.copy()
    est[:, :3, :3] = np.stack([_rot([0, 0, ai]) for ai in a])
    # E = [Rz(a_j - a_i) | Rz(-a_i)(q_j - q_i) - (q_j - q_i)] for a pair (i, j).
    for delta, all_pairs in [(1, False), (3, False), (2, True)]:
        starts = range(n - delta) if all_pairs else range(0, n - delta, delta)
        pairs = [(i, i + delta) for i in starts]
        te = [np.linalg.norm(_rot([0, 0, -a[i]]) @ (q[j] - q[i]) - (q[j] - q[i])) for i, j in pairs]
        re = [np.degrees(abs(a[j] - a[i])) for i, j in pairs]
        out = ev.rpe(est, ref, delta=delta, all_pairs=all_pairs)
        assert out["n_pairs"] == len(pairs)
        np.testing.assert_allclose(out["trans_rmse"], np.sqrt(np.mean(np.square(te))), rtol=1e-9)
        np.testing.assert_allclose(out["rot_rmse_deg"], np.sqrt(np.mean(np.square(re))), rtol=1e-9)
        np.testing.assert_allclose(out["rot_deg"]["max"], max(re), rtol=1e-9)


def test_rpe_is_zero_for_a_rigidly_moved_copy():
    ref = _trajectory(60, seed=9)
    est = _similarity([1.0, 2.0, 0.5], [5.0, 0.0, -1.0], 1.0, ref)
    out = ev.rpe(est, ref, delta=4, all_pairs=True)
    assert out["trans_rmse"] < 1e-12 and out["rot_rmse_deg"] < 1e-9


def test_rpe_pairs_in_metres():
    # Straight line, 0.125 m a step (exact in binary): delta 0.5 m = 4 steps.
    P = np.tile(np.eye(4), (13, 1, 1))
    P[:, 0, 3] = 0.125 * np.arange(13)
    np.testing.assert_array_equal(ev.rpe_pairs(P, 0.5, "m"), [[0, 4], [4, 8], [8, 12]])
    np.testing.assert_array_equal(ev.rpe_pairs(P, 0.5, "m", all_pairs=True)[:2], [[0, 4], [1, 5]])
    assert len(ev.rpe_pairs(P, 0.5, "m", all_pairs=True)) == 9
    np.testing.assert_array_equal(ev.rpe_pairs(P, 5, "frames"), [[0, 5], [5, 10]])


def test_path_length_of_a_square():
    P = np.tile(np.eye(4), (5, 1, 1))
    P[:, :3, 3] = [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 0]]
    np.testing.assert_allclose(ev.path_length(P), 4.0)


def test_associate_jittered_timestamps():
    rng = np.random.default_rng(10)
    t_ref = np.arange(300) / 30.0
    picked = np.sort(rng.choice(300, size=100, replace=False))
    t_est = t_ref[picked] + rng.uniform(-0.005, 0.005, size=100)
    # Stamps half-way between two reference frames (16.7 ms from both) must stay unmatched.
    lone = (np.arange(5) * 37 + 0.5) / 30.0
    t_all = np.concatenate([t_est, lone])
    perm = rng.permutation(len(t_all))  # unsorted input
    pairs = ev.associate(t_all[perm], t_ref, max_diff=0.01)
    got = dict(zip(perm[pairs[:, 0]], pairs[:, 1], strict=True))
    assert got == dict(zip(range(100), picked, strict=True))


def test_associate_is_one_to_one():
    t_ref = np.array([0.0, 1.0])
    t_est = np.array([0.004, 0.001, 0.003])
    np.testing.assert_array_equal(ev.associate(t_est, t_ref, 0.02), [[1, 0]])
    # evo's nearest-time mode matches every stamp of the shorter list (here the reference).
    np.testing.assert_array_equal(ev.associate(t_est, t_ref, 0.02, one_to_one=False), [[1, 0]])
    # With the estimate shorter, evo's mode lets two estimates share one reference.
    t_est2 = np.array([0.001, 0.003])
    t_ref2 = np.array([0.0, 1.0, 2.0])
    np.testing.assert_array_equal(
        ev.associate(t_est2, t_ref2, 0.02, one_to_one=False), [[0, 0], [1, 0]]
    )
    np.testing.assert_array_equal(ev.associate(t_est2, t_ref2, 0.02), [[0, 0]])


def test_evaluate_synthetic_sim3_with_time_jitter():
    rng = np.random.default_rng(11)
    ref = _trajectory(300, seed=12)
    t_ref = 1000.0 + np.arange(300) / 30.0
    keep = np.arange(0, 300, 3)
    est = ref[keep].copy()
    # Reference positions = estimate - noise, the noise invisible to the alignment.
    noise = _noise_invisible_to_umeyama(est[:, :3, 3], 0.004, seed=13)
    ref[keep, :3, 3] -= noise
    # Estimate lives in another frame at another scale: est_w = G^-1 est.
    R, t, s = _rot([0.2, 0.4, 1.0]), np.array([0.3, -0.1, 2.0]), 0.5
    est_w = est.copy()
    est_w[:, :3, 3] = ((est[:, :3, 3] - t) @ R) / s
    est_w[:, :3, :3] = R.T @ est[:, :3, :3]
    t_est = t_ref[keep] + rng.uniform(-0.004, 0.004, len(keep))
    out = ev.evaluate(t_est, est_w, t_ref, ref, align="sim3", max_diff=0.01)
    json.dumps(out)
    assert out["n_matched"] == len(keep) and out["n_est"] == 100 and out["n_ref"] == 300
    np.testing.assert_allclose(out["ate"]["scale"], s, rtol=1e-9)
    err = np.linalg.norm(noise, axis=1)
    np.testing.assert_allclose(out["ate"]["rmse"], np.sqrt(np.mean(err**2)), rtol=1e-9)
    length = np.sum(np.linalg.norm(np.diff(ref[keep, :3, 3], axis=0), axis=1))
    np.testing.assert_allclose(out["path_length_ref_m"], length, rtol=1e-12)
    np.testing.assert_allclose(out["ate_percent"], 100 * out["ate"]["rmse"] / length, rtol=1e-12)
    assert out["rpe"]["n_pairs"] == len(keep) - 1


def test_evaluate_rejects_unmatched_time_bases():
    P = _trajectory(20, seed=14)
    t = np.arange(20) / 10.0
    with pytest.raises(InputError, match="0 estimate/reference timestamps match"):
        ev.evaluate(t + 1e9, P, t, P)


# Real data: the evo test trajectories, our figures against evo's own in the same run.
EVO_CASES = [
    ("freiburg1_xyz-groundtruth.txt", "freiburg1_xyz-ORB_kf_mono.txt", "sim3"),
    ("freiburg1_xyz-groundtruth.txt", "freiburg1_xyz-rgbdslam.txt", "se3"),
    ("fr2_desk_groundtruth.txt", "fr2_desk_ORB.txt", "se3"),
    ("fr2_desk_groundtruth.txt", "fr2_desk_ORB.txt", "sim3"),
    ("V102_groundtruth.csv", "V102.txt", "se3"),
]
EVO_MAX_DIFF = 0.01  # evo's default association tolerance


def _evo_figures(ref_file, est_file, align, rpe_kwargs):
    from evo.core import metrics, sync
    from evo.tools import file_interface

    if ref_file.suffix == ".csv":
        traj_ref = file_interface.read_euroc_csv_trajectory(str(ref_file))
    else:
        traj_ref = file_interface.read_tum_trajectory_file(str(ref_file))
    traj_est = file_interface.read_tum_trajectory_file(str(est_file))
    traj_ref, traj_est = sync.associate_trajectories(traj_ref, traj_est, max_diff=EVO_MAX_DIFF)
    traj_est.align(traj_ref, correct_scale=align == "sim3")
    out = {"t_ref": traj_ref.timestamps, "t_est": traj_est.timestamps}
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((traj_ref, traj_est))
    out["ate"] = ape.get_all_statistics()
    for key, relation in [
        ("rpe_t", metrics.PoseRelation.translation_part),
        ("rpe_r", metrics.PoseRelation.rotation_angle_deg),
    ]:
        m = metrics.RPE(relation, **rpe_kwargs)
        m.process_data((traj_ref, traj_est))
        out[key] = m.get_all_statistics()
    return out


@pytest.mark.parametrize(("ref_name", "est_name", "align"), EVO_CASES)
def test_against_evo(ref_name, est_name, align):
    from engine.io.trajectory import read_trajectory

    ref_file = require_data("trajectories", "evo-test", ref_name)
    est_file = require_data("trajectories", "evo-test", est_name)
    evo = _evo_figures(ref_file, est_file, align, {})
    t_ref, P_ref = read_trajectory(ref_file)
    t_est, P_est = read_trajectory(est_file)
    ours = ev.evaluate(
        t_est, P_est, t_ref, P_ref, align=align, max_diff=EVO_MAX_DIFF, one_to_one=False
    )
    # Same association as evo: the matched timestamps agree pose by pose.
    pairs = ev.associate(t_est, t_ref, EVO_MAX_DIFF, one_to_one=False)
    np.testing.assert_allclose(t_ref[pairs[:, 1]], evo["t_ref"], rtol=0, atol=1e-6)
    np.testing.assert_allclose(t_est[pairs[:, 0]], evo["t_est"], rtol=0, atol=1e-6)
    # Same data, same definitions: only floating-point summation order and the SVD routine
    # differ, so agreement is near machine precision; 1e-9 relative leaves ample margin.
    tol = {"rtol": 1e-9, "atol": 1e-12}
    for k in ("rmse", "mean", "median", "std", "max", "min"):
        np.testing.assert_allclose(ours["ate"][k], evo["ate"][k], **tol, err_msg=f"ATE {k}")
        np.testing.assert_allclose(ours["rpe"]["trans"][k], evo["rpe_t"][k], **tol, err_msg=k)
        np.testing.assert_allclose(ours["rpe"]["rot_deg"][k], evo["rpe_r"][k], **tol, err_msg=k)
    assert ours["rpe"]["n_pairs"] == len(evo["t_ref"]) - 1


def test_rpe_variants_against_evo():
    from engine.io.trajectory import read_tum

    ref_file = require_data("trajectories", "evo-test", "freiburg1_xyz-groundtruth.txt")
    est_file = require_data("trajectories", "evo-test", "freiburg1_xyz-rgbdslam.txt")
    t_ref, P_ref = read_tum(ref_file)
    t_est, P_est = read_tum(est_file)
    pairs = ev.associate(t_est, t_ref, EVO_MAX_DIFF, one_to_one=False)
    aligned, *_ = ev.align_trajectory(P_est[pairs[:, 0]], P_ref[pairs[:, 1]], "se3")
    from evo.core import metrics

    for delta, unit, all_pairs in [(10, "frames", True), (0.1, "m", False), (0.1, "m", True)]:
        evo_unit = metrics.Unit.frames if unit == "frames" else metrics.Unit.meters
        evo = _evo_figures(
            ref_file,
            est_file,
            "se3",
            {"delta": delta, "delta_unit": evo_unit, "all_pairs": all_pairs},
        )
        ours = ev.rpe(aligned, P_ref[pairs[:, 1]], delta=delta, unit=unit, all_pairs=all_pairs)
        assert ours["n_pairs"] > 10
        # Pair selection by path length compares accumulated float sums with delta, so exact
        # agreement (same pairs) is expected; statistics then agree to rounding.
        np.testing.assert_allclose(ours["trans"]["rmse"], evo["rpe_t"]["rmse"], rtol=1e-9)
        np.testing.assert_allclose(ours["rot_deg"]["rmse"], evo["rpe_r"]["rmse"], rtol=1e-9)


def test_one_to_one_differs_from_evo_only_at_repeated_stamps():
    from engine.io.trajectory import read_euroc_csv, read_tum

    t_ref, _ = read_euroc_csv(require_data("trajectories", "evo-test", "V102_groundtruth.csv"))
    t_est, _ = read_tum(require_data("trajectories", "evo-test", "V102.txt"))
    strict = {tuple(p) for p in ev.associate(t_est, t_ref, EVO_MAX_DIFF)}
    evo_like = {tuple(p) for p in ev.associate(t_est, t_ref, EVO_MAX_DIFF, one_to_one=False)}
    assert len({i for i, _ in strict}) == len({j for _, j in strict}) == len(strict)
    repeated = set(np.flatnonzero(np.diff(t_est) == 0.0) + 1) | set(
        np.flatnonzero(np.diff(t_est) == 0.0)
    )
    changed = {i for i, _ in strict ^ evo_like}
    assert changed and changed <= repeated
