"""Confidence-weighted TSDF fusion on Open3D's tensor VoxelBlockGrid (CPU).

Open3D's own `VoxelBlockGrid.integrate` adds weight 1 per observation. Here every depth pixel
carries a confidence in [0, 1] and each observation adds that confidence as its weight:

    tsdf <- (tsdf * w + sdf * c) / (w + c),   colour likewise,   w <- w + c

with sdf = clamp(d - z, -trunc, trunc) / trunc (d: the depth read at the voxel's projection,
z: the voxel's depth along the depth frame's optical axis; voxels with d - z < -trunc are
left untouched). A voxel whose pixel has no depth (in a hole enclosed by valid pixels, or just
past the image border; not past the depth map's outline) reads the nearest valid pixel
within cfg.footprint_fill of its footprint (the voxel's size in
pixels at its depth), at cfg.fill_weight of its weight, so sparse depth still reaches every
voxel it covers while a voxel's own pixels dominate where other views give them.

Each voxel also counts its views: the depth maps in which it projected into the image and was
not hidden behind the surface, with or without depth there (a neighbour's reading counts as
cfg.fill_weight of a view). It is meshed when its weight reaches min(cfg.min_weight,
cfg.min_view_weight * views): a voxel many views could see needs the full min_weight, one only
a single keyframe could see needs only that keyframe's confidence.

Block allocation, the hash map and marching cubes are Open3D's; the update runs either as a
numba kernel over the block buffers (default, fastest) or with Open3D tensor ops (the pattern
of Open3D's integrate_custom.py example).

Conventions: metres; T_world_cam maps camera to world; a DepthMap lives in its own depth frame
whose pose is T_world_cam @ [R_cam_depth | 0]; colour images are uint8 BGR, pixel-aligned with
the depth map; per-voxel colour is stored as RGB in 0..255.
"""

from __future__ import annotations

import logging

import cv2
import numba
import numpy as np
import numpy.typing as npt
import open3d as o3d
import open3d.core as o3c

from engine.camera import pose_inverse
from engine.config import FusionConfig
from engine.errors import FrameError
from engine.types import F64, U8, DepthMap

log = logging.getLogger(__name__)

_CPU = o3c.Device("CPU:0")
# gap (pixels) of a pixel with no valid pixel to read: finite, as the numba kernel is fastmath
_NO_DEPTH = np.float32(1e9)


