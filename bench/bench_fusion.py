"""Fusion benchmark: our confidence-weighted TsdfVolume against Open3D's own TSDF pipelines.

7-Scenes redkitchen, 150 frames with the dataset's poses, 1 cm voxels, truncation 4 voxels:
(a) ours (numba kernel; the Open3D-tensor-ops backend on a few frames too), (b) Open3D tensor
VoxelBlockGrid.integrate, (c) legacy UniformTSDFVolume, (d) legacy ScalableTSDFVolume.
Endoscope scale (synthetic lumen, 0.8 mm voxels, depth 20-100 mm): ours and (b), with the
distance of each mesh to the true surface. Each method runs in its own process so its peak RSS
is its own; timings cover the integrate call only (frame decoding excluded); the mesh
agreement is ours vs each peer, both directions, point-to-triangle distances.

Run: python -m bench.bench_fusion  ->  bench/results/bench_fusion.json
"""

from __future__ import annotations

import json
import resource
import sys
import tempfile
import time
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

import cv2
import numpy as np
import psutil

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data" / "rgbd" / "7scenes-redkitchen-150"
K7 = np.array([[585.0, 0.0, 320.0], [0.0, 585.0, 240.0], [0.0, 0.0, 1.0]])
N_FRAMES = 150
VOXEL = 0.01
TRUNC_VOX = 4.0
MAX_DEPTH = 4.0
BLOCK_RES = 16
BLOCK_COUNT = 2000  # initial hash-map capacity for every TSDF here (it grows by doubling)
N_TENSOR_FRAMES = 8

# endoscope scale: camera inside a lumen (cylinder radius 20 mm along z) closed by a cap
ENDO_VOXEL = 0.0008
ENDO_MAX_DEPTH = 0.12
ENDO_R = 0.020
ENDO_CAP_Z = 0.100
ENDO_FRAMES = 60
KE = np.array([[400.0, 0.0, 319.5], [0.0, 400.0, 239.5], [0.0, 0.0, 1.0]])


