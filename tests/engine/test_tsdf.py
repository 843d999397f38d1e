"""TsdfVolume on analytically rendered scenes (sphere, planes) and on real 7-Scenes RGB-D.

Truth is computed here in closed form (ray-sphere and ray-plane intersections); the real-data
test compares with Open3D's own VoxelBlockGrid.integrate on the same frames and poses.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import open3d.core as o3c
import pytest
from scipy.spatial import cKDTree

from engine.camera import pose_inverse
from engine.config import FusionConfig
from engine.errors import FrameError
from engine.fusion.tsdf import TsdfVolume
from engine.types import DepthMap
from tests.conftest import require_data

W, H = 160, 120
K = np.array([[140.0, 0.0, 79.5], [0.0, 140.0, 59.5], [0.0, 0.0, 1.0]])
VOXEL = 0.002
SPHERE_C = np.array([0.0, 0.0, 0.25])
SPHERE_R = 0.05


def _rot(axis: np.ndarray, deg: float) -> np.ndarray:
    """Rotation matrix about a unit axis (Rodrigues)."""
    R, _ = cv2.Rodrigues(np.asarray(axis, np.float64) * np.deg2rad(deg))
    return R


def _look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """T_world_cam of an OpenCV camera at eye looking at target (y roughly down)."""
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], axis=1)
    T[:3, 3] = eye
    return T


def _rays(T_world_depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Camera centre and per-pixel world ray directions scaled so the depth-frame z is 1."""
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    r_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, float)], -1)
    return T_world_depth[:3, 3], r_cam @ T_world_depth[:3, :3].T


def _render_sphere(T_world_depth: np.ndarray) -> np.ndarray:
    """Exact z-depth of the sphere seen from a depth frame (NaN where the ray misses)."""
    c, d = _rays(T_world_depth)
    oc = c - SPHERE_C
    a = np.sum(d * d, -1)
    b = 2.0 * d @ oc
    disc = b * b - 4.0 * a * (oc @ oc - SPHERE_R**2)
    t = (-b - np.sqrt(np.where(disc > 0, disc, np.nan))) / (2.0 * a)
    return np.where(t > 0, t, np.nan).astype(np.float32)


def _render_plane(T_world_depth: np.ndarray, n: np.ndarray, h: float) -> np.ndarray:
    """Exact z-depth of the plane n . X = h seen from a depth frame."""
    c, d = _rays(T_world_depth)
    t = (h - n @ c) / (d @ n)
    return np.where(t > 0, t, np.nan).astype(np.float32)


def _unproject(depth: np.ndarray, T_world_depth: np.ndarray) -> np.ndarray:
    """World points of the valid pixels of a z-depth map."""
    c, d = _rays(T_world_depth)
    ok = np.isfinite(depth)
    return c + d[ok] * depth[ok][:, None]


def _sphere_poses() -> list[np.ndarray]:
    """Six cameras 0.2 m from the sphere centre, spread over its front hemisphere."""
    poses = []
    for az, el in [(0, 0), (35, 0), (-35, 0), (0, 30), (0, -30), (25, 25)]:
        dirn = _rot([0, 1, 0], az) @ _rot([1, 0, 0], el) @ np.array([0.0, 0.0, -1.0])
        poses.append(_look_at(SPHERE_C + 0.2 * dirn, SPHERE_C))
    return poses


def _cfg(**kw: object) -> FusionConfig:
    base = dict(
        voxel_size_m=VOXEL,
        sdf_trunc_voxels=4.0,
        block_resolution=8,
        block_count=2000,
        max_depth_m=1.0,
        min_confidence=0.05,
        min_weight=1.0,
    )
    base.update(kw)
    return FusionConfig(**base)


def _full_conf(depth: np.ndarray, c: float = 1.0) -> np.ndarray:
    return np.where(np.isfinite(depth), c, 0.0).astype(np.float32)


def _fuse_sphere(cfg: FusionConfig) -> tuple[TsdfVolume, list[np.ndarray]]:
    vol = TsdfVolume(cfg)
    samples = []
    for T in _sphere_poses():
        d = _render_sphere(T)
        vol.integrate(DepthMap(d, _full_conf(d), K), T)
        # true surface samples seen within 60 degrees of the view direction
        p = _unproject(d, T)
        nrm = (p - SPHERE_C) / SPHERE_R
        view = T[:3, 3] - p
        cosang = np.sum(nrm * view, 1) / np.linalg.norm(view, axis=1)
        samples.append(p[cosang > 0.5])
    return vol, samples


