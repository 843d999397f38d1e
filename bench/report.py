"""Markdown tables of the measured figures from bench/results/*.json (pasted into the README).

Run: python -m bench.report
"""

from __future__ import annotations

import json
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"


def _load(name: str) -> dict | None:
    p = RESULTS / f"{name}.json"
    return json.loads(p.read_text()) if p.is_file() else None


def pipeline(d: dict) -> list[str]:
    r = d["default_recording"]
    k = r["keyframe_depth"]
    lib = r["library_time_first_100_frames"]
    out = [
        "| default recording (250 stereo frames, 640x480) | measured | target |",
        "|---|---|---|",
        f"| ATE RMSE (SE(3)-aligned) | {r['ate_rmse_m'] * 1e3:.3f} mm = "
        f"{r['ate_percent_of_path']:.3f} % of the {r['path_length_m'] * 1e3:.1f} mm path | <= 0.5 % |",
        f"| RPE (frame to frame) | {r['rpe_trans_rmse_m'] * 1e3:.3f} mm, "
        f"{r['rpe_rot_rmse_deg']:.3f} deg | |",
        f"| keyframe depth MAE vs GT depth ({k['frames']} frames) | "
        f"{k['mae_percent_of_depth']:.3f} % of depth ({k['mae_m'] * 1e3:.3f} mm), median "
        f"{k['median_rel_percent']:.2f} %, density {k['density_percent']:.1f} % | <= 1 % |",
        f"| tracking losses | {r['tracking_losses']} | 0 |",
        f"| tracking (prepare + track, per frame) | {r['tracking_ms_per_frame']:.1f} ms = "
        f"{r['tracking_fps']:.0f} fps | >= 30 fps |",
        f"| whole pipeline incl. depth + fusion (sustained) | {r['fps_whole_pipeline']:.1f} fps | "
        ">= 15 fps |",
        f"| time inside library calls (cProfile, first 100 frames, single thread) | "
        f"{lib['library_share_percent']} % (total / library = {lib['ratio_total_to_library']}) | |",
    ]
    g = d.get("rgbd_7scenes", {})
    if "ate_rmse_m" in g:
        out.append(
            f"| `--mode rgbd`, 7-Scenes redkitchen 150 frames vs its KinectFusion poses | ATE "
            f"{g['ate_rmse_m'] * 1e3:.1f} mm = {g['ate_percent_of_path']:.2f} % of "
            f"{g['path_length_m']:.2f} m, {g['tracking_losses']} losses, {g['fps']:.1f} fps | |"
        )
    return out


def stereo(d: dict) -> list[str]:
    out = [
        "| scene | bad-2 ours | bad-2 SGBM+WLS | ratio | EPE dense ours / peer | density ours / peer |",
        "|---|---|---|---|---|---|",
    ]
    for name, s in d["scenes"].items():
        o, p = s["ours"], s["peer"]
        out.append(
            f"| {name} | {o['bad2.0']:.2f} % | {p['bad2.0']:.2f} % | {s['ratio_bad2']:.2f} | "
            f"{o['epe_dense']:.3f} / {p['epe_dense']:.3f} | {o['density']:.0f} / {p['density']:.0f} % |"
        )
    ms = d["ms_640x480"]["D128"]
    out.append(
        f"\nWorst ratio {d['max_ratio_bad2']:.2f} (target <= 0.6). 640x480 pair at 128 px search: "
        f"ours {ms['ours']:.0f} ms, peer {ms['peer']:.0f} ms (load average "
        f"{d['load_average_1min']:.1f})."
    )
    return out


def fusion(d: dict) -> list[str]:
    m = d["methods"]
    out = [
        "| 7-Scenes 150 frames, 1 cm voxels | ms / frame | vertices | mesh distance to ours "
        "(mean / p95) |",
        "|---|---|---|---|",
    ]
    names = {
        "ours": "ours (confidence-weighted, numba)",
        "o3d_vbg": "Open3D VoxelBlockGrid",
        "o3d_legacy_uniform": "Open3D legacy UniformTSDFVolume",
        "o3d_legacy_scalable": "Open3D legacy ScalableTSDFVolume",
    }
    for k, label in names.items():
        if k not in m:
            continue
        v = m[k]
        a = v.get("agreement_with_ours") or {}
        dist = (
            f"{a['ours_to_peer_m']['mean'] * 1e3:.2f} / {a['ours_to_peer_m']['p95'] * 1e3:.2f} mm"
            if a
            else ("integrated nothing" if v.get("integrated_nothing") else "-")
        )
        out.append(f"| {label} | {v['ms_per_frame_mean']:.1f} | {v['n_vertices']} | {dist} |")
    e = d.get("endoscope", {}).get("methods", {})
    if e:
        o, p = e["ours"], e["o3d_vbg"]
        out.append(
            f"\nEndoscope scale (0.8 mm voxels, 20-100 mm): ours {o['ms_per_frame_mean']:.1f} ms, "
            f"mean distance to the true surface {o['distance_to_truth_mm']['mean']:.3f} mm; Open3D "
            f"VoxelBlockGrid {p['ms_per_frame_mean']:.1f} ms, "
            f"{p['distance_to_truth_mm']['mean']:.3f} mm (its half-pixel lookup)."
        )
    return out