def _pose_inverse(T: np.ndarray) -> np.ndarray:
    Ti = np.eye(4)
    Ti[:3, :3] = T[:3, :3].T
    Ti[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return Ti


def _frames_7scenes(n: int) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """(uint16 depth mm with 65535 -> 0, BGR colour, T_world_cam) of the first n frames."""
    for i in range(n):
        raw = cv2.imread(str(DATA / f"frame-{i:06d}.depth.png"), cv2.IMREAD_UNCHANGED)
        raw[raw == 65535] = 0
        bgr = cv2.imread(str(DATA / f"frame-{i:06d}.color.jpg"))
        yield raw, bgr, np.loadtxt(DATA / f"frame-{i:06d}.pose.txt")


def _endo_pose(i: int) -> np.ndarray:
    """T_world_cam of endoscope frame i: moving 0.3 mm a frame along the lumen, wobbling."""
    rvec = np.array([0.06 * np.sin(i / 7.0), 0.06 * np.cos(i / 9.0), 0.02 * i])
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(rvec)[0]
    T[:3, 3] = [0.002 * np.sin(i / 5.0), 0.002 * np.cos(i / 6.0), 0.0003 * i]
    return T


def _frames_endo(n: int) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """(z-depth metres, confidence, BGR texture, T_world_cam) rendered exactly for the lumen."""
    from engine.geometry.rays import pixel_rays
    from engine.types import CameraModel

    r_cam = pixel_rays(CameraModel(K=KE, D=np.zeros(5), width=640, height=480))
    for i in range(n):
        T = _endo_pose(i)
        c, d = T[:3, 3], r_cam @ T[:3, :3].T
        # ray-cylinder (x^2 + y^2 = R^2) and ray-cap (z = cap) intersections, nearest positive
        a = d[..., 0] ** 2 + d[..., 1] ** 2
        b = 2 * (c[0] * d[..., 0] + c[1] * d[..., 1])
        cc = c[0] ** 2 + c[1] ** 2 - ENDO_R**2
        t_cyl = (-b + np.sqrt(b * b - 4 * a * cc)) / (2 * a)
        t_cap = (ENDO_CAP_Z - c[2]) / d[..., 2]
        t = np.where(t_cap > 0, np.minimum(t_cyl, t_cap), t_cyl).astype(np.float32)
        p = c + d * t[..., None]
        # a procedural texture on the surface and a confidence falling with depth
        ang = np.arctan2(p[..., 1], p[..., 0])
        tex = 0.5 + 0.5 * np.sin(12 * ang) * np.cos(300 * p[..., 2])
        bgr = np.stack([60 + 80 * tex, 40 + 60 * tex, 150 + 100 * tex], -1).astype(np.uint8)
        conf = np.clip(1.2 - t / ENDO_CAP_Z, 0.2, 1.0).astype(np.float32)
        yield t, conf, bgr, T


def _endo_truth_distance(verts: np.ndarray) -> np.ndarray:
    """Distance of points to the lumen surface: the wall (z <= cap) or the cap disc (r <= R)."""
    r = np.linalg.norm(verts[:, :2], axis=1)
    dr, dz = r - ENDO_R, verts[:, 2] - ENDO_CAP_Z
    rim = np.hypot(dr, dz)
    wall = np.where(dz <= 0, np.abs(dr), rim)
    cap = np.where(dr <= 0, np.abs(dz), rim)
    return np.minimum(wall, cap)


def _stats(x: np.ndarray) -> dict:
    return {
        "mean": float(np.mean(x)),
        "median": float(np.median(x)),
        "p95": float(np.percentile(x, 95)),
    }


def _finish(
    times: list[float], t_extract: float, verts, tris, mesh_path: Path, rss0: float
) -> dict:
    """Common result fields of one method; saves its mesh for the agreement step."""
    np.savez(mesh_path, verts=np.asarray(verts, np.float64), tris=np.asarray(tris, np.int64))
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    return {
        "frames": len(times),
        "ms_per_frame_mean": 1000.0 * float(np.mean(times)),
        "ms_per_frame_median": 1000.0 * float(np.median(times)),
        "extract_ms": 1000.0 * t_extract,
        "n_vertices": int(len(verts)),
        "n_triangles": int(len(tris)),
        "peak_rss_mb": peak_mb,
        "rss_before_volume_mb": rss0,
        "mesh_path": str(mesh_path),
    }


def _rss_mb() -> float:
    return psutil.Process().memory_info().rss / 2**20


def _run_ours(mesh_path: Path, backend: str, n: int, scale: str, o3d_pixels: bool = False) -> dict:
    """Our TsdfVolume on 7-Scenes (confidence 1 on valid pixels) or the endoscope scene.

    o3d_pixels: emulate Open3D's pixel lookup (it truncates u, v where we round to the nearest
    pixel centre, OpenCV convention) by shifting cx, cy by -0.5 px.
    """
    from engine.config import FusionConfig
    from engine.fusion.tsdf import TsdfVolume
    from engine.types import DepthMap

    if scale == "7scenes":
        cfg = FusionConfig(
            voxel_size_m=VOXEL,
            sdf_trunc_voxels=TRUNC_VOX,
            block_resolution=BLOCK_RES,
            block_count=BLOCK_COUNT,
            max_depth_m=MAX_DEPTH,
            min_confidence=0.5,
            backend=backend,
        )
        K = K7 - np.array([[0, 0, 0.5], [0, 0, 0.5], [0, 0, 0]]) if o3d_pixels else K7
        frames = (
            (DepthMap(d, np.isfinite(d).astype(np.float32), K), bgr, T)
            for d, bgr, T in (
                (np.where(raw > 0, raw / 1000.0, np.nan).astype(np.float32), bgr, T)
                for raw, bgr, T in _frames_7scenes(n)
            )
        )
    else:
        cfg = FusionConfig(
            voxel_size_m=ENDO_VOXEL,
            block_resolution=BLOCK_RES,
            block_count=BLOCK_COUNT,
            max_depth_m=ENDO_MAX_DEPTH,
            backend=backend,
        )
        frames = ((DepthMap(d, c, KE), bgr, T) for d, c, bgr, T in _frames_endo(n))
    rss0 = _rss_mb()
    vol = TsdfVolume(cfg)
    times = []
    for k, (dm, bgr, T) in enumerate(frames):
        if k == 0:  # warm-up (numba cache load), then start afresh
            vol.integrate(dm, T, bgr)
            vol.reset()
        t0 = time.perf_counter()
        vol.integrate(dm, T, bgr)
        times.append(time.perf_counter() - t0)
    t0 = time.perf_counter()
    verts, tris, _ = vol.extract_mesh(1.0)
    t_extract = time.perf_counter() - t0
    out = _finish(times, t_extract, verts, tris, mesh_path, rss0)
    out.update(active_blocks=vol.n_blocks, volume_mb=vol.memory_bytes / 2**20)
    if scale == "endo":
        out["distance_to_truth_mm"] = {
            k: 1000 * v for k, v in _stats(_endo_truth_distance(verts)).items()
        }
    return out


def _run_vbg(mesh_path: Path, n: int, scale: str) -> dict:
    """Open3D tensor VoxelBlockGrid used directly (compute_unique_block_coordinates, integrate)."""
    import open3d as o3d
    import open3d.core as o3c

    rss0 = _rss_mb()
    voxel = VOXEL if scale == "7scenes" else ENDO_VOXEL
    vbg = o3d.t.geometry.VoxelBlockGrid(
        ("tsdf", "weight", "color"), (o3c.float32,) * 3, (1, 1, 3), voxel, BLOCK_RES, BLOCK_COUNT
    )
    if scale == "7scenes":
        intr, scale_d, max_d = o3c.Tensor(K7), 1000.0, MAX_DEPTH
        frames = ((raw, bgr[..., ::-1], T) for raw, bgr, T in _frames_7scenes(n))
    else:
        # Open3D wants (uint16, uint8) or (float, float): float metres and float colour here
        intr, scale_d, max_d = o3c.Tensor(KE), 1.0, ENDO_MAX_DEPTH
        frames = (
            (d, bgr[..., ::-1].astype(np.float32) / 255.0, T) for d, _, bgr, T in _frames_endo(n)
        )
    times = []
    for raw, rgb, T in frames:
        t0 = time.perf_counter()
        d_img = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(raw)))
        c_img = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(rgb)))
        ext = o3c.Tensor(_pose_inverse(T))
        coords = vbg.compute_unique_block_coordinates(d_img, intr, ext, scale_d, max_d, TRUNC_VOX)
        vbg.integrate(coords, d_img, c_img, intr, ext, scale_d, max_d, TRUNC_VOX)
        times.append(time.perf_counter() - t0)
    t0 = time.perf_counter()
    mesh = vbg.extract_triangle_mesh(0.999999)
    t_extract = time.perf_counter() - t0
    verts = mesh.vertex["positions"].numpy()
    tris = mesh.triangle["indices"].numpy()
    out = _finish(times, t_extract, verts, tris, mesh_path, rss0)
    out["active_blocks"] = int(vbg.hashmap().size())
    if scale == "endo":
        out["distance_to_truth_mm"] = {
            k: 1000 * v for k, v in _stats(_endo_truth_distance(verts)).items()
        }
    return out


