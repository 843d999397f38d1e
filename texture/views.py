"""View scoring and selection: which keyframe image textures which face.

Samples on the surface are scored against every keyframe image (distance, viewing angle, local
sharpness, distance to the image border), with visibility by ray casting and specular highlights
kept out of the data term. Visibility allows for the reconstruction's own roughness: the facing and
angle tests use normals smoothed over a few rings of the mesh (a marching-cubes face tilts by tens
of degrees), and a ray hit within a few edge lengths before the sample is the sample's own
surface, not an occluder. Faces that face no view unoccluded are hidden (fusion artefacts
behind the observed surface, see hidden_faces). Each face takes its best image, then a Potts MRF
(ICM sweeps on the face adjacency graph) and isolated-region removal make regions large enough for
the atlas.
Conventions: see texture/README.md (metres, world frame, BGR uint8, pixel centres at integers).
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numba as nb
import numpy as np
import numpy.typing as npt
import open3d as o3d
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from engine.config import ViewScoreConfig
from engine.errors import InputError
from engine.geometry.colour import to_grey
from engine.geometry.sampling import bilinear_sample
from engine.masks import specular_mask, valid_region_mask

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Views:
    """The keyframe images (V of them) and their cameras. See texture/README.md."""

    images: list[np.ndarray]  # V x (H, W, 3) uint8 BGR
    K: np.ndarray  # (3, 3) float64
    T_world_image: list[np.ndarray]  # V x (4, 4) float64 world-from-camera
    width: int
    height: int
    ids: list[int]
    specular: list[np.ndarray]  # V x (H, W) bool, True = highlight
    valid: np.ndarray  # (H, W) bool, the lit region of the scope (all True without a border)

    @property
    def centers(self) -> np.ndarray:
        """(V, 3) camera centres, world."""
        return np.array([T[:3, 3] for T in self.T_world_image]).reshape(-1, 3)


@dataclass(frozen=True)
class Samples:
    """N surface samples scored against V views. See texture/README.md."""

    points: np.ndarray  # (N, 3) float64 world
    normals: np.ndarray  # (N, 3) float64 unit
    face: np.ndarray  # (N,) int64
    uv: np.ndarray  # (V, N, 2) float32 pixel coords (x, y)
    depth: np.ndarray  # (V, N) float32 camera z, metres
    seen: np.ndarray  # (V, N) bool geometric visibility (in image, facing, not occluded)
    visible: np.ndarray  # (V, N) bool seen and not on a specular highlight
    score: np.ndarray  # (V, N) float32; 0 where not seen, x specular_penalty on highlights
    front: np.ndarray | None = None  # (V, N) bool lit, facing, unoccluded (any angle)


def make_views(
    images: Sequence[np.ndarray],
    K: npt.ArrayLike,
    T_world_image: Sequence[npt.ArrayLike],
    ids: Sequence[int] | None = None,
    specular_dilate_px: int = 3,
) -> Views:
    """Bundle keyframe images and cameras, with their specular masks and the lit region.

    Args:
        images: V uint8 BGR images of one size. K: 3x3 intrinsics.
        T_world_image: V 4x4 world-from-camera poses.
        ids: keyframe ids (default 0..V-1).
        specular_dilate_px: growth of the highlight masks (engine.masks.specular_mask).

    Returns:
        The Views.
    """
    if len(images) == 0:
        raise InputError("no keyframe images to texture from")
    if len(images) != len(T_world_image):
        raise InputError(f"{len(images)} images but {len(T_world_image)} poses")
    h, w = images[0].shape[:2]
    for i, im in enumerate(images):
        if im.shape[:2] != (h, w) or im.dtype != np.uint8 or im.ndim != 3:
            raise InputError(
                f"image {i}: expected {w}x{h}x3 uint8, got {im.shape} {im.dtype}", frame=i
            )
    spec = [specular_mask(im, dilate_px=specular_dilate_px) > 0 for im in images]
    # The lit region's convex hull, less what lies outside the lit pixels themselves (holes
    # filled): the hull bridges the straight cuts of a round aperture clipped by the sensor's
    # edge, whose black slivers textured faces as black pinholes (sinus-35).
    valid = (valid_region_mask(list(images)) > 0) & (
        valid_region_mask(list(images), convex=False) > 0
    )
    return Views(
        images=list(images),
        K=np.asarray(K, dtype=np.float64).reshape(3, 3),
        T_world_image=[np.asarray(T, dtype=np.float64).reshape(4, 4) for T in T_world_image],
        width=w,
        height=h,
        ids=list(range(len(images))) if ids is None else [int(i) for i in ids],
        specular=spec,
        valid=valid,
    )


def face_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F, 3) unit face normals (right-hand rule over the face's vertex order).

    Args:
        vertices: (M, 3). faces: (F, 3).

    Returns:
        (F, 3) float64 unit normals (zero for degenerate faces).
    """
    a, b, c = (vertices[faces[:, k]] for k in range(3))
    n = np.cross(b - a, c - a)
    length = np.linalg.norm(n, axis=1, keepdims=True)
    return n / np.maximum(length, 1e-30)


