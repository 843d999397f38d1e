"""Texture real recordings end to end and render the models into a keyframe and a held-out view.

Sets (../shared/data):
- sinus-35: `endofuse run --mode mono --texture`-style run (35 real sinus-endoscopy frames);
  held-out view: a non-keyframe frame at its tracked pose (trajectory.tum).
- 7-Scenes redkitchen (RGB-D, first KITCHEN_FRAMES frames, room light), mesh decimated to
  KITCHEN_FACES faces; held-out view: the non-keyframe frame nearest the middle at its tracked
  pose, its own colour image.
- Hamlyn f7 heart (frame 100) and an OpenCV stereo chessboard pair: one stereo frame each
  (`endofuse run`, the rig of the OpenCV set calibrated by `endofuse calibrate stereo` from its 13
  pairs); held-out view: the right camera's raw image at the rig's right-from-left pose.

For each set: (a) the TSDF mesh's vertex colours, (b) one view per face without colour
correction, (c) the default method (views blended per face, gains without a light model),
(d) `--albedo` (tip-light model flattened, one view per face, seam levelling), rendered by ray
casting (texture/render.py). Figures: coverage of the valid (lit) image area by the textured
model; photometric MAE against the real held-out image over the pixels every method renders
(valid region, no highlights), after each method's best global gain; faces, texels, seconds
per stage. PNGs: real | (a) | (b) | (c) | (d) per view in bench/results/.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from bench.bench_texture import _variant
from engine.errors import EndofuseError
from texture.evaluate import keyframe_view, read_textured_obj, render_models, view_figures

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
SINUS = DATA / "mono-endo" / "sinus-35"
KITCHEN = DATA / "rgbd" / "7scenes-redkitchen-150"
KITCHEN_FRAMES = 60
KITCHEN_FACES = 100000
HAMLYN = DATA / "stereo-endo" / "hamlyn-f7-heart"
OPENCV = DATA / "calib" / "opencv-stereo-chessboard"
OPENCV_PAIR = "01"
# One stereo frame per set: each voxel sees one observation, so mesh from a weight of 0.3.
# texture.run.main settings of the textured methods.
VARIANTS = {
    "b_best_view": {"color_correction": False, "albedo": True},
    "c_full": {},
    "d_albedo": {"albedo": True},
}


def _cli(*args: str) -> float:
    """Run `endofuse ARGS` as a user does (a subprocess); returns the wall seconds."""
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "frontends.cli", *args], cwd=ROOT, check=True,
                   capture_output=True)  # fmt: skip
    return round(time.perf_counter() - t0, 2)


def _texture(run: Path, surface: str = "tsdf", faces: int | None = None) -> tuple[dict, dict]:
    """Texture the run once per VARIANTS entry: models and texture.json figures."""
    from texture import run as trun

    models, figures = {}, {}
    for name, kw in VARIANTS.items():
        d = _variant(run, name)
        t0 = time.perf_counter()
        tex = trun.main(d, surface=surface, faces=faces, **kw)
        figures[name] = json.loads((tex / "texture.json").read_text())
        figures[name]["wall_s"] = round(time.perf_counter() - t0, 2)
        models[name] = read_textured_obj(tex / "model.obj")
    return models, figures


def _view_figures(name: str, real: np.ndarray, valid: np.ndarray, renders: dict, out_dir: Path):
    """Coverage and photometric error of one view; writes real | (a) | (b) | (c) | (d) as PNG."""
    path = out_dir / f"texture_{name}.png"
    fig = view_figures(real, valid, renders, png=path)
    fig["png"] = str(path.relative_to(ROOT)) if path.is_relative_to(ROOT) else str(path)
    return fig


def _set_sinus(tmp: Path, out_dir: Path) -> dict:
    """sinus-35 in mono mode; held out: the non-keyframe frame nearest the middle."""
    from engine.io.trajectory import read_tum
    from engine.masks import valid_region_mask
    from engine.types import CameraModel
    from frontends.sources.datasets_mono import SinusSource

    run = tmp / "sinus" / "run"
    wall = _cli("run", str(SINUS), "--mode", "mono", "--out", str(run))
    models, tex = _texture(run)
    src = SinusSource(SINUS)
    frames = list(src)
    # The working image of the mono engine: the pinhole frame scaled to at most 960 px.
    cams = json.loads((run / "keyframes" / "cameras.json").read_text())
    K, w, h = np.asarray(cams["K"]), cams["width"], cams["height"]
    maps = cv2.initUndistortRectifyMap(src.calibration.K, src.calibration.D, None, K, (w, h),
                                       cv2.CV_32FC1)  # fmt: skip
    kf_t = {round(k["timestamp"], 6) for k in cams["keyframes"]}
    ts, poses = read_tum(run / "trajectory.tum")
    by_t = {round(float(t), 6): T for t, T in zip(ts, poses, strict=True)}
    cand = [i for i, fr in enumerate(frames)
            if round(fr.timestamp, 6) not in kf_t and round(fr.timestamp, 6) in by_t]  # fmt: skip
    held = min(cand, key=lambda i: abs(i - len(frames) // 2))
    real = cv2.remap(frames[held].image, *maps, cv2.INTER_LINEAR)
    valid = cv2.remap(src.mask, *maps, cv2.INTER_NEAREST) > 0 if src.mask is not None else (
        valid_region_mask(real) > 0)  # fmt: skip
    cam = CameraModel(K=K, D=np.zeros(5), width=w, height=h)
    kcam, kT, kimg, kvalid, kid = keyframe_view(run)
    views = {
        f"sinus35_kf{kid}": _view_figures(
            f"sinus35_kf{kid}", kimg, kvalid, render_models(run, models, kcam, kT), out_dir
        ),
        f"sinus35_heldout_frame{held:02d}": _view_figures(
            f"sinus35_heldout_frame{held:02d}", real, valid,
            render_models(run, models, cam, by_t[round(frames[held].timestamp, 6)]), out_dir,
        ),
    }  # fmt: skip
    return _set_figures("sinus-35 (mono)", run, wall, tex, views)


def _set_kitchen(tmp: Path, out_dir: Path) -> dict:
    """7-Scenes redkitchen RGB-D; held out: the non-keyframe frame nearest the middle."""
    from engine.io.trajectory import read_tum
    from engine.types import CameraModel

    run = tmp / "kitchen" / "run"
    wall = _cli("run", str(KITCHEN), "--mode", "rgbd", "--max-frames", str(KITCHEN_FRAMES),
                "--out", str(run))  # fmt: skip
    models, tex = _texture(run, faces=KITCHEN_FACES)
    cams = json.loads((run / "keyframes" / "cameras.json").read_text())
    K, w, h = np.asarray(cams["K"]), cams["width"], cams["height"]
    kf_t = {round(k["timestamp"], 6) for k in cams["keyframes"]}
    ts, poses = read_tum(run / "trajectory.tum")
    # 7-Scenes has no timestamps: the source gives frame i the time i / 30 s.
    cand = [j for j, t in enumerate(ts) if round(float(t), 6) not in kf_t]
    j = min(cand, key=lambda k: abs(k - len(ts) // 2))
    held = int(round(float(ts[j]) * 30))
    real = cv2.imread(str(KITCHEN / f"frame-{held:06d}.color.jpg"))
    cam = CameraModel(K=K, D=np.zeros(5), width=w, height=h)
    kcam, kT, kimg, kvalid, kid = keyframe_view(run)
    views = {
        f"kitchen_kf{kid}": _view_figures(
            f"kitchen_kf{kid}", kimg, kvalid, render_models(run, models, kcam, kT), out_dir
        ),
        f"kitchen_heldout_frame{held:02d}": _view_figures(
            f"kitchen_heldout_frame{held:02d}", real, np.ones((h, w), bool),
            render_models(run, models, cam, poses[j]), out_dir,
        ),
    }  # fmt: skip
    return _set_figures("7-Scenes redkitchen (RGB-D)", run, wall, tex, views)


def _set_stereo(
    tmp: Path, out_dir: Path, name: str, source: Path, right_image: Path, calib: Path | None
) -> dict:
    """One stereo frame; held out: the raw right image at the rig's right-from-left pose."""
    from engine.camera import pose_inverse
    from engine.io.trajectory import read_tum
    from engine.masks import valid_region_mask
    from frontends.calib_io import load_calibration

    run = tmp / name / "run"
    # the default fusion weights adapt to a voxel's views: one pair needs no config
    args = ["run", str(source), "--out", str(run)]
    wall = _cli(*args, *(["--calib", str(calib)] if calib else []))
    # One frame leaves the stereo holes in the TSDF mesh; the Poisson surface bridges them.
    models, tex = _texture(run, "poisson")
    rig = load_calibration(run / "calibration.yaml")
    _, poses = read_tum(run / "trajectory.tum")
    T_world_right = poses[0] @ pose_inverse(rig.T_right_left)
    right = cv2.imread(str(right_image))
    kcam, kT, kimg, kvalid, kid = keyframe_view(run)
    views = {
        f"{name}_kf{kid}": _view_figures(
            f"{name}_kf{kid}", kimg, kvalid, render_models(run, models, kcam, kT), out_dir
        ),
        f"{name}_heldout_right": _view_figures(
            f"{name}_heldout_right", right, valid_region_mask(right) > 0,
            render_models(run, models, rig.right, T_world_right), out_dir,
        ),
    }  # fmt: skip
    return _set_figures(name, run, wall, tex, views)


