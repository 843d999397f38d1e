"""Render a textured (or vertex-coloured) triangle mesh into a camera by ray casting.

One ray per pixel through the camera model (pinhole, or OpenCV distortion through
cv2.undistortPoints) is cast with open3d's RaycastingScene; the hit triangle and its barycentric
coordinates interpolate the face-corner texture coordinates (or vertex colours), and the atlas is
sampled bilinearly.

Conventions: metres, poses T_world_cam (4x4, world-from-camera, OpenCV camera axes), images uint8
BGR, pixel centres at integer coordinates. Texture coordinates follow OBJ/glTF-as-exported-by-
trimesh: (u, v) in [0, 1], u to the right, v up (v = 0 is the bottom row of the atlas image).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from engine.errors import InputError
from engine.geometry.rays import pixel_rays
from engine.geometry.sampling import bilinear_sample
from engine.types import CameraModel

log = logging.getLogger(__name__)

F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]
U8 = npt.NDArray[np.uint8]


@dataclass(frozen=True)
class Hits:
    """Per-pixel ray hits of one view.

    face: (H, W) int64 hit triangle, -1 where the ray misses. bary: (H, W, 3) float32
    barycentric weights of the triangle's corners (order of faces[f]). depth: (H, W) float32
    camera z-depth (m), NaN where the ray misses.
    """

    face: npt.NDArray[np.int64]
    bary: F32
    depth: F32

    @property
    def mask(self) -> npt.NDArray[np.bool_]:
        """(H, W) True where a ray hit the mesh."""
        return self.face >= 0


class MeshRaycaster:
    """A triangle mesh in an open3d RaycastingScene (built once), cast into many views."""

    def __init__(self, vertices: npt.ArrayLike, faces: npt.ArrayLike):
        """Args:
        vertices: (M, 3) world points (m). faces: (F, 3) vertex indices (F > 0).
        """
        import open3d as o3d

        vertices = np.asarray(vertices, np.float32)
        faces = np.asarray(faces, np.int64)
        if vertices.ndim != 2 or vertices.shape[1] != 3:
            raise InputError(f"vertices must be (M, 3), got {vertices.shape}")
        if faces.ndim != 2 or faces.shape[1] != 3 or len(faces) == 0:
            raise InputError(f"faces must be (F, 3) with F > 0, got {faces.shape}")
        if faces.min() < 0 or faces.max() >= len(vertices):
            raise InputError(f"face indices out of range for {len(vertices)} vertices")
        self.n_faces = len(faces)
        self._o3d = o3d
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(
            o3d.core.Tensor(vertices), o3d.core.Tensor(faces.astype(np.uint32))
        )
        self._rays: dict[tuple, F32] = {}

    def cast(self, cam: CameraModel, T_world_cam: npt.ArrayLike) -> Hits:
        """Cast one ray per pixel of a camera at a pose.

        Args:
            cam: the camera model (size, K, distortion).
            T_world_cam: 4x4 world-from-camera pose.

        Returns:
            The Hits of every pixel.
        """
        T = np.asarray(T_world_cam, np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise InputError(f"T_world_cam must be a finite 4x4 pose, got shape {T.shape}")
        key = (cam.width, cam.height, *np.asarray(cam.K).ravel(), *np.asarray(cam.D).ravel())
        if key not in self._rays:
            self._rays[key] = pixel_rays(cam).astype(np.float32)
        H, W = cam.height, cam.width
        # Rays in the world frame; the direction keeps z_cam = 1, so t_hit is the z-depth.
        d = self._rays[key].reshape(-1, 3) @ T[:3, :3].T.astype(np.float32)
        o = np.broadcast_to(T[:3, 3].astype(np.float32), d.shape)
        ans = self._scene.cast_rays(self._o3d.core.Tensor(np.concatenate([o, d], axis=1)))
        t = ans["t_hit"].numpy()
        hit = np.isfinite(t)
        face = np.where(hit, ans["primitive_ids"].numpy().astype(np.int64), -1)
        # Open3D's primitive_uvs (b1, b2) weight corners 1 and 2; corner 0 takes the rest.
        buv = ans["primitive_uvs"].numpy()
        bary = np.stack([1.0 - buv[:, 0] - buv[:, 1], buv[:, 0], buv[:, 1]], axis=1)
        bary[~hit] = 0.0
        depth = np.where(hit, t, np.nan).astype(np.float32)
        return Hits(
            face.reshape(H, W), bary.astype(np.float32).reshape(H, W, 3), depth.reshape(H, W)
        )


def _interpolate(hits: Hits, corner_values: F32) -> F32:
    """Barycentric interpolation of per-face-corner values (F, 3, C) at the hits -> (H, W, C)."""
    f = np.maximum(hits.face, 0)
    vals = corner_values[f]  # (H, W, 3, C)
    out = np.einsum("hwk,hwkc->hwc", hits.bary, vals)
    out[~hits.mask] = 0.0
    return out.astype(np.float32)


def render_atlas(
    hits: Hits,
    face_uv: npt.ArrayLike,
    atlas: U8 | list[U8],
    face_page: npt.ArrayLike | None = None,
    background: int = 0,
) -> tuple[U8, npt.NDArray[np.bool_]]:
    """Colour the hits from a texture atlas.

    Args:
        hits: from MeshRaycaster.cast.
        face_uv: (F, 3, 2) texture coordinates (u right, v up, in [0, 1]) of every face corner.
        atlas: the atlas image (h, w, 3) uint8 BGR, or a list of pages.
        face_page: (F,) page index per face when `atlas` is a list (default: page 0).
        background: grey level where the ray misses.

    Returns:
        (image (H, W, 3) uint8 BGR, mask (H, W) bool of the pixels that show the mesh).
    """
    face_uv = np.asarray(face_uv, np.float32)
    pages = atlas if isinstance(atlas, list) else [atlas]
    if face_uv.ndim != 3 or face_uv.shape[1:] != (3, 2):
        raise InputError(f"face_uv must be (F, 3, 2), got {face_uv.shape}")
    if hits.mask.any() and hits.face.max() >= len(face_uv):
        raise InputError(f"hits name face {hits.face.max()} but face_uv has {len(face_uv)} faces")
    for p in pages:
        if p.ndim != 3 or p.shape[2] != 3 or p.dtype != np.uint8:
            raise InputError(f"atlas pages must be (h, w, 3) uint8, got {p.shape} {p.dtype}")
    uv = _interpolate(hits, face_uv)
    page = np.zeros(hits.face.shape, np.int64)
    if face_page is not None:
        page = np.asarray(face_page, np.int64)[np.maximum(hits.face, 0)]
    H, W = hits.face.shape
    out = np.full((H, W, 3), background, np.uint8)
    for p, img in enumerate(pages):
        sel = hits.mask & (page == p)
        if not sel.any():
            continue
        # Texel coordinates: u * w - 0.5 columns, (1 - v) * h - 0.5 rows (pixel centres).
        h, w = img.shape[:2]
        mx = (uv[..., 0] * w - 0.5).astype(np.float32)
        my = ((1.0 - uv[..., 1]) * h - 0.5).astype(np.float32)
        s = cv2.remap(img, mx, my, cv2.INTER_LINEAR, None, cv2.BORDER_REPLICATE)
        out[sel] = s[sel]
    return out, hits.mask.copy()


def render_vertex_colors(
    hits: Hits, faces: npt.ArrayLike, colors: npt.ArrayLike, background: int = 0
) -> tuple[U8, npt.NDArray[np.bool_]]:
    """Colour the hits by interpolating vertex colours (Gouraud).

    Args:
        hits: from MeshRaycaster.cast. faces: (F, 3) vertex indices.
        colors: (M, 3) vertex colours, BGR, uint8 or float 0..255.
        background: grey level where the ray misses.

    Returns:
        (image (H, W, 3) uint8 BGR, mask (H, W) bool).
    """
    faces = np.asarray(faces, np.int64)
    colors = np.asarray(colors, np.float32)
    if colors.ndim != 2 or colors.shape[1] != 3:
        raise InputError(f"vertex colours must be (M, 3), got {colors.shape}")
    if faces.size and faces.max() >= len(colors):
        raise InputError(f"faces name vertex {faces.max()} but there are {len(colors)} colours")
    img = _interpolate(hits, colors[faces])
    out = np.clip(np.round(img), 0, 255).astype(np.uint8)
    out[~hits.mask] = background
    return out, hits.mask.copy()


def render_face_values(hits: Hits, values: npt.ArrayLike, fill: float = -1) -> np.ndarray:
    """Per-pixel value of the hit face (e.g. the region label), `fill` where the ray misses.

    Args:
        hits: from MeshRaycaster.cast. values: (F,) or (F, C) per-face values.
        fill: value where no face is hit.

    Returns:
        (H, W) or (H, W, C) array of the values' dtype.
    """
    values = np.asarray(values)
    out = values[np.maximum(hits.face, 0)].copy()
    out[~hits.mask] = fill
    return out


def model_border_jump(
    vertices: npt.ArrayLike,
    faces: npt.ArrayLike,
    labels: npt.ArrayLike,
    face_uv: npt.ArrayLike,
    atlas: U8 | list[U8],
    face_page: npt.ArrayLike | None = None,
    edge_mean: bool = False,
) -> float:
    """Mean colour jump across region borders of the textured model, read from its atlas.

    At the points 1/4, 1/2, 3/4 along every edge between two faces of different (valid) labels,
    each side's colour is what a renderer shows there: its atlas sampled bilinearly at the
    point's texture coordinate in that face; the jump is the L2 BGR distance of the two sides
    (the definition of texture.views.border_color_jump, on the baked model). With edge_mean,
    each side's colour is first averaged over the edge's three points (the same surface points
    on both sides, so no texture of either side's interior enters), which averages texel noise
    along the border; the jump is then one value per edge.

    Args:
        vertices: (M, 3). faces: (F, 3). labels: (F,) region label per face (-1: none).
        face_uv: (F, 3, 2) texture coordinates (u right, v up, [0, 1]) of the face corners.
        atlas: the atlas image (h, w, 3) uint8 BGR or a list of pages.
        face_page: (F,) page per face for a list of pages (default: page 0).
        edge_mean: compare the sides' mean colours per edge instead of per point.

    Returns:
        The mean jump in grey levels (0.0 when there is no border).
    """
    from texture.views import face_adjacency

    faces = np.asarray(faces, np.int64)
    labels = np.asarray(labels, np.int64)
    face_uv = np.asarray(face_uv, np.float64)
    pages = atlas if isinstance(atlas, list) else [atlas]
    fpage = np.zeros(len(faces), np.int64) if face_page is None else np.asarray(face_page)
    pairs, edges = face_adjacency(faces)
    la, lb = labels[pairs[:, 0]], labels[pairs[:, 1]]
    border = (la != lb) & (la >= 0) & (lb >= 0)
    pairs, edges = pairs[border], edges[border]
    if len(pairs) == 0:
        return 0.0
    sides = []
    for side in range(2):
        fa = pairs[:, side]
        fv = faces[fa]
        # Corner weights of the edge's two vertices in this face.
        w0 = (fv == edges[:, :1]).astype(np.float64)
        w1 = (fv == edges[:, 1:]).astype(np.float64)
        cols = []
        for t in (0.25, 0.5, 0.75):
            uv = np.einsum("nk,nkc->nc", (1.0 - t) * w0 + t * w1, face_uv[fa])
            cols.append(_sample_pages(pages, fpage[fa], uv))
        cols = np.stack(cols)  # (3 points, edges, 3)
        sides.append(cols.mean(axis=0, keepdims=True) if edge_mean else cols)
    return float(np.mean(np.linalg.norm(sides[0] - sides[1], axis=-1)))


def _sample_pages(pages: list[U8], page: np.ndarray, uv: np.ndarray) -> F32:
    """Bilinear colours (n, 3) of normalised uv (u right, v up) on the given atlas pages."""
    out = np.zeros((len(uv), 3), np.float32)
    for p, img in enumerate(pages):
        sel = np.nonzero(page == p)[0]
        if len(sel) == 0:
            continue
        h, w = img.shape[:2]
        # Texel coordinates: u * w - 0.5 columns, (1 - v) * h - 0.5 rows (pixel centres).
        xy = np.column_stack([uv[sel, 0] * w - 0.5, (1.0 - uv[sel, 1]) * h - 0.5])
        out[sel] = bilinear_sample(img, xy)
    return out
