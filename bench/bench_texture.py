"""Texture benchmark: vertex colours vs best view vs the full method, against the known albedo.

The embedded default recording (synthetic tube, seed 0: light at the scope tip with 1/r^2
fall-off, vignetting, specular highlights, sensor noise) is run through `endofuse run`; its run
directory is textured by texture/run.py with `albedo=True` (the light moves with the camera
here), (b) without and (c) with colour correction and seam levelling, and (d) with the defaults
(views blended per face, no light model: looks like the video, not the albedo); (a) is the
run's TSDF mesh with its fused vertex colours. Each model is rendered (texture/render.py, ray
casting through the true distorted left camera at the run's own estimated pose) into HELD-OUT
frames (never keyframes) and compared with the truth: the unlit albedo of the same frame at its
GT pose (StereoRenderer.render_albedo), with the camera's optics blur (Gaussian sigma 0.6 px)
and gamma 1/2.2 applied, as 8-bit BGR.

Photometric error (per method): over the pixels where the truth and all three renders show the
surface (4 px image margin dropped), MAE = mean over pixels and channels of |g * R - A| in grey
levels (0..255), where R is the render, A the albedo truth and g the single global gain that
minimises it (the weighted median of A / R, weights R): the albedo carries no light, so every
method is allowed one exposure. Reported with and without g, and as a ratio (c) / (a).

Border colour jump, two definitions, both reported:
- "images" (the earlier figure): texture/views.border_color_jump, the mean L2 BGR difference
  between the SOURCE images of the two regions (plus the global seam offsets) at points 1/4, 1/2,
  3/4 along region-border edges, for (b) (raw images) and (c) (corrected images + offsets), as
  they are and after a Gaussian blur of sigma 2 px. It never looks at the baked atlas, so it
  cannot see the local Poisson strip blending that the baker does.
- "model" (the rendered model, the same definition for every variant): texture/render.
  model_border_jump on the exported OBJ + atlas, i.e. at the same edge points each side's colour
  is what a renderer shows (its atlas chart sampled bilinearly at the point's uv in that face);
  raw pixels, no blur. Also with edge_mean (each side averaged over the edge's three points, the
  same surface points on both sides, before the difference: less texel noise, no texture of
  either side's interior mixed in).
The ablation (c0) = the full method without the local strip blending (seam_blend=False).

Peer: Open3D's colour map optimisation (Zhou & Koltun 2014, rigid) of the TSDF mesh's vertex
colours from the keyframes, timed and scored the same way.

Run: python -m bench.bench_texture  ->  bench/results/bench_texture.json and bench_texture_*.png
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from texture.evaluate import best_gain, read_textured_obj, read_vertex_colour_mesh

ROOT = Path(__file__).resolve().parents[1]
RECORDING = ROOT / "recordings" / "default"
N_HELD_OUT = 8
MARGIN = 4


def _run_pipeline(out: Path) -> Path:
    """`endofuse run` on the default recording into out/run (a subprocess, as a user runs it)."""
    run = out / "run"
    cmd = [sys.executable, "-m", "frontends.cli", "run", str(RECORDING), "--out", str(run)]
    subprocess.run(cmd, cwd=ROOT, check=True, capture_output=True)
    return run


def _variant(run: Path, name: str) -> Path:
    """A run dir sharing the run's files (symlinks), so each variant has its own textured/."""
    d = run.parent / name
    d.mkdir()
    for p in run.iterdir():
        if p.name != "textured":
            os.symlink(p, d / p.name)
    return d