def _legacy_rgbd(raw: np.ndarray, bgr: np.ndarray):
    import open3d as o3d

    return o3d.geometry.RGBDImage.create_from_color_and_depth(
        o3d.geometry.Image(np.ascontiguousarray(bgr[..., ::-1])),
        o3d.geometry.Image(raw),
        depth_scale=1000.0,
        depth_trunc=MAX_DEPTH,
        convert_rgb_to_intensity=False,
    )


def _scene_bounds(n: int) -> tuple[np.ndarray, np.ndarray]:
    """World bounding box of the depth points of every 10th frame (every 50th pixel)."""
    pts = []
    for k, (raw, _, T) in enumerate(_frames_7scenes(n)):
        if k % 10:
            continue
        v, u = np.nonzero((raw > 0) & (raw <= MAX_DEPTH * 1000))
        v, u = v[::50], u[::50]
        z = raw[v, u] / 1000.0
        p = np.stack([(u - K7[0, 2]) / K7[0, 0] * z, (v - K7[1, 2]) / K7[1, 1] * z, z], 1)
        pts.append(p @ T[:3, :3].T + T[:3, 3])
    p = np.concatenate(pts)
    return p.min(0), p.max(0)


def _run_legacy(mesh_path: Path, n: int, kind: str) -> dict:
    """Open3D legacy UniformTSDFVolume (a cube over the scene's bounds) or ScalableTSDFVolume."""
    import open3d as o3d

    integ = o3d.pipelines.integration
    intr = o3d.camera.PinholeCameraIntrinsic(640, 480, K7[0, 0], K7[1, 1], K7[0, 2], K7[1, 2])
    extra = {}
    if kind == "uniform":
        lo, hi = _scene_bounds(n)
        margin = TRUNC_VOX * VOXEL
        res = int(np.ceil((float((hi - lo).max()) + 2 * margin) / VOXEL))
        extra = {"resolution": res, "origin": (lo - margin).tolist()}
    rss0 = _rss_mb()
    if kind == "uniform":
        vol = integ.UniformTSDFVolume(
            length=res * VOXEL,
            resolution=res,
            sdf_trunc=TRUNC_VOX * VOXEL,
            color_type=integ.TSDFVolumeColorType.RGB8,
            origin=(lo - margin).reshape(3, 1),
        )
    else:
        vol = integ.ScalableTSDFVolume(
            voxel_length=VOXEL,
            sdf_trunc=TRUNC_VOX * VOXEL,
            color_type=integ.TSDFVolumeColorType.RGB8,
            volume_unit_resolution=BLOCK_RES,
            depth_sampling_stride=1,
        )
    times = []
    for raw, bgr, T in _frames_7scenes(n):
        t0 = time.perf_counter()
        vol.integrate(_legacy_rgbd(raw, bgr), intr, _pose_inverse(T))
        times.append(time.perf_counter() - t0)
    t0 = time.perf_counter()
    mesh = vol.extract_triangle_mesh()
    t_extract = time.perf_counter() - t0
    out = _finish(
        times, t_extract, np.asarray(mesh.vertices), np.asarray(mesh.triangles), mesh_path, rss0
    )
    out.update(extra)
    if kind == "scalable":
        out["extracted_points"] = len(vol.extract_point_cloud().points)
        out["integrated_nothing"] = out["n_vertices"] == 0 and out["extracted_points"] == 0
    return out