def _set_figures(label: str, run: Path, wall: float, tex: dict, views: dict) -> dict:
    """The figures of one set: run stages, texture stages, faces, texels, views."""
    rj = json.loads((run / "run.json").read_text())
    c = tex["c_full"]
    return {
        "set": label,
        "surface": c["surface"],
        "frames": rj["frames"],
        "keyframes": rj["keyframes"],
        "run_wall_s": wall,
        "run_stage_ms": {k: v["mean_ms"] for k, v in rj["stages"].items()},
        "faces": c["faces"],
        "texels": int(np.prod(c["atlas_size"]) * c["atlases"]),
        # A mono run without known_scale_m has no millimetres: its density is per scene unit.
        "texels_per_mm": c.get("texels_per_mm"),
        "texels_per_unit": c.get("texels_per_unit"),
        "faces_without_view": c["faces_without_view"],
        "texture_seconds": {k: t["seconds"] for k, t in tex.items()},
        "texture_wall_s": {k: t["wall_s"] for k, t in tex.items()},
        "views": views,
    }


def main(out_dir: Path | None = None) -> dict:
    """Run the real-data texture benchmark; write bench_texture_real.json and PNGs to out_dir."""
    out_dir = Path(out_dir or ROOT / "bench" / "results")
    out_dir.mkdir(parents=True, exist_ok=True)
    res: dict = {"sets": {}}
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp_s:
        tmp = Path(tmp_s)
        if SINUS.is_dir():
            res["sets"]["sinus35"] = _set_sinus(tmp, out_dir)
        if KITCHEN.is_dir():
            res["sets"]["kitchen"] = _set_kitchen(tmp, out_dir)
        if HAMLYN.is_dir():
            res["sets"]["hamlyn"] = _set_stereo(
                tmp, out_dir, "hamlyn", HAMLYN, sorted(HAMLYN.glob("*_R_*.png"))[0], None
            )
        if OPENCV.is_dir():
            pair = tmp / "opencv_pair"
            for side in ("left", "right"):
                (pair / side).mkdir(parents=True)
                (pair / side / f"{side}{OPENCV_PAIR}.jpg").symlink_to(
                    OPENCV / f"{side}{OPENCV_PAIR}.jpg"
                )
            rig = tmp / "opencv_rig.yaml"
            lefts = sorted(OPENCV.glob("left[0-9][0-9].jpg"))
            rights = sorted(OPENCV.glob("right[0-9][0-9].jpg"))
            board = ["--board", "9x6", "--square", "25", "--unit", "mm", "--out", str(rig)]
            calib_s = _cli(
                "calibrate", "stereo", *map(str, lefts), "--right", *map(str, rights), *board
            )
            try:
                res["sets"]["opencv"] = _set_stereo(
                    tmp, out_dir, "opencv", pair, OPENCV / f"right{OPENCV_PAIR}.jpg", rig
                )
                res["sets"]["opencv"]["calibrate_s"] = calib_s
            except EndofuseError as e:
                # A set the pipeline gives nothing to texture is a figure too, not the end.
                res["sets"]["opencv"] = {"set": "opencv", "error": str(e), "views": {}}
    res["total_s"] = round(time.perf_counter() - t0, 1)
    (out_dir / "bench_texture_real.json").write_text(json.dumps(res, indent=2) + "\n")
    for key, s in res["sets"].items():
        for vname, v in s["views"].items():
            print(f"{key} {vname}: coverage (c) {v['coverage']['c_full']:.3f}, MAE "
                  f"{v['photometric_mae_gain']}")  # fmt: skip
    return res


if __name__ == "__main__":
    main()
