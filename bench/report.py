"""The measured figures as markdown tables, from bench/results/*.json, into docs/figures.md.

Run: python -m bench.report (after `make bench`); it also prints the page.
"""

from __future__ import annotations

import json
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"
FIGURES = Path(__file__).resolve().parents[1] / "docs" / "figures.md"
HEADER = """# Measured figures

Reproduce them with `make bench`, which writes `bench/results/*.json`; `python -m bench.report`
writes this page from those files. The machine has 2 cores and no GPU, and each peer is timed in
the same run. Other jobs may share the machine while these are measured (the load average is
recorded in the JSON files), so the times are upper bounds.
"""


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


def kiss(d: dict) -> list[str]:
    if "skipped" in d:
        return [f"Skipped: {d['skipped']}."]
    out = [
        "| 7-Scenes redkitchen, 150 RGB-D frames, vs its KinectFusion poses | ATE (SE(3)) | "
        "RPE (frame to frame) | keyframes | fps | track ms / frame | CPU ms / frame |",
        "|---|---|---|---|---|---|---|",
    ]
    for key, label in (("kiss_icp", "`--odometry kiss-icp`"), ("features", "features (default)")):
        r = d[key]
        out.append(
            f"| {label} | {r['ate_rmse_m'] * 1e3:.1f} mm = {r['ate_percent_of_path']:.2f} % | "
            f"{r['rpe_trans_rmse_m'] * 1e3:.2f} mm, {r['rpe_rot_rmse_deg']:.3f} deg | "
            f"{r['keyframes']} | {r['fps']:.1f} | {r['track_ms_per_frame']:.1f} | "
            f"{r['cpu_s_per_frame'] * 1e3:.0f} |"
        )
    verdict = "wins" if d["kiss_wins"] else "does not win"
    out.append(
        f"\nkiss-icp {verdict} on accuracy (ATE and RPE) and speed together, the condition for "
        f"making it the RGB-D default (load average {d['load_average_1min_start']:.1f})."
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
        *(
            f"| laparoscope 9 pairs, `calibrate stereo` {label} | fx left "
            f"{err(v['left'], 'fx')}, right {err(v['right'], 'fx')}; baseline "
            f"{v['baseline_mm']:.3f} mm ({v['baseline_err_pct']:+.2f} %), RMS {v['rms_px']:.3f} px"
            f" | authors {lap['authors']['baseline_mm']} mm; targets 1 % / 2 % |"
            for label, v in (
                ("default (mono intrinsics, then R, T)", lap["cli_default"]),
                ("`--joint` (all refined jointly)", lap["cli_joint"]),
                ("`--fix-k3`", lap["cli_fix_k3"]),
            )
        ),
    ]


def _ms(x) -> str:
    return f"{x[0]:.3f} +- {x[1]:.3f} mm" if x else "-"


def _common_normal_rows(o: dict) -> list[str]:
    if "step_common_normal_angle_deg_range" not in o:
        return []
    a, s = o["step_common_normal_angle_deg_range"], o["step_common_normal_separation_mm_range"]
    return [
        f"| step target: riser to the parallel faces fitted with one common normal | | "
        f"{a[0]:.2f}-{a[1]:.2f} deg | 90 +- 0.5 deg |",
        f"| step target: separation, common normal | | {s[0]:.3f}-{s[1]:.3f} mm | +- 0.1 mm |",
        *_crease_rows(o),
        *_no_spot_test_row(o),
    ]


def _crease_rows(o: dict) -> list[str]:
    w = o.get("step_crease_spots")
    if not w:
        return []
    a, s = w["common_normal_angle_range_deg"], w["common_normal_separation_range_mm"]
    aa, sa = w["angle_range_deg"], w["separation_range_mm"]
    return [
        "| **step target, planes refitted with the dots whose spot falls across a crease** "
        f"(`fit planes --rig`): common normal: angles; separation | | {a[0]:.2f}-{a[1]:.2f} deg; "
        f"{s[0]:.3f}-{s[1]:.3f} mm | 90 +- 0.5 deg; +- 0.1 mm |",
        f"| same, each face alone: angles; separation | | {aa[0]:.2f}-{aa[1]:.2f} deg; "
        f"{sa[0]:.3f}-{sa[1]:.3f} mm | 90 +- 0.5 deg; +- 0.1 mm |",
        *_crease_off_row(o),
    ]