def _in_process(fn, *args) -> dict:
    """Run one method in a fresh process (its own peak RSS)."""
    with ProcessPoolExecutor(max_workers=1, mp_context=get_context("spawn")) as ex:
        return ex.submit(fn, *args).result()


def _agreement(ours: Path, peer: Path) -> dict | None:
    """Point-to-triangle distances ours->peer and peer->ours (metres), or None if one is empty."""
    import open3d as o3d
    import open3d.core as o3c

    meshes = [np.load(p) for p in (ours, peer)]
    if any(len(m["tris"]) == 0 for m in meshes):
        return None
    scenes = []
    for m in meshes:
        s = o3d.t.geometry.RaycastingScene()
        s.add_triangles(
            o3c.Tensor(m["verts"].astype(np.float32)), o3c.Tensor(m["tris"].astype(np.uint32))
        )
        scenes.append(s)
    d_op = scenes[1].compute_distance(o3c.Tensor(meshes[0]["verts"].astype(np.float32))).numpy()
    d_po = scenes[0].compute_distance(o3c.Tensor(meshes[1]["verts"].astype(np.float32))).numpy()
    return {"ours_to_peer_m": _stats(d_op), "peer_to_ours_m": _stats(d_po)}


def main(out_dir: Path | None = None) -> dict:
    """Run the fusion benchmark and write bench_fusion.json.

    Args:
        out_dir: folder for the JSON (default bench/results).

    Returns:
        The result dictionary that was written.
    """
    out_dir = Path(out_dir) if out_dir is not None else ROOT / "bench" / "results"
    out_dir.mkdir(parents=True, exist_ok=True)
    if not DATA.is_dir():
        raise FileNotFoundError(f"7-Scenes data not found: {DATA}")
    results: dict = {
        "data": "7-Scenes redkitchen, first 150 frames, dataset poses",
        "voxel_m": VOXEL,
        "sdf_trunc_m": TRUNC_VOX * VOXEL,
        "max_depth_m": MAX_DEPTH,
        "block_resolution": BLOCK_RES,
        "timing": "integrate call only, frame decoding excluded; 2-core machine shared by others",
        "methods": {},
        "endoscope": {
            "scene": "synthetic lumen r 20 mm + cap at 100 mm, 640x480 fx 400, depth 20-100 mm",
            "voxel_m": ENDO_VOXEL,
            "frames": ENDO_FRAMES,
            "methods": {},
        },
    }
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        runs = {
            "ours": (_run_ours, tmp / "ours.npz", "numba", N_FRAMES, "7scenes"),
            "ours_tensor_backend": (
                _run_ours,
                tmp / "ours_t.npz",
                "tensor",
                N_TENSOR_FRAMES,
                "7scenes",
            ),
            "ours_o3d_pixel_convention": (
                _run_ours,
                tmp / "ours_p.npz",
                "numba",
                N_FRAMES,
                "7scenes",
                True,
            ),
            "o3d_vbg": (_run_vbg, tmp / "vbg.npz", N_FRAMES, "7scenes"),
            "o3d_legacy_uniform": (_run_legacy, tmp / "uni.npz", N_FRAMES, "uniform"),
            "o3d_legacy_scalable": (_run_legacy, tmp / "sca.npz", N_FRAMES, "scalable"),
        }
        for name, (fn, *args) in runs.items():
            print(f"  {name} ...", flush=True)
            results["methods"][name] = _in_process(fn, *args)
        for peer in ("o3d_vbg", "o3d_legacy_uniform", "o3d_legacy_scalable"):
            results["methods"][peer]["agreement_with_ours"] = _agreement(
                tmp / "ours.npz", Path(results["methods"][peer]["mesh_path"])
            )
        # with Open3D's pixel lookup emulated, the remaining difference to Open3D's own VBG
        results["methods"]["ours_o3d_pixel_convention"]["agreement_with_o3d_vbg"] = _agreement(
            tmp / "ours_p.npz", tmp / "vbg.npz"
        )
        endo = results["endoscope"]["methods"]
        print("  endoscope scale ...", flush=True)
        endo["ours"] = _in_process(_run_ours, tmp / "e_ours.npz", "numba", ENDO_FRAMES, "endo")
        endo["o3d_vbg"] = _in_process(_run_vbg, tmp / "e_vbg.npz", ENDO_FRAMES, "endo")
        endo["o3d_vbg"]["agreement_with_ours"] = _agreement(tmp / "e_ours.npz", tmp / "e_vbg.npz")
        for group in (results["methods"], endo):
            for r in group.values():
                r.pop("mesh_path", None)
    (out_dir / "bench_fusion.json").write_text(json.dumps(results, indent=2))
    _print_table(results)
    return results