def smooth_face_normals(vertices: np.ndarray, faces: np.ndarray, rings: int) -> np.ndarray:
    """Face normals averaged over the mesh: area-weighted vertex normals summed over `rings`
    rings of vertex neighbours, then over each face's corners.

    The neighbourhood follows the mesh's edges, so the two sides of a thin sheet (close in
    space, not connected) do not mix.

    Args:
        vertices: (M, 3). faces: (F, 3). rings: neighbour rings (0: vertex normals only).

    Returns:
        (F, 3) float64 unit normals (zero where the neighbourhood's normals cancel).
    """
    n_v = len(vertices)
    a, b, c = (vertices[faces[:, k]] for k in range(3))
    area_n = np.cross(b - a, c - a)  # length = twice the face's area
    corners = faces.ravel()
    owner = np.repeat(np.arange(len(faces)), 3)
    to_vertex = coo_matrix((np.ones(len(corners)), (corners, owner)), shape=(n_v, len(faces)))
    vn = to_vertex.tocsr() @ area_n
    if rings > 0:
        e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
        e = np.concatenate([e, e[:, ::-1], np.repeat(np.arange(n_v), 2).reshape(-1, 2)])
        ring = coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n_v, n_v)).tocsr()
        ring.data[:] = 1.0  # each neighbour (and the vertex itself) once
        for _ in range(rings):
            vn = ring @ vn
            vn /= np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-30)
    n = vn[faces].sum(axis=1)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)