def _crease_off_row(o: dict) -> list[str]:
    a, b = o.get("off_surface_step_shots"), o.get("off_surface_step_shots_crease_corrected")
    if not a or not b:
        return []
    return [
        f"| step shots ({a['shots']} scans, {a['points']} points): points over 0.5 mm; largest; "
        "as scanned / with the crease dots' points corrected (`fit planes --rig --corrected`) | | "
        f"{a['over_0.5mm']}; {a['max_mm']:.3f} mm / {b['over_0.5mm']}; {b['max_mm']:.3f} mm | "
        "none over 0.5 mm |"
    ]


def _no_spot_test_row(o: dict) -> list[str]:
    w = o.get("step_without_spot_test")
    if not w:
        return []
    a, s = w["common_normal_angle_range_deg"], w["common_normal_separation_range_mm"]
    return [
        "| step target, common normal, without the spot test (all dots, also those whose spot "
        f"crosses a crease) | | {a[0]:.2f}-{a[1]:.2f} deg; {s[0]:.3f}-{s[1]:.3f} mm | |"
    ]


def _cylinder_bound_row(d: dict) -> list[str]:
    c = d.get("cylinders", {})
    if "diameter_cramer_rao_std_mm" not in c.get("large", {}):
        return []
    s, g = c["small"], c["large"]
    return [
        "| cylinder diameter 1-sigma, small / large: the fit's own; Cramer-Rao bound of the "
        f"simulated noise | | {s['diameter_std_fit_mm']:.3f} / {g['diameter_std_fit_mm']:.3f} mm; "
        f"{s['diameter_cramer_rao_std_mm']:.3f} / {g['diameter_cramer_rao_std_mm']:.3f} mm | |"
    ]


def _off_all_row(a: dict | None) -> list[str]:
    if not a:
        return []
    return [
        f"| every shot ({a['shots']} scans, {a['points']} points): largest off-surface; points "
        f"over 0.5 mm; over 2 mm (mismatches) | | {a['max_mm']:.3f} mm; {a['over_0.5mm']}; "
        f"{a['over_2mm']} | none over 0.5 mm |"
    ]


def _burst_rows(o: dict) -> list[str]:
    if "burst_frames" not in o:
        return []
    f, n = o["burst_frames"], o.get("shots_per_target", 5)
    ac, sc = (
        o["burst_step_common_normal_angle_deg_range"],
        o["burst_step_common_normal_separation_mm_range"],
    )
    aa, sa = o["burst_step_angle_deg_range"], o["burst_step_separation_mm_range"]
    cs, cl = (
        o["burst_cylinder_small_mm_mean_std_max_error"],
        o["burst_cylinder_large_mm_mean_std_max_error"],
    )
    a = o["burst_off_surface_all_shots"]
    head = f"**a burst of {f} frames of each shot** (a still scene, `scan dots IMAGES...`)"
    plane = []
    if "burst_plane_distance_error_pct_max" in o:
        plane = [
            f"| {head}: plane 15-45 mm, distance error (worst) | | "
            f"{o['burst_plane_distance_error_pct_max']:.3f} %, normal "
            f"{o['burst_plane_normal_error_deg_max']:.2f} deg | < 1 %, < 0.5 deg |"
        ]
        head = "burst"
    every = "every plane, step and cylinder shot" if plane else "every step and cylinder shot"
    return plane + [
        f"| {head}: step, "
        f"common normal: angles; separation | | {ac[0]:.2f}-{ac[1]:.2f} deg; {sc[0]:.3f}-{sc[1]:.3f} mm"
        " | 90 +- 0.5 deg; +- 0.1 mm |",
        f"| burst: step, each face alone: angles; separation | | {aa[0]:.2f}-{aa[1]:.2f} deg; "
        f"{sa[0]:.3f}-{sa[1]:.3f} mm | 90 +- 0.5 deg; +- 0.1 mm |",
        f"| burst: cylinders 12.34 / 28.77 mm, mean +- std of {n}; worst error | | {cs[0]:.3f} +- "
        f"{cs[1]:.3f}; {cs[2]:.3f} / {cl[0]:.3f} +- {cl[1]:.3f}; {cl[2]:.3f} mm | +- 0.1 mm |",
        f"| burst: {every} ({a['shots']} scans, {a['points']} points): largest "
        f"off-surface; over 0.5 mm; over 2 mm | | {a['max_mm']:.3f} mm; {a['over_0.5mm']}; "
        f"{a['over_2mm']} | none over 0.5 mm |",
        f"| burst: visible dots reconstructed (worst target) | | "
        f"{o['burst_reconstructed_visible_pct_min']:.1f} % | >= 95 % |",
    ]


