"""UV charts, packing and baking of the texture atlas.

Charts: each connected region of one chosen view is projected into that view's image and scaled
to the requested texel density (so a chart is the image patch the region was seen in, as in
mvs-texturing); faces no view sees (baked from vertex colours) share one lattice chart, and so
do faces whose chart triangle would be degenerate or a needle (baked from their view there).
xatlas packs the charts (`method="projection"`, the default), or computes charts and packs
them itself (`method="xatlas"`, 12.6 s for a 35k-face mesh here, so for small meshes only).
Bake: every texel inside a face is lifted to its 3D point (barycentric), projected into the
face's view and sampled bilinearly; seam offsets are interpolated over the face and added.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numba as nb
import numpy as np
import xatlas

from engine.errors import InputError
from engine.geometry.sampling import bilinear_sample
from texture.color import poisson_strip, seam_distance
from texture.views import Views, face_adjacency, label_regions, project

log = logging.getLogger(__name__)

FREE_CELL = 3.0  # texels per lattice cell of the faces no view sees
# Chart triangles below this area (texels^2, in the float32 uvs xatlas gets) go to the lattice:
# xatlas leaves degenerate ones out of every chart and misplaces the corners they share.
MIN_CHART_AREA = 1e-3
# Chart triangles whose longest side is over this many times that of the face at the texel
# density go to the lattice too: a face seen edge-on, alone in its region, is scaled to a
# needle (sinus-35: 3287 texels long, 1.2 texels^2, making the atlas 3692 texels wide).
MAX_CHART_STRETCH = 8.0
# Lattice triangles are shrunk by this about their centres once packed: in the lattice, faces
# meet at their corners, where bilinear lookups read the neighbours (unrelated colours).
LATTICE_SHRINK = 0.5


@dataclass(frozen=True)
class Atlas:
    """Packed UV charts. A wedge is a (vertex, chart) corner with its own texture coordinate.

    vmap: (W,) int64 mesh vertex of each wedge.
    wedge_faces: (F, 3) int64 wedge indices of each face (same corner order as the faces).
    wedge_uv: (W, 2) float64 normalised [0, 1], OBJ convention (u right, v up).
    atlas_index: (F,) int64 which atlas image each face lies in.
    width, height: size of each atlas image (texels).
    n_atlases, n_charts: counts. texels_per_m: the texel density the charts were scaled to.
    """

    vmap: np.ndarray
    wedge_faces: np.ndarray
    wedge_uv: np.ndarray
    atlas_index: np.ndarray
    width: int
    height: int
    n_atlases: int
    n_charts: int
    texels_per_m: float

    @property
    def uv(self) -> np.ndarray:
        """(F, 3, 2) normalised uv of every face corner."""
        return self.wedge_uv[self.wedge_faces]


def pixels_per_metre(
    vertices: np.ndarray, faces: np.ndarray, labels: np.ndarray, views: Views
) -> np.ndarray:
    """Image resolution on the surface: sqrt(projected area / 3D area) per labelled face.

    Args:
        vertices: (M, 3). faces: (F, 3). labels: (F,) view per face. views: the cameras.

    Returns:
        (F,) float64 pixels per metre in the face's view (NaN for unlabelled faces).
    """
    out = np.full(len(faces), np.nan)
    tri = vertices[faces]
    area3 = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    for i in np.unique(labels[labels >= 0]):
        sel = np.nonzero(labels == i)[0]
        px = project(views, int(i), tri[sel].reshape(-1, 3)).reshape(-1, 3, 2)
        area2 = 0.5 * np.abs(_cross2(px[:, 1] - px[:, 0], px[:, 2] - px[:, 0]))
        out[sel] = np.sqrt(area2 / np.maximum(area3[sel], 1e-30))
    return out


def _cross2(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """z of the cross product of 2D vectors."""
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _group_median(values: np.ndarray, groups: np.ndarray) -> np.ndarray:
    """Median of values per group id (every id of 0..G-1 present), vectorised: (G,)."""
    order = np.lexsort((values, groups))
    g = groups[order]
    start = np.searchsorted(g, np.arange(g.max() + 1))
    count = np.bincount(g)
    lo = order[start + (count - 1) // 2]
    hi = order[start + count // 2]
    return 0.5 * (values[lo] + values[hi])


def _projection_uv_mesh(vertices, faces, labels, views, texels_per_m, in_lattice):
    """Chart UVs in texel units from 0: (F, 3, 2) corners, (F, 3) uv-vertex indices and (F,)
    chart ids. The faces in_lattice ((F,) bool: at least the unlabelled ones) are laid out in
    the lattice chart (the last id), beside the others; which faces those are changes neither
    the scale nor the uvs of the other charts."""
    n_faces = len(faces)
    corner_uv = np.zeros((n_faces, 3, 2))
    pairs, _ = face_adjacency(faces)
    comp, _ = label_regions(labels, pairs)
    tri = vertices[faces]
    ppm = pixels_per_metre(vertices, faces, labels, views)
    # Labelled regions: the image projection, one scale per region (connected label component).
    lab_faces = np.nonzero(labels >= 0)[0]
    _, region = np.unique(comp[lab_faces], return_inverse=True)
    chart = np.full(n_faces, region.max() + 1 if len(lab_faces) else 0, np.int64)
    chart[lab_faces] = region
    med = np.ones(n_faces)
    if len(lab_faces):
        med[lab_faces] = _group_median(np.nan_to_num(ppm[lab_faces], nan=1.0), region)[region]
    for i in np.unique(labels[lab_faces]):
        sel = lab_faces[labels[lab_faces] == i]
        px = project(views, int(i), tri[sel].reshape(-1, 3)).reshape(-1, 3, 2)
        corner_uv[sel] = px * (texels_per_m / np.maximum(med[sel], 1e-30))[:, None, None]
    x_free = 0.0
    if len(lab_faces):
        corner_uv[lab_faces] -= corner_uv[lab_faces].reshape(-1, 2).min(axis=0)
        x_free = np.ceil(corner_uv[lab_faces, :, 0].max()) + 2 * FREE_CELL
    # UV vertices of the regions: one per (mesh vertex, region).
    charted = np.nonzero(~in_lattice)[0]
    keys = comp[charted].repeat(3) * (int(faces.max()) + 1) + faces[charted].ravel()
    _, inv = np.unique(keys, return_inverse=True)
    uv_index = np.zeros((n_faces, 3), np.int64)
    uv_index[charted] = inv.reshape(-1, 3)
    # Unlabelled faces (vertex colours) and degenerate chart triangles: one lattice chart, a
    # half cell of FREE_CELL texels each (where a labelled face is still baked from its view).
    free = np.nonzero(in_lattice)[0]
    if len(free):
        q = int(np.ceil(np.sqrt(len(free))))
        r, c = np.divmod(np.arange(len(free)), q)
        lattice = np.stack([r * (q + 1) + c, r * (q + 1) + c + 1, (r + 1) * (q + 1) + c], axis=1)
        uv_index[free] = lattice + (inv.max() + 1 if len(inv) else 0)
        corner_uv[free, :, 0] = x_free + np.stack([c, c + 1, c], axis=1) * FREE_CELL
        corner_uv[free, :, 1] = np.stack([r, r, r + 1], axis=1) * FREE_CELL
        chart[free] = chart.max() + 1
    _, uv_index = np.unique(uv_index, return_inverse=True)
    return corner_uv, uv_index.reshape(n_faces, 3), chart


def _left_out(a: xatlas.Atlas, n_faces: int) -> np.ndarray:
    """(F,) bool: the faces xatlas did not place whole into one chart of one atlas."""
    _, idx, _ = a[0]
    if len(idx) != n_faces:
        raise InputError(f"xatlas returned {len(idx)} faces for {n_faces}")
    atlas_of, chart_of = (x.astype(np.int64)[idx] for x in a.get_mesh_vertex_assignment(0))
    return (
        (atlas_of[:, 0] >= a.atlas_count)
        | (chart_of[:, 0] >= a.chart_count)
        | (chart_of != chart_of[:, :1]).any(axis=1)
        | (atlas_of != atlas_of[:, :1]).any(axis=1)
    )


def _pack_projection_charts(vertices, faces, labels, views, texels_per_m, max_size, po):
    """The projection charts packed by xatlas (po: its pack options): (xatlas.Atlas, (F,) bool
    the faces in the lattice chart)."""

    def chart_uvs(in_lattice):
        # The uv mesh as xatlas gets it (float32 texels), its charts, its triangles' areas
        # and stretch (longest side over the face's at the density).
        corner_uv, uv_index, chart = _projection_uv_mesh(
            vertices, faces, labels, views, texels_per_m, in_lattice
        )
        uvs = np.zeros((int(uv_index.max()) + 1, 2), np.float32)
        uvs[uv_index.ravel()] = corner_uv.reshape(-1, 2)
        tri = uvs[uv_index].astype(np.float64)
        area = 0.5 * np.abs(_cross2(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]))
        side = np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2).max(axis=1)
        side3 = np.linalg.norm(tri3 - np.roll(tri3, 1, axis=1), axis=2).max(axis=1)
        return uvs, uv_index, chart, area, side / np.maximum(side3 * texels_per_m, 1e-30)

    tri3 = vertices[faces]

    po.texels_per_unit = 1.0
    in_lattice = labels < 0
    for _ in range(2):
        uvs, uv_index, chart, area, stretch = chart_uvs(in_lattice)
        # Degenerate or needle chart triangles (faces of no area, seen edge-on) to the lattice.
        bad = ~in_lattice & ((area < MIN_CHART_AREA) | (stretch > MAX_CHART_STRETCH))
        if bad.any():
            in_lattice |= bad
            uvs, uv_index, chart, area, _ = chart_uvs(in_lattice)
        # One xatlas material per chart: xatlas joins charts that merely touch or overlap at a
        # uv (the charts of several images, the lattice), and packs the joint ones overlapping.
        a = xatlas.Atlas()
        a.add_uv_mesh(uvs, uv_index.astype(np.uint32), chart.astype(np.uint32)[:, None])
        # One atlas sized to fit, unless the charts need more than about half of the largest.
        if area.sum() > 0.5 * max_size**2:
            po.resolution = int(max_size)
        a.generate(xatlas.ChartOptions(), po)
        # Faces xatlas left out all the same (its own degeneracy test): to the lattice, again.
        left_out = _left_out(a, len(faces))
        if not left_out.any():
            return a, in_lattice
        log.warning("xatlas left %d faces uncharted; packing again", int(left_out.sum()))
        in_lattice |= left_out
    raise InputError(f"xatlas left {int(left_out.sum())} of {len(faces)} faces uncharted")


def make_atlas(
    vertices: np.ndarray,
    faces: np.ndarray,
    labels: np.ndarray,
    views: Views,
    texels_per_m: float,
    max_size: int = 8192,
    padding: int = 3,
    method: str = "projection",
) -> Atlas:
    """Chart and pack the surface into one or more atlases at a texel density.

    Args:
        vertices: (M, 3) metres. faces: (F, 3). labels: (F,) view per face (-1: none).
        views: the cameras (for projection charts).
        texels_per_m: texel density (texels per metre on the surface).
        max_size: largest atlas side; more atlases are made when the charts do not fit.
        padding: texels between charts.
        method: "projection" (region charts from the chosen images) or "xatlas".

    Returns:
        The Atlas.
    """
    if texels_per_m <= 0 or not np.isfinite(texels_per_m):
        raise InputError(f"texel density must be positive, got {texels_per_m} per metre")
    if len(faces) == 0:
        raise InputError("cannot make an atlas of a mesh with no faces")
    po = xatlas.PackOptions()
    # xatlas' bilinear option is slow (4.3 s against 0.3 s for 35k faces): the gap between
    # charts (padding) and the baker's own padding keep bilinear lookups inside a chart.
    po.padding, po.bilinear = int(padding), False
    if method == "projection":
        a, in_lattice = _pack_projection_charts(
            vertices, faces, labels, views, texels_per_m, max_size, po
        )
    elif method == "xatlas":
        in_lattice = np.zeros(len(faces), bool)
        a = xatlas.Atlas()
        a.add_mesh(vertices.astype(np.float32), faces.astype(np.uint32))
        tri = vertices[faces]
        area = (
            0.5
            * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1).sum()
            * texels_per_m**2
        )
        po.texels_per_unit = float(texels_per_m)
        # One atlas sized to fit, unless the charts need more than about half of the largest.
        if area > 0.5 * max_size**2:
            po.resolution = int(max_size)
        a.generate(xatlas.ChartOptions(), po)
        left_out = _left_out(a, len(faces))
        if left_out.any():
            raise InputError(f"xatlas left {int(left_out.sum())} of {len(faces)} faces uncharted")
    else:
        raise InputError(f"unknown chart method {method!r}; expected projection or xatlas")
    _, idx, uv = a[0]
    atlas_of_vertex, _ = a.get_mesh_vertex_assignment(0)
    idx = idx.astype(np.int64)
    # A wedge is one (xatlas vertex, mesh vertex) pair: an xatlas vertex of the projection
    # method's lattice chart is a corner of several unrelated faces (different mesh vertices at
    # one uv), so it cannot stand for one mesh vertex (a GLB built on that was all slivers).
    keys = idx * len(vertices) + faces
    corner_uv = uv[idx].astype(np.float64)
    # Lattice triangles shrunk about their centres, with a wedge per corner.
    if in_lattice.any():
        centre = corner_uv[in_lattice].mean(axis=1, keepdims=True)
        corner_uv[in_lattice] = centre + LATTICE_SHRINK * (corner_uv[in_lattice] - centre)
        lattice_corners = np.arange(3 * int(in_lattice.sum())).reshape(-1, 3)
        keys[in_lattice] = len(uv) * len(vertices) + lattice_corners
    _, first, wedge_faces = np.unique(keys.ravel(), return_index=True, return_inverse=True)
    wedge_uv = corner_uv.reshape(-1, 2)[first]
    wedge_uv[:, 1] = 1.0 - wedge_uv[:, 1]
    return Atlas(
        vmap=faces.ravel()[first].astype(np.int64),
        wedge_faces=wedge_faces.reshape(-1, 3),
        wedge_uv=wedge_uv,
        atlas_index=atlas_of_vertex[idx[:, 0]].astype(np.int64),
        width=int(a.width),
        height=int(a.height),
        n_atlases=int(a.atlas_count),
        n_charts=int(a.chart_count),
        texels_per_m=float(texels_per_m),
    )


@nb.njit(cache=True)
def _rasterise(tex, atlas_index, face_map, bary, best, gutter):  # pragma: no cover - numba
    n_faces = min(tex.shape[0], atlas_index.shape[0])
    n_at, h, w = face_map.shape[0], face_map.shape[1], face_map.shape[2]
    for f in range(n_faces):
        a = atlas_index[f]
        x0, y0 = tex[f, 0, 0], tex[f, 0, 1]
        x1, y1 = tex[f, 1, 0], tex[f, 1, 1]
        x2, y2 = tex[f, 2, 0], tex[f, 2, 1]
        den = (y1 - y2) * (x0 - x2) + (x2 - x1) * (y0 - y2)
        # Never write out of bounds: no page, or no finite triangle, no texels.
        if a < 0 or a >= n_at or not np.isfinite(den) or abs(den) < 1e-12:
            continue
        if not (np.isfinite(x0 + x1 + x2) and np.isfinite(y0 + y1 + y2)):
            continue
        # Texel heights of the corners over their opposite edges (barycentric -> texels).
        h0 = abs(den) / max(np.hypot(x2 - x1, y2 - y1), 1e-12)
        h1 = abs(den) / max(np.hypot(x0 - x2, y0 - y2), 1e-12)
        h2 = abs(den) / max(np.hypot(x1 - x0, y1 - y0), 1e-12)
        xmin = max(int(np.floor(min(x0, x1, x2) - gutter)), 0)
        xmax = min(int(np.ceil(max(x0, x1, x2) + gutter)), w - 1)
        ymin = max(int(np.floor(min(y0, y1, y2) - gutter)), 0)
        ymax = min(int(np.ceil(max(y0, y1, y2) + gutter)), h - 1)
        # Each texel goes to the face it is deepest inside (signed distance to the nearest
        # edge, in texels); texels up to `gutter` outside a face's edges are included, with
        # extrapolated weights, so bilinear lookups on a chart's border read the face itself.
        for y in range(ymin, ymax + 1):
            for x in range(xmin, xmax + 1):
                b0 = ((y1 - y2) * (x - x2) + (x2 - x1) * (y - y2)) / den
                b1 = ((y2 - y0) * (x - x2) + (x0 - x2) * (y - y2)) / den
                b2 = 1.0 - b0 - b1
                d = min(b0 * h0, b1 * h1, b2 * h2)
                if d >= -gutter and d > best[a, y, x]:
                    best[a, y, x] = d
                    face_map[a, y, x] = f
                    bary[a, y, x, 0] = b0
                    bary[a, y, x, 1] = b1
    return face_map, bary


def _pad(img: np.ndarray, filled: np.ndarray, rounds: int) -> np.ndarray:
    """Grow the filled texels outwards by `rounds` texels (mean of filled neighbours)."""
    img = img.astype(np.float32)
    m = filled.astype(np.float32)
    for _ in range(rounds):
        s = cv2.boxFilter(img * m[..., None], -1, (3, 3), normalize=False)
        c = cv2.boxFilter(m, -1, (3, 3), normalize=False)
        grow = (m == 0) & (c > 0)
        img[grow] = s[grow] / c[grow][:, None]
        m[grow] = 1.0
    return img


def texel_coords(atlas: Atlas) -> np.ndarray:
    """(F, 3, 2) texel coordinates (x right, y down, texel centres at integers) of the corners."""
    x = atlas.uv[..., 0] * atlas.width - 0.5
    y = (1.0 - atlas.uv[..., 1]) * atlas.height - 0.5
    return np.stack([x, y], axis=-1)


@dataclass(frozen=True)
class _SeamGeometry:
    """What the strip blending needs to know about the region borders of a mesh.

    region: (F,) region id per face (-1 unlabelled). across: (F, 3) the face on the other side
    of the edge opposite each corner when that edge is a region border, else -1. height: (F, 3)
    texel distance of each corner from its opposite edge. dist: (M,) vertex distance to the
    nearest border (m). strip: strip width (texels). texels_per_m: atlas density.
    """

    region: np.ndarray
    across: np.ndarray
    height: np.ndarray
    dist: np.ndarray
    strip: float
    texels_per_m: float

    @staticmethod
    def make(vertices, faces, labels, tex, strip, texels_per_m) -> _SeamGeometry | None:
        """The seam geometry of a labelled mesh (tex: (F, 3, 2) texel coordinates), or None
        when strip <= 0 or there is no border."""
        if strip <= 0:
            return None
        pairs, edges = face_adjacency(faces)
        la, lb = labels[pairs[:, 0]], labels[pairs[:, 1]]
        border = (la != lb) & (la >= 0) & (lb >= 0)
        if not border.any():
            return None
        comp, _ = label_regions(labels, pairs)
        region = np.where(labels >= 0, comp, -1)
        across = np.full((len(faces), 3), -1, np.int64)
        for side in range(2):
            fa, fb = pairs[border, side], pairs[border, 1 - side]
            fv = faces[fa]
            e = edges[border]
            # The corner of face fa that is not on the shared edge.
            corner = np.argmax((fv != e[:, :1]) & (fv != e[:, 1:]), axis=1)
            across[fa, corner] = fb
        # Height of each corner over its opposite edge, in texels: 2 * area / edge length.
        area2 = np.abs(_cross2(tex[:, 1] - tex[:, 0], tex[:, 2] - tex[:, 0]))
        opp = np.stack([tex[:, 2] - tex[:, 1], tex[:, 0] - tex[:, 2], tex[:, 1] - tex[:, 0]], 1)
        height = area2[:, None] / np.maximum(np.linalg.norm(opp, axis=2), 1e-12)
        dist = seam_distance(vertices, faces, labels, limit=2.0 * strip / texels_per_m)
        return _SeamGeometry(region, across, height, dist, float(strip), float(texels_per_m))

    def blend(self, img, ys, xs, f, b, vertices, faces, labels, views, offsets) -> np.ndarray:
        """Poisson-blend the strip of one atlas page (img (h, w, 3) float32, its texels at
        rows ys, columns xs, on faces f with barycentric weights b (n, 3))."""
        lab = labels[f]
        # Distance (texels) of each texel to the border edges of its own face.
        d_edge = np.where(self.across[f] >= 0, b * self.height[f], np.inf)
        k = np.argmin(d_edge, axis=1)
        on_seam = (lab >= 0) & (d_edge[np.arange(len(f)), k] < 1.0)
        # Texels on a border take the mean of both sides' colours at their foot on the edge.
        s = np.nonzero(on_seam)[0]
        fa, ks = f[s], k[s]
        bf = b[s].copy()
        bf[np.arange(len(s)), ks] = 0.0
        bf = np.maximum(bf, 0.0)  # texels beyond the edge's ends: its nearer end
        bf /= np.maximum(bf.sum(axis=1, keepdims=True), 1e-12)
        foot = np.einsum("nk,nkc->nc", bf, vertices[faces[fa]])
        fb = self.across[fa, ks]
        # Barycentric weights of the foot in the face across (same vertices, its corner order).
        bb = np.einsum("nj,njc->nc", bf, (faces[fa][:, :, None] == faces[fb][:, None, :]))
        mean = 0.5 * (
            _face_colors(foot, fa, bf, labels, views, offsets)
            + _face_colors(foot, fb, bb, labels, views, offsets)
        )
        # The strip: texels of labelled faces within `strip` texels of a border.
        near = np.einsum("nk,nk->n", b, self.dist[faces[f]]) * self.texels_per_m < self.strip
        h, w = img.shape[:2]
        region = np.full((h, w), -1, np.int64)
        region[ys, xs] = self.region[f]
        seam = np.zeros((h, w), bool)
        seam[ys[s], xs[s]] = True
        value = np.zeros_like(img)
        value[ys[s], xs[s]] = mean
        free = np.zeros((h, w), bool)
        free[ys, xs] = near & (lab >= 0) & ~on_seam
        return poisson_strip(img, region, seam, value, free)


def _face_colors(points, face, bary, labels, views, offsets) -> np.ndarray:
    """Colours (n, 3) of points on faces as baked: the face's view plus its seam offsets."""
    col = np.zeros((len(points), 3), np.float32)
    lab = labels[face]
    for i in np.unique(lab):
        sel = lab == i
        col[sel] = bilinear_sample(views.images[i], project(views, int(i), points[sel]))
    if offsets is not None:
        col += np.einsum("nk,nkc->nc", bary, offsets[face]).astype(np.float32)
    return col