def memory(d: dict) -> list[str]:
    marks = d["rss_by_video_minute"]
    cells = ", ".join(f"{k}: {v['rss_mb']:.0f} MiB" for k, v in marks.items())
    return [
        f"Memory over {d['video_minutes']:.0f} minutes of video ({d['frames']} frames, "
        f"{d['keyframes']} keyframes, {d['tracking_losses']} tracking losses, {d['fps']:.1f} fps): "
        f"resident {cells}; growth from minute 1 to the end {d['growth_mb_1_to_end']} MiB."
    ]


def calibration(d: dict) -> list[str]:
    def err(entry: dict, key: str) -> str:
        o, r = entry["ours"], entry["reference"]
        return f"{100 * (o[key] - r[key]) / r[key]:+.2f} %"

    cs = d["opencv_stereo"]
    lap = d["laparoscope"]
    ap = lap["authors_procedure_k1k2p1p2_fixed_intrinsics"]
    c = d["corners"]["summary"]
    return [
        "| check | ours | reference / peer |",
        "|---|---|---|",
        f"| OpenCV stereo set, fx vs intrinsics.yml | left {err(cs['left']['default_model'], 'fx')},"
        f" right {err(cs['right']['default_model'], 'fx')} | OpenCV sample procedure: left "
        f"{err(cs['left']['peer_opencv_sample'], 'fx')}, right "
        f"{err(cs['right']['peer_opencv_sample'], 'fx')} |",
        f"| corners vs opencv-extra reference files (12 chessboards) | mean "
        f"{c['chessboard/ours']['mean_px']:.3f} px, max {c['chessboard/ours']['max_px']:.2f} px | "
        f"OpenCV sample window: mean {c['chessboard/peer']['mean_px']:.3f} px, max "
        f"{c['chessboard/peer']['max_px']:.1f} px |",
        f"| laparoscope 9 pairs (default: mono intrinsics, then R, T) | fx left "
        f"{err(ap['left'], 'fx')}, right {err(ap['right'], 'fx')}; baseline "
        f"{ap['baseline_mm']:.3f} mm ({ap['baseline_err_pct']:+.2f} %) | authors "
        f"{lap['authors']['baseline_mm']} mm; targets 1 % / 2 % |",
        f"| laparoscope, joint refinement (`--joint`) | baseline "
        f"{lap['default_joint_5coef']['baseline_mm']:.3f} mm "
        f"({lap['default_joint_5coef']['baseline_err_pct']:+.2f} %), RMS "
        f"{lap['default_joint_5coef']['rms_px']:.3f} px | |",
    ]


def dots(d: dict) -> list[str]:
    o, p = d["ours"], d["published"]
    n = d["simulation"]["noise"]
    sa, ss = o["step_angle_deg_range"], o["step_separation_mm_range"]
    return [
        "| figure | published | ours | goal |",
        "|---|---|---|---|",
        f"| plane 15-45 mm: distance error (worst) | < 2 % depth | "
        f"{o['plane_distance_error_pct_max']:.3f} %, normal {o['plane_normal_error_deg_max']:.2f} deg"
        " | < 1 %, < 0.5 deg |",
        f"| step target: angles between planes | {p['step_angle_deg_range']} deg | "
        f"{sa[0]:.2f}-{sa[1]:.2f} deg | 90 +- 0.5 deg |",
        f"| step target: separation (9.2 mm) | {p['step_separation_mm_range']} mm | "
        f"{ss[0]:.3f}-{ss[1]:.3f} mm | +- 0.1 mm |",
        f"| cylinder 12.34 mm | {p['cylinder_small_mm']} | {o['cylinder_small_mm']:.3f} mm | +- 0.1 |",
        f"| cylinder 28.77 mm | {p['cylinder_large_mm']} | {o['cylinder_large_mm']:.3f} mm | +- 0.1 |",
        f"| cylinder point-to-surface | {p['cylinder_point_to_surface_pct']} % | "
        f"{o['cylinder_point_to_surface_pct']:.3f} % | |",
        f"| calibration 3-D error camera / projector | {p['calib_3d_error_camera_pct']} / "
        f"{p['calib_3d_error_projector_pct']} % | {o['calib_3d_error_camera_pct']:.4f} / "
        f"{o['calib_3d_error_projector_pct']:.4f} % | |",
        f"| visible dots reconstructed (worst target) | | {o['reconstructed_visible_pct_min']:.1f} % "
        "| >= 95 % |",
        f"| largest off-surface error | | {o['max_off_surface_mm']:.3f} mm | <= 0.5 mm |",
        f"\nRig calibrated from rendered images by `calibrate camera --stage-z` and `calibrate "
        f"projector`. Simulation: dot spot sigma {n['spot_sigma_px']} px, blur {n['blur_px']} px, "
        f"read noise {n['read_noise']} DN, shot noise {n['shot']} sqrt(signal), dark field "
        f"{n['dark']} DN, {n['glints']} glints, {d['simulation']['dot_gain']} dot gain.",
    ]