@numba.njit(parallel=True, fastmath=True, cache=True)
def _integrate_blocks(
    tsdf: npt.NDArray[np.float32],
    weight: npt.NDArray[np.float32],
    views: npt.NDArray[np.float32],
    color: npt.NDArray[np.float32],
    keys: npt.NDArray[np.int32],
    bufs: npt.NDArray[np.int32],
    res: int,
    voxel_size: float,
    T_depth_world: npt.NDArray[np.float64],
    K: npt.NDArray[np.float64],
    depth: npt.NDArray[np.float32],
    conf: npt.NDArray[np.float32],
    gap: npt.NDArray[np.float32],
    fill: float,
    fill_weight: float,
    bgr: npt.NDArray[np.uint8],
    has_color: bool,
    trunc: float,
) -> None:
    """Weighted TSDF update of every voxel of the listed blocks, in place (flat attribute views).

    depth and conf hold each pixel's depth and weight, or those of its nearest valid pixel,
    gap pixels away (0 where valid, _NO_DEPTH where no pixel is); a voxel reads them when the
    valid pixel is within its reach, fill times its footprint in pixels (also just outside the
    image, from the border pixel). views counts the voxel's views (in the image, not hidden).
    bgr is the colour image (BGR) whose average is kept as RGB.
    Voxel (x, y, z) of block `key` at buffer `buf` sits at world (key * res + (x, y, z)) * voxel
    and at flat index buf * res^3 + x + y * res + z * res^2 (Open3D's layout).
    """
    h, w = depth.shape
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    r00, r01, r02, t0 = (
        T_depth_world[0, 0],
        T_depth_world[0, 1],
        T_depth_world[0, 2],
        T_depth_world[0, 3],
    )
    r10, r11, r12, t1 = (
        T_depth_world[1, 0],
        T_depth_world[1, 1],
        T_depth_world[1, 2],
        T_depth_world[1, 3],
    )
    r20, r21, r22, t2 = (
        T_depth_world[2, 0],
        T_depth_world[2, 1],
        T_depth_world[2, 2],
        T_depth_world[2, 3],
    )
    res3 = res * res * res
    footprint = fx * voxel_size
    for b in numba.prange(bufs.shape[0]):
        base = np.int64(bufs[b]) * res3
        ox = keys[b, 0] * res
        oy = keys[b, 1] * res
        oz = keys[b, 2] * res
        for z in range(res):
            wz = (oz + z) * voxel_size
            for y in range(res):
                wy = (oy + y) * voxel_size
                for x in range(res):
                    # voxel centre in the depth frame
                    wx = (ox + x) * voxel_size
                    zc = r20 * wx + r21 * wy + r22 * wz + t2
                    if zc <= 0.0:
                        continue
                    # its projection and reach (fill x footprint) in pixels
                    u = fx * (r00 * wx + r01 * wy + r02 * wz + t0) / zc + cx
                    v = fy * (r10 * wx + r11 * wy + r12 * wz + t1) / zc + cy
                    reach = fill * footprint / zc
                    if u < -0.5 - reach or v < -0.5 - reach:
                        continue
                    if u >= w - 0.5 + reach or v >= h - 0.5 + reach:
                        continue
                    # nearest image pixel, and how far its nearest valid pixel is
                    uc = min(max(u, 0.0), w - 1.0)
                    vc = min(max(v, 0.0), h - 1.0)
                    ui = int(uc + 0.5)
                    vi = int(vc + 0.5)
                    inside = u >= -0.5 and v >= -0.5 and u < w - 0.5 and v < h - 0.5
                    g = gap[vi, ui]
                    if not inside:
                        g += np.sqrt((u - uc) ** 2 + (v - vc) ** 2)
                    idx = base + x + y * res + z * res * res
                    # no depth within reach: a view if in the image, nothing to fuse
                    if g > reach:
                        if inside:
                            views[idx] += 1.0
                        continue
                    # truncated signed distance along the optical axis; hidden: not a view
                    sdf = depth[vi, ui] - zc
                    if sdf < -trunc:
                        continue
                    # a neighbour's depth counts as fill_weight of a view
                    share = 1.0 if g == 0.0 else fill_weight
                    views[idx] += share
                    if sdf > trunc:
                        sdf = trunc
                    sdf /= trunc
                    # confidence-weighted running average
                    c = conf[vi, ui] * share
                    w0 = weight[idx]
                    wn = w0 + c
                    tsdf[idx] = (tsdf[idx] * w0 + sdf * c) / wn
                    if has_color:
                        for ch in range(3):
                            col = np.float32(bgr[vi, ui, 2 - ch])
                            color[3 * idx + ch] = (color[3 * idx + ch] * w0 + col * c) / wn
                    weight[idx] = wn


