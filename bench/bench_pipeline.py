"""Pipeline benchmark: the default recording (ATE, keyframe depth MAE, fps, library-time ratio) and
`--mode rgbd` on the 7-Scenes frames (ATE against their poses). Writes
bench/results/bench_pipeline.json.

Run alone: python -m bench.bench_pipeline
"""

from __future__ import annotations

import cProfile
import json
import os
import pstats
import tempfile
import time
from pathlib import Path

import numpy as np

from engine.camera import project_distorted
from engine.config import Config
from engine.eval.trajectory import evaluate
from engine.slam.pipeline import Engine
from frontends.runner import Runner
from frontends.sources.registry import DEFAULT_RECORDING, open_source

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data"
LIBS = ("cv2", "gtsam", "open3d", "numba", "numpy", "scipy")


def depth_mae_against_gt(engine: Engine, source, gt_depth: dict[int, np.ndarray]) -> dict:
    """Dense depth of the frames that have GT depth, through the keyframe depth path.

    Our depth (rectified left frame) is back-projected, rotated into the unrectified camera and
    projected with its distortion; the GT depth is sampled there.
    """
    errs, rel, dens = [], [], []
    cam = source.calibration.left
    for frame in source:
        if frame.index not in gt_depth:
            continue
        left, right = engine.rect.rectify(frame.image, frame.right)
        dm = engine._dense_depth(frame, left, right)
        h, w = dm.depth.shape
        u, v = np.meshgrid(np.arange(w), np.arange(h))
        ok = np.isfinite(dm.depth)
        z = dm.depth[ok].astype(np.float64)
        P = (
            np.stack(
                [(u[ok] - dm.K[0, 2]) / dm.K[0, 0] * z, (v[ok] - dm.K[1, 2]) / dm.K[1, 1] * z, z], 1
            )
            @ dm.R_cam_depth.T
        )
        uv = np.round(project_distorted(cam, P)).astype(int)
        gt = gt_depth[frame.index]
        inside = (uv[:, 0] >= 0) & (uv[:, 1] >= 0) & (uv[:, 0] < w) & (uv[:, 1] < h)
        g = np.full(len(P), np.nan)
        g[inside] = gt[uv[inside, 1], uv[inside, 0]]
        good = np.isfinite(g)
        e = np.abs(P[good, 2] - g[good])
        errs.append(e)
        rel.append(e / g[good])
        dens.append(100.0 * good.sum() / np.isfinite(gt).sum())
    e = np.concatenate(errs)
    r = np.concatenate(rel)
    return {
        "frames": len(errs),
        "mae_m": float(e.mean()),
        "mae_percent_of_depth": 100 * float(r.mean()),
        "median_rel_percent": 100 * float(np.median(r)),
        "p95_rel_percent": 100 * float(np.percentile(r, 95)),
        "density_percent": float(np.mean(dens)),
    }


def run_recording(
    folder: Path | None,
    out: Path,
    mode: str | None = None,
    profile: bool = False,
    max_frames: int | None = None,
) -> tuple[dict, Engine, object]:
    """Run the pipeline on a source into out; returns (run.json contents, engine, source)."""
    src = open_source(folder, mode=mode)
    cfg = Config.load(None, src.mode)
    # cProfile sees one thread: the profiled run keeps depth and fusion on the main thread.
    cfg.run.async_backend = not profile
    engine = Engine(cfg, src.calibration, mask=getattr(src, "mask", None))
    runner = Runner(
        engine, src, out, cfg, max_frames=max_frames, progress=False, source_name=str(folder)
    )
    prof = cProfile.Profile() if profile else None
    if prof:
        prof.enable()
    runner.run()
    if prof:
        prof.disable()
    run = json.loads((out / "run.json").read_text())
    if prof:
        run["library_time"] = library_time_ratio(prof)
    return run, engine, src


def library_time_ratio(prof: cProfile.Profile) -> dict:
    """Share of the run spent inside compiled library calls (cv2, gtsam, open3d, numba, numpy)."""
    st = pstats.Stats(prof)
    total = sum(v[2] for v in st.stats.values())
    lib = 0.0
    for (file, _line, name), v in st.stats.items():
        tag = f"{file}:{name}"
        if file == "~" and any(x in tag for x in LIBS + ("built-in method",)):
            lib += v[2]
        elif any(f"/{x}/" in file for x in ("open3d", "gtsam", "numba")):
            lib += v[2]
    return {
        "total_s": round(total, 3),
        "inside_libraries_s": round(lib, 3),
        "ratio_total_to_library": round(total / lib, 3) if lib else None,
        "library_share_percent": round(100 * lib / total, 1) if total else None,
    }