def _truth(renderer, T_gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Albedo truth of a frame: optics blur and gamma as the camera, float BGR 0..255."""
    albedo, depth = renderer.render_albedo(T_gt)
    img = cv2.GaussianBlur(albedo, (0, 0), 0.6)
    return 255.0 * np.clip(img, 0.0, 1.0) ** (1.0 / 2.2), np.isfinite(depth)


def _photometric(renders: dict, truths: list, masks: list) -> dict:
    """MAE of each method (with its best global gain and without) over the common pixels."""
    out = {}
    for name, imgs in renders.items():
        R = np.concatenate([im[m].reshape(-1) for im, m in zip(imgs, masks, strict=True)])
        A = np.concatenate([t[m].reshape(-1) for t, m in zip(truths, masks, strict=True)])
        g = best_gain(R.astype(np.float64), A)
        out[name] = {
            "mae_gain": round(float(np.mean(np.abs(g * R - A))), 3),
            "rmse_gain": round(float(np.sqrt(np.mean((g * R - A) ** 2))), 3),
            "mae_no_gain": round(float(np.mean(np.abs(R - A))), 3),
            "gain": round(g, 4),
        }
    return out


def _seam_figures(run: Path) -> dict:
    """Border colour jumps of (b) and (c), raw and blurred, with the run's own texture stages."""
    from texture import color
    from texture import run as trun
    from texture import views as tv

    views = trun.load_views(run)
    s = trun.load_surface(run, "tsdf", views.centers)
    v, f = s.vertices, tv.orient_faces(s.vertices, s.faces, views.centers)
    samples = tv.score_views(v, f, views)
    pe = tv.face_adjacency(f)
    labels = tv.select_views(samples, len(f), pe[0])
    res: dict = {}
    for mode in color.MODES:
        gains = color.correct_colors(samples, labels, views, mode=mode)
        cv = tv.apply_gains(views, gains)
        off = color.level_seams(v, f, labels, cv)
        spread = {}
        for name, vv in (("raw", views), ("corrected", cv)):
            c = tv.sample_colors(vv, samples)
            many = np.isfinite(c[..., 0]).sum(axis=0) >= 2
            spread[name] = round(float(np.nanmean(np.nanstd(c[:, many], axis=0))), 3)
        fig = {"cross_view_std_raw": spread["raw"], "cross_view_std_corrected": spread["corrected"]}
        for blur in (0.0, 2.0):

            def b(vv, blur=blur):
                if blur == 0:
                    return vv
                imgs = [cv2.GaussianBlur(i, (0, 0), blur) for i in vv.images]
                return dataclasses.replace(vv, images=imgs)

            j_b = tv.border_color_jump(v, f, labels, b(views), pairs_edges=pe)
            j_g = tv.border_color_jump(v, f, labels, b(cv), pairs_edges=pe)
            j_c = tv.border_color_jump(v, f, labels, b(cv), off, pairs_edges=pe)
            key = "blur0" if blur == 0 else f"blur{blur:g}px"
            fig[key] = {
                "jump_b_best_view": round(j_b, 3),
                "jump_gains_only": round(j_g, 3),
                "jump_c_full": round(j_c, 3),
                "ratio_c_to_b": round(j_c / j_b, 3) if j_b > 0 else None,
            }
        res[mode] = fig
        if mode == "rgb":
            res["_gain_images"] = color.gain_fields(gains[:: max(1, len(gains) // 3)][:3])
    return res


def _model_jumps(run: Path, models: dict) -> dict:
    """Border colour jumps of the rendered models (texture/render.model_border_jump) on the
    exported OBJ + atlas of every variant, at the region borders of the run's labels."""
    from texture import run as trun
    from texture import views as tv
    from texture.render import model_border_jump

    views = trun.load_views(run)
    # The surface every variant exports (the run's mesh less the faces no keyframe sees).
    v, f = next(iter(models.values()))[:2]
    labels = tv.select_views(tv.score_views(v, f, views), len(f), tv.face_adjacency(f)[0])
    res: dict = {"edge_mean": {}}
    for name, (mv, mf, uv, pages, page) in models.items():
        # The OBJs are the same surface (vertices to the OBJ's printed precision, same faces).
        if not (np.array_equal(mf, f) and np.allclose(mv, v, atol=1e-6)):
            raise RuntimeError(f"{name}: exported OBJ does not match the run's surface")
        res[name] = round(model_border_jump(v, f, labels, uv, pages, page), 3)
        res["edge_mean"][name] = round(
            model_border_jump(v, f, labels, uv, pages, page, edge_mean=True), 3
        )
    for r in (res, res["edge_mean"]):
        r["ratio_c_to_b"] = round(r["c_full"] / r["b_best_view"], 3)
        r["ratio_c0_to_b"] = round(r["c0_no_seam_blend"] / r["b_best_view"], 3)
    return res


def _peer_colormap(run: Path, mesh_path: Path) -> tuple[np.ndarray, float]:
    """Open3D colour map optimisation (rigid) of the TSDF mesh from the keyframes (BGR colours)."""
    import open3d as o3d

    from engine.types import CameraModel
    from texture import run as trun
    from texture.render import MeshRaycaster

    views = trun.load_views(run)
    m = o3d.io.read_triangle_mesh(str(mesh_path))
    v, f = np.asarray(m.vertices), np.asarray(m.triangles, np.int64)
    rc = MeshRaycaster(v, f)
    cam = CameraModel(views.K, np.zeros(5), views.width, views.height)
    rgbd, traj = [], o3d.camera.PinholeCameraTrajectory()
    params = []
    intr = o3d.camera.PinholeCameraIntrinsic(
        views.width, views.height, views.K[0, 0], views.K[1, 1], views.K[0, 2], views.K[1, 2]
    )
    for img, T in zip(views.images, views.T_world_image, strict=True):
        depth = np.nan_to_num(rc.cast(cam, T).depth, nan=0.0).astype(np.float32)
        col = o3d.geometry.Image(np.ascontiguousarray(img[..., ::-1]))
        rgbd.append(
            o3d.geometry.RGBDImage.create_from_color_and_depth(
                col, o3d.geometry.Image(depth), depth_scale=1.0, depth_trunc=1.0,
                convert_rgb_to_intensity=False,
            )
        )  # fmt: skip
        p = o3d.camera.PinholeCameraParameters()
        p.intrinsic, p.extrinsic = intr, np.linalg.inv(T)
        params.append(p)
    traj.parameters = params
    t0 = time.perf_counter()
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        m2, _ = o3d.pipelines.color_map.run_rigid_optimizer(
            m, rgbd, traj, o3d.pipelines.color_map.RigidOptimizerOption(maximum_iteration=100)
        )
    dt = time.perf_counter() - t0
    return np.asarray(m2.vertex_colors)[:, ::-1] * 255.0, dt


def main(out_dir: Path | None = None) -> dict:
    """Run the benchmark; write bench_texture.json and the PNG renders into out_dir."""
    from engine.io.trajectory import read_tum
    from frontends.sources.sim.synthetic import SyntheticStereoSource
    from texture import run as trun
    from texture.render import MeshRaycaster, render_atlas, render_vertex_colors

    out_dir = Path(out_dir or ROOT / "bench" / "results")
    out_dir.mkdir(parents=True, exist_ok=True)
    meta = json.loads((RECORDING / "meta.json").read_text())
    res: dict = {"recording": str(RECORDING.relative_to(ROOT)), "frames": meta["n_frames"]}
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        run = _run_pipeline(Path(tmp))
        res["pipeline_s"] = round(time.perf_counter() - t0, 1)
        # Texture the run: the albedo method (--albedo: the light here moves with the camera)
        # as (b) one view per face without colour correction, (c0) without the strip blending,
        # (c) in full; (d) the default (views blended, looks like the video).
        models, texture_json = {}, {}
        variants = (
            ("b_best_view", {"color_correction": False, "albedo": True}),
            ("c0_no_seam_blend", {"seam_blend": False, "albedo": True}),
            ("c_full", {"albedo": True}),
            ("d_default", {}),
        )
        for name, kw in variants:
            d = _variant(run, name)
            t0 = time.perf_counter()
            tex = trun.main(d, **kw)
            texture_json[name] = json.loads((tex / "texture.json").read_text())
            texture_json[name]["wall_s"] = round(time.perf_counter() - t0, 2)
            models[name] = read_textured_obj(tex / "model.obj")
        peer_colors, peer_s = _peer_colormap(run, run / "mesh.ply")
        seams = _seam_figures(run)
        model_jumps = _model_jumps(run, models)
        # Held-out frames: evenly spread, never a keyframe.
        cams = json.loads((run / "keyframes" / "cameras.json").read_text())
        kf_frames = {round(k["timestamp"] * meta["fps"]) for k in cams["keyframes"]}
        _, est = read_tum(run / "trajectory.tum")
        cand = np.linspace(7, meta["n_frames"] - 3, N_HELD_OUT).round().astype(int)
        held = [int(i) for i in cand if i not in kf_frames]
        src = SyntheticStereoSource(seed=meta["seed"], n_frames=meta["n_frames"], scene="tube")
        cam = src.rig.left
        a_v, a_f, a_c = read_vertex_colour_mesh(run / "mesh.ply")
        tsdf_rc = MeshRaycaster(a_v, a_f)
        rcs = {k: MeshRaycaster(m[0], m[1]) for k, m in models.items()}
        renders: dict = {"a_vertex_colours": [], "peer": [], **{k: [] for k in models}}
        truths, masks = [], []
        for i in held:
            A, ok = _truth(src.renderer, src.poses[i])
            hits = tsdf_rc.cast(cam, est[i])
            ra, ma = render_vertex_colors(hits, a_f, a_c)
            rp, _ = render_vertex_colors(hits, a_f, peer_colors)
            renders["a_vertex_colours"].append(ra)
            renders["peer"].append(rp)
            ok &= ma
            for k, (_, _, uv, pages, page) in models.items():
                h = rcs[k].cast(cam, est[i])
                r, m = render_atlas(h, uv, pages, page)
                renders[k].append(r)
                ok &= m
            ok[:MARGIN] = ok[-MARGIN:] = False
            ok[:, :MARGIN] = ok[:, -MARGIN:] = False
            truths.append(A)
            masks.append(ok)
    photo = _photometric(renders, truths, masks)
    ratio = photo["c_full"]["mae_gain"] / photo["a_vertex_colours"]["mae_gain"]
    ratio_d = photo["d_default"]["mae_gain"] / photo["a_vertex_colours"]["mae_gain"]
    rgb = seams["rgb"]
    mj = model_jumps
    res.update(
        {
            "held_out_frames": held,
            "pixels_compared": int(sum(m.sum() for m in masks)),
            "photometric": photo,
            "photometric_ratio_c_to_a": round(ratio, 3),
            "photometric_ratio_d_to_a": round(ratio_d, 3),
            "seams": {k: v for k, v in seams.items() if not k.startswith("_")},
            "seams_model": mj,
            "texture_json": texture_json,
            "peer_open3d_color_map_s": round(peer_s, 2),
            "targets": {"photometric_ratio_c_to_a_max": 0.5, "jump_ratio_c_to_b_max": 0.3},
            "met": {
                "photometric": bool(ratio <= 0.5),
                "jump_model_raw": bool(mj["ratio_c_to_b"] <= 0.3),
                "jump_model_edge_mean": bool(mj["edge_mean"]["ratio_c_to_b"] <= 0.3),
                "jump_images_blur0": bool(rgb["blur0"]["ratio_c_to_b"] <= 0.3),
                "jump_images_blur2px": bool(rgb["blur2px"]["ratio_c_to_b"] <= 0.3),
            },
        }
    )
    # PNGs: truth | (a) | (b) | (c) with each method's gain, two held-out frames; gain fields.
    for j in (0, len(held) // 2):
        row = [truths[j]] + [
            photo[k]["gain"] * renders[k][j].astype(np.float32)
            for k in ("a_vertex_colours", "b_best_view", "c_full")
        ]
        strip = np.concatenate([np.clip(r, 0, 255) for r in row], axis=1).astype(np.uint8)
        cv2.imwrite(str(out_dir / f"bench_texture_frame{held[j]:03d}.png"), strip)
    # Seams close up: (b) | (c0) no strip blending | (c) | 8 x (c - c0) + 128 (where the strip
    # blending acts: along the region borders), centre of a held-out frame, 3x.
    j = len(held) // 2
    H, W = truths[j].shape[:2]
    crop = (slice(H // 2 - 60, H // 2 + 60), slice(W // 2 - 80, W // 2 + 80))
    tiles = [
        np.clip(photo[k]["gain"] * renders[k][j][crop].astype(np.float32), 0, 255)
        for k in ("b_best_view", "c0_no_seam_blend", "c_full")
    ]
    diff = renders["c_full"][j][crop].astype(np.float32) - renders["c0_no_seam_blend"][j][crop]
    tiles.append(np.clip(128.0 + 8.0 * diff, 0, 255))
    zoom = np.concatenate(tiles, axis=1).astype(np.uint8)
    zoom = cv2.resize(zoom, None, fx=3, fy=3, interpolation=cv2.INTER_NEAREST)
    cv2.imwrite(str(out_dir / f"bench_texture_seams_frame{held[j]:03d}.png"), zoom)
    gains_png = np.concatenate(seams["_gain_images"], axis=1)
    cv2.imwrite(str(out_dir / "bench_texture_gains.png"), gains_png)
    (out_dir / "bench_texture.json").write_text(json.dumps(res, indent=2) + "\n")
    print(
        f"photometric MAE (global gain): a {photo['a_vertex_colours']['mae_gain']}, "
        f"b {photo['b_best_view']['mae_gain']}, c {photo['c_full']['mae_gain']}, "
        f"d {photo['d_default']['mae_gain']}, "
        f"peer {photo['peer']['mae_gain']} -> c/a {ratio:.3f}, d/a {ratio_d:.3f}; "
        f"border jump (model) b "
        f"{mj['b_best_view']} c0 {mj['c0_no_seam_blend']} c {mj['c_full']} -> c/b "
        f"{mj['ratio_c_to_b']} (edge mean {mj['edge_mean']['ratio_c_to_b']}); images: b "
        f"{rgb['blur0']['jump_b_best_view']} c {rgb['blur0']['jump_c_full']} "
        f"(blur 2 px: {rgb['blur2px']['jump_b_best_view']} -> {rgb['blur2px']['jump_c_full']})"
    )
    return res


if __name__ == "__main__":
    main()