def _riser_bound_row(d: dict) -> list[str]:
    b = [(st["rotation_deg"], st.get("riser_tilt_cramer_rao_deg")) for st in d.get("steps", [])]
    if not b or any(x is None for _, x in b):
        return []

    def fmt(key: str) -> str:
        return " / ".join(f"{x[key]:.2f}" if key in x else "-" for _, x in b)

    rot = "/".join(str(r) for r, _ in b)
    rows = [
        f"| step riser tilt, Cramer-Rao bound (1 sigma) at {rot} deg, first shot: from the dots "
        "the spot test keeps; from every visible riser dot (those cut by a crease too) | | "
        f"{fmt('kept_dots')} deg; {fmt('all_visible_dots')} deg | |"
    ]
    faces = [x.get("faces_AB_angle_all_visible_dots") for _, x in b]
    if all(f is not None for f in faces):
        worst = " / ".join(
            f"{max(v for v in f if v is not None):.2f}" if any(f) else "-" for f in faces
        )
        rows.append(
            f"| step, the less seen parallel face's angle to the riser, Cramer-Rao bound "
            f"(1 sigma) at {rot} deg from all its visible dots: the limit of that face fitted "
            f"alone | | {worst} deg | |"
        )
    return rows


def _step_row(st: dict) -> str:
    w = st.get("over_shots", {})
    if "angle_range_deg" not in w:
        return f"| {st['rotation_deg']} deg | {st.get('planes_found', 0)} planes found | | | | |"
    a, ac = w["angle_range_deg"], w["common_normal_angle_range_deg"]
    sp, sc = w["separation_range_mm"], w["common_normal_separation_range_mm"]
    cr = w.get("crease_spots", {}).get("common_normal_angle_range_deg")
    crease = f"{cr[0]:.2f}-{cr[1]:.2f} deg" if cr else ""
    return (
        f"| {st['rotation_deg']} deg | {a[0]:.2f}-{a[1]:.2f} / {ac[0]:.2f}-{ac[1]:.2f} deg | "
        f"{crease} | {sp[0]:.3f}-{sp[1]:.3f} / {sc[0]:.3f}-{sc[1]:.3f} mm | "
        f"{st['reconstructed_visible_pct']:.1f} % | {_off_max(st):.3f} mm |"
    )


def _off_max(st: dict) -> float:
    """The largest off-surface distance over a target's shots."""
    return max(o["max_mm"] for o in st["off_surface_shots"])


