"""Monocular benchmark: our MonoEngine against pycolmap's incremental mapping on the same frames
(sinus-35 and KITTI 07 first 160 frames: time, Sim(3)-aligned ATE against the reference and
against each other) and monocular dense depth on synthetic keyframes with GT poses (MAE after
scale alignment, density). Writes bench/results/bench_mono.json.

pycolmap: SIFT (CPU, COLMAP's default 8192 features) on the images scaled to a longest side of
COLMAP_MAX_SIZE[set] px, sequential matching (10 following images, quadratic overlap), incremental
mapping with one shared PINHOLE camera of the known intrinsics kept fixed. Its mapping varies from
run to run (RANSAC): it runs COLMAP_TRIES times on the same matches (random seeds 0, 1, ...) and
the best try against the reference is its figure (every try's is recorded). Our engine works on
its own working image (MonoConfig.max_width) and is deterministic (one run). Both are timed
wall-clock in the same run on this machine (pycolmap: extraction, matching and its best try's
mapping).

Synthetic loop (section "synthetic_loop"): a rendered out-and-back mono sequence whose last pose
equals its first, run with loop closure off and on: Sim(3)-aligned ATE and the start-return gap
(the error of the estimated relative pose between the first and the last frame, translation scaled
by the ATE's Sim(3) scale; no alignment can hide it since ground truth has them equal).

Run alone: python -m bench.bench_mono [--skip-colmap] [--skip-ours]
[--only real|synthetic_loop|mono_depth] (--only runs one section and merges it into the
existing bench_mono.json; real: both real sets).
"""

from __future__ import annotations

import argparse
import json
import logging
import shutil
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from engine.config import Config, MonoDepthConfig
from engine.depth.mono import Undistorter, depth_from_views
from engine.eval.trajectory import evaluate, loop_sim3_error, start_return_gap
from engine.slam.mono.engine import run_offline
from frontends.sources.sim.synthetic import out_and_back_source

log = logging.getLogger(__name__)

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data"
SETS = {
    "sinus-35": SHARED / "mono-endo" / "sinus-35",
    "kitti07-mono-160": SHARED / "trajectories" / "kitti07-mono-160",
}
# Longest image side SIFT works at: the 1920x1080 sinus frames at half size, KITTI at full size.
COLMAP_MAX_SIZE = {"sinus-35": 960, "kitti07-mono-160": -1}
COLMAP_TRIES = 3


# ----------------------------------------------------------------------------------------------
# pycolmap, headless
# ----------------------------------------------------------------------------------------------


@dataclass
class ColmapResult:
    """What one pycolmap mapping produced.

    poses: image name -> T_world_cam of the largest model. seconds: stage -> wall time (the
    extraction and matching shared by every try). n_models: models COLMAP made. n_points: 3-D
    points of the largest model. seed: the mapper's random seed.
    """

    poses: dict[str, np.ndarray] = field(default_factory=dict)
    seconds: dict[str, float] = field(default_factory=dict)
    n_models: int = 0
    n_points: int = 0
    version: str = ""
    seed: int = -1