class TsdfVolume:
    """A sparse TSDF volume fed with confidence-weighted depth maps.

    Args:
        cfg: the fusion stage's config (voxel size, truncation in voxels, block resolution,
            initial block capacity, max depth, min confidence, depth stride, footprint fill,
            meshing weights, colour, backend).
    """

    def __init__(self, cfg: FusionConfig):
        self.cfg = cfg
        self.voxel_size = float(cfg.voxel_size_m)
        self.trunc = float(cfg.sdf_trunc_voxels) * self.voxel_size
        self.res = int(cfg.block_resolution)
        self.n_frames = 0
        self.has_color = False
        self.reset()

    def reset(self) -> None:
        """Drop everything fused so far (a fresh, empty grid)."""
        names: tuple[str, ...] = ("tsdf", "weight", "views")
        if self.cfg.integrate_color:
            names += ("color",)
        channels = tuple((3 if n == "color" else 1) for n in names)
        # release the old grid first: its buffers are as large as the new one's
        self.vbg = None
        self.vbg = o3d.t.geometry.VoxelBlockGrid(
            names,
            (o3c.float32,) * len(names),
            channels,
            self.voxel_size,
            self.res,
            int(self.cfg.block_count),
            _CPU,
        )
        self.n_frames = 0
        self.has_color = False

    @property
    def n_blocks(self) -> int:
        """Number of allocated (active) voxel blocks."""
        return int(self.vbg.hashmap().size())

    @property
    def memory_bytes(self) -> int:
        """Bytes of voxel attributes (float32 tsdf, weight, views, colour) of the active blocks."""
        per_voxel = 4 * (3 + (3 if self.cfg.integrate_color else 0))
        return self.n_blocks * self.res**3 * per_voxel

    def integrate(self, depth: DepthMap, T_world_cam: F64, color: U8 | None = None) -> None:
        """Fuse one depth map, each pixel weighted by its confidence.

        Args:
            depth: the depth map (metres along z of its depth frame, NaN unknown), its confidence
                and intrinsics K; R_cam_depth rotates the depth frame into the posed camera frame.
            T_world_cam: 4x4 world-from-camera pose (metres).
            color: optional uint8 BGR image pixel-aligned with the depth map (same HxW).

        Pixels with NaN or non-positive depth, depth beyond cfg.max_depth_m or confidence below
        cfg.min_confidence are ignored (a voxel over one reads its nearest valid pixel within
        cfg.footprint_fill of its footprint).
        """
        d, conf, K, bgr = self._prepare(depth, color)
        self.has_color |= bgr is not None
        T_world_cam = np.asarray(T_world_cam, np.float64)
        if T_world_cam.shape != (4, 4) or not np.all(np.isfinite(T_world_cam)):
            raise FrameError(
                f"T_world_cam must be a finite 4x4 pose, got {T_world_cam.shape}",
                frame=self.n_frames,
            )
        T_world_depth = T_world_cam @ _rot4(depth.R_cam_depth)
        T_depth_world = pose_inverse(T_world_depth)
        if not np.any(d > 0):
            log.debug("frame %d: no valid depth, nothing fused", self.n_frames)
            self.n_frames += 1
            return
        # allocate the blocks within the truncation band of every valid depth pixel
        # the fill's reach in pixels at the median depth (a voxel's footprint, times the fill)
        reach_px = float(self.cfg.footprint_fill * K[0, 0] * self.voxel_size) / float(
            np.median(d[d > 0])
        )
        d_near, conf_near, gap = _nearest_valid(d, conf, reach_px)
        K_t = o3c.Tensor(K)
        ext_t = o3c.Tensor(T_depth_world)
        block_coords = self.vbg.compute_unique_block_coordinates(
            o3d.t.geometry.Image(o3c.Tensor(d)),
            K_t,
            ext_t,
            1.0,
            float(self.cfg.max_depth_m),
            float(self.cfg.sdf_trunc_voxels),
        )
        hashmap = self.vbg.hashmap()
        hashmap.activate(block_coords)
        buf_indices, _ = hashmap.find(block_coords)
        # weighted update of their voxels
        if self.cfg.backend == "numba":
            self._update_numba(
                block_coords.numpy(),
                buf_indices.numpy(),
                T_depth_world,
                K,
                (d_near, conf_near, gap),
                bgr,
            )
        else:
            self._update_tensor(buf_indices, T_depth_world, K, (d_near, conf_near, gap), bgr)
        self.n_frames += 1

    def _prepare(
        self, depth: DepthMap, color: U8 | None
    ) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32], F64, U8 | None]:
        """Validate, subsample and mask the inputs: depth 0 where a pixel is to be ignored."""
        d = np.asarray(depth.depth, np.float32)
        conf = np.asarray(depth.confidence, np.float32)
        if d.ndim != 2 or conf.shape != d.shape:
            raise FrameError(
                f"depth {d.shape} and confidence {conf.shape} must be the same HxW",
                frame=self.n_frames,
            )
        if color is not None and (
            color.ndim != 3 or color.shape[:2] != d.shape or color.shape[2] != 3
        ):
            raise FrameError(
                f"colour image {color.shape} must be HxWx3 BGR with the depth's HxW {d.shape}",
                frame=self.n_frames,
            )
        K = np.asarray(depth.K, np.float64).copy()
        s = int(self.cfg.depth_stride)
        if s > 1:
            # pixel (s*j, s*i) becomes (j, i): the intrinsics scale by 1/s
            d, conf = d[::s, ::s], conf[::s, ::s]
            color = None if color is None else color[::s, ::s]
            K[:2] /= s
        valid = (d > 0) & (d <= self.cfg.max_depth_m) & (conf >= self.cfg.min_confidence)
        valid &= np.isfinite(d) & np.isfinite(conf)
        d = np.ascontiguousarray(np.where(valid, d, 0.0), np.float32)
        conf = np.ascontiguousarray(np.where(valid, conf, 0.0), np.float32)
        bgr = None
        if color is not None and self.cfg.integrate_color:
            bgr = np.ascontiguousarray(color, np.uint8)
        return d, conf, K, bgr

    def _update_numba(
        self,
        keys: npt.NDArray[np.int32],
        bufs: npt.NDArray[np.int32],
        T_depth_world: F64,
        K: F64,
        near: tuple[npt.NDArray[np.float32], ...],
        bgr: npt.NDArray[np.uint8] | None,
    ) -> None:
        """The weighted update by the numba kernel, writing into Open3D's buffers in place.
        near: (depth, confidence, gap) of each pixel's nearest valid pixel (_nearest_valid)."""
        tsdf = self.vbg.attribute("tsdf").numpy().reshape(-1)
        weight = self.vbg.attribute("weight").numpy().reshape(-1)
        views = self.vbg.attribute("views").numpy().reshape(-1)
        if self.cfg.integrate_color:
            color = self.vbg.attribute("color").numpy().reshape(-1)
        else:
            color = np.zeros(3, np.float32)
        has_color = bgr is not None
        _integrate_blocks(
            tsdf,
            weight,
            views,
            color,
            np.ascontiguousarray(keys, np.int32),
            np.ascontiguousarray(bufs, np.int32),
            self.res,
            self.voxel_size,
            np.ascontiguousarray(T_depth_world),
            K,
            *near,
            float(self.cfg.footprint_fill),
            float(self.cfg.fill_weight),
            bgr if has_color else np.zeros((1, 1, 3), np.uint8),
            has_color,
            self.trunc,
        )

    def _update_tensor(
        self,
        buf_indices: o3c.Tensor,
        T_depth_world: F64,
        K: F64,
        near: tuple[npt.NDArray[np.float32], ...],
        bgr: npt.NDArray[np.uint8] | None,
    ) -> None:
        """The weighted update with Open3D tensor ops (Open3D's integrate_custom.py pattern).
        near: (depth, confidence, gap) of each pixel's nearest valid pixel (_nearest_valid)."""
        d, conf, gap = near
        h, w = d.shape
        voxel_coords, voxel_indices = self.vbg.voxel_coordinates_and_flattened_indices(buf_indices)
        # voxel centres into the depth frame, then onto the image
        # (in float64 from the voxels' grid indices, as the numba kernel: the same pixels)
        grid = (voxel_coords.to(o3c.float64) / self.voxel_size).round() * self.voxel_size
        T = o3c.Tensor(np.asarray(T_depth_world, np.float64))
        xyz = T[:3, :3] @ grid.T() + T[:3, 3:]
        uvd = o3c.Tensor(np.asarray(K, np.float64)) @ xyz
        front = uvd[2] > 0
        z = uvd[2][front]
        uf, vf = uvd[0][front] / z, uvd[1][front] / z
        # the voxels within their reach (fill x footprint, pixels) of the image
        reach = float(self.cfg.footprint_fill * K[0, 0] * self.voxel_size) / z
        near = (uf + reach >= -0.5) & (vf + reach >= -0.5)
        near = near & (uf - reach < w - 0.5) & (vf - reach < h - 0.5)
        z, uf, vf, reach = z[near], uf[near], vf[near], reach[near]
        idx_near = voxel_indices.reshape((-1,))[front][near]
        # nearest image pixel, and how far its nearest valid pixel is
        uc, vc = uf.clip(0.0, w - 1.0), vf.clip(0.0, h - 1.0)
        u, v = (uc + 0.5).floor().to(o3c.int64), (vc + 0.5).floor().to(o3c.int64)
        inside = (uf >= -0.5) & (vf >= -0.5) & (uf < w - 0.5) & (vf < h - 0.5)
        off = ((uf - uc) * (uf - uc) + (vf - vc) * (vf - vc)).sqrt()
        off[inside] = 0.0
        d_t, g_t = o3c.Tensor(d.astype(np.float64)), o3c.Tensor(gap.astype(np.float64))
        c_t = o3c.Tensor(conf)
        g = g_t[v, u] + off
        within = g <= reach
        # keep voxels with depth within reach, in front of the surface or inside the band
        readings = d_t[v, u]
        sdf = readings - z
        inlier = within & (sdf >= -self.trunc)
        # views: in the image and not hidden behind the surface; a neighbour's depth counts as
        # fill_weight of a view
        share = o3c.Tensor.ones(g.shape, o3c.float32)
        share[g > 0] = float(self.cfg.fill_weight)
        views = self.vbg.attribute("views").reshape((-1,))
        blind = idx_near[inside & within.logical_not()]
        views[blind] = views[blind] + 1.0
        share = share[inlier]
        views[idx_near[inlier]] = views[idx_near[inlier]] + share
        sdf = sdf[inlier]
        sdf[sdf > self.trunc] = self.trunc
        sdf = (sdf / self.trunc).to(o3c.float32).reshape((-1, 1))
        c = (c_t[v, u][inlier] * share).reshape((-1, 1))
        idx = idx_near[inlier]
        # confidence-weighted running average of tsdf (and colour)
        tsdf = self.vbg.attribute("tsdf").reshape((-1, 1))
        weight = self.vbg.attribute("weight").reshape((-1, 1))
        w0 = weight[idx]
        wn = w0 + c
        tsdf[idx] = (tsdf[idx] * w0 + sdf * c) / wn
        if bgr is not None:
            color = self.vbg.attribute("color").reshape((-1, 3))
            rgb = o3c.Tensor(np.ascontiguousarray(bgr[..., ::-1]))
            readings_rgb = rgb[v, u][inlier].to(o3c.float32)
            color[idx] = (color[idx] * w0 + readings_rgb * c) / wn
        weight[idx] = wn

    def extract_mesh(
        self, min_weight: float | None = None
    ) -> tuple[F64, npt.NDArray[np.int64], U8 | None]:
        """Marching-cubes mesh of the zero level set.

        Args:
            min_weight: the weight a voxel many views saw needs (cfg.min_weight); one seen by
                fewer needs min(min_weight, cfg.min_view_weight x its views).

        Returns:
            vertices Nx3 float64 (world metres), triangles Mx3 int64, vertex colours Nx3 uint8 RGB
            (None when no colour image was fused).
        """
        empty = (np.zeros((0, 3)), np.zeros((0, 3), np.int64), None)
        if self.n_blocks == 0:
            return empty
        mesh = self._extract(self.vbg.extract_triangle_mesh, min_weight)
        if "positions" not in mesh.vertex or len(mesh.vertex["positions"]) == 0:
            return empty
        verts = mesh.vertex["positions"].numpy().astype(np.float64)
        tris = mesh.triangle["indices"].numpy().astype(np.int64)
        colors = None
        if self.has_color and "colors" in mesh.vertex:
            colors = _to_u8(mesh.vertex["colors"].numpy())
        return verts, tris, colors

    def extract_points(self, min_weight: float | None = None) -> tuple[F64, U8 | None]:
        """Zero-crossing surface points (one per crossing voxel edge).

        Args:
            min_weight: as for extract_mesh.

        Returns:
            points Nx3 float64 (world metres), colours Nx3 uint8 RGB (None if no colour fused).
        """
        if self.n_blocks == 0:
            return np.zeros((0, 3)), None
        pcd = self._extract(self.vbg.extract_point_cloud, min_weight)
        if "positions" not in pcd.point or len(pcd.point["positions"]) == 0:
            return np.zeros((0, 3)), None
        pts = pcd.point["positions"].numpy().astype(np.float64)
        colors = None
        if self.has_color and "colors" in pcd.point:
            colors = _to_u8(pcd.point["colors"].numpy())
        return pts, colors

    def _extract(self, extract, min_weight: float | None):
        """Open3D's extraction over the voxels that reach their weight, min(min_weight,
        cfg.min_view_weight x views): Open3D takes one threshold, so the weights are swapped for
        a 0/1 mark of those voxels while it extracts (not while integrating: one caller)."""
        thr = self.cfg.min_weight if min_weight is None else float(min_weight)
        weight = self.vbg.attribute("weight").numpy()
        need = np.minimum(thr, self.cfg.min_view_weight * self.vbg.attribute("views").numpy())
        kept = weight.copy()
        weight[...] = (kept > 0) & (kept >= _strict_threshold(need))
        try:
            return extract(0.5)
        finally:
            weight[...] = kept


