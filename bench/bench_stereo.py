"""Dense stereo benchmark: ours (lrfill) against OpenCV SGBM + WLS on real data with GT.

Scenes: the 8 Middlebury 2001/2003 pairs (im2 left, im6 right, disp2 GT / scale from
datasets.xml, max disparity 256 / scale) and the SCARED sample (max disparity 96). Dense
evaluation: every pixel with valid GT counts, holes are errors. Timing: both matchers on the
same pairs in the same run, plus a 640x480 pair (SCARED resized) for the streaming budget.

Run: python -m bench.bench_stereo [out_dir]
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from engine.config import StereoDepthConfig
from engine.depth.stereo import make_stereo_matcher, peer_sgbm_wls
from engine.eval.disparity import disparity_metrics
from engine.eval.stereo_gt import load_middlebury_2001, load_scared, middlebury_scales

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
MIDDLEBURY = DATA / "stereo-gt" / "middlebury-2001-2003" / "datasets"
SCARED = DATA / "stereo-endo" / "scared-sample" / "SCARED" / "train"


def scenes() -> list[tuple[str, np.ndarray, np.ndarray, np.ndarray, int]]:
    """All benchmark scenes as (name, left, right, gt, max_disparity)."""
    out = []
    for name in sorted(middlebury_scales(MIDDLEBURY)):
        out.append((name, *load_middlebury_2001(MIDDLEBURY / name)))
    out.append(("scared", *load_scared(SCARED)))
    return out


def ours(left: np.ndarray, right: np.ndarray, max_disp: int) -> np.ndarray:
    """Our default matcher at the given search range (the only per-data-set parameter)."""
    return make_stereo_matcher(StereoDepthConfig(max_disparity=max_disp)).compute(left, right)[0]


def _timed(fn, *args, repeats: int = 3) -> tuple[np.ndarray, float]:
    fn(*args)  # warm-up
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn(*args)
        best = min(best, time.perf_counter() - t)
    return out, 1000.0 * best


def main(out_dir: Path = ROOT / "bench" / "results") -> dict:
    """Run the benchmark, print a table and write bench_stereo.json.

    Args:
        out_dir: folder for bench_stereo.json.

    Returns:
        the result dict (per scene ours/peer metrics and ms, ratios, 640x480 timing).
    """
    cv2.setNumThreads(2)
    result: dict = {
        "scenes": {},
        "evaluation": "dense: all GT-valid pixels, holes count as bad; epe over own valid "
        "pixels, epe_dense with holes = |gt|, epe_common over pixels both matchers filled",
        "load_average_1min": os.getloadavg()[0],
    }
    print(
        f"{'scene':9s} {'bad2 ours':>9s} {'peer':>6s} {'ratio':>6s} {'EPE ours':>8s} {'peer':>6s}"
        f" {'EPEc ours':>9s} {'peer':>6s} {'ms ours':>7s} {'peer':>5s}"
    )
    for name, left, right, gt, max_disp in scenes():
        d_ours, t_ours = _timed(ours, left, right, max_disp)
        d_peer, t_peer = _timed(peer_sgbm_wls, left, right, max_disp)
        m_ours = disparity_metrics(d_ours, gt) | {"ms": t_ours}
        m_peer = disparity_metrics(d_peer, gt) | {"ms": t_peer}
        ratio = m_ours["bad2.0"] / m_peer["bad2.0"]
        # EPE on the pixels both matchers filled (the peer leaves its left border empty)
        common = (d_peer > 0) & np.isfinite(d_ours)
        m_ours["epe_common"] = disparity_metrics(d_ours, gt, valid_mask=common)["epe"]
        m_peer["epe_common"] = disparity_metrics(d_peer, gt, valid_mask=common)["epe"]
        result["scenes"][name] = {
            "max_disparity": max_disp,
            "ours": m_ours,
            "peer": m_peer,
            "ratio_bad2": ratio,
            "ratio_epe": m_ours["epe"] / m_peer["epe"],
            "ratio_epe_dense": m_ours["epe_dense"] / m_peer["epe_dense"],
            "ratio_epe_common": m_ours["epe_common"] / m_peer["epe_common"],
        }
        print(
            f"{name:9s} {m_ours['bad2.0']:9.2f} {m_peer['bad2.0']:6.2f} {ratio:6.2f}"
            f" {m_ours['epe']:8.3f} {m_peer['epe']:6.3f} {m_ours['epe_common']:9.3f}"
            f" {m_peer['epe_common']:6.3f} {t_ours:7.0f} {t_peer:5.0f}"
        )
    ratios = [s["ratio_bad2"] for s in result["scenes"].values()]
    result["max_ratio_bad2"] = max(ratios)
    # streaming budget: a 640x480 pair (SCARED resized), search range 64, 96 and 128; at 128
    # also without the range preview (the full range searched)
    left, right, _, _ = load_scared(SCARED)
    left = cv2.resize(left, (640, 480), interpolation=cv2.INTER_AREA)
    right = cv2.resize(right, (640, 480), interpolation=cv2.INTER_AREA)
    result["ms_640x480"] = {}
    for max_disp in (64, 96, 128):
        _, t_ours = _timed(ours, left, right, max_disp, repeats=5)
        _, t_peer = _timed(peer_sgbm_wls, left, right, max_disp, repeats=5)
        row = {"ours": t_ours, "peer": t_peer}
        msg = f"640x480 D={max_disp}: ours {t_ours:.0f} ms, peer {t_peer:.0f} ms"
        if max_disp == 128:
            full = make_stereo_matcher(StereoDepthConfig(max_disparity=128, range_preview=False))
            _, row["ours_full_range"] = _timed(full.compute, left, right, repeats=5)
            msg += f", ours without range preview {row['ours_full_range']:.0f} ms"
        result["ms_640x480"][f"D{max_disp}"] = row
        print(msg)
    result["load_average_1min_end"] = os.getloadavg()[0]
    print(f"max bad-2 ratio ours/peer: {result['max_ratio_bad2']:.2f}")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "bench_stereo.json").write_text(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else ROOT / "bench" / "results")