def test_sphere_mesh_on_surface_and_complete() -> None:
    vol, samples = _fuse_sphere(_cfg())
    verts, tris, colors = vol.extract_mesh(1.0)
    assert len(verts) > 1000 and len(tris) > 1000
    assert colors is None  # no colour image was given
    err = np.abs(np.linalg.norm(verts - SPHERE_C, axis=1) - SPHERE_R)
    # accuracy: mean < 0.3 voxel, 99 % < 0.75 voxel, max < 1 voxel (a voxel reads a valid pixel
    # within its footprint only inside a hole of the depth map, so a limb grows no skirt past
    # the silhouette)
    assert err.mean() < 0.3 * VOXEL, err.mean() / VOXEL
    assert np.percentile(err, 99) < 0.75 * VOXEL, np.percentile(err, 99) / VOXEL
    assert err.max() < VOXEL, err.max() / VOXEL
    # completeness: > 95 % of the observed true surface has a vertex within 1 voxel
    pts = np.concatenate(samples)
    dist, _ = cKDTree(verts).query(pts)
    assert np.mean(dist < VOXEL) > 0.95, np.mean(dist < VOXEL)
    # extracted points lie on the sphere too
    pts_x, _ = vol.extract_points(1.0)
    err_p = np.abs(np.linalg.norm(pts_x - SPHERE_C, axis=1) - SPHERE_R)
    assert len(pts_x) > 1000 and err_p.mean() < 0.3 * VOXEL


def test_tensor_backend_matches_numba() -> None:
    vols = {}
    for backend in ("numba", "tensor"):
        vol = TsdfVolume(_cfg(backend=backend))
        T = _sphere_poses()[1]
        d = _render_sphere(T)
        conf = _full_conf(d, 0.7)
        img = np.zeros((H, W, 3), np.uint8)
        img[..., 0], img[..., 1], img[..., 2] = 10, 120, 250  # BGR
        vol.integrate(DepthMap(d, conf, K), T, img)
        vols[backend] = vol
    (va, ta, ca), (vb, tb, cb) = (vols[b].extract_mesh(0.5) for b in ("numba", "tensor"))
    assert len(va) > 500 and len(ta) == len(tb)
    np.testing.assert_allclose(np.sort(va, 0), np.sort(vb, 0), atol=1e-3 * VOXEL)
    # colours are stored RGB: the BGR (10, 120, 250) image gives (250, 120, 10)
    np.testing.assert_allclose(ca, np.tile([250, 120, 10], (len(ca), 1)), atol=1)
    np.testing.assert_allclose(cb, np.tile([250, 120, 10], (len(cb), 1)), atol=1)


def test_tensor_backend_matches_numba_across_holes_and_border() -> None:
    # two views of the holey plane filling the image: neighbours' readings, past-the-border
    # voxels and view counts all take part (poses off the voxel grid: no pixel-centre ties)
    poses = []
    for t, axis in (([0.0003, 0.0007, -0.0002], [0, 1, 0]), ([0.004, -0.002, 0.001], [1, 0, 0])):
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = _rot(np.array(axis, float), 1.0), t
        poses.append(T)
    meshes = []
    for backend in ("numba", "tensor"):
        vol = TsdfVolume(_cfg(backend=backend))
        for seed, T in enumerate(poses):
            depth = _holey_plane(seed)[1]
            vol.integrate(DepthMap(depth, _full_conf(depth, 0.7), K), T)
        meshes.append(vol.extract_mesh())
    (va, ta, _), (vb, tb, _) = meshes
    assert len(va) > 1000 and len(ta) == len(tb)
    np.testing.assert_allclose(np.sort(va, 0), np.sort(vb, 0), atol=1e-3 * VOXEL)


def _render_mesh(verts: np.ndarray, tris: np.ndarray, T_world_depth: np.ndarray) -> np.ndarray:
    """z-depth of a mesh seen from a depth frame, by Open3D's ray caster (NaN where it misses)."""
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3c.Tensor(verts.astype(np.float32)), o3c.Tensor(tris.astype(np.uint32)))
    c, d = _rays(T_world_depth)
    rays = np.concatenate([np.broadcast_to(c, d.shape), d], -1).reshape(-1, 6)
    t = scene.cast_rays(o3c.Tensor(rays.astype(np.float32)))["t_hit"].numpy().reshape(H, W)
    return np.where(np.isfinite(t), t, np.nan)  # the rays' z is 1: t is the z-depth


# A tilted plane filling the view 6 cm away: a voxel spans about 5 px there
NEAR_N = np.array([0.25, -0.15, 1.0]) / np.linalg.norm([0.25, -0.15, 1.0])
NEAR_H = 0.06 * NEAR_N[2]