def bench_default(tmp: Path) -> dict:
    run, engine, src = run_recording(None, tmp / "default", profile=False)
    t, P = engine.trajectory()
    tg, Pg = src.ground_truth()
    ev = evaluate(t, P, tg, Pg, align="se3")
    depth = depth_mae_against_gt(engine, open_source(None), src.gt_depth())
    prof_run, _, _ = run_recording(None, tmp / "default_prof", profile=True, max_frames=100)
    tracking_ms = [run["stages"][k]["mean_ms"] for k in ("prepare", "track")]
    return {
        "recording": str(DEFAULT_RECORDING),
        "frames": run["frames"],
        "keyframes": run["keyframes"],
        "tracking_losses": run["tracking_losses"],
        "fps_whole_pipeline": run["fps"],
        "tracking_ms_per_frame": round(sum(tracking_ms), 2),
        "tracking_fps": round(1000.0 / sum(tracking_ms), 1),
        "stages": run["stages"],
        "ate_rmse_m": ev["ate"]["rmse"],
        "ate_percent_of_path": ev["ate_percent"],
        "path_length_m": ev["path_length_ref_m"],
        "rpe_trans_rmse_m": ev["rpe"]["trans"]["rmse"],
        "rpe_rot_rmse_deg": ev["rpe"]["rot_deg"]["rmse"],
        "keyframe_depth": depth,
        "peak_rss_mb": run["peak_rss_mb"],
        "library_time_first_100_frames": prof_run["library_time"],
        "targets": {
            "ate_percent_max": 0.5,
            "depth_mae_percent_max": 1.0,
            "tracking_fps_min": 30,
            "pipeline_fps_min": 15,
            "tracking_losses": 0,
        },
    }


def bench_rgbd(tmp: Path) -> dict:
    folder = SHARED / "rgbd" / "7scenes-redkitchen-150"
    if not folder.is_dir():
        return {"skipped": f"{folder} not found"}
    run, engine, src = run_recording(folder, tmp / "rgbd", mode="rgbd")
    t, P = engine.trajectory()
    tg, Pg = src.ground_truth()
    ev = evaluate(t, P, tg, Pg, align="se3", max_diff=0.005)
    return {
        "data": str(folder),
        "frames": run["frames"],
        "keyframes": run["keyframes"],
        "tracking_losses": run["tracking_losses"],
        "fps": run["fps"],
        "ate_rmse_m": ev["ate"]["rmse"],
        "ate_percent_of_path": ev["ate_percent"],
        "path_length_m": ev["path_length_ref_m"],
        "stages": run["stages"],
        "reference": "the dataset's own KinectFusion poses",
    }


def main(out_dir: Path | None = None) -> dict:
    """Run both benchmarks; write bench_pipeline.json into out_dir."""
    out_dir = Path(out_dir or ROOT / "bench" / "results")
    out_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    res_load = round(os.getloadavg()[0], 2)
    with tempfile.TemporaryDirectory() as tmp:
        res = {
            "default_recording": bench_default(Path(tmp)),
            "rgbd_7scenes": bench_rgbd(Path(tmp)),
            "load_average_1min_start": res_load,
        }
    res["seconds"] = round(time.perf_counter() - t0, 1)
    res["load_average_1min_end"] = round(os.getloadavg()[0], 2)
    (out_dir / "bench_pipeline.json").write_text(json.dumps(res, indent=2))
    d = res["default_recording"]
    print(
        f"default recording: ATE {d['ate_rmse_m'] * 1e3:.3f} mm = {d['ate_percent_of_path']:.3f} % "
        f"of {d['path_length_m'] * 1e3:.1f} mm; depth MAE "
        f"{d['keyframe_depth']['mae_percent_of_depth']:.3f} %"
        f"; tracking {d['tracking_fps']} fps; pipeline {d['fps_whole_pipeline']} fps; "
        f"losses {d['tracking_losses']}"
    )
    r = res["rgbd_7scenes"]
    if "ate_rmse_m" in r:
        print(
            f"7-Scenes rgbd: ATE {r['ate_rmse_m'] * 1e3:.1f} mm = "
            f"{r['ate_percent_of_path']:.2f} % of "
            f"{r['path_length_m']:.2f} m; {r['fps']} fps"
        )
    return res


if __name__ == "__main__":
    main()
