"""Monocular loop closure on a rendered out-and-back sequence (last pose = first pose): loops are
detected where the ground truth revisits a place, false pairs are refused by the geometric
verification, and closing the loop shrinks the start-return drift (error of the estimated
relative pose between the first and the last frame against the ground truth, which is identity).
The issue's 5x figure is measured by `python -m bench.bench_mono --only synthetic_loop` on five
loops, with the default settings (keyframe observations aligned with their landmarks' first views)
and with translation-only KLT observations; this test holds the short loop to 5x with the defaults
and 3x without the alignment.
Dense depth is off in these runs: only the poses are checked."""

from __future__ import annotations

import numpy as np
import pytest

from engine.eval.trajectory import loop_sim3_error, start_return_gap
from engine.slam.mono.engine import MonoEngine, run_offline
from frontends.sources.sim.synthetic import out_and_back_source


def run_poses_only(src, frames, loop_closure: bool, **mono_cfg) -> MonoEngine:
    """run_offline with poses only (no dense depth)."""
    return run_offline(src, frames, loop_closure=loop_closure, dense_depth=False, **mono_cfg)


@pytest.fixture(scope="module")
def loop_runs():
    src = out_and_back_source(seed=2, n_frames=200, advance=0.03)
    frames = list(src)
    return src, run_poses_only(src, frames, False), run_poses_only(src, frames, True)


def _rotation_error_deg(eng: MonoEngine, src, kf: int, cand: int, S: np.ndarray) -> float:
    """Angle between the verified Sim(3)'s rotation and the ground-truth relative rotation."""
    lp = {"keyframe": kf, "candidate": cand, "S": S}
    return loop_sim3_error(eng.kf_times, lp, *src.ground_truth(), 1.0)["rotation_deg"]


def test_loops_are_detected_and_agree_with_ground_truth(loop_runs):
    src, _, eng = loop_runs
    assert eng.loops, "no loop detected on the out-and-back sequence"
    for lp in eng.loops:
        err = _rotation_error_deg(eng, src, lp["keyframe"], lp["candidate"], lp["S"])
        assert err < 1.5, f"loop {lp}: Sim(3) rotation {err:.2f} deg off the ground truth"


def test_geometric_verification_accepts_no_false_pair(loop_runs):
    src, _, eng = loop_runs
    ids = sorted(eng.kf_times)
    pairs = [(k, j) for k in ids for j in ids if k - j >= 15]
    assert len(pairs) >= 50
    wrong = []
    for k, j in pairs:
        fit = eng._loop_sim3(k, j)
        found = None if fit is None else eng._verify_loop(k, j, *fit)
        if found is not None and _rotation_error_deg(eng, src, k, j, found["S"]) > 3.0:
            wrong.append((k, j))
    assert not wrong, f"pairs accepted with a Sim(3) that disagrees with ground truth: {wrong}"


def test_loop_closure_reduces_start_return_drift(loop_runs):
    src, off, on = loop_runs
    g_off = start_return_gap(*off.trajectory(), *src.ground_truth())
    g_on = start_return_gap(*on.trajectory(), *src.ground_truth())
    assert off.tracking_losses == 0 and on.tracking_losses == 0
    assert g_on["ate_percent_of_path"] < 1.0, g_on
    assert g_on["ate_percent_of_path"] < g_off["ate_percent_of_path"], (g_off, g_on)
    # The start-return drift (translation and rotation) at least 5x smaller (the target).
    assert g_on["gap_m"] * 5.0 <= g_off["gap_m"], (g_off, g_on)
    assert g_on["gap_deg"] * 5.0 <= g_off["gap_deg"], (g_off, g_on)


def test_translation_only_klt_observations_still_close_the_loop():
    # mono.align_first_view = false: keyframe observations as frame-to-frame KLT tracked them
    # (faster; each track drifts with its patch's deformation, which the BA cannot tell from
    # geometry); the same short loop still closes, to 3x.
    src = out_and_back_source(seed=2, n_frames=200, advance=0.03)
    frames = list(src)
    off, on = (run_poses_only(src, frames, lc, align_first_view=False) for lc in (False, True))
    g_off = start_return_gap(*off.trajectory(), *src.ground_truth())
    g_on = start_return_gap(*on.trajectory(), *src.ground_truth())
    assert on.tracking_losses == 0 and on.loops
    assert g_on["ate_percent_of_path"] < 1.0, g_on
    assert g_on["gap_m"] * 3.0 <= g_off["gap_m"], (g_off, g_on)