def run_colmap(
    image_dir: Path,
    names: list[str],
    K: np.ndarray,
    work_dir: Path,
    max_image_size: int = -1,
    mask_path: Path | None = None,
    overlap: int = 10,
    max_features: int = 8192,
    seeds: tuple[int, ...] = (0,),
) -> list[ColmapResult]:
    """SIFT extraction, sequential matching, then incremental mapping with one fixed PINHOLE
    camera once per seed (on the same matches).

    Args:
        image_dir: folder holding the images. names: their file names in time order.
        K: 3x3 intrinsics of the full-size images (kept fixed in the bundle adjustment).
        work_dir: scratch folder (database, models); emptied first.
        max_image_size: SIFT works on images scaled to this longest side (-1: full size);
            COLMAP reports keypoints in full-size pixels.
        mask_path: optional single image-size mask (0 = no features) for every image.
        overlap: sequential matching with this many following images (quadratic overlap).
        max_features: SIFT features per image (COLMAP's default).
        seeds: the mapper's random seeds, one mapping each.

    Returns:
        One ColmapResult per seed.
    """
    import pycolmap

    if work_dir.exists():
        shutil.rmtree(work_dir)
    work_dir.mkdir(parents=True)
    db = work_dir / "database.db"
    seconds = {}
    # 1. SIFT features with a single shared PINHOLE camera of the known intrinsics.
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "PINHOLE"
    reader.camera_params = ",".join(f"{x:.6f}" for x in (K[0, 0], K[1, 1], K[0, 2], K[1, 2]))
    if mask_path is not None:
        reader.camera_mask_path = str(mask_path)
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = max_image_size
    extraction.sift.max_num_features = max_features
    t0 = time.perf_counter()
    pycolmap.extract_features(
        db, image_dir, image_names=names, camera_mode=pycolmap.CameraMode.SINGLE,
        reader_options=reader, extraction_options=extraction, device=pycolmap.Device.cpu,
    )  # fmt: skip
    seconds["extract"] = time.perf_counter() - t0
    # 2. Sequential matching with geometric verification.
    pairing = pycolmap.SequentialPairingOptions()
    pairing.overlap = overlap
    t0 = time.perf_counter()
    pycolmap.match_sequential(db, pairing_options=pairing, device=pycolmap.Device.cpu)
    seconds["match"] = time.perf_counter() - t0
    out = []
    for seed in seeds:
        res = ColmapResult(version=pycolmap.__version__, seed=seed, seconds=dict(seconds))
        # 3. Incremental mapping; the intrinsics stay fixed.
        opts = pycolmap.IncrementalPipelineOptions()
        opts.random_seed = seed
        opts.ba_refine_focal_length = False
        opts.ba_refine_principal_point = False
        opts.ba_refine_extra_params = False
        opts.mapper.abs_pose_refine_focal_length = False
        opts.mapper.abs_pose_refine_extra_params = False
        t0 = time.perf_counter()
        models = pycolmap.incremental_mapping(db, image_dir, work_dir / f"sparse-{seed}", opts)
        res.seconds["map"] = time.perf_counter() - t0
        res.seconds["total"] = sum(res.seconds.values())
        res.n_models = len(models)
        out.append(res)
        if not models:
            continue
        rec = max(models.values(), key=lambda r: r.num_reg_images())
        for img in rec.images.values():
            if img.has_pose:
                # COLMAP stores cam_from_world; the engine's convention is world-from-camera.
                T_cam_world = np.eye(4)
                T_cam_world[:3, :] = img.cam_from_world().matrix()
                res.poses[img.name] = np.linalg.inv(T_cam_world)
        res.n_points = rec.num_points3D()
    return out


# ----------------------------------------------------------------------------------------------
# The two real sequences
# ----------------------------------------------------------------------------------------------


def open_mono_set(name: str):
    """(source, image folder, image names in frame order, mask file or None) of a real set."""
    from frontends.sources.datasets_mono import KittiMonoSource, SinusSource

    folder = SETS[name]
    if name == "sinus-35":
        src, mask = SinusSource(folder), folder / "undistorted_mask.bmp"
    else:
        src, mask = KittiMonoSource(folder), None
    return src, src.files[0].parent, [p.name for p in src.files], mask


def _ate(t_est, P_est, t_ref, P_ref) -> dict:
    """Sim(3)-aligned ATE summary of an estimate against a reference (same time base)."""
    ev = evaluate(t_est, P_est, t_ref, P_ref, align="sim3", max_diff=1e-3)
    return {
        "ate_rmse_m": ev["ate"]["rmse"],
        "ate_percent_of_path": ev["ate_percent"],
        "path_length_ref_m": ev["path_length_ref_m"],
        "matched": ev["n_matched"],
        "scale": ev["ate"]["scale"],
    }


def colmap_side(name: str, work: Path) -> tuple[dict, tuple[np.ndarray, np.ndarray] | None]:
    """pycolmap on one set, COLMAP_TRIES mappings: the best try's figures (each try's ATE
    listed), and its (timestamps, poses) on the source's time base."""
    src, image_dir, names, mask = open_mono_set(name)
    t_ref, P_ref = src.ground_truth()
    K = np.asarray(src.calibration.K, dtype=np.float64)
    tries = run_colmap(image_dir, names, K, work / f"colmap-{name}", COLMAP_MAX_SIZE[name], mask,
                       seeds=tuple(range(COLMAP_TRIES)))  # fmt: skip
    scored = []
    for res in tries:
        if len(res.poses) < 3:
            scored.append((np.inf, res, None, None))
            continue
        # Image names map to frame indices, hence to the reference timestamps.
        idx = np.array(sorted(names.index(n) for n in res.poses))
        traj = (np.asarray(t_ref)[idx], np.array([res.poses[names[i]] for i in idx]))
        ev = _ate(*traj, t_ref, P_ref)
        scored.append((ev["ate_percent_of_path"], res, ev, traj))
    best = min(range(len(scored)), key=lambda i: scored[i][0])
    _, res, ev, traj = scored[best]
    out = {
        "pycolmap_version": res.version,
        "seconds": {k: round(v, 2) for k, v in res.seconds.items()},
        "frames": len(names),
        "registered": len(res.poses),
        "models": res.n_models,
        "points": res.n_points,
        "sift_max_image_size": COLMAP_MAX_SIZE[name],
        "seed": res.seed,
        "tries": [
            {
                "seed": r.seed,
                "registered": len(r.poses),
                "models": r.n_models,
                "map_s": round(r.seconds["map"], 2),
                "ate_percent_of_path": None if e is None else e["ate_percent_of_path"],
            }
            for _, r, e, _ in scored
        ],  # fmt: skip
    }
    if ev is None:
        return out, None
    out["vs_reference"] = ev
    return out, traj


