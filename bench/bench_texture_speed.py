"""Texturing speed: a 200k-face mesh from 100 keyframes (target: at most 60 s on this machine).

Scene: the synthetic tissue tube (frontends.sources.sim.synthetic), its true mesh decimated to 200k
faces, 100 keyframes rendered with the moving scope light along the default trajectory (pinhole
left camera, no distortion: keyframes are rectified images), written as a run dir; then
`texture.run.main` with colour correction. Peer in the same run: Open3D's colour-map pipeline
(`o3d.pipelines.color_map.run_rigid_optimizer`, 0 iterations = projecting the RGB-D keyframes
onto the mesh as vertex colours), on the same mesh and keyframes.

Run: python -m bench.bench_texture_speed  ->  bench/results/bench_texture_speed.json
"""

from __future__ import annotations

import dataclasses
import json
import os
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
N_KEYFRAMES = 100
N_FACES = 200_000


def _make_run(run: Path) -> tuple[list[np.ndarray], list[np.ndarray], np.ndarray]:
    """Write keyframes, cameras.json and mesh.ply; return images, depths, K."""
    from engine.io.ply import write_ply
    from frontends.sources.sim.synthetic import (
        StereoRenderer,
        make_rig,
        make_scene,
        make_trajectory,
    )
    from texture.surface import Surface, decimate

    scene = make_scene("tube")
    rig = make_rig()
    left = dataclasses.replace(rig.left, D=np.zeros(5))
    rig = dataclasses.replace(rig, left=left, right=dataclasses.replace(rig.right, D=np.zeros(5)))
    poses = make_trajectory(scene, n_frames=250)[:: 250 // N_KEYFRAMES][:N_KEYFRAMES]
    ren = StereoRenderer(scene, rig)
    kf = run / "keyframes"
    kf.mkdir(parents=True)
    images, depths, entries = [], [], []
    for i, T in enumerate(poses):
        img, _, depth = ren.render(T, index=i, right=False)
        cv2.imwrite(str(kf / f"kf_{i:06d}.png"), img)
        images.append(img)
        depths.append(depth)
        entries.append(
            {"id": i, "timestamp": i / 25.0, "file": f"kf_{i:06d}.png", "T_world_image": T.tolist()}
        )
    cams = {
        "K": left.K.tolist(),
        "width": left.width,
        "height": left.height,
        "unit": "m",
        "keyframes": entries,
    }
    (kf / "cameras.json").write_text(json.dumps(cams))
    s = decimate(
        Surface(scene.vertices.astype(np.float64), scene.triangles.astype(np.int64)), N_FACES
    )
    write_ply(run / "mesh.ply", s.vertices, s.faces, colors=np.full((len(s.vertices), 3), 128))
    return images, depths, left.K, poses


def _open3d_color_map(run: Path, images, depths, K, poses) -> float:
    """Seconds of Open3D's colour-map projection (0 optimiser iterations)."""
    import open3d as o3d

    mesh = o3d.io.read_triangle_mesh(str(run / "mesh.ply"))
    rgbd = []
    for img, d in zip(images, depths, strict=True):
        d = np.nan_to_num(d, nan=0.0).astype(np.float32)
        rgbd.append(
            o3d.geometry.RGBDImage.create_from_color_and_depth(
                o3d.geometry.Image(np.ascontiguousarray(img[..., ::-1])),
                o3d.geometry.Image(d),
                depth_scale=1.0,
                depth_trunc=1.0,
                convert_rgb_to_intensity=False,
            )
        )
    traj = o3d.camera.PinholeCameraTrajectory()
    params = []
    h, w = images[0].shape[:2]
    for T in poses:
        p = o3d.camera.PinholeCameraParameters()
        p.intrinsic = o3d.camera.PinholeCameraIntrinsic(w, h, K[0, 0], K[1, 1], K[0, 2], K[1, 2])
        p.extrinsic = np.linalg.inv(T)
        params.append(p)
    traj.parameters = params
    opt = o3d.pipelines.color_map.RigidOptimizerOption(maximum_iteration=0)
    t = time.perf_counter()
    o3d.pipelines.color_map.run_rigid_optimizer(mesh, rgbd, traj, opt)
    return time.perf_counter() - t


def main(out_dir: Path = ROOT / "bench" / "results") -> dict:
    """Render the scene, texture it, time the peer; write bench_texture_speed.json.

    Args:
        out_dir: folder of the JSON result.

    Returns:
        The figures.
    """
    from texture.run import main as texture_main

    with tempfile.TemporaryDirectory() as tmp:
        run = Path(tmp)
        t = time.perf_counter()
        images, depths, K, poses = _make_run(run)
        render_s = time.perf_counter() - t
        load_start = os.getloadavg()
        t = time.perf_counter()
        out = texture_main(run)
        wall = time.perf_counter() - t
        fig = json.loads((out / "texture.json").read_text())
        peer = _open3d_color_map(run, images, depths, K, poses)
    res = {
        "scene": "synthetic tube, true mesh decimated, 640x480 keyframes",
        "faces": fig["faces"],
        "keyframes": fig["keyframes"],
        "texture_wall_s": round(wall, 2),
        "target_s": 60.0,
        "stages_s": fig["seconds"],
        "charts": fig["charts"],
        "atlas_size": fig["atlas_size"],
        "atlases": fig["atlases"],
        "texels_per_mm": fig["texels_per_mm"],
        "border_color_jump_before": fig["border_color_jump_before"],
        "border_color_jump_after": fig["border_color_jump_after"],
        "border_color_jump_model": fig["border_color_jump_model"],
        "seam_blend_texels": fig["seam_blend_texels"],
        "faces_without_view": fig["faces_without_view"],
        "peer_open3d_color_map_0iter_s": round(peer, 2),
        "render_s": round(render_s, 1),
        "load_average_1_5_15min_at_texture_start": [round(x, 2) for x in load_start],
        "load_average_1min_at_end": round(os.getloadavg()[0], 2),
        "cores": os.cpu_count(),
    }
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "bench_texture_speed.json").write_text(json.dumps(res, indent=1) + "\n")
    return res


if __name__ == "__main__":
    print(json.dumps(main(), indent=1))