def dots(d: dict) -> list[str]:
    o, p = d["ours"], d["published"]
    n = d["simulation"]["noise"]
    sa, ss = o["step_angle_deg_range"], o["step_separation_mm_range"]
    k = o.get("shots_per_target", 5)
    return [
        "| figure | published | ours | goal |",
        "|---|---|---|---|",
        f"| plane 15-45 mm: distance error (worst) | < 2 % depth | "
        f"{o['plane_distance_error_pct_max']:.3f} %, normal {o['plane_normal_error_deg_max']:.2f} deg"
        " | < 1 %, < 0.5 deg |",
        f"| step target (4 rotations x {k} shots): angles between planes, each fitted alone | "
        f"{p['step_angle_deg_range']} deg | {sa[0]:.2f}-{sa[1]:.2f} deg | 90 +- 0.5 deg |",
        f"| step target: separation (9.2 mm), each fitted alone | "
        f"{p['step_separation_mm_range']} mm | {ss[0]:.3f}-{ss[1]:.3f} mm | +- 0.1 mm |",
        *_common_normal_rows(o),
        f"| cylinder 12.34 mm: one shot; mean +- std of {k} | {p['cylinder_small_mm']} | "
        f"{o['cylinder_small_mm']:.3f} mm; {_ms(o.get('cylinder_small_mm_mean_std'))} | +- 0.1 |",
        f"| cylinder 28.77 mm: one shot; mean +- std of {k} | {p['cylinder_large_mm']} | "
        f"{o['cylinder_large_mm']:.3f} mm; {_ms(o.get('cylinder_large_mm_mean_std'))} | +- 0.1 |",
        *_cylinder_bound_row(d),
        *_riser_bound_row(d),
        f"| cylinder point-to-surface | {p['cylinder_point_to_surface_pct']} % | "
        f"{o['cylinder_point_to_surface_pct']:.3f} % | |",
        *_projector_rows(d),
        f"| calibration 3-D error camera / projector | {p['calib_3d_error_camera_pct']} / "
        f"{p['calib_3d_error_projector_pct']} % | {o['calib_3d_error_camera_pct']:.4f} / "
        f"{o['calib_3d_error_projector_pct']:.4f} % | |",
        f"| visible dots reconstructed (worst target) | | {o['reconstructed_visible_pct_min']:.1f} % "
        "| >= 95 % |",
        f"| largest off-surface error (first shot of each target) | | "
        f"{o['max_off_surface_mm']:.3f} mm | <= 0.5 mm |",
        *_off_all_row(o.get("off_surface_all_shots")),
        *_burst_rows(o),
        "",
        f"| step target rotation | angles, {k} shots (alone / common normal) | common normal, "
        f"crease dots refitted | separation, {k} shots (alone / common normal) | visible dots "
        f"reconstructed (1st shot) | largest off-surface ({k} shots) |",
        "|---|---|---|---|---|---|",
        *(_step_row(st) for st in d.get("steps", [])),
        f"\nDot classes. {d.get('visible_definition', '')}",
        f"\nRig calibrated from rendered images by `calibrate camera --stage-z` and `calibrate "
        f"projector`. Beams: {d['simulation'].get('beams', 'grid')}, the grid at "
        f"{d['simulation'].get('grid_angle_deg', 11.0):g} deg. "
        f"Simulation: dot spot sigma {n['spot_sigma_px']} px, blur {n['blur_px']} px, "
        f"read noise {n['read_noise']} DN, shot noise {n['shot']} sqrt(signal), dark field "
        f"{n['dark']} DN, {n['glints']} glints, {d['simulation']['dot_gain']} dot gain.",
        *_dot_peers(d.get("peers")),
    ]


def _projector_rows(d: dict) -> list[str]:
    """The projector calibration's residual about the rig's rays and about the inverse camera
    alone, and the dots rejected as ambiguous groups (runs from before these were recorded
    have neither)."""
    c, o = d["calibration"], d["ours"]
    if "projector_inverse_camera_rms_px" not in c:
        return []
    rays = "per-dot rays" if c["projector_per_dot_rays"] else "inverse camera"
    return [
        f"| projector calibration RMS (screens): the rig's rays ({rays}) / an inverse camera "
        f"alone | | {c['projector_rms_px']:.4f} / {c['projector_inverse_camera_rms_px']:.4f} px "
        "| noise level |",
        f"| dots rejected as an ambiguous group (first shots of all targets) | | "
        f"{o['ambiguous_group_dots_first_shots']} | |",
    ]


def _dot_peers(pe: dict | None) -> list[str]:
    if not pe:
        return []
    co, cb = pe["centres_ours"], pe["centres_opencv_simpleblob"]
    po, p3 = pe["plane_ours"], pe["plane_open3d_segment_plane"]
    return [
        f"\nPeers in the same run (plane at 30 mm): dot centres, ours {co['median_px']:.4f} px "
        f"median error ({co['found']} found) in {co['ms']:.0f} ms against OpenCV "
        f"SimpleBlobDetector {cb['median_px']:.4f} px ({cb['found']}) in {cb['ms']:.0f} ms; plane "
        f"fit, ours {po['distance_error_pct']:.3f} % / {po['normal_error_deg']:.2f} deg in "
        f"{po['ms']:.0f} ms against Open3D segment_plane {p3['distance_error_pct']:.3f} % / "
        f"{p3['normal_error_deg']:.2f} deg in {p3['ms']:.1f} ms."
    ]