def _blend_views(col, pts, f, lab, view_weights, views) -> None:
    """col[n] = the view_weights[f[n]]-weighted mean of the views' colours at pts[n] (labelled
    texels only; a texel of a face whose weights are all 0 keeps its label's colour)."""
    w = view_weights[f]
    acc = np.zeros((len(f), 3), np.float64)
    wsum = np.zeros(len(f), np.float64)
    for i in range(len(views.images)):
        sel = np.nonzero((w[:, i] > 0) & (lab >= 0))[0]
        if len(sel):
            c = bilinear_sample(views.images[i], project(views, i, pts[sel]))
            acc[sel] += w[sel, i, None] * c
            wsum[sel] += w[sel, i]
    ok = wsum > 0
    col[ok] = (acc[ok] / wsum[ok, None]).astype(np.float32)
    for i in np.unique(lab[~ok & (lab >= 0)]):
        sel = np.nonzero(~ok & (lab == i))[0]
        col[sel] = bilinear_sample(views.images[i], project(views, int(i), pts[sel]))


def bake(
    vertices: np.ndarray,
    faces: np.ndarray,
    labels: np.ndarray,
    atlas: Atlas,
    views: Views,
    offsets: np.ndarray | None = None,
    vertex_colors: np.ndarray | None = None,
    pad_px: int = 3,
    seam_strip: float = 0.0,
    gutter: float = 1.5,
    view_weights: np.ndarray | None = None,
) -> list[np.ndarray]:
    """Bake the chosen (corrected) images into the atlas.

    Args:
        vertices: (M, 3). faces: (F, 3). labels: (F,) view per face (-1: vertex colours).
        atlas: from make_atlas. views: the (corrected) images.
        offsets: (F, 3, 3) additive BGR seam offsets per face corner, or None.
        vertex_colors: (M, 3) uint8 RGB for unlabelled faces (grey when None).
        pad_px: texels grown around every chart (against bilinear/mipmap bleeding).
        seam_strip: width (texels) of the strip along region borders that is Poisson blended
            (texture.color.poisson_strip: the texels on a border take the mean of both sides'
            colours there, the strip keeps its own gradients); 0 = no blending.
        gutter: texels up to this far outside a chart's faces are baked from the face (its
            image continued beyond the edge); the rest of the padding repeats the border.

    Returns:
        atlas.n_atlases images, each (height, width, 3) uint8 BGR.
    """
    n_at, h, w = atlas.n_atlases, atlas.height, atlas.width
    off_page = (atlas.atlas_index < 0) | (atlas.atlas_index >= n_at)
    if len(atlas.atlas_index) != len(faces) or off_page.any():
        raise InputError(
            f"atlas does not fit the mesh: {len(atlas.atlas_index)} faces for {len(faces)}, "
            f"{int(off_page.sum())} on none of its {n_at} pages"
        )
    face_map = np.full((n_at, h, w), -1, np.int32)
    bary = np.zeros((n_at, h, w, 2), np.float32)
    tex = texel_coords(atlas)
    best = np.full((n_at, h, w), -np.inf, np.float32)
    _rasterise(tex, atlas.atlas_index, face_map, bary, best, float(gutter))
    seams = _SeamGeometry.make(vertices, faces, labels, tex, seam_strip, atlas.texels_per_m)
    out = []
    for k in range(n_at):
        ys, xs = np.nonzero(face_map[k] >= 0)
        f = face_map[k, ys, xs].astype(np.int64)
        b = np.empty((len(f), 3), np.float64)
        b[:, :2] = bary[k, ys, xs]
        b[:, 2] = 1.0 - b[:, 0] - b[:, 1]
        # 3D point of every texel.
        pts = np.einsum("nk,nkc->nc", b, vertices[faces[f]])
        col = np.zeros((len(f), 3), np.float32)
        lab = labels[f]
        # Texels grouped by label (one sort instead of a mask per label).
        order = np.argsort(lab, kind="stable")
        bounds = np.searchsorted(lab[order], np.arange(len(views.images) + 1))
        if view_weights is None:
            for i in range(len(views.images)):
                sel = order[bounds[i] : bounds[i + 1]]
                if len(sel):
                    col[sel] = bilinear_sample(views.images[i], project(views, i, pts[sel]))
        else:
            _blend_views(col, pts, f, lab, view_weights, views)
        # Seam offsets, interpolated over each face.
        if offsets is not None:
            col += np.einsum("nk,nkc->nc", b, offsets[f]).astype(np.float32)
        # Faces no view sees: vertex colours (RGB -> BGR).
        free = lab < 0
        if free.any():
            vc = (
                np.full((len(vertices), 3), 128.0)
                if vertex_colors is None
                else vertex_colors[:, ::-1].astype(np.float64)
            )
            col[free] = np.einsum("nk,nkc->nc", b[free], vc[faces[f[free]]])
        img = np.zeros((h, w, 3), np.float32)
        img[ys, xs] = col
        # Local seam levelling: Poisson blending of a strip along the region borders.
        if seams is not None:
            img = seams.blend(img, ys, xs, f, b, vertices, faces, labels, views, offsets)
        img = _pad(img, face_map[k] >= 0, pad_px)
        out.append(np.clip(img + 0.5, 0, 255).astype(np.uint8))
    return out