def ours_side(name: str, work: Path) -> tuple[dict, tuple[np.ndarray, np.ndarray] | None]:
    """Our MonoEngine through the Runner on one set: figures and its trajectory."""
    from engine.slam.mono.engine import MonoEngine
    from frontends.runner import Runner

    src, _, _, _ = open_mono_set(name)
    t_ref, P_ref = src.ground_truth()
    cfg = Config.load(None, "mono")
    engine = MonoEngine(cfg, src.calibration, mask=getattr(src, "mask", None))
    out_dir = work / f"ours-{name}"
    t0 = time.perf_counter()
    Runner(engine, src, out_dir, cfg, progress=False, source_name=name).run()
    wall = time.perf_counter() - t0
    run = json.loads((out_dir / "run.json").read_text())
    t, P = engine.trajectory()
    out = {
        "seconds": {"total": round(wall, 2)},
        "frames": run["frames"],
        "keyframes": run["keyframes"],
        "tracking_losses": run["tracking_losses"],
        "fps": run["fps"],
        "working_size": list(engine.size),
        "loops": len(engine.loops),
        "relocalisations": engine.relocalisations,
        "stages": run["stages"],
    }
    if len(P) < 3:
        return out, None
    out["vs_reference"] = _ate(t, P, t_ref, P_ref)
    return out, (t, P)


def bench_real(name: str, work: Path, colmap: bool = True, ours: bool = True) -> dict:
    """Both systems on one real set, and each one's ATE against the other."""
    if not SETS[name].is_dir():
        return {"skipped": f"{SETS[name]} not found"}
    res: dict = {"data": str(SETS[name])}
    trajs = {}
    for side, run, enabled in (("pycolmap", colmap_side, colmap), ("ours", ours_side, ours)):
        if not enabled:
            continue
        try:
            res[side], trajs[side] = run(name, work)
        except Exception as e:  # keep the other side's figures
            log.exception("%s on %s failed", side, name)
            res[side] = {"failed": f"{type(e).__name__}: {e}"}
    if trajs.get("pycolmap") is not None and trajs.get("ours") is not None:
        res["ours_vs_pycolmap"] = _ate(*trajs["ours"], *trajs["pycolmap"])
        res["pycolmap_vs_ours"] = _ate(*trajs["pycolmap"], *trajs["ours"])
        res["time_ratio_ours_over_pycolmap"] = round(
            res["ours"]["seconds"]["total"] / res["pycolmap"]["seconds"]["total"], 3
        )
    return res


# ----------------------------------------------------------------------------------------------
# Monocular dense depth on synthetic keyframes with GT poses
# ----------------------------------------------------------------------------------------------

DEPTH_KEYFRAMES = (60, 120, 180)
DEPTH_OFFSETS = (-60, -40, -20, 20, 40, 60)  # neighbour frames (about 2-6 mm baselines)


def depth_errors(depth: np.ndarray, gt: np.ndarray) -> dict:
    """Density, unaligned and median-scale-aligned relative errors of one depth map."""
    ok = np.isfinite(depth) & np.isfinite(gt)
    e, g = depth[ok].astype(np.float64), gt[ok].astype(np.float64)
    s = float(np.median(g / e))
    rel = np.abs(s * e - g) / g
    return {
        "density_percent": 100.0 * float(ok.sum()) / float(np.isfinite(gt).sum()),
        "mae_aligned_percent_of_depth": 100.0 * float(np.mean(np.abs(s * e - g)) / g.mean()),
        "absrel_aligned_percent": 100.0 * float(rel.mean()),
        "absrel_unaligned_percent": 100.0 * float(np.mean(np.abs(e - g) / g)),
        "p95_rel_aligned_percent": 100.0 * float(np.percentile(rel, 95)),
        "scale": s,
    }


