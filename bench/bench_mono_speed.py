"""Monocular tracking speed: a 640x480 synthetic mono video (pre-rendered, so only the engine is
timed) and the 1920x1080 sinus-35 frames at the 960x540 working resolution. Tracking fps is the
number of frames over the time spent in MonoEngine.step() (the tracking thread; the windowed BA
runs in its child process). "tracking_only" runs without dense depth (poses only, the figure of
the issue's tracking target); "with_dense_depth_and_fusion" adds the back-end thread as in a full
run (its back-pressure then slows the tracking thread when depth is slower than keyframes come).
For reference the same frames are run with the BA on the tracking thread. Writes
bench/results/bench_mono_speed.json.

Run alone: python -m bench.bench_mono_speed
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np

from engine.config import Config
from engine.eval.trajectory import ate, path_length
from engine.slam.mono.engine import MonoConfig, MonoEngine

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data"


def _frames_synthetic(n: int = 300):
    from frontends.sources.sim.synthetic import SyntheticStereoSource

    src = SyntheticStereoSource(seed=1, n_frames=n, mono=True, loop=True, width=640, height=480)
    return src, list(src)


def time_run(calibration, frames, gt=None, mask=None, ba_process: bool = True, **mono) -> dict:
    """Run MonoEngine over in-memory frames; per-frame step() times and stage means.

    Args:
        calibration: the camera. frames: list of Frame. gt: (timestamps, poses) or None.
        mask: valid-region mask. ba_process: BA in the child process (else on the tracking thread).
        mono: MonoConfig overrides.

    Returns:
        Figures: fps (frames / step time), per-frame ms percentiles, stage means, keyframes,
        ATE % of the path when gt is given.
    """
    cfg = Config.load(None, "mono")
    eng = MonoEngine(cfg, calibration, mask=mask, mono=MonoConfig(ba_process=ba_process, **mono))
    step_ms: list[float] = []
    stages: dict[str, list[float]] = {}
    t_wall = time.perf_counter()
    for f in frames:
        t0 = time.perf_counter()
        r = eng.step(f)
        step_ms.append(1e3 * (time.perf_counter() - t0))
        for k, v in r.timings_ms.items():
            stages.setdefault(k, []).append(v)
    t_track = sum(step_ms) / 1e3
    eng.finish()
    wall = time.perf_counter() - t_wall
    ms = np.array(step_ms)
    out = {
        "frames": len(frames),
        "working_size": list(eng.size),
        "ba_process": ba_process,
        "tracking_fps": round(len(frames) / t_track, 2),
        "step_ms": {
            "median": round(float(np.median(ms)), 2),
            "mean": round(float(ms.mean()), 2),
            "p95": round(float(np.percentile(ms, 95)), 2),
            "max": round(float(ms.max()), 2),
        },
        "wall_seconds_incl_finish": round(wall, 2),
        "keyframes": len(eng.kf_times),
        "stages_mean_ms": {k: round(float(np.mean(v)), 2) for k, v in stages.items()},
        "ba_solves": eng.ba_solves,
        "tracking_losses": eng.tracking_losses,
    }
    if gt is not None:
        ts, P = eng.trajectory()
        tg, G = gt
        G = G[np.searchsorted(tg, ts)]
        out["ate_percent_of_path"] = round(
            100.0 * ate(P, G, align="sim3")["rmse"] / path_length(G), 4
        )
    return out


def main(out_dir: Path | None = None) -> dict:
    """Run both sets with the BA in the child process and on the tracking thread."""
    out_dir = Path(out_dir or ROOT / "bench" / "results")
    out_dir.mkdir(parents=True, exist_ok=True)
    res: dict = {"load_average_start": list(os.getloadavg())}
    src, frames = _frames_synthetic()
    gt = src.ground_truth()
    res["synthetic_640x480"] = {
        "tracking_only": time_run(src.calibration, frames, gt, dense_depth=False),
        "tracking_only_without_first_view_alignment": time_run(
            src.calibration, frames, gt, dense_depth=False, align_first_view=False
        ),
        "tracking_only_ba_on_tracking_thread": time_run(
            src.calibration, frames, gt, ba_process=False, dense_depth=False
        ),
        "with_dense_depth_and_fusion": time_run(src.calibration, frames, gt),
    }
    sinus = SHARED / "mono-endo" / "sinus-35"
    if sinus.is_dir():
        from frontends.sources.datasets_mono import SinusSource

        s = SinusSource(sinus)
        fr = list(s)
        res["sinus35_1920x1080"] = {
            "tracking_only": time_run(
                s.calibration, fr, s.ground_truth(), mask=s.mask, max_width=960, dense_depth=False
            ),
            "with_dense_depth_and_fusion": time_run(
                s.calibration, fr, s.ground_truth(), mask=s.mask, max_width=960
            ),
        }
    res["load_average_end"] = list(os.getloadavg())
    (out_dir / "bench_mono_speed.json").write_text(json.dumps(res, indent=2))
    syn = res["synthetic_640x480"]
    print(
        f"mono tracking 640x480: {syn['tracking_only']['tracking_fps']} fps (BA on the tracking "
        f"thread: {syn['tracking_only_ba_on_tracking_thread']['tracking_fps']} fps; with dense "
        f"depth and fusion: {syn['with_dense_depth_and_fusion']['tracking_fps']} fps)"
    )
    if "sinus35_1920x1080" in res:
        sin = res["sinus35_1920x1080"]
        print(
            f"sinus-35 at 960x540: {sin['tracking_only']['tracking_fps']} fps "
            f"(with dense depth: {sin['with_dense_depth_and_fusion']['tracking_fps']} fps)"
        )
    return res


if __name__ == "__main__":
    main()