def _nearest_valid(
    d: npt.NDArray[np.float32], conf: npt.NDArray[np.float32], reach_px: float
) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32], npt.NDArray[np.float32]]:
    """Each pixel's nearest valid pixel (depth > 0): its depth, its confidence, and the
    distance to it in pixels (0 where valid; _NO_DEPTH where no valid pixel is, or reach_px is
    0). Only holes enclosed by valid pixels get a distance: an invalid pixel outside the
    closing of the valid mask by a disc of radius reach_px (beyond a depth map's outline, or
    on the far side of a depth edge whose other side has no depth) reads nothing, so a
    surface does not grow a skirt past its silhouette."""
    valid = d > 0
    if valid.all() or reach_px <= 0:
        return d, conf, np.where(valid, 0.0, _NO_DEPTH).astype(np.float32)
    # OpenCV's labelled distance transform (5x5 mask, within 0.4 px of the exact one, 7x faster
    # than scipy's): each valid pixel has its own label, in raster order
    dist, label = cv2.distanceTransformWithLabels(
        (~valid).view(np.uint8), cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL
    )
    r = int(np.ceil(reach_px))
    disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
    enclosed = cv2.morphologyEx(valid.view(np.uint8), cv2.MORPH_CLOSE, disc).view(bool)
    # only the enclosed hole pixels read a neighbour (valid pixels keep their own)
    hole = np.flatnonzero(enclosed & ~valid)
    nearest = np.flatnonzero(valid)[label.ravel()[hole] - 1]
    d_near, conf_near = d.copy(), conf.copy()
    d_near.ravel()[hole] = d.ravel()[nearest]
    conf_near.ravel()[hole] = conf.ravel()[nearest]
    return d_near, conf_near, np.where(enclosed, dist, _NO_DEPTH).astype(np.float32)


def _rot4(R: npt.ArrayLike) -> F64:
    """A 3x3 rotation as a 4x4 rigid transform with zero translation."""
    M = np.eye(4)
    M[:3, :3] = np.asarray(R, np.float64)
    return M


def _strict_threshold(min_weight: npt.ArrayLike) -> npt.ArrayLike:
    """A weight just below min_weight: float32 sums of it count as reaching it."""
    return np.asarray(min_weight) * (1.0 - 1e-6)


def _to_u8(c: npt.NDArray[np.float32]) -> U8:
    """Open3D's extracted colours (0..1) as uint8."""
    return np.clip(np.rint(c * 255.0), 0, 255).astype(np.uint8)
