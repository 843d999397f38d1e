"""A new map after a loss relocalisation cannot recover, merged once a loop joins it.

The rendered out-and-back loop (last pose = first pose) has 20 black frames around its turn
(frames 85-104): tracking is lost, relocalisation finds nothing, so after new_map_after_frames
lost frames a second map initialises (its own world, an unknown Sim(3) from the first). On the
way back the camera passes places of the first map: a loop across the maps merges the second
one into the first. Checked against the renderer's ground truth: the merge's Sim(3) rotation,
and the Sim(3)-aligned ATE of every frame after the merge. Without loop closure the maps stay
apart: each map's frames are reported in their own world and the Runner writes them apart.
Dense depth is off: only the poses are checked."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from engine.camera import depth_to_points
from engine.config import Config
from engine.eval.trajectory import ate, loop_sim3_error, path_length
from engine.io.trajectory import read_tum
from engine.slam.mono.engine import MonoEngine, run_offline
from frontends.runner import Runner
from frontends.sources.sim.synthetic import out_and_back_source
from tests.engine.test_mono_loop import run_poses_only

GAP = (85, 105)  # black frames [start, end)


def _run(src, frames, loop_closure: bool) -> MonoEngine:
    return run_poses_only(src, frames, loop_closure, new_map_after_frames=10)


def _gap_frames(src) -> list:
    """The source's frames with the frames of GAP black."""
    return [
        dataclasses.replace(f, image=np.zeros_like(f.image)) if GAP[0] <= f.index < GAP[1] else f
        for f in src
    ]


@pytest.fixture(scope="module")
def gap_runs():
    src = out_and_back_source(seed=2, n_frames=200, advance=0.03)
    frames = _gap_frames(src)
    return src, frames, _run(src, frames, True), _run(src, frames, False)


def _ate_percent(t, P, src) -> float:
    t_ref, P_ref = src.ground_truth()
    G = np.asarray(P_ref)[np.searchsorted(t_ref, t)]
    return 100.0 * ate(P, G, align="sim3")["rmse"] / path_length(np.asarray(P_ref))


def test_new_map_after_the_gap_is_merged_by_a_loop(gap_runs):
    src, frames, eng, _ = gap_runs
    t_gap = frames[GAP[1]].timestamp
    # A second map was made after the gap and merged into the first one.
    assert eng.tracking_losses == 1 and eng.relocalisations == 0
    assert len(eng.merges) == 1, eng.merges
    mg = eng.merges[0]
    assert mg["maps"] == (1, 0)
    assert min(eng.kf_times[k] for k in mg["keyframes"]) >= t_gap
    first = min(mg["keyframes"])
    assert max(eng.kf_times[k] for k in eng.kf_times if k < first) < frames[GAP[0]].timestamp
    assert set(eng.kf_map.values()) == {0} and eng.map_ids() == [0]
    # The loop's Sim(3) rotation agrees with the ground-truth relative rotation of the two
    # keyframes (as in test_mono_loop).
    lp = next(lp for lp in eng.loops if lp["merge"])
    assert (lp["keyframe"], lp["candidate"]) == (mg["keyframe"], mg["candidate"])
    err = loop_sim3_error(eng.kf_times, lp, *src.ground_truth(), 1.0)["rotation_deg"]
    assert err < 1.5, f"merge Sim(3) rotation {err:.2f} deg off the ground truth"
    # All frames in one world: before and after the gap, lost frames left out.
    t, P = eng.trajectory()
    _, maps = eng.frame_maps()
    assert len(t) == len(maps) and np.all(maps == 0)
    assert np.sum(t < frames[GAP[0]].timestamp) >= 60 and np.sum(t >= t_gap) >= 70
    assert not np.any((t >= frames[GAP[0]].timestamp) & (t < t_gap))
    pct = _ate_percent(t, P, src)
    assert pct < 2.0, f"ATE after the merge {pct:.3f} % of the path"


