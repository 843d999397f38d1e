"""RGB-D odometry side by side: kiss-icp on the depth (`--odometry kiss-icp`) against the feature
path (KLT + PnP, the default; the peer), both through the whole engine (keyframes, pose graph,
loop closure, fusion) on the 7-Scenes redkitchen frames in the same run, against the dataset's own
KinectFusion poses: ATE (SE(3)-aligned), RPE (frame to frame), fps and CPU time. Writes
bench/results/bench_kiss.json.

Run alone: python -m bench.bench_kiss
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from pathlib import Path

from engine.config import Config
from engine.eval.trajectory import evaluate
from engine.io.trajectory import read_tum
from engine.slam.pipeline import Engine
from frontends.runner import Runner
from frontends.sources.registry import open_source

ROOT = Path(__file__).resolve().parents[1]
KITCHEN = ROOT.parent / "shared" / "data" / "rgbd" / "7scenes-redkitchen-150"
PATHS = {"kiss_icp": "kiss-icp", "features": "features"}


def run_path(folder: Path, out: Path, odometry: str) -> dict:
    """One whole `endofuse run --mode rgbd --odometry <odometry>` of a recording, evaluated."""
    src = open_source(folder, mode="rgbd")
    cfg = Config.load(None, "rgbd", overrides={"tracking": {"odometry": odometry}})
    engine = Engine(cfg, src.calibration)
    c0 = time.process_time()
    Runner(engine, src, out, cfg, progress=False, source_name=str(folder)).run()
    cpu_s = time.process_time() - c0
    run = json.loads((out / "run.json").read_text())
    t, P = read_tum(out / "trajectory.tum")
    tg, Pg = src.ground_truth()
    ev = evaluate(t, P, tg, Pg, align="se3", max_diff=0.005)
    return {
        "odometry": odometry,
        "frames": run["frames"],
        "keyframes": run["keyframes"],
        "tracking_losses": run["tracking_losses"],
        "loops": run["loops"],
        "ate_rmse_m": ev["ate"]["rmse"],
        "ate_percent_of_path": ev["ate_percent"],
        "path_length_m": ev["path_length_ref_m"],
        "rpe_trans_rmse_m": ev["rpe"]["trans"]["rmse"],
        "rpe_rot_rmse_deg": ev["rpe"]["rot_deg"]["rmse"],
        "fps": run["fps"],
        "track_ms_per_frame": run["stages"]["track"]["mean_ms"],
        "keyframe_ms": {
            k: run["stages"][k]["mean_ms"]
            for k in ("stereo_features", "pose_graph", "loop")
            if k in run["stages"]
        },
        "cpu_s_per_frame": round(cpu_s / max(run["frames"], 1), 4),
        "wall_s": run["wall_s"],
    }


def main(out_dir: Path | None = None) -> dict:
    """Both paths on the 7-Scenes frames; write bench_kiss.json into out_dir."""
    out_dir = Path(out_dir or ROOT / "bench" / "results")
    out_dir.mkdir(parents=True, exist_ok=True)
    res: dict = {"data": str(KITCHEN), "reference": "the dataset's own KinectFusion poses"}
    if not KITCHEN.is_dir():
        res["skipped"] = f"{KITCHEN} not found"
    else:
        res["load_average_1min_start"] = round(os.getloadavg()[0], 2)
        with tempfile.TemporaryDirectory() as tmp:
            for name, odometry in PATHS.items():
                res[name] = run_path(KITCHEN, Path(tmp) / name, odometry)
        res["load_average_1min_end"] = round(os.getloadavg()[0], 2)
        k, f = res["kiss_icp"], res["features"]
        # The default for RGB-D only if kiss-icp wins on accuracy (ATE and RPE) and speed.
        res["kiss_wins"] = bool(
            k["ate_rmse_m"] < f["ate_rmse_m"]
            and k["rpe_trans_rmse_m"] < f["rpe_trans_rmse_m"]
            and k["cpu_s_per_frame"] < f["cpu_s_per_frame"]
        )
    (out_dir / "bench_kiss.json").write_text(json.dumps(res, indent=2))
    for name in PATHS:
        if name in res:
            r = res[name]
            print(
                f"7-Scenes {name}: ATE {r['ate_rmse_m'] * 1e3:.1f} mm = "
                f"{r['ate_percent_of_path']:.2f} %, RPE {r['rpe_trans_rmse_m'] * 1e3:.2f} mm "
                f"{r['rpe_rot_rmse_deg']:.3f} deg, {r['fps']:.1f} fps, track "
                f"{r['track_ms_per_frame']:.1f} ms, CPU {r['cpu_s_per_frame'] * 1e3:.0f} ms/frame"
            )
    return res


if __name__ == "__main__":
    main()