def _holey_plane(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """The near plane's exact depth, and that depth with holes as stereo leaves them: every
    third row, a fifth of the pixels at random, and a few blobs of up to 3 px radius."""
    truth = _render_plane(np.eye(4), NEAR_N, NEAR_H)
    rng = np.random.default_rng(seed)
    holes = rng.random((H, W)) < 0.2
    holes[::3] = True
    blobs = np.zeros((H, W), np.uint8)
    for x, y in rng.integers(0, (W, H), size=(25, 2)):
        cv2.circle(blobs, (int(x), int(y)), int(rng.integers(1, 4)), 1, -1)
    return truth, np.where(holes | (blobs > 0), np.nan, truth).astype(np.float32)


def test_single_view_gives_its_surface() -> None:
    truth, d = _holey_plane()
    valid = np.isfinite(d)
    conf = _full_conf(d, 0.6)  # confident, but below min_weight (1.0)
    covered = {}
    for name, kw in {
        "adaptive": {},
        "fixed": dict(min_view_weight=1.0, footprint_fill=0.0),
    }.items():
        vol = TsdfVolume(_cfg(**kw))
        vol.integrate(DepthMap(d, conf, K), np.eye(4))
        verts, tris, _ = vol.extract_mesh()
        z = _render_mesh(verts, tris, np.eye(4)) if len(tris) else np.full((H, W), np.nan)
        covered[name] = np.isfinite(z) & valid
        if name == "adaptive":
            err = np.abs(z - truth)[covered[name]]
    # one view's confident depth gives its surface, holes spanned
    assert covered["adaptive"].sum() / valid.sum() > 0.97, covered["adaptive"].sum() / valid.sum()
    # on the true plane: median within 0.05 voxel, 99 % within 0.3 voxel
    assert np.median(err) < 0.05 * VOXEL and np.percentile(err, 99) < 0.3 * VOXEL, (
        np.median(err) / VOXEL,
        np.percentile(err, 99) / VOXEL,
    )
    # a fixed min_weight over the voxel's own pixel (Open3D's way) meshes almost none of it
    assert covered["fixed"].sum() / valid.sum() < 0.05


def test_views_without_depth_raise_the_weight_needed() -> None:
    truth, _ = _holey_plane()
    conf = _full_conf(truth, 0.6)
    patch = np.zeros((H, W), bool)
    patch[30:90, 50:110] = True
    second = np.where(patch, np.nan, truth).astype(np.float32)
    vol = TsdfVolume(_cfg())
    vol.integrate(DepthMap(truth, conf, K), np.eye(4))
    vol.integrate(DepthMap(second, conf, K), np.eye(4))
    verts, tris, _ = vol.extract_mesh()
    hit = np.isfinite(_render_mesh(verts, tris, np.eye(4)))
    inner = np.zeros((H, W), bool)
    inner[36:84, 56:104] = True  # the patch less a voxel's footprint
    outer = ~cv2.dilate(patch.astype(np.uint8), np.ones((13, 13), np.uint8)).astype(bool)
    # both views saw the patch, one gave it depth (weight 0.6 of the 1.0 two views need): no
    # surface; around it both gave depth (1.2): surface, up to the image border
    assert hit[inner].mean() < 0.02, hit[inner].mean()
    assert hit[outer].mean() > 0.98, hit[outer].mean()


def _plane_setup() -> tuple[np.ndarray, np.ndarray, float]:
    """A camera facing a fronto-parallel plane at z = 0.3013 (not on the voxel grid)."""
    return np.eye(4), np.array([0.0, 0.0, 1.0]), 0.3013


def test_confidence_weighting_follows_confident_depth() -> None:
    T, n, h = _plane_setup()
    right = _render_plane(T, n, h)
    offset = 1.5 * VOXEL
    patch = (slice(40, 80), slice(60, 100))
    wrong = right.copy()
    wrong[patch] += offset
    in_patch = np.zeros((H, W), bool)
    in_patch[patch] = True

    def fused_patch_z(conf_wrong: float, min_conf: float) -> float:
        vol = TsdfVolume(_cfg(min_confidence=min_conf))
        vol.integrate(DepthMap(right, _full_conf(right, 0.9), K), T)
        conf_b = np.where(in_patch, conf_wrong, 0.9).astype(np.float32)
        vol.integrate(DepthMap(wrong, conf_b, K), T)
        verts, _, _ = vol.extract_mesh(0.5)
        # vertices well inside the patch (its projection, 4 px margin)
        uv = verts[:, :2] / verts[:, 2:] * K[0, 0] + K[:2, 2]
        sel = (uv[:, 0] > 64) & (uv[:, 0] < 96) & (uv[:, 1] > 44) & (uv[:, 1] < 76)
        assert sel.sum() > 50
        return float(np.mean(verts[sel, 2]))

    # the sdf of a fronto-parallel plane is exact, so the zero crossing is the weighted mean depth
    np.testing.assert_allclose(fused_patch_z(0.1, 0.05), h + offset * 0.1 / 1.0, atol=0.05 * VOXEL)
    np.testing.assert_allclose(fused_patch_z(0.9, 0.05), h + offset * 0.5, atol=0.05 * VOXEL)
    # below min_confidence the wrong depth is ignored altogether
    np.testing.assert_allclose(fused_patch_z(0.1, 0.2), h, atol=0.05 * VOXEL)


def test_rotated_depth_frame_is_honoured() -> None:
    T_world_cam = _look_at(np.array([0.03, -0.02, 0.02]), SPHERE_C)
    R_cam_depth = _rot([0.3, 1.0, 0.1] / np.linalg.norm([0.3, 1.0, 0.1]), 12.0)
    T_world_depth = T_world_cam.copy()
    T_world_depth[:3, :3] = T_world_cam[:3, :3] @ R_cam_depth
    d_rot = _render_sphere(T_world_depth)
    d_plain = _render_sphere(T_world_cam)
    vol_rot, vol_plain = TsdfVolume(_cfg()), TsdfVolume(_cfg())
    vol_rot.integrate(DepthMap(d_rot, _full_conf(d_rot), K, R_cam_depth=R_cam_depth), T_world_cam)
    vol_plain.integrate(DepthMap(d_plain, _full_conf(d_plain), K), T_world_cam)
    v_rot, _, _ = vol_rot.extract_mesh(1.0)
    v_plain, _, _ = vol_plain.extract_mesh(1.0)
    err = np.abs(np.linalg.norm(v_rot - SPHERE_C, axis=1) - SPHERE_R)
    assert len(v_rot) > 500
    assert err.mean() < 0.3 * VOXEL and err.max() < VOXEL
    # same surface as the unrotated view, where both saw it
    dist, _ = cKDTree(v_plain).query(v_rot)
    assert np.median(dist) < 0.5 * VOXEL


def test_invalid_depth_ignored() -> None:
    T, n, h = _plane_setup()
    d = _render_plane(T, n, h)
    d[:, :60] = np.nan  # unknown
    d[:, 60:70] = 0.0  # invalid
    d[:, 140:] = 5.0  # beyond max_depth_m
    vol = TsdfVolume(_cfg())
    vol.integrate(DepthMap(d, np.ones_like(d), K), T)
    verts, _, _ = vol.extract_mesh(0.5)
    u = verts[:, 0] / verts[:, 2] * K[0, 0] + K[0, 2]
    np.testing.assert_allclose(verts[:, 2], h, atol=0.05 * VOXEL)
    # no surface where depth was NaN, zero or too far (1 voxel of slack at the band's edge)
    slack = VOXEL / h * K[0, 0]
    assert u.min() > 70 - 1 - slack and u.max() < 140 + slack
    # an all-NaN map allocates nothing
    vol.reset()
    vol.integrate(DepthMap(np.full((H, W), np.nan, np.float32), np.zeros((H, W), np.float32), K), T)
    assert vol.n_blocks == 0 and len(vol.extract_mesh(0.5)[0]) == 0
    # a malformed pose or a colour image of another size is refused with the frame named
    with pytest.raises(FrameError, match="frame 1"):
        vol.integrate(DepthMap(d, np.ones_like(d), K), np.eye(3))
    with pytest.raises(FrameError, match="colour image"):
        vol.integrate(DepthMap(d, np.ones_like(d), K), T, np.zeros((H // 2, W, 3), np.uint8))


def _read_7scenes(folder: Path, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Raw uint16 depth (mm), BGR colour and T_world_cam of one 7-Scenes frame."""
    raw = cv2.imread(str(folder / f"frame-{i:06d}.depth.png"), cv2.IMREAD_UNCHANGED)
    color = cv2.imread(str(folder / f"frame-{i:06d}.color.jpg"))
    T = np.loadtxt(folder / f"frame-{i:06d}.pose.txt")
    return raw, color, T


def test_real_7scenes_matches_open3d_vbg() -> None:
    folder = require_data("rgbd", "7scenes-redkitchen-150")
    K7 = np.array([[585.0, 0, 320.0], [0, 585.0, 240.0], [0, 0, 1.0]])
    voxel, trunc_vox, max_depth = 0.02, 4.0, 3.5
    cfg = FusionConfig(
        voxel_size_m=voxel,
        sdf_trunc_voxels=trunc_vox,
        block_resolution=8,
        block_count=4000,
        max_depth_m=max_depth,
        min_confidence=0.5,
    )
    ours = TsdfVolume(cfg)
    # Open3D truncates u, v to pick the pixel where we round to the nearest (OpenCV) pixel
    # centre; shifting cx, cy by -0.5 px emulates its lookup, which must then match it exactly
    # with Open3D's sampling (the voxel's pixel only) and its one threshold for every voxel
    o3d_like = {"footprint_fill": 0.0, "min_view_weight": 3.5}
    ours_o3d_px = TsdfVolume(cfg.model_copy(update=o3d_like))
    K7_o3d_px = K7 - np.array([[0, 0, 0.5], [0, 0, 0.5], [0, 0, 0]])
    peer = o3d.t.geometry.VoxelBlockGrid(
        ("tsdf", "weight", "color"), (o3c.float32,) * 3, (1, 1, 3), voxel, 8, 4000
    )
    intr = o3c.Tensor(K7)
    for i in range(0, 150, 5):
        raw, color, T = _read_7scenes(folder, i)
        raw = np.where(raw == 65535, 0, raw).astype(np.uint16)
        depth = np.where(raw > 0, raw / 1000.0, np.nan).astype(np.float32)
        conf = np.isfinite(depth).astype(np.float32)
        ours.integrate(DepthMap(depth, conf, K7), T, color)
        ours_o3d_px.integrate(DepthMap(depth, conf, K7_o3d_px), T, color)
        # Open3D's own integration of the same frame
        d_img = o3d.t.geometry.Image(o3c.Tensor(raw))
        c_img = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(color[..., ::-1])))
        ext = o3c.Tensor(pose_inverse(T))
        coords = peer.compute_unique_block_coordinates(
            d_img, intr, ext, 1000.0, max_depth, trunc_vox
        )
        peer.integrate(coords, d_img, c_img, intr, ext, 1000.0, max_depth, trunc_vox)
    # weights are whole numbers here: ours keeps weight >= 3.5, Open3D weight > 3, the same voxels
    v_ours, t_ours, c_ours = ours.extract_mesh(3.5)
    peer_mesh = peer.extract_triangle_mesh(3.0)
    assert len(v_ours) > 10000 and c_ours is not None
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(peer_mesh)
    d_to_peer = scene.compute_distance(o3c.Tensor(v_ours.astype(np.float32))).numpy()
    mine = o3d.t.geometry.RaycastingScene()
    mine.add_triangles(o3c.Tensor(v_ours.astype(np.float32)), o3c.Tensor(t_ours.astype(np.uint32)))
    d_to_ours = mine.compute_distance(peer_mesh.vertex["positions"]).numpy()
    assert d_to_peer.mean() < voxel and d_to_ours.mean() < voxel, (
        d_to_peer.mean(),
        d_to_ours.mean(),
    )
    assert np.median(d_to_peer) < 0.1 * voxel
    v_px, _, _ = ours_o3d_px.extract_mesh(3.5)
    d_px = scene.compute_distance(o3c.Tensor(v_px.astype(np.float32))).numpy()
    # all but the image-border column (we accept u in [w-1, w), Open3D does not) coincide
    assert np.mean(d_px < 0.01 * voxel) > 0.97, np.mean(d_px < 0.01 * voxel)
    # vertex colours agree with Open3D's (both RGB; peer in 0..1)
    peer_c = peer_mesh.vertex["colors"].numpy() * 255.0
    _, j = cKDTree(peer_mesh.vertex["positions"].numpy()).query(v_ours)
    close = d_to_peer < 0.1 * voxel
    assert np.median(np.abs(c_ours[close].astype(float) - peer_c[j[close]])) < 3.0


def test_depth_stride_keeps_surface() -> None:
    vol = TsdfVolume(_cfg(depth_stride=2))
    for T in _sphere_poses()[:3]:
        d = _render_sphere(T)
        vol.integrate(DepthMap(d, _full_conf(d), K), T)
    verts, _, _ = vol.extract_mesh(1.0)
    err = np.abs(np.linalg.norm(verts - SPHERE_C, axis=1) - SPHERE_R)
    assert len(verts) > 500 and err.mean() < 0.3 * VOXEL