def texture(d: dict) -> list[str]:
    ph = d["photometric"]
    sm = d["seams"]["rgb"]
    return [
        "| method (held-out frames vs the known albedo) | MAE (grey levels, best global gain) |",
        "|---|---|",
        f"| (a) vertex colours | {ph['a_vertex_colours']['mae_gain']:.2f} |",
        f"| (b) best view, no correction | {ph['b_best_view']['mae_gain']:.2f} |",
        f"| (c) full method | {ph['c_full']['mae_gain']:.2f} |",
        f"| peer: Open3D colour-map optimisation | {ph['peer']['mae_gain']:.2f} |",
        f"\n(c)/(a) = {d['photometric_ratio_c_to_a']:.3f} (target <= 0.5). Colour jump across "
        f"region borders (c)/(b): {sm['blur0']['ratio_c_to_b']:.3f} on raw pixels, "
        f"{sm['blur2px']['ratio_c_to_b']:.3f} after a 2 px blur (target <= 0.3).",
    ]


def texture_speed(d: dict) -> list[str]:
    st = ", ".join(f"{k} {v:.1f} s" for k, v in d["stages_s"].items())
    return [
        f"Texturing {d['faces']} faces from {d['keyframes']} keyframes: {d['texture_wall_s']:.1f} s "
        f"(target {d['target_s']:.0f} s): {st}."
    ]


def mono(d: dict) -> list[str]:
    out = [
        "| set | ours: ATE (Sim(3)) / time / losses | pycolmap: ATE / time / registered | ours vs pycolmap |",
        "|---|---|---|---|",
    ]
    for name in ("sinus-35", "kitti07-mono-160"):
        r = d.get(name, {})
        o, c = r.get("ours", {}), r.get("pycolmap", {})

        def cell(x: dict, extra: str) -> str:
            if "vs_reference" not in x:
                return x.get("failed", "not run")
            a = x["vs_reference"]
            return (
                f"{a['ate_percent_of_path']:.2f} % of path / {x['seconds']['total']:.0f} s / "
                f"{extra}"
            )

        ours = cell(o, f"{o.get('tracking_losses', '?')} losses, {o.get('working_size')} px")
        peer = cell(c, f"{c.get('registered', '?')}/{c.get('frames', '?')}")
        cross = r.get("ours_vs_pycolmap")
        ratio = r.get("time_ratio_ours_over_pycolmap")
        cross_s = f"ATE {cross['ate_percent_of_path']:.2f} %, time ratio {ratio}" if cross else "-"
        out.append(f"| {name} | {ours} | {peer} | {cross_s} |")
    md = d.get("mono_depth_synthetic", {}).get("dis_medium")
    if md:
        out.append(
            f"\nMono dense depth (synthetic, GT poses): MAE {md['mae_aligned_percent_of_depth']:.2f} % of "
            f"depth after scale alignment, density {md['density_percent']:.1f} %, "
            f"{md['seconds_per_keyframe']:.2f} s per keyframe."
        )
    return out


def main() -> str:
    parts = []
    for title, name, fn in (
        ("Pipeline", "bench_pipeline", pipeline),
        ("Dense stereo (dense evaluation: holes count as errors)", "bench_stereo", stereo),
        ("TSDF fusion against Open3D's own pipelines", "bench_fusion", fusion),
        ("Memory", "bench_memory", memory),
        ("Calibration", "bench_calibration", calibration),
        ("Projected dot matrix (simulated rig)", "bench_dots", dots),
        ("Texture", "bench_texture", texture),
        ("Texture speed", "bench_texture_speed", texture_speed),
        ("Monocular (issue 3, in progress)", "bench_mono", mono),
    ):
        d = _load(name)
        if d is not None:
            parts.append(f"### {title}\n\n" + "\n".join(fn(d)))
    text = "\n\n".join(parts)
    print(text)
    return text


if __name__ == "__main__":
    main()