def test_unmerged_maps_are_reported_apart(gap_runs, tmp_path):
    src, frames, _, eng = gap_runs
    t_gap = frames[GAP[1]].timestamp
    assert not eng.merges and eng.map_ids() == [0, 1]
    ts, maps = eng.frame_maps()
    np.testing.assert_array_equal(maps, (ts >= t_gap).astype(np.int64))
    t0, P0 = eng.trajectory()
    t1, P1 = eng.trajectory(map_id=1)
    assert np.all(t0 < t_gap) and np.all(t1 >= t_gap) and len(t0) + len(t1) == len(ts)
    # Each map alone fits the ground truth up to its own Sim(3).
    assert _ate_percent(t0, P0, src) < 2.0
    assert _ate_percent(t1, P1, src) < 2.0
    # The second map's world is its own first keyframe's camera.
    k1 = min(k for k, m in eng.kf_map.items() if m == 1)
    np.testing.assert_allclose(eng.kf_rect_poses[k1], np.eye(4), atol=1e-6)
    # The Runner writes the first map to trajectory.tum, the other to trajectory_map1.tum.
    Runner(eng, None, tmp_path, Config.load(None, "mono"))._write_trajectories(eng.snapshot())
    ta, _ = read_tum(tmp_path / "trajectory.tum")
    tb, _ = read_tum(tmp_path / "trajectory_map1.tum")
    np.testing.assert_allclose(ta, t0, atol=1e-6)
    np.testing.assert_allclose(tb, t1, atol=1e-6)


def test_merged_maps_keyframes_are_fused_on_the_true_surface():
    # With dense depth on: the second map's keyframes are kept while their map is apart, and
    # after the merge every keyframe is fused with its corrected pose and its depth in the
    # joined map's scale. Carried into the ground-truth frame by the trajectory's Sim(3), the
    # second map's keyframe depths lie on the rendered scene about as well as the first map's,
    # and so does the fused surface. (With SLAM poses a keyframe's depth is off the surface by
    # a few % of the 52 mm scene depth: this checks the merge, not the depth's accuracy.)
    src = out_and_back_source(seed=2, n_frames=200, advance=0.03)
    frames = _gap_frames(src)
    eng = run_offline(src, frames, new_map_after_frames=10)
    assert len(eng.merges) == 1
    second = set(eng.merges[0]["keyframes"])
    # (a keyframe without neighbours of its own map when its depth is due has none)
    kept = second & set(eng.mapper.kept)
    assert len(kept) >= 0.8 * len(second), (sorted(second), sorted(eng.mapper.kept))
    assert eng.mapper.fused_keyframes == len(eng.mapper.kept)
    # The trajectory's Sim(3) into the ground truth; the rendered surface.
    t, P = eng.trajectory()
    t_ref, P_ref = src.ground_truth()
    a = ate(P, np.asarray(P_ref)[np.searchsorted(t_ref, t)], align="sim3")
    R, tt = np.asarray(a["R"]), np.asarray(a["t"])

    def off_surface(Xw: np.ndarray) -> np.ndarray:
        return src.renderer.surface_distance(a["scale"] * Xw @ R.T + tt)

    def keyframe_median(k: int) -> float:
        dm = eng.mapper.kept_depth(k)
        Pc = depth_to_points(dm.depth, dm.K) @ dm.R_cam_depth.T
        T = eng.kf_rect_poses[k]
        return float(np.median(off_surface(Pc @ T[:3, :3].T + T[:3, 3])))

    first = [k for k in eng.mapper.kept if eng.kf_times[k] < frames[GAP[0]].timestamp]
    d_first = np.median([keyframe_median(k) for k in first])
    d_second = np.median([keyframe_median(k) for k in kept])
    assert d_second < 2.5 * d_first, (d_first, d_second)
    X, _ = eng.mapper.extract_points()
    assert len(X) > 2000
    depth = 0.052  # the median true depth at the keyframes
    assert np.median(off_surface(X)) < 0.1 * depth
