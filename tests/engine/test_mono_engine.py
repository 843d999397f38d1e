"""MonoEngine on synthetic mono recordings with exact ground truth, on the real sinus-35 frames
against their COLMAP poses, relocalisation after withheld frames, and bad input."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from engine.config import Config
from engine.errors import FrameError, TrackingError
from engine.eval.trajectory import ate, path_length
from engine.slam.mono.engine import MonoConfig, MonoEngine
from engine.types import CameraModel, Frame
from frontends.sources.sim.synthetic import SyntheticStereoSource
from tests.conftest import require_data


def _cfg() -> Config:
    cfg = Config.load(None, "mono")
    cfg.run.async_backend = False
    return cfg


@pytest.fixture(scope="module")
def synthetic():
    src = SyntheticStereoSource(
        seed=1, n_frames=80, mono=True, loop=True, width=320, height=240, atlas_width=1024
    )
    return src, list(src)


def _ate_percent(eng: MonoEngine, src) -> tuple[float, int]:
    ts, P = eng.trajectory()
    tg, G = src.ground_truth()
    G = G[np.searchsorted(tg, ts)]
    return 100.0 * ate(P, G, align="sim3")["rmse"] / path_length(G), len(ts)


def test_synthetic_mono_trajectory_within_one_percent(synthetic):
    src, frames = synthetic
    eng = MonoEngine(_cfg(), src.calibration, mono=MonoConfig(loop_closure=False))
    for f in frames:
        eng.step(f)
    eng.finish()
    assert eng.initialised and eng.tracking_losses == 0
    pct, n = _ate_percent(eng, src)
    assert n >= len(frames) - 10  # only frames before the reference may be missing
    assert pct < 1.0, f"Sim(3)-aligned ATE {pct:.3f} % of the path"


def test_frames_follow_their_keyframe_when_the_map_is_rescaled(synthetic):
    """A BA or a loop that rescales the map after frames were recorded: each frame's offset from
    its keyframe scales with that keyframe's baseline (a mono map has no fixed scale)."""
    src, frames = synthetic
    eng = MonoEngine(_cfg(), src.calibration, mono=MonoConfig(loop_closure=False))
    for f in frames[:50]:
        eng.step(f)
    _, P1 = eng.trajectory()
    assert len(P1) > 20 and len(eng.kf_times) >= 4
    for k in eng.kf_rect_poses:  # the whole map twice as large (the world origin stays)
        eng.kf_rect_poses[k] = eng.kf_rect_poses[k].copy()
        eng.kf_rect_poses[k][:3, 3] *= 2.0
    _, P2 = eng.trajectory()
    np.testing.assert_allclose(P2[:, :3, 3], 2.0 * P1[:, :3, 3], atol=1e-9)
    np.testing.assert_allclose(P2[:, :3, :3], P1[:, :3, :3], atol=1e-12)


def test_a_late_ba_result_moves_the_landmarks_made_since(synthetic):
    """A windowed BA solved beside tracking lands after new keyframes and landmarks were made:
    those keyframes, the current pose and the landmarks triangulated since all take the newest
    window keyframe's correction (left behind, the next PnP would mix two worlds)."""
    from concurrent.futures import Future

    from engine.slam.mono.engine import _BAJob

    src, frames = synthetic
    eng = MonoEngine(_cfg(), src.calibration, mono=MonoConfig(loop_closure=False))
    for f in frames[:50]:
        eng.step(f)
    kf = eng.last_kf
    since = sorted(eng.map.positions)[-30]  # the 30 newest landmarks: made after the BA posed
    before = {j: eng.map.positions[j].copy() for j in eng.map.positions}
    T_now, T_kf = eng.T_world_rect.copy(), eng.kf_rect_poses[kf].copy()
    # The BA of the previous keyframe moved it by D (nothing else in its window).
    D = np.eye(4)
    c, s_ = np.cos(0.02), np.sin(0.02)
    D[:3, :3] = [[c, -s_, 0], [s_, c, 0], [0, 0, 1]]
    D[:3, 3] = [1e-3, -2e-3, 5e-4]
    prev = kf - 1
    fut: Future = Future()
    fut.set_result(({prev: D @ eng.kf_rect_poses[prev]}, {}, []))
    eng._ba_job = _BAJob(fut, prev, [prev], [], set(), eng.kf_rect_poses[prev].copy(), 0, since)
    eng._ba_collect(wait=False)
    np.testing.assert_allclose(eng.kf_rect_poses[kf], D @ T_kf, atol=1e-12)
    np.testing.assert_allclose(eng.T_world_rect, D @ T_now, atol=1e-12)
    for j, X in before.items():
        want = D[:3, :3] @ X + D[:3, 3] if j >= since else X
        np.testing.assert_allclose(eng.map.positions[j], want, atol=1e-12)


def test_relocalisation_after_withheld_frames(synthetic):
    src, frames = synthetic
    eng = MonoEngine(_cfg(), src.calibration, mono=MonoConfig(loop_closure=False))
    for f in frames[:40]:
        eng.step(f)
    # A blank frame breaks every track; the frames after it are withheld until frame 46.
    eng.step(dataclasses.replace(frames[40], image=np.zeros_like(frames[40].image)))
    results = [eng.step(f) for f in frames[46:]]
    assert eng.tracking_losses == 1 and eng.relocalisations >= 1
    assert results[-1].tracked
    pct, _ = _ate_percent(eng, src)
    # Measured 0.779 % (0.726 % without the withheld frames); bound with a 40 % margin.
    assert pct < 1.1, f"ATE after relocalisation {pct:.3f} % of the path"


def test_bad_input_is_refused_clearly(synthetic):
    src, frames = synthetic
    # A calibration for another frame size.
    cam = src.calibration
    wrong = CameraModel(K=cam.K, D=cam.D, width=640, height=480)
    with pytest.raises(FrameError, match="calibration expects 640x480"):
        MonoEngine(_cfg(), wrong).step(frames[0])
    # A black video.
    eng = MonoEngine(_cfg(), cam)
    black = np.zeros_like(frames[0].image)
    with pytest.raises(TrackingError, match="no trackable features"):
        for i in range(40):
            eng.step(Frame(i, i / 25.0, black))
    # No parallax: the same image again and again never initialises a map.
    eng = MonoEngine(_cfg(), cam)
    for i in range(20):
        r = eng.step(Frame(i, i / 25.0, frames[0].image))
        assert not r.tracked
    assert not eng.initialised and eng.trajectory()[0].size == 0


def test_sinus35_against_colmap_reference():
    from frontends.sources.datasets_mono import SinusSource

    src = SinusSource(require_data("mono-endo", "sinus-35"))
    eng = MonoEngine(_cfg(), src.calibration, mask=src.mask, mono=MonoConfig(max_width=960))
    for f in src:
        eng.step(f)
    assert eng.size == (960, 540)
    pct, n = _ate_percent(eng, src)
    assert n >= 30
    assert pct < 2.0, f"Sim(3)-aligned ATE {pct:.3f} % of the COLMAP path"