def _depth_source(width: int):
    """The synthetic mono sequence of the depth benches (250 frames, 4:3) and its undistorter."""
    from frontends.sources.sim.synthetic import SyntheticStereoSource

    src = SyntheticStereoSource(seed=0, n_frames=250, mono=True, width=width, height=width * 3 // 4)
    return src, Undistorter(src.calibration)


def bench_depth(width: int = 640) -> dict:
    """Mono dense depth of synthetic keyframes from GT-posed neighbours, per flow setting."""
    src, und = _depth_source(width)
    _, poses = src.ground_truth()
    frames = sorted({k + o for k in DEPTH_KEYFRAMES for o in (0, *DEPTH_OFFSETS)})
    images = {i: und(src.render(i)[0]) for i in frames}
    gts = {k: und(src.depth(k), nearest=True) for k in DEPTH_KEYFRAMES}
    variants = {
        "dis_medium": MonoDepthConfig(),
        "dis_fast": MonoDepthConfig(flow="dis_fast"),
        "dis_medium_half_res_flow": MonoDepthConfig(flow_scale=0.5),
        "dis_medium_3_views": MonoDepthConfig(max_neighbours=3),
    }
    out: dict = {"size": [width, width * 3 // 4], "keyframes": list(DEPTH_KEYFRAMES),
                 "neighbour_offsets": list(DEPTH_OFFSETS), "poses": "ground truth"}  # fmt: skip
    for vname, cfg in variants.items():
        per, secs = [], []
        for k in DEPTH_KEYFRAMES:
            # Nearest views first, alternating sides, so max_neighbours keeps the closest ones.
            order = sorted(DEPTH_OFFSETS, key=lambda o: (abs(o), o))
            views = [(images[k + o], poses[k + o]) for o in order]
            t0 = time.perf_counter()
            dm = depth_from_views(images[k], poses[k], views, und.K, cfg)
            secs.append(time.perf_counter() - t0)
            per.append(depth_errors(dm.depth, gts[k]))
        out[vname] = {key: float(np.mean([p[key] for p in per])) for key in per[0]}
        out[vname]["seconds_per_keyframe"] = float(np.mean(secs))
    return out


def bench_depth_pipeline(width: int = 640) -> dict:
    """Mono dense depth as the pipeline makes it: MonoEngine (its own poses, dense depth on) over
    the synthetic sequence of bench_depth; each keyframe's depth against the rendered depth,
    scale-aligned per keyframe (the target's measure) and by the trajectory's one Sim(3) scale."""
    from engine.eval.trajectory import ate
    from engine.slam.mono.engine import MonoConfig, MonoEngine

    src, und = _depth_source(width)
    cfg = Config.load(None, "mono")
    cfg.run.async_backend = False
    eng = MonoEngine(cfg, src.calibration, mono=MonoConfig())
    depths = {}
    t0 = time.perf_counter()
    for f in src:
        r = eng.step(f)
        if r.depth is not None and r.depth_keyframe is not None:
            depths[r.depth_keyframe.frame_index] = r.depth.depth
    eng.finish()
    sec = time.perf_counter() - t0
    t, P = eng.trajectory()
    t_ref, P_ref = src.ground_truth()
    scale = ate(P, np.asarray(P_ref)[np.searchsorted(t_ref, t)], align="sim3")["scale"]
    per, glob = [], []
    for fi, d in sorted(depths.items()):
        gt = und(src.depth(fi), nearest=True)
        if gt.shape != d.shape:
            continue
        per.append(depth_errors(d, gt))
        ok = np.isfinite(d) & np.isfinite(gt)
        glob.append(100.0 * float(np.mean(np.abs(scale * d[ok] - gt[ok])) / gt[ok].mean()))
    keys = ("density_percent", "mae_aligned_percent_of_depth", "absrel_aligned_percent",
            "p95_rel_aligned_percent")  # fmt: skip
    out = {key: float(np.mean([p[key] for p in per])) for key in keys} if per else {}
    out |= {
        "keyframes": len(per),
        "mae_aligned_percent_of_depth_max": max(p["mae_aligned_percent_of_depth"] for p in per),
        "mae_trajectory_scale_percent_of_depth": float(np.mean(glob)),
        "size": [width, width * 3 // 4],
        "poses": "the pipeline's own (MonoEngine, loop closure on)",
        "seconds": round(sec, 1),
    }
    return out


# ----------------------------------------------------------------------------------------------
# Synthetic loop: drift between start and return with and without loop closure
# ----------------------------------------------------------------------------------------------

# name: (seed, frames, advance m, width px). The same two loops at 320x240 and at 640x480 (the
# tracking target's size), and a longer one (more drift to remove).
LOOP_SCENES = {
    "seed2_200f_30mm": (2, 200, 0.03, 320),
    "seed1_300f_40mm": (1, 300, 0.04, 320),
    "seed2_200f_30mm_640": (2, 200, 0.03, 640),
    "seed1_300f_40mm_640": (1, 300, 0.04, 640),
    "seed3_400f_60mm": (3, 400, 0.06, 320),
}


def _loop_runs(src, frames, **mono) -> dict:
    """One loop scene with loop closure off and on (MonoConfig overrides in mono): the gaps,
    their reduction, loops and their Sim(3) errors."""
    r: dict = {}
    for key, lc in (("without_loop_closure", False), ("with_loop_closure", True)):
        t0 = time.perf_counter()
        eng = run_offline(src, frames, loop_closure=lc, dense_depth=False, **mono)
        sec = time.perf_counter() - t0
        gap = start_return_gap(*eng.trajectory(), *src.ground_truth())
        r[key] = gap | {
            "seconds": round(sec, 2),
            "keyframes": len(eng.kf_times),
            "loops": [
                {k: v for k, v in lp.items() if k != "S"}
                | {
                    "sim3_vs_gt": loop_sim3_error(
                        eng.kf_times, lp, *src.ground_truth(), gap["scale"]
                    )
                }
                for lp in eng.loops
            ],
            "tracking_losses": eng.tracking_losses,
        }
    off, on = r["without_loop_closure"], r["with_loop_closure"]
    r["gap_reduction"] = off["gap_m"] / max(on["gap_m"], 1e-12)
    r["gap_rotation_reduction"] = off["gap_deg"] / max(on["gap_deg"], 1e-12)
    return r


def bench_loop() -> dict:
    """MonoEngine on the synthetic loops with loop closure off and on: the default settings,
    and with the keyframe observations left as frame-to-frame KLT tracked them (`klt_only`,
    MonoConfig.align_first_view = False)."""
    out: dict = {"scenes": {}, "klt_only": {"scenes": {}}}
    for name, (seed, n, adv, width) in LOOP_SCENES.items():
        src = out_and_back_source(seed, n, adv, width)
        frames = list(src)
        head = {"frames": n, "advance_m": adv, "size": [width, width * 3 // 4]}
        out["scenes"][name] = head | _loop_runs(src, frames)
        out["klt_only"]["scenes"][name] = head | _loop_runs(src, frames, align_first_view=False)
    for o in (out, out["klt_only"]):
        red = [r["gap_reduction"] for r in o["scenes"].values()]
        o["gap_reduction_min"] = min(red)
        o["scenes_with_5x"] = [sum(x >= 5.0 for x in red), len(red)]
    return out


# ----------------------------------------------------------------------------------------------
# Driver
# ----------------------------------------------------------------------------------------------


def _fmt(d: dict, *keys: str, scale: float = 1.0, spec: str = ".3f") -> str:
    for k in keys:
        if not isinstance(d, dict) or k not in d:
            return "-"
        d = d[k]
    return format(d * scale, spec) if isinstance(d, int | float) else str(d)


def print_table(res: dict) -> None:
    """The figures as a plain-text table."""
    print(f"{'set':18} {'system':9} {'reg/frames':>10} {'time s':>8} {'ATE m':>9} {'ATE %':>7}")
    for name in SETS:
        r = res.get(name, {})
        for side in ("pycolmap", "ours"):
            s = r.get(side)
            if not s:
                continue
            reg = f"{s.get('registered', s.get('frames', '-'))}/{s.get('frames', '-')}"
            print(
                f"{name:18} {side:9} {reg:>10} {_fmt(s, 'seconds', 'total', spec='.1f'):>8} "
                f"{_fmt(s, 'vs_reference', 'ate_rmse_m', spec='.4f'):>9} "
                f"{_fmt(s, 'vs_reference', 'ate_percent_of_path', spec='.2f'):>7}"
            )
        if "ours_vs_pycolmap" in r:
            cross = r["ours_vs_pycolmap"]["ate_percent_of_path"]
            print(
                f"{name:18} ours vs pycolmap ATE {cross:.2f} %"
                f"; time ratio ours/pycolmap {r['time_ratio_ours_over_pycolmap']:.3f}"
            )
    d = res.get("mono_depth_synthetic", {})
    for v, f in d.items():
        if isinstance(f, dict) and "density_percent" in f:
            print(
                f"mono depth {v:26} MAE(aligned) {_fmt(f, 'mae_aligned_percent_of_depth')} % "
                f"AbsRel(unaligned) {_fmt(f, 'absrel_unaligned_percent')} % density "
                f"{_fmt(f, 'density_percent', spec='.1f')} % "
                f"{_fmt(f, 'seconds_per_keyframe', spec='.2f')} s/kf"
            )


def main(
    out_dir: Path | None = None, colmap: bool = True, ours: bool = True, only: str | None = None
) -> dict:
    """Run the monocular benchmark; write bench_mono.json into out_dir.

    Args:
        out_dir: results folder. colmap, ours: run either side on the real sets.
        only: "real" (the two real sets), "synthetic_loop" or "mono_depth" runs that section
            alone and merges it into the existing file.
    """
    out_dir = Path(out_dir or ROOT / "bench" / "results")
    out_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    if only is not None:
        path = out_dir / "bench_mono.json"
        res = json.loads(path.read_text()) if path.exists() else {}
        if only == "real":
            with tempfile.TemporaryDirectory() as tmp:
                for name in SETS:
                    res[name] = bench_real(name, Path(tmp), colmap=colmap, ours=ours)
            print_table(res)
        elif only == "synthetic_loop":
            res["synthetic_loop"] = bench_loop()
            res["synthetic_loop"]["seconds"] = round(time.perf_counter() - t0, 1)
            print_loop(res["synthetic_loop"])
        else:
            res["mono_depth_synthetic"] = bench_depth()
            res["mono_depth_synthetic"]["in_pipeline"] = bench_depth_pipeline()
            print(json.dumps(res["mono_depth_synthetic"]["in_pipeline"], indent=1))
        path.write_text(json.dumps(res, indent=2))
        return res
    res: dict = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name in SETS:
            res[name] = bench_real(name, Path(tmp), colmap=colmap, ours=ours)
    res["mono_depth_synthetic"] = bench_depth()
    res["mono_depth_synthetic"]["in_pipeline"] = bench_depth_pipeline()
    res["synthetic_loop"] = bench_loop()
    res["targets"] = {
        "sinus_ate_percent_max": 2.0,
        "kitti_ate_at_most_pycolmap": True,
        "mono_depth_mae_percent_max": 3.0,
        "synthetic_loop_ate_percent_max": 1.0,
        "synthetic_loop_gap_reduction_min": 5.0,
    }
    res["seconds"] = round(time.perf_counter() - t0, 1)
    (out_dir / "bench_mono.json").write_text(json.dumps(res, indent=2))
    print_table(res)
    print_loop(res["synthetic_loop"])
    return res


def print_loop(loop: dict, label: str = "") -> None:
    """The synthetic-loop figures as text (then those of the klt_only variant)."""
    for name, r in loop["scenes"].items():
        name = label + name
        for key in ("without_loop_closure", "with_loop_closure"):
            f = r[key]
            print(
                f"loop {name:16} {key:21} ATE {f['ate_percent_of_path']:.2f} % gap "
                f"{f['gap_percent_of_path']:.2f} % {1e3 * f['gap_m']:.3f} mm {f['gap_deg']:.2f} deg"
                f" loops {len(f['loops'])} kfs {f['keyframes']} {f['seconds']:.1f} s"
            )
            for lp in f["loops"]:
                e = lp["sim3_vs_gt"]
                print(
                    f"    loop kf {lp['keyframe']} -> {lp['candidate']}: {lp['inliers']} inliers"
                    f" ({lp['ransac_inliers']} RANSAC), Sim(3) vs GT {e['rotation_deg']:.3f} deg"
                    f" {1e3 * e['translation_m']:.3f} mm (of {1e3 * e['gt_distance_m']:.2f} mm)"
                )
        print(f"loop {name:16} gap reduction x{r['gap_reduction']:.2f}")
    if "klt_only" in loop:
        print_loop(loop["klt_only"], "klt_only ")


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--skip-colmap", action="store_true")
    ap.add_argument("--skip-ours", action="store_true")
    ap.add_argument("--only", choices=["real", "synthetic_loop", "mono_depth"], default=None)
    a = ap.parse_args(sys.argv[1:])
    logging.basicConfig(level=logging.WARNING)
    main(colmap=not a.skip_colmap, ours=not a.skip_ours, only=a.only)
