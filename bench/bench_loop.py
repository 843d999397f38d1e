"""Stereo loop-closure benchmark: a synthetic scope flies out and back through the tube (and
retraces its start); the same frames run with and without loop closure. Reports the start-return
drift (relative pose first frame -> returning frames against ground truth, no alignment), the
SE(3)-aligned ATE, loops found, the per-keyframe loop step time, the re-fusion time and the
memory of the kept keyframe depth maps. Also the default (non-looping) recording with dense
keyframes: loops found there (expected 0). Writes bench/results/bench_loop.json.

No peer library closes stereo loops on these inputs (OpenCV/Open3D have no place recognition), so
the comparison is ours with vs without loop closure.

Run alone: python -m bench.bench_loop
"""

from __future__ import annotations

import itertools
import json
import os
import time
from pathlib import Path

import numpy as np

from engine.camera import pose_inverse
from engine.config import Config
from engine.eval.trajectory import ate, path_length, rotation_angle
from engine.slam.pipeline import Engine
from frontends.sources.recording import RecordingSource
from frontends.sources.registry import DEFAULT_RECORDING
from frontends.sources.sim.synthetic import SyntheticStereoSource, make_scene, make_trajectory

ROOT = Path(__file__).resolve().parents[1]
SEED, N_LOOP, ADVANCE, RETRACE = 1, 200, 0.04, 40
RETURN_RADIUS_M = 0.002


def _run(frames, calibration, loop: bool, max_interval: int | None = None) -> tuple[Engine, dict]:
    cfg = Config.load(None, "stereo")
    cfg.run.async_backend = False
    cfg.loop.enabled = loop
    if max_interval is not None:
        cfg.keyframes.max_interval_frames = max_interval
    eng = Engine(cfg, calibration)
    t0 = time.perf_counter()
    loop_ms, step_ms = [], []
    for f in frames:
        r = eng.step(f)
        step_ms.append(r.timings_ms["total"])
        if "loop" in r.timings_ms:
            loop_ms.append(r.timings_ms["loop"])
    eng.finish()
    info = {
        "seconds": round(time.perf_counter() - t0, 2),
        "keyframes": len(eng.kf_times),
        "loops": len(eng.loops),
        "step_ms_mean": round(float(np.mean(step_ms)), 2),
    }
    if loop_ms:
        info |= {
            "loop_ms_per_keyframe_mean": round(float(np.mean(loop_ms)), 2),
            "loop_ms_per_keyframe_median": round(float(np.median(loop_ms)), 2),
            "loop_ms_per_keyframe_max": round(float(np.max(loop_ms)), 2),
            "kept_depth_mb": round(eng.mapper.kept_bytes / 2**20, 2),
            "refusion_ms": [round(v, 1) for v in eng.mapper.stage_ms.get("refusion", [])],
            "loop_pairs": [(lo["keyframe"], lo["candidate"], lo["inliers"]) for lo in eng.loops],
        }
    return eng, info


def _drift(eng: Engine, G: np.ndarray) -> dict:
    _, P = eng.trajectory()
    back = [i for i in range(N_LOOP // 2, len(G)) if np.linalg.norm(G[i][:3, 3]) < RETURN_RADIUS_M]
    E = [pose_inverse(pose_inverse(G[0]) @ G[i]) @ (pose_inverse(P[0]) @ P[i]) for i in back]
    return {
        "returning_frames": len(back),
        "drift_trans_mean_m": float(np.mean([np.linalg.norm(e[:3, 3]) for e in E])),
        "drift_rot_mean_deg": float(
            np.mean([np.degrees(float(rotation_angle(e[:3, :3]))) for e in E])
        ),
        "ate_se3_rmse_m": float(ate(P, G, align="se3")["rmse"]),
    }


def bench_synthetic_loop() -> dict:
    poses = make_trajectory(make_scene("tube", SEED, 1024), N_LOOP, 25.0, SEED, True, ADVANCE)
    poses = np.concatenate([poses, poses[1:RETRACE]])
    src = SyntheticStereoSource(seed=SEED, width=320, height=240, poses=poses, atlas_width=1024)
    frames = list(src)
    _, G = src.ground_truth()
    G = np.array([pose_inverse(G[0]) @ g for g in G])
    out = {
        "sequence": f"synthetic tube seed {SEED}, 320x240, {N_LOOP}-frame out-and-back loop "
        f"(advance {ADVANCE} m) + {RETRACE - 1} frames retracing the start",
        "frames": len(frames),
        "path_length_m": path_length(G),
    }
    for name, loop in (("without_loop_closure", False), ("with_loop_closure", True)):
        eng, info = _run(frames, src.calibration, loop)
        out[name] = info | _drift(eng, G)
    a, b = out["without_loop_closure"], out["with_loop_closure"]
    out["drift_reduction_factor"] = a["drift_trans_mean_m"] / max(b["drift_trans_mean_m"], 1e-12)
    out["ate_ratio_with_over_without"] = b["ate_se3_rmse_m"] / a["ate_se3_rmse_m"]
    return out


def bench_non_loop() -> dict:
    src = RecordingSource(DEFAULT_RECORDING)
    frames = list(itertools.islice(src, 250))
    eng, info = _run(frames, src.calibration, True, max_interval=4)
    return info | {"queries": eng.loop_closer.queries, "sequence": "default recording, 250 "
                   "frames, keyframe at least every 4 frames"}  # fmt: skip


def main(out_dir: Path | None = None) -> dict:
    """Run the loop benchmarks; write bench_loop.json into out_dir."""
    out_dir = Path(out_dir or ROOT / "bench" / "results")
    out_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    res = {"load_average_1min_start": round(os.getloadavg()[0], 2)}
    res["synthetic_loop"] = bench_synthetic_loop()
    res["default_recording_no_loop"] = bench_non_loop()
    res["seconds"] = round(time.perf_counter() - t0, 1)
    res["load_average_1min_end"] = round(os.getloadavg()[0], 2)
    (out_dir / "bench_loop.json").write_text(json.dumps(res, indent=2))
    s = res["synthetic_loop"]
    a, b = s["without_loop_closure"], s["with_loop_closure"]
    print(
        f"stereo loop: drift start-return {a['drift_trans_mean_m'] * 1e3:.3f} mm / "
        f"{a['drift_rot_mean_deg']:.3f} deg -> {b['drift_trans_mean_m'] * 1e3:.3f} mm / "
        f"{b['drift_rot_mean_deg']:.3f} deg ({s['drift_reduction_factor']:.1f}x); ATE "
        f"{a['ate_se3_rmse_m'] * 1e3:.3f} -> {b['ate_se3_rmse_m'] * 1e3:.3f} mm; loops "
        f"{b['loops']}; loop step {b['loop_ms_per_keyframe_mean']} ms/keyframe; "
        f"non-loop recording: {res['default_recording_no_loop']['loops']} loops"
    )
    return res


if __name__ == "__main__":
    main()