def texture(d: dict) -> list[str]:
    ph = d["photometric"]
    sm = d["seams"]["rgb"]
    out = [
        "| method (held-out frames vs the known albedo) | MAE (grey levels, best global gain) |",
        "|---|---|",
        f"| (a) vertex colours | {ph['a_vertex_colours']['mae_gain']:.2f} |",
        f"| (b) `--albedo`, one view per face, no correction | {ph['b_best_view']['mae_gain']:.2f} |",
        f"| (c) `--albedo`, full method | {ph['c_full']['mae_gain']:.2f} |",
        *(
            [f"| (d) default (views blended, no light model) | {ph['d_default']['mae_gain']:.2f} |"]
            if "d_default" in ph
            else []
        ),
        f"| peer: Open3D colour-map optimisation | {ph['peer']['mae_gain']:.2f} |",
        f"\n(c)/(a) = {d['photometric_ratio_c_to_a']:.3f} (target <= 0.5). The default (d) keeps "
        "the scope's light (it looks like the video); `--albedo` flattens a light that moves "
        "with the camera.",
    ]
    mj = d.get("seams_model")
    if mj:
        out += [
            "",
            "| colour jump across region borders (0..255 BGR) | (b) best view | (c0) no seam strip "
            "| (c) full | (c)/(b) |",
            "|---|---|---|---|---|",
            f"| on the baked model, raw texels | {mj['b_best_view']:.3f} | "
            f"{mj['c0_no_seam_blend']:.3f} | {mj['c_full']:.3f} | {mj['ratio_c_to_b']:.3f} |",
            f"| on the baked model, mean per border edge | {mj['edge_mean']['b_best_view']:.3f} | "
            f"{mj['edge_mean']['c0_no_seam_blend']:.3f} | {mj['edge_mean']['c_full']:.3f} | "
            f"{mj['edge_mean']['ratio_c_to_b']:.3f} |",
            f"| source images + seam offsets (cannot see the strip), raw | "
            f"{sm['blur0']['jump_b_best_view']:.3f} | - | {sm['blur0']['jump_c_full']:.3f} | "
            f"{sm['blur0']['ratio_c_to_b']:.3f} |",
            f"| same, after a 2 px blur | {sm['blur2px']['jump_b_best_view']:.3f} | - | "
            f"{sm['blur2px']['jump_c_full']:.3f} | {sm['blur2px']['ratio_c_to_b']:.3f} |",
            "\nTarget (c)/(b) <= 0.3.",
        ]
    return out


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
        tries = [t["ate_percent_of_path"] for t in c.get("tries", [])]
        best = (
            f" (best of {len(tries)}: "
            + ", ".join("-" if t is None else f"{t:.2f}" for t in tries)
            + " %)"
            if len(tries) > 1
            else ""
        )
        peer = cell(c, f"{c.get('registered', '?')}/{c.get('frames', '?')}{best}")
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
    ip = d.get("mono_depth_synthetic", {}).get("in_pipeline")
    if ip:
        out.append(
            f"In the pipeline (its own poses, {ip['size'][0]}x{ip['size'][1]}, "
            f"{ip['keyframes']} keyframes): MAE {ip['mae_aligned_percent_of_depth']:.2f} % of "
            f"depth after per-keyframe scale alignment (worst keyframe "
            f"{ip['mae_aligned_percent_of_depth_max']:.2f} %), "
            f"{ip['mae_trajectory_scale_percent_of_depth']:.2f} % with the trajectory's one "
            f"Sim(3) scale, density {ip['density_percent']:.1f} %."
        )
    return out


