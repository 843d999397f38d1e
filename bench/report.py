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
    names = {"ours": "ours (confidence-weighted, numba)", "o3d_vbg": "Open3D VoxelBlockGrid",
             "o3d_legacy_uniform": "Open3D legacy UniformTSDFVolume",
             "o3d_legacy_scalable": "Open3D legacy ScalableTSDFVolume"}
    for k, label in names.items():
        if k not in m:
            continue
        v = m[k]
        a = v.get("agreement_with_ours") or {}
        dist = (f"{a['ours_to_peer_m']['mean'] * 1e3:.2f} / {a['ours_to_peer_m']['p95'] * 1e3:.2f} mm"
                if a else ("integrated nothing" if v.get("integrated_nothing") else "-"))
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


def main() -> str:
    parts = []
    for title, name, fn in (("Pipeline", "bench_pipeline", pipeline),
                            ("Dense stereo (dense evaluation: holes count as errors)",
                             "bench_stereo", stereo),
                            ("TSDF fusion against Open3D's own pipelines", "bench_fusion", fusion),
                            ("Memory", "bench_memory", memory)):
        d = _load(name)
        if d is not None:
            parts.append(f"### {title}\n\n" + "\n".join(fn(d)))
    text = "\n\n".join(parts)
    print(text)
    return text


if __name__ == "__main__":
    main()
