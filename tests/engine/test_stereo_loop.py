"""Stereo loop closure: a synthetic scope goes out and back (and retraces its start), the return is
recognised, the pose graph removes the start-to-return drift; no loop on a non-looping flight."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from engine.camera import pose_inverse
from engine.config import Config
from engine.eval.trajectory import ate
from engine.slam.pipeline import Engine
from engine.slam.pose_graph import optimise_pose_graph
from engine.types import Reconstruction
from frontends.sources.recording import RecordingSource
from frontends.sources.registry import DEFAULT_RECORDING
from frontends.sources.sim.synthetic import SyntheticStereoSource, make_scene, make_trajectory

SEED, N_LOOP, ADVANCE, RETRACE = 1, 100, 0.03, 25
RETURN_RADIUS_M = 0.002  # frames back within 2 mm of the start (ground truth) count as returned


def _cfg(loop: bool) -> Config:
    cfg = Config.load(None, "stereo")
    cfg.run.async_backend = False  # deterministic
    cfg.loop.enabled = loop
    return cfg


def _run(frames, calibration, loop: bool) -> tuple[Engine, Reconstruction, list[dict]]:
    """The engine after the run, what its finish() returned and the loops its steps reported."""
    eng = Engine(_cfg(loop), calibration)
    events = [r.loop for r in map(eng.step, frames) if r.loop is not None]
    return eng, eng.finish(), events


@pytest.fixture(scope="module")
def loop_runs():
    # Out and back (the loop ends at the first pose), then the start is flown over once more.
    poses = make_trajectory(make_scene("tube", SEED, 1024), N_LOOP, 25.0, SEED, True, ADVANCE)
    poses = np.concatenate([poses, poses[1:RETRACE]])
    src = SyntheticStereoSource(seed=SEED, width=320, height=240, poses=poses, atlas_width=1024)
    frames = list(src)
    _, G = src.ground_truth()
    G = np.array([pose_inverse(G[0]) @ g for g in G])  # world = the first camera, as the engine
    return G, _run(frames, src.calibration, False), _run(frames, src.calibration, True)


def _return_drift(eng: Engine, G: np.ndarray) -> float:
    """Mean translation error (m) of the relative pose first frame -> returning frames."""
    _, P = eng.trajectory()
    back = [i for i in range(N_LOOP // 2, len(G)) if np.linalg.norm(G[i][:3, 3]) < RETURN_RADIUS_M]
    assert len(back) >= 10
    err = [pose_inverse(pose_inverse(G[0]) @ G[i]) @ (pose_inverse(P[0]) @ P[i]) for i in back]
    return float(np.mean([np.linalg.norm(E[:3, 3]) for E in err]))


def test_loop_is_detected_and_removes_the_return_drift(loop_runs):
    G, (plain, rec_plain, _), (closed, rec, events) = loop_runs
    assert not plain.loops and closed.loops
    # Each loop is reported once, by the step that closed it; finish() returns them all.
    assert len(events) == len(closed.loops) and all(
        e is lo for e, lo in zip(events, closed.loops, strict=True)
    )
    assert rec.loops == closed.loops and not rec_plain.loops
    # Every accepted loop joins keyframes that are truly close (ground truth) and far apart in
    # time; its measured relative pose agrees with the truth.
    kf_frame = {k: int(np.argmin(np.abs(np.arange(len(G)) / 25.0 - t)))
                for k, t in closed.kf_times.items()}  # fmt: skip
    T_rc = closed.T_rect_cam
    for lo in closed.loops:
        a, b = kf_frame[lo["candidate"]], kf_frame[lo["keyframe"]]
        T_true = T_rc @ pose_inverse(G[a]) @ G[b] @ pose_inverse(T_rc)
        E = pose_inverse(T_true) @ lo["T"]
        assert np.linalg.norm(E[:3, 3]) < 0.002, lo
        assert lo["keyframe"] - lo["candidate"] >= closed.cfg.loop.min_gap_keyframes
    d_plain, d_closed = _return_drift(plain, G), _return_drift(closed, G)
    print(f"start-return drift {1e3 * d_plain:.3f} mm -> {1e3 * d_closed:.3f} mm")
    assert d_closed < d_plain / 3.0, (d_plain, d_closed)
    # The whole trajectory: the SE(3)-aligned ATE does not get worse.
    a_plain = ate(rec_plain.trajectory.poses, G, align="se3")["rmse"]
    a_closed = ate(rec.trajectory.poses, G, align="se3")["rmse"]
    print(f"ATE {1e3 * a_plain:.3f} mm -> {1e3 * a_closed:.3f} mm")
    assert a_closed <= a_plain
    # The fused surface was rebuilt with the corrected poses, from every keyframe.
    assert closed.mapper.fused_keyframes == len(closed.kf_times)
    assert len(rec.points[0]) > 1000


def test_no_loop_on_a_flight_that_never_returns():
    src = RecordingSource(DEFAULT_RECORDING)
    cfg = _cfg(True)
    cfg.keyframes.max_interval_frames = 4  # ~60 keyframes: the detector gets to query
    eng = Engine(cfg, src.calibration)
    for f in itertools.islice(src, 120):
        eng.step(f)
    # The detector ran (old enough keyframes were queried), no loop was accepted: the keyframes
    # that look alike share tracked landmarks (covisible), the scope never left them.
    assert eng.loop_closer.queries > 5
    assert eng.loops == []


def test_pose_graph_spreads_a_loop_error():
    # A square path of 4 keyframes whose odometry drifted: the loop edge says 3 -> 0 is exact.
    def T(x, y, yaw=0.0):
        M = np.eye(4)
        c, s = np.cos(yaw), np.sin(yaw)
        M[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
        M[:3, 3] = [x, y, 0]
        return M

    truth = {0: T(0, 0), 1: T(1, 0), 2: T(1, 1), 3: T(0, 1)}
    drifted = {0: T(0, 0), 1: T(1, 0), 2: T(1.1, 1), 3: T(0.1, 1.05, 0.05)}
    edges = [(k, k + 1, pose_inverse(drifted[k]) @ drifted[k + 1]) for k in range(3)]
    loops = [(0, 3, pose_inverse(truth[0]) @ truth[3])]
    out = optimise_pose_graph(drifted, edges, loops, fixed=0, sigmas=(0.01, 0.01),
                              loop_sigmas=(0.001, 0.001))  # fmt: skip
    np.testing.assert_allclose(out[0], drifted[0], atol=1e-9)
    # The loop is satisfied to its (tight) std and the drift is spread: 3 is far closer to truth.
    E = pose_inverse(pose_inverse(out[0]) @ out[3]) @ loops[0][2]
    assert np.linalg.norm(E[:3, 3]) < 0.01
    before = np.linalg.norm(drifted[3][:3, 3] - truth[3][:3, 3])
    after = np.linalg.norm(out[3][:3, 3] - truth[3][:3, 3])
    assert after < 0.2 * before