def _print_table(results: dict) -> None:
    def rows(group: dict, unit: float, unit_name: str) -> None:
        print(
            f"{'method':24s} {'ms/frame':>9s} {'frames':>6s} {'verts':>8s} {'tris':>8s} "
            f"{'RSS MB':>7s}  agreement mean/median/p95 ({unit_name}, ours->peer | peer->ours)"
        )
        for name, r in group.items():
            agr = r.get("agreement_with_ours", r.get("agreement_with_o3d_vbg"))
            if agr is None:
                a = "-" if name.startswith("ours") else "n/a (empty mesh)"
            else:
                a = " | ".join(
                    "/".join(f"{unit * agr[k][s]:.2f}" for s in ("mean", "median", "p95"))
                    for k in ("ours_to_peer_m", "peer_to_ours_m")
                )
            print(
                f"{name:24s} {r['ms_per_frame_mean']:9.1f} {r['frames']:6d} {r['n_vertices']:8d} "
                f"{r['n_triangles']:8d} {r['peak_rss_mb']:7.0f}  {a}"
            )

    print(f"\n7-Scenes redkitchen, voxel {VOXEL * 100:.0f} cm")
    rows(results["methods"], 1000.0, "mm")
    print(f"\nendoscope scale, voxel {ENDO_VOXEL * 1000:.1f} mm")
    rows(results["endoscope"]["methods"], 1000.0, "mm")
    for name, r in results["endoscope"]["methods"].items():
        d = r["distance_to_truth_mm"]
        print(f"  {name}: distance to true surface mean {d['mean']:.3f} mm, p95 {d['p95']:.3f} mm")


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))
    main()