def median_edge_length(vertices: np.ndarray, faces: np.ndarray) -> float:
    """The median edge length of a mesh (its resolution: about a voxel for a TSDF mesh)."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    return float(np.median(np.linalg.norm(vertices[e[:, 0]] - vertices[e[:, 1]], axis=1)))


def orient_faces(vertices: np.ndarray, faces: np.ndarray, centers: np.ndarray) -> np.ndarray:
    """Flip the winding of the whole mesh when most faces point away from the cameras.

    Args:
        vertices: (M, 3). faces: (F, 3). centers: (V, 3) camera centres.

    Returns:
        (F, 3) faces, wound so that normals face the cameras.
    """
    n = face_normals(vertices, faces)
    cent = vertices[faces].mean(axis=1)
    c = centers.mean(axis=0) if len(centers) else cent.mean(axis=0)
    if np.einsum("ij,ij->i", n, c - cent).mean() < 0:
        return faces[:, ::-1].copy()
    return faces


def _sharpness_pyramid(view_img: np.ndarray, spec: np.ndarray, levels: int) -> list[np.ndarray]:
    """Contrast-normalised local Laplacian energy (highlights zeroed) at `levels` octaves."""
    g = to_grey(view_img).astype(np.float32)
    m = (~spec).astype(np.float32)
    out = []
    for _ in range(levels):
        lap = cv2.Laplacian(cv2.GaussianBlur(g, (0, 0), 0.8), cv2.CV_32F, ksize=3)
        mean = cv2.GaussianBlur(g, (0, 0), 3.0)
        e = lap * lap * m / (mean * mean + 25.0)
        out.append(cv2.GaussianBlur(e, (0, 0), 3.0))
        g, m = cv2.pyrDown(g), cv2.resize(m, None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA)
        m = (m > 0.99).astype(np.float32)
    return out


@nb.njit(cache=True)
def _project_cull(pts, nrm, R, t, K, border, margin, cos_min, depth_out):  # pragma: no cover
    n = pts.shape[0]
    h, w = border.shape
    idx = np.empty(n, np.int64)
    out = np.empty((n, 4), np.float64)  # x, y, dist, cos of the kept samples
    k = 0
    for j in range(n):
        # Camera coordinates (R^T (p - t)), ray from the camera centre, incidence cosine.
        r0, r1, r2 = pts[j, 0] - t[0], pts[j, 1] - t[1], pts[j, 2] - t[2]
        cx = r0 * R[0, 0] + r1 * R[1, 0] + r2 * R[2, 0]
        cy = r0 * R[0, 1] + r1 * R[1, 1] + r2 * R[2, 1]
        z = r0 * R[0, 2] + r1 * R[1, 2] + r2 * R[2, 2]
        depth_out[j] = z
        if not z > 1e-9:
            continue
        dist = np.sqrt(r0 * r0 + r1 * r1 + r2 * r2)
        cos = -(nrm[j, 0] * r0 + nrm[j, 1] * r1 + nrm[j, 2] * r2) / max(dist, 1e-30)
        if not cos > cos_min:
            continue
        x = K[0, 0] * cx / z + K[0, 2]
        y = K[1, 1] * cy / z + K[1, 2]
        # Inside the image with a margin, and inside the lit region by that margin.
        if not (x >= margin and y >= margin and x <= w - 1 - margin and y <= h - 1 - margin):
            continue
        if border[int(np.rint(y)), int(np.rint(x))] < margin:
            continue
        idx[k] = j
        out[k, 0], out[k, 1], out[k, 2], out[k, 3] = x, y, dist, cos
        k += 1
    return idx[:k], out[:k]


def score_views(
    vertices: npt.ArrayLike,
    faces: npt.ArrayLike,
    views: Views,
    params: ViewScoreConfig | None = None,
) -> Samples:
    """Score every face centroid against every view.

    Only the (view, sample) pairs that pass the cheap tests (in front, facing the camera, inside
    the lit region) are ray cast and scored; the dense (V, N) arrays are filled at the end.
    Facing and viewing angle are those of the smoothed normal (smooth_face_normals, over
    params.normal_rings rings); a ray hit occludes the sample when it lies more than
    params.occlusion_tol median edge lengths before it.

    Args:
        vertices: (M, 3) metres, world. faces: (F, 3), normals facing the cameras
            (see orient_faces).
        views: the keyframe images and cameras.
        params: data-term weights (defaults: ViewScoreConfig()).

    Returns:
        Samples with one sample per face (samples.face = arange(F)), normals the smoothed ones,
        front set.
    """
    p = params or ViewScoreConfig()
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    pts = np.ascontiguousarray(v[f].mean(axis=1))
    nrm = np.ascontiguousarray(smooth_face_normals(v, f, p.normal_rings))
    tol = p.occlusion_tol * median_edge_length(v, f)
    n_views, n = len(views.images), len(pts)
    K = np.ascontiguousarray(views.K, dtype=np.float64)
    # Distance to the edge of the lit region (or the image border), shared by all views.
    inside = np.pad(views.valid.astype(np.uint8), 1)
    border = cv2.distanceTransform(inside, cv2.DIST_L2, 3)[1:-1, 1:-1]
    # Ray-casting scene of the surface itself.
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(v.astype(np.float32), f.astype(np.uint32))
    depth = np.zeros((n_views, n), np.float32)
    z_row = np.empty(n, np.float64)
    per_view = []
    front = np.zeros((n_views, n), bool)
    cos_min = float(np.cos(np.deg2rad(p.max_angle_deg)))
    for i, T in enumerate(views.T_world_image):
        # Project the samples into view i; keep those in front, facing it, in the lit region.
        R, t = np.ascontiguousarray(T[:3, :3]), np.ascontiguousarray(T[:3, 3])
        idx, g = _project_cull(pts, nrm, R, t, K, border, float(p.margin_px), 0.0, z_row)
        depth[i] = z_row
        x, y, dist, cos = g.T
        # Occlusion: no hit along the camera ray more than tol before the sample.
        if len(idx):
            d = ((pts[idx] - t) / dist[:, None]).astype(np.float32)
            rays = np.concatenate([np.broadcast_to(t.astype(np.float32), d.shape), d], axis=1)
            t_hit = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
            ok = dist - t_hit <= tol
            front[i, idx[ok]] = True
            ok &= cos > cos_min
            idx, x, y, dist, cos = idx[ok], x[ok], y[ok], dist[ok], cos[ok]
        xi, yi = np.rint(x).astype(np.int64), np.rint(y).astype(np.int64)
        spec = views.specular[i][yi, xi]
        # Geometric score: projected area (distance^-2 cos), extra obliqueness, border ramp.
        geo = cos ** (1.0 + p.angle_power) / dist**2
        geo *= np.clip(border[yi, xi] / p.border_px, 0.0, 1.0)
        geo[spec] *= p.specular_penalty
        # Resolution on the surface (pixels per metre) and the sharpness pyramid samples.
        ppm = (K[0, 0] * np.sqrt(cos) / dist).astype(np.float32)
        pyr = _sharpness_pyramid(views.images[i], views.specular[i], p.sharpness_levels)
        xy = np.stack([x, y], 1)
        e = np.stack(
            [
                bilinear_sample(e_lv[..., None], xy / 2**lv - (0.5 - 0.5 / 2**lv))[:, 0]
                for lv, e_lv in enumerate(pyr)
            ]
        )
        per_view.append((idx, xy.astype(np.float32), spec, geo.astype(np.float32), ppm, e))
    # Sharpness at a common scale (the coarsest view of each sample), relative to the sharpest.
    coarsest = np.full(n, np.inf, np.float32)
    for idx, _, _, _, ppm, _ in per_view:
        coarsest[idx] = np.minimum(coarsest[idx], ppm)
    sharp_max = np.zeros(n, np.float32)
    sharps = []
    for idx, _, _, _, ppm, e in per_view:
        lv = np.clip(np.log2(ppm / coarsest[idx]), 0, p.sharpness_levels - 1)
        lo = np.floor(lv).astype(np.int64)
        hi = np.minimum(lo + 1, p.sharpness_levels - 1)
        t = lv - lo
        cols = np.arange(len(idx))
        sharps.append((1 - t) * e[lo, cols] + t * e[hi, cols])
        sharp_max[idx] = np.maximum(sharp_max[idx], sharps[-1])
    all_sharp = np.concatenate(sharps) if sharps else np.zeros(0, np.float32)
    e0 = p.sharpness_floor * float(np.median(all_sharp)) if len(all_sharp) else 0.0
    scores = [
        geo * ((sh + e0) / (sharp_max[idx] + e0 + 1e-30)) ** p.sharpness_power
        for (idx, _, _, geo, _, _), sh in zip(per_view, sharps, strict=True)
    ]
    # Normalise to a typical value of 1 (the ranking is unchanged).
    all_scores = np.concatenate(scores) if scores else np.zeros(0, np.float32)
    norm = max(float(np.median(all_scores)), 1e-30) if len(all_scores) else 1.0
    # The dense (V, N) arrays.
    uv_all = np.full((n_views, n, 2), -1.0, np.float32)
    seen = np.zeros((n_views, n), bool)
    visible = np.zeros((n_views, n), bool)
    score = np.zeros((n_views, n), np.float32)
    for i, ((idx, xy, spec, _, _, _), sc) in enumerate(zip(per_view, scores, strict=True)):
        uv_all[i, idx] = xy
        seen[i, idx] = True
        visible[i, idx] = ~spec
        score[i, idx] = sc / norm
    return Samples(
        pts, nrm, np.arange(n, dtype=np.int64), uv_all, depth, seen, visible, score, front
    )


def hidden_faces(samples: Samples, n_faces: int) -> np.ndarray:
    """Faces that face no view unoccluded (Samples.front false for every view and sample).

    Every face of a surface fused from the keyframes' own depth faces some keyframe unoccluded;
    the others are artefacts behind the observed surface (closed bubbles and folds of a TSDF
    where the keyframes' depth maps disagree, the unseen back of a Poisson surface) and no
    image can texture them.

    Args:
        samples: scored samples (score_views). n_faces: F.

    Returns:
        (F,) bool, True where the face is hidden from every view.
    """
    if samples.front is None:
        raise InputError("samples carry no front mask: score them with score_views")
    faces_front = np.zeros(n_faces, bool)
    faces_front[samples.face[samples.front.any(axis=0)]] = True
    return ~faces_front


def keep_faces(samples: Samples, keep: np.ndarray) -> Samples:
    """The samples of the kept faces, with face indices renumbered over the kept faces.

    Args:
        samples: scored samples. keep: (F,) bool over the faces.

    Returns:
        Samples whose face indices follow the faces kept (in order).
    """
    new_index = np.cumsum(keep) - 1
    sel = keep[samples.face]
    cols = {k: getattr(samples, k)[:, sel] for k in ("uv", "depth", "seen", "visible", "score")}
    return Samples(
        points=samples.points[sel],
        normals=samples.normals[sel],
        face=new_index[samples.face[sel]],
        front=None if samples.front is None else samples.front[:, sel],
        **cols,
    )


def face_adjacency(faces: npt.ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """Pairs of faces sharing an edge.

    Args:
        faces: (F, 3) vertex indices.

    Returns:
        pairs (E, 2) int64 face indices, edges (E, 2) int64 the shared vertices of each pair.
    """
    f = np.asarray(faces, dtype=np.int64)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    e.sort(axis=1)
    owner = np.tile(np.arange(len(f), dtype=np.int64), 3)
    key = e[:, 0] * (int(f.max()) + 1 if len(f) else 1) + e[:, 1]
    order = np.argsort(key, kind="stable")
    ks, es, os_ = key[order], e[order], owner[order]
    same = np.nonzero(ks[1:] == ks[:-1])[0]
    return np.stack([os_[same], os_[same + 1]], axis=1), es[same]


def _csr(pairs: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Symmetric neighbour lists (indptr, indices) of an undirected pair list."""
    a = np.concatenate([pairs[:, 0], pairs[:, 1]])
    b = np.concatenate([pairs[:, 1], pairs[:, 0]])
    order = np.argsort(a, kind="stable")
    indptr = np.zeros(n + 1, np.int64)
    np.cumsum(np.bincount(a, minlength=n), out=indptr[1:])
    return indptr, b[order]


@nb.njit(cache=True)
def _icm(cost, labels, indptr, indices, smooth, sweeps):  # pragma: no cover - numba
    n_faces, n_views = cost.shape
    for _ in range(sweeps):
        changed = 0
        for f in range(n_faces):
            if labels[f] < 0:
                continue
            best, best_e = labels[f], np.inf
            deg = indptr[f + 1] - indptr[f]
            # Energy of each admissible label: data cost + Potts disagreement with neighbours.
            for lab in range(n_views):
                c = cost[f, lab]
                if not np.isfinite(c):
                    continue
                agree = 0
                for k in range(indptr[f], indptr[f + 1]):
                    if labels[indices[k]] == lab:
                        agree += 1
                e = c + smooth * (deg - agree)
                if e < best_e:
                    best_e, best = e, lab
            if best != labels[f]:
                labels[f] = best
                changed += 1
        if changed == 0:
            break
    return labels


@nb.njit(cache=True)
def _absorb(labels, small, cost, indptr, indices):  # pragma: no cover - numba
    n_views = cost.shape[1]
    counts = np.zeros(n_views, np.int64)
    for f in range(len(labels)):
        if not small[f]:
            continue
        # Take the most frequent admissible label among neighbours of another label.
        counts[:] = 0
        for k in range(indptr[f], indptr[f + 1]):
            lab = labels[indices[k]]
            if lab >= 0 and lab != labels[f] and np.isfinite(cost[f, lab]):
                counts[lab] += 1
        best = np.argmax(counts)
        if counts[best] > 0:
            labels[f] = best
    return labels


def label_regions(labels: np.ndarray, pairs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Connected regions of equal label: (component id per face, component sizes)."""
    n = len(labels)
    same = pairs[labels[pairs[:, 0]] == labels[pairs[:, 1]]]
    g = coo_matrix((np.ones(len(same), np.int8), (same[:, 0], same[:, 1])), shape=(n, n))
    _, comp = connected_components(g, directed=False)
    return comp, np.bincount(comp)


def select_views(
    samples: Samples,
    n_faces: int,
    pairs: np.ndarray,
    smoothness: float = 0.5,
    sweeps: int = 5,
    min_region_faces: int = 20,
    absorb_rounds: int = 8,
) -> np.ndarray:
    """Choose a view per face: best score, then Potts ICM sweeps and isolated-region removal.

    Args:
        samples: scored samples. n_faces: F.
        pairs: (E, 2) adjacent faces (face_adjacency).
        smoothness: Potts weight per disagreeing neighbour, against a data cost of
            1 - score / best score of the face (in [0, 1]).
        sweeps: ICM sweeps.
        min_region_faces: regions with fewer faces are merged into a neighbouring region whose
            view sees them.
        absorb_rounds: merge rounds (each eats one ring of faces of every small region).

    Returns:
        (F,) int64 labels (view index, -1 where no view sees the face).
    """
    # Per-face score (mean over the face's samples) and data cost.
    n_views = samples.score.shape[0]
    if len(samples.face) == n_faces and (samples.face == np.arange(n_faces)).all():
        s = samples.score.T.astype(np.float64)
    else:
        s = np.zeros((n_faces, n_views), np.float64)
        np.add.at(s, samples.face, samples.score.T)
        cnt = np.bincount(samples.face, minlength=n_faces).astype(np.float64)
        s /= np.maximum(cnt, 1)[:, None]
    best = s.max(axis=1) if n_views else np.zeros(n_faces)
    with np.errstate(divide="ignore", invalid="ignore"):
        cost = np.where(s > 0, 1.0 - s / best[:, None], np.inf)
    labels = np.where(best > 0, s.argmax(axis=1) if n_views else -1, -1).astype(np.int64)
    if n_views == 0 or len(pairs) == 0:
        return labels
    indptr, indices = _csr(pairs, n_faces)
    # MRF smoothing by ICM.
    labels = _icm(cost, labels, indptr, indices, float(smoothness), int(sweeps))
    # Isolated-region removal.
    for _ in range(absorb_rounds):
        comp, size = label_regions(labels, pairs)
        small = (size[comp] < min_region_faces) & (labels >= 0)
        if not small.any():
            break
        labels = _absorb(labels, small, cost, indptr, indices)
    return labels


def blend_weights(samples: Samples, n_faces: int, power: float) -> np.ndarray:
    """(F, V) weights of the views in a face's blended colour: (score / the face's best score)
    ** power where the view sees the face off any highlight (`visible`), else 0 (a face only
    highlights see: its highlight views, scores x 1e-3). Face scores are the mean of its samples'.

    Args:
        samples: scored samples. n_faces: F. power: >= 0 (0: a plain mean over the views).
    """
    if power < 0:
        raise InputError(f"blend power must be >= 0, got {power}")
    V = samples.score.shape[0]
    s = np.zeros((n_faces, V), np.float64)
    np.add.at(s, samples.face, samples.score.T)
    vis = np.zeros((n_faces, V), bool)
    np.logical_or.at(vis, samples.face, samples.visible.T)
    s = np.where(vis.any(axis=1, keepdims=True), np.where(vis, s, 0.0), s)
    best = s.max(axis=1, keepdims=True) if V else np.zeros((n_faces, 1))
    rel = np.divide(s, best, out=np.zeros_like(s), where=best > 0)
    return np.where(rel > 0, rel**power, 0.0)


def sample_colors(views: Views, samples: Samples) -> np.ndarray:
    """Bilinear BGR colour of every sample in every view.

    Args:
        views: the images. samples: scored samples.

    Returns:
        (V, N, 3) float32 BGR 0..255, NaN where the sample is not visible.
    """
    out = np.full((len(views.images), len(samples.points), 3), np.nan, np.float32)
    for i, img in enumerate(views.images):
        idx = np.nonzero(samples.visible[i])[0]
        out[i, idx] = bilinear_sample(img, samples.uv[i, idx])
    return out


def apply_gains(views: Views, gains: Sequence[np.ndarray]) -> Views:
    """Multiply each image by its gain image (BGR channel gains), rounded and clipped.

    Args:
        views: the images. gains: V x (H, W, 3) float32 gains.

    Returns:
        Views with the corrected images (masks and cameras unchanged).
    """
    if len(gains) != len(views.images):
        raise InputError(f"{len(gains)} gain images for {len(views.images)} views")
    imgs = [
        np.clip(im.astype(np.float32) * g + 0.5, 0, 255).astype(np.uint8)
        for im, g in zip(views.images, gains, strict=True)
    ]
    return dataclasses.replace(views, images=imgs)


def project(views: Views, i: int, points: np.ndarray) -> np.ndarray:
    """(N, 2) pixel coords of world points in view i."""
    T = views.T_world_image[i]
    pc = (points - T[:3, 3]) @ T[:3, :3]
    z = np.where(np.abs(pc[:, 2]) > 1e-12, pc[:, 2], 1e-12)
    K = views.K
    return np.stack([K[0, 0] * pc[:, 0] / z + K[0, 2], K[1, 1] * pc[:, 1] / z + K[1, 2]], axis=1)


def border_color_jump(
    vertices: np.ndarray,
    faces: np.ndarray,
    labels: np.ndarray,
    views: Views,
    offsets: np.ndarray | None = None,
    pairs_edges: tuple[np.ndarray, np.ndarray] | None = None,
) -> float:
    """Mean colour jump across region borders (the figure T2's seam work is judged by).

    At points 1/4, 1/2, 3/4 along every edge between two faces of different (valid) labels,
    the colour of each side is sampled from that side's image (plus its seam offset,
    interpolated from the face's corners); the jump is the L2 BGR distance (0..255).

    Args:
        vertices: (M, 3). faces: (F, 3). labels: (F,) view per face.
        views: the images (corrected or not). offsets: (F, 3, 3) seam offsets or None.
        pairs_edges: face_adjacency(faces), if already computed.

    Returns:
        The mean jump over all border points (0.0 when there is no border).
    """
    pairs, edges = pairs_edges if pairs_edges is not None else face_adjacency(faces)
    la, lb = labels[pairs[:, 0]], labels[pairs[:, 1]]
    border = (la != lb) & (la >= 0) & (lb >= 0)
    pairs, edges = pairs[border], edges[border]
    if len(pairs) == 0:
        return 0.0
    ts = np.array([0.25, 0.5, 0.75])
    jumps = []
    for t in ts:
        pts = (1 - t) * vertices[edges[:, 0]] + t * vertices[edges[:, 1]]
        sides = []
        for side in range(2):
            fa = pairs[:, side]
            lab = labels[fa]
            col = np.zeros((len(fa), 3), np.float32)
            for i in np.unique(lab):
                sel = lab == i
                col[sel] = bilinear_sample(views.images[i], project(views, i, pts[sel]))
            if offsets is not None:
                # Barycentric weights of the edge point at the face's corners.
                fv = faces[fa]
                w0 = (fv == edges[:, :1]).astype(np.float32) * (1 - t)
                w1 = (fv == edges[:, 1:]).astype(np.float32) * t
                col += np.einsum("nk,nkc->nc", w0 + w1, offsets[fa])
            sides.append(col)
        jumps.append(np.linalg.norm(sides[0] - sides[1], axis=1))
    return float(np.mean(np.concatenate(jumps)))