def texture_real(d: dict) -> list[str]:
    out = [
        "| set, view | coverage of the lit view (a / c) | MAE vs the real image: (a) vertex / "
        "(b) one view per face / (c) default / (d) `--albedo` | faces | texture s |",
        "|---|---|---|---|---|",
    ]
    for st in d["sets"].values():
        if "error" in st:
            out.append(f"| {st['set']} | - | not textured: {st['error']} | - | - |")
        for vname, v in st["views"].items():
            cov, mae = v["coverage"], v["photometric_mae_gain"]
            out.append(
                f"| {st['set']}, {vname} | {cov['a_vertex_colours']:.2f} / {cov['c_full']:.2f} | "
                f"{mae['a_vertex_colours']:.2f} / {mae['b_best_view']:.2f} / {mae['c_full']:.2f} / "
                f"{mae['d_albedo']:.2f} | "
                f"{st['faces']} ({st['surface']}) | {_total(st.get('texture_wall_s'))} |"
            )
    out.append(
        "\nRenders (real | a | b | c | d) are in `bench/results/texture_*.png`. (c), the default, "
        "blends the views that see a face (weights (score / best score) ** 0.25) and keeps the "
        "light: it looks like the video. (d) removes the scope's light (it estimates albedo; "
        "`--albedo`, for a light that moves with the camera), so against a lit real image it "
        "scores worse than (a), which keeps the light baked in."
    )
    return out


def _total(x) -> str:
    if isinstance(x, dict):
        x = x.get("c_full", next(iter(x.values())))
    return f"{x:.1f}" if isinstance(x, (int, float)) else "-"


def _loop_rows(sl: dict) -> list[str]:
    out = [
        "| loop | size | loop closure | drift mm / deg | ATE % of path | loops "
        "| reduction (trans / rot) |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, sc in sl["scenes"].items():
        size = "x".join(str(v) for v in sc.get("size", sl.get("size", ["?", "?"])))
        for key, label in (("without_loop_closure", "off"), ("with_loop_closure", "on")):
            r = sc[key]
            red = (
                f"x{sc['gap_reduction']:.2f} / x{sc['gap_rotation_reduction']:.2f}"
                if label == "on"
                else ""
            )
            out.append(
                f"| {name} | {size} | {label} | {1e3 * r['gap_m']:.3f} / {r['gap_deg']:.2f} | "
                f"{r['ate_percent_of_path']:.2f} | {len(r['loops'])} | {red} |"
            )
    if "scenes_with_5x" in sl:
        k, n = sl["scenes_with_5x"]
        out.append(f"\nTarget: ATE <= 1 %, drift reduced >= 5x (met on {k} of {n} loops).")
    return out


def mono_loop(d: dict) -> list[str]:
    sl = d.get("synthetic_loop")
    if not sl:
        return []
    out = [
        "Synthetic mono loops (out and back, last pose = first): start-return drift = error of the "
        "estimated first-to-last relative pose (Sim(3) scale only).",
        "",
        "Default settings:",
        "",
        *_loop_rows(sl),
    ]
    if "klt_only" in sl:
        out += [
            "",
            "With `align_first_view = false` under `[mono]` (keyframe observations as frame-to-frame "
            "KLT tracked them, no alignment with the landmark's first view):",
            "",
            *_loop_rows(sl["klt_only"]),
        ]
    return out


def mono_speed(d: dict) -> list[str]:
    syn = d["synthetic_640x480"]
    out = [
        "| run | tracking fps (frames / time in step) | step ms median / p95 | BA solves |",
        "|---|---|---|---|",
    ]
    for name, r in syn.items():
        out.append(
            f"| synthetic 640x480, {name.replace('_', ' ')} | {r['tracking_fps']:.1f} | "
            f"{r['step_ms']['median']:.1f} / {r['step_ms']['p95']:.1f} | {r['ba_solves']} |"
        )
    for name, r in d.get("sinus35_1920x1080", {}).items():
        out.append(
            f"| sinus-35 1920x1080 at {r['working_size'][0]}x{r['working_size'][1]}, "
            f"{name.replace('_', ' ')} | {r['tracking_fps']:.1f} | {r['step_ms']['median']:.1f} / "
            f"{r['step_ms']['p95']:.1f} | {r['ba_solves']} |"
        )
    la = d.get("load_average_start", [0])[0]
    out.append(f"\nTarget >= 30 fps at 640x480. Load average at the start: {la:.1f}.")
    return out


def stereo_loop(d: dict) -> list[str]:
    sl = d["synthetic_loop"]
    a, b = sl["without_loop_closure"], sl["with_loop_closure"]
    nl = d.get("default_recording_no_loop", {})
    return [
        f"{sl['sequence']}.",
        "",
        "| stereo loop closure | drift to the returning frames (mm / deg) | ATE (SE(3)) | loops |",
        "|---|---|---|---|",
        f"| off | {1e3 * a['drift_trans_mean_m']:.3f} / {a['drift_rot_mean_deg']:.2f} | "
        f"{1e3 * a['ate_se3_rmse_m']:.3f} mm | {a['loops']} |",
        f"| on | {1e3 * b['drift_trans_mean_m']:.3f} / {b['drift_rot_mean_deg']:.2f} | "
        f"{1e3 * b['ate_se3_rmse_m']:.3f} mm | {b['loops']} |",
        f"\nDrift reduced x{sl['drift_reduction_factor']:.2f}. Default recording (no loop): "
        f"{nl.get('queries', '?')} queries, {nl.get('loops', '?')} loops closed.",
    ]


def _um(v) -> str:
    return "-" if v is None else f"{v:.2f}"


def _peer_cell(p: dict | None) -> str:
    if not isinstance(p, dict):
        return "-"
    if "skipped" in p:
        return f"skipped: {p['skipped']}"
    cells = []
    g = p.get("graycode", {})
    if "getProjPixel_s" in g:
        cells.append(
            f"GrayCodePattern getProjPixel {g['getProjPixel_us_per_pixel']:.1f} us / pixel "
            f"({g['getProjPixel_pixels']} pixels of cam{p.get('camera', 0)} in "
            f"{g['getProjPixel_s']:.2f} s; every camera pixel at that rate "
            f"{g.get('getProjPixel_all_pixels_s_extrapolated', float('nan')):.1f} s)"
        )
    if "decode_pair_s" in g:
        cells.append(f"decode (2 cameras) {g['decode_pair_s']:.2f} s")
    sn = p.get("sinusoidal", {})
    if sn:
        cells.append(
            f"SinusoidalPattern FTP {sn['ftp_s']:.2f} s, PSP {sn['psp_s']:.2f} s (1 camera)"
        )
    return "; ".join(cells) or "-"


def _fringe_rows(name: str, r: dict) -> list[str]:
    out = []
    noise = f"noise {r['noise_grey_levels_8bit']:g} grey levels at 8 bit"
    k = r["plane"]["k"]
    ks = sorted(k, key=int)
    std = " / ".join(_um(k[x]["std_um"]) for x in ks)
    bnd = " / ".join(_um(k[x].get("bound_um")) for x in ks)
    cov = " / ".join(f"{k[x]['coverage_k_rays_pct']:.1f}" for x in ks)
    res = r["calibration"]["residuals_um"]
    out += [
        f"| {name} | calibration ray residuals RMS, cameras; projector | "
        + ", ".join(f"{v['rms_um']:.2f}" for c, v in res.items() if c != "projector")
        + f"; {res['projector']['rms_um']:.2f} um | |",
        f"| {name} | plane-fit std, K = {', '.join(map(str, ks))} rays ({noise}) | "
        f"{std} um | published 1.83 / 1.38 / 1.02 / 0.95 um; <= 1.0 at 5 rays |",
        f"| {name} | Cramer-Rao-style bound, same K | {bnd} um | |",
        f"| {name} | flat region measured with K rays | {cov} % | >= 90 % |",
    ]
    if "stage" in r:
        st = r["stage"]
        out.append(
            f"| {name} | stage, 5 steps of 100 um at 9 points: worst mean error; worst std | "
            f"{st['worst_mean_error_um']:.2f}; {st['worst_std_um']:.2f} um | <= 0.5; <= 0.6 um |"
        )
    if "two_step" in r:
        ts = r["two_step"]
        out += [
            f"| {name} | two-step ({' / '.join(f'{t:.2f}' for t in ts['true_mm'])} mm): errors | "
            f"{' / '.join(f'{e:+.2f}' for e in ts['error_um'])} um | <= 2 um |",
            f"| {name} | two-step visible surface covered: merged; best branch | "
            f"{ts['coverage']['merged_pct']:.1f}; "
            f"{max(ts['coverage']['branches_pct'].values()):.1f} % | >= 95 %, every branch less |",
        ]
    if "ramp" in r:
        ramp = r["ramp"]
        best = max(b["range_m"] for b in ramp["branches"].values())
        out.append(
            f"| {name} | ramp depth range: merged; best branch (ratio) | "
            f"{ramp['merged']['range_m'] * 1e3:.2f}; {best * 1e3:.2f} mm "
            f"({ramp['ratio'] if ramp['ratio'] is not None else '-'}) | about 2.5 / 1 mm; >= 2.5x |"
        )
        c = ramp.get("common_noise")
        if c:
            out.append(
                f"| {name} | same, one threshold for all (2 x the worst branch's in-focus noise, "
                f"{2 * c['noise_m'] * 1e6:.1f} um): merged; best branch (ratio) | "
                f"{c['merged_m'] * 1e3:.2f}; {c['best_branch_m'] * 1e3:.2f} mm ({c['ratio']}) | |"
            )
    off = {n: s["outliers"]["pct"] or 0 for n, s in r["specimens"].items()}
    out.append(
        f"| {name} | points > 50 um off the surface: "
        + ", ".join(off)
        + " | "
        + " / ".join(f"{v:.2f}" for v in off.values())
        + " % | <= 1 % |"
    )
    if "components" in r:
        comp = r["components"]
        out.append(
            f"| {name} | component board covered: merged; best branch | "
            f"{comp['merged_pct']:.1f}; {max(comp['branches_pct'].values()):.1f} % | "
            ">= 97 %, above every branch |"
        )
    sp = r["speed"]
    out.append(
        f"| {name} | decode + reconstruct, {sp['cameras']} cameras x {sp['frames']} frames "
        f"{sp['image_size'][0]}x{sp['image_size'][1]} (load {sp['load_average_1min']:.1f}) | "
        f"{sp['decode_s']:.2f} + {sp['reconstruct_s']:.2f} = "
        f"{sp['decode_and_reconstruct_s']:.2f} s wall, "
        f"{sp.get('decode_and_reconstruct_cpu_s', float('nan')):.2f} s CPU | <= 2 s; "
        f"OpenCV structured_light: {_peer_cell(sp.get('opencv'))} |"
    )
    return out


def fringe(d: dict) -> list[str]:
    out = ["| rig | figure | measured | published / target |", "|---|---|---|---|"]
    for name, r in d["rigs"].items():
        out += _fringe_rows(name, r)
    out.append(
        "\nEvery rig is calibrated from its simulated calibration captures (`endofuse calibrate "
        "fringe`), never from the simulator's truth. The bound: one camera pixel's phase noise "
        "sigma_I sqrt(2/N) / B per camera through each camera's triangulation geometry, the K-1 "
        "most informative cameras optimally combined (`docs/method.md`)."
    )
    return out


def main() -> str:
    parts = []
    for title, name, fn in (
        ("Pipeline", "bench_pipeline", pipeline),
        ("RGB-D odometry: kiss-icp against the feature path", "bench_kiss", kiss),
        ("Dense stereo (dense evaluation: holes count as errors)", "bench_stereo", stereo),
        ("TSDF fusion against Open3D's own pipelines", "bench_fusion", fusion),
        ("Memory", "bench_memory", memory),
        ("Calibration", "bench_calibration", calibration),
        ("Projected dot matrix (simulated rig)", "bench_dots", dots),
        (
            "Projected dot matrix, a grating's equal-angle beams (simulated rig)",
            "bench_dots_equal_angle",
            dots,
        ),
        ("Texture", "bench_texture", texture),
        ("Texture speed", "bench_texture_speed", texture_speed),
        ("Texture on real data", "bench_texture_real", texture_real),
        ("Monocular", "bench_mono", mono),
        ("Monocular loop closure", "bench_mono", mono_loop),
        ("Monocular tracking speed", "bench_mono_speed", mono_speed),
        ("Stereo loop closure", "bench_loop", stereo_loop),
        ("Multi-view fringe projection (simulated rigs)", "bench_fringe", fringe),
    ):
        d = _load(name)
        if d is not None:
            parts.append(f"### {title}\n\n" + "\n".join(fn(d)))
    text = HEADER + "\n" + "\n\n".join(parts) + "\n"
    FIGURES.parent.mkdir(parents=True, exist_ok=True)
    FIGURES.write_text(text)
    print(text)
    return text


if __name__ == "__main__":
    main()
