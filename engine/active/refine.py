"""Second pass over triangulated dots: expected-dot-shape correction and local-surface checks.

A dot's centre of gravity in the camera is not the image of its projector ray's hit: on a slanted
or curved surface the spot's footprint is stretched unevenly (perspective, the local slope and
curvature, Lambert shading and 1/d^2 across the spot), so the centre slides along the epipolar
line and the point along its ray. The first-pass points give each dot a local surface (a quadric
fitted to its matched neighbours in the dot matrix); the spot, a Gaussian in the projector's image
plane of the size measured from the blobs themselves, is cast onto that surface and imaged by the
camera model, and the same windowed centre of gravity as the extraction is taken of it: its
offset from the ray's own image is subtracted from the observed centre before re-triangulating.

The correction is applied only where the neighbourhood is one smooth surface: a quadric whose
rms exceeds a few times the scan's typical rms at that depth (triangulation noise grows with
depth squared) spans a crease, and its model would be wrong. Such a dot is corrected on the
quadric of one side of its neighbourhood when it lies on that clean side (beside the line where
two cylinders touch, or beside a step's crease), else left as seen and flagged creased. Finally
(surface_tol) every dot must lie near its neighbours' surface: its own local quadric or one
clean face beside it (one of four half-neighbourhood planes that stop at a crease; for a crease
dot only these), or it is rejected (a missing dot is better than a wrong one).

Metres; OpenCV camera frame; x_p = R x_c + T.
"""

from __future__ import annotations

import logging
import warnings
from dataclasses import dataclass, replace

import numpy as np
import numpy.typing as npt

from engine.active.rays import ActiveRig, camera_rays, normalised_to_rays, triangulate
from engine.camera import project_distorted, undistort_points
from engine.config import RefineConfig
from engine.types import F64

log = logging.getLogger(__name__)
_MAD_SCALE = 1.4826


@dataclass(frozen=True)
class LocalSurfaces:
    """Local quadrics of matched points: z = q(x, y) in a frame E (rows e1, e2, n) at centre.

    coef: Mx6 [1, x, y, x^2, xy, y^2] coefficients. rms: M fit rms (metres, inf if unfitted).
    residual: M distance of each point from its quadric (metres). clean: M usable quadrics.
    trimmed: M neighbours left out by the robust fit (across a depth jump).
    """

    centre: F64
    frame: F64
    coef: F64
    rms: F64
    residual: F64
    clean: npt.NDArray[np.bool_]
    trimmed: npt.NDArray[np.int64]


def grid_neighbours(
    proj_index: npt.ArrayLike, rows: int, cols: int, offsets: npt.ArrayLike
) -> npt.NDArray[np.int64]:
    """Matched neighbours of each matched dot at dot-matrix offsets.

    Args:
        proj_index: M projector dots of the matched points (row-major over the matrix).
        rows, cols: the matrix size. offsets: Kx2 (row, col) offsets.

    Returns:
        MxK indices into the matched points (-1 where the neighbour is not matched).
    """
    pi = np.asarray(proj_index, np.int64)
    off = np.asarray(offsets, np.int64).reshape(-1, 2)
    G = np.full((rows, cols), -1, np.int64)
    G[pi // cols, pi % cols] = np.arange(len(pi))
    r = pi[:, None] // cols + off[:, 0]
    c = pi[:, None] % cols + off[:, 1]
    inside = (r >= 0) & (r < rows) & (c >= 0) & (c < cols)
    return np.where(inside, G[np.clip(r, 0, rows - 1), np.clip(c, 0, cols - 1)], -1)


def _square(reach: int) -> F64:
    """(row, col) offsets of the square neighbourhood without its centre."""
    r = np.arange(-reach, reach + 1)
    rr, cc = np.meshgrid(r, r, indexing="ij")
    off = np.column_stack([rr.ravel(), cc.ravel()])
    return off[np.any(off != 0, axis=1)]


def _frames(P: F64, nb: npt.NDArray[np.int64]) -> tuple[F64, F64, F64, npt.NDArray[np.int64]]:
    """Centroid, principal frame (rows e1 e2 n, n towards the camera), smallest-axis rms and
    count of each point's neighbours (0 where they lie along a line: no plane)."""
    have = nb >= 0
    cnt = have.sum(axis=1)
    Q = np.where(have[..., None], P[np.maximum(nb, 0)], 0.0)
    cen = Q.sum(axis=1) / np.maximum(cnt, 1)[:, None]
    D = np.where(have[..., None], Q - cen[:, None, :], 0.0)
    w, V = np.linalg.eigh(np.einsum("nki,nkj->nij", D, D))
    E = np.transpose(V[:, :, ::-1], (0, 2, 1)).copy()  # rows: largest axis first, normal last
    flip = np.einsum("ni,ni->n", E[:, 2], cen) > 0
    E[flip, 2] *= -1
    E[:, 1] = np.cross(E[:, 2], E[:, 0])
    rms = np.sqrt(np.maximum(w[:, 0], 0) / np.maximum(cnt, 1))
    flat = w[:, 1] > 0.05 * w[:, 2]  # spread in two directions (not a line of points)
    return cen, E, rms, np.where(flat, cnt, 0)


def _monomials(x: F64, y: F64) -> F64:
    return np.stack([np.ones_like(x), x, y, x * x, x * y, y * y], axis=-1)


def local_quadrics(
    points: F64,
    proj_index: npt.ArrayLike,
    rows: int,
    cols: int,
    cfg: RefineConfig,
    offsets: npt.ArrayLike | None = None,
    min_count: int | None = None,
    at: npt.NDArray[np.int64] | None = None,
) -> LocalSurfaces:
    """Fit each matched point's local quadric to its matched neighbours (not to itself).

    With cfg.trim_rounds > 0 the fit is robust: neighbours farther than trim_k robust sigmas
    from the quadric (another surface across a depth jump, e.g. an occluding edge) are dropped
    and the quadric refitted, so a dot beside a jump gets the surface it lies on.

    Args:
        points: Mx3 matched points. proj_index: their projector dots. rows, cols: the matrix.
        cfg: the reach, the fewest neighbours, the clean rms and the trimming.
        offsets: Kx2 (row, col) neighbourhood (default: the square of cfg.reach without its
        centre). min_count: fewest neighbours (default cfg.min_quadric). at: the points whose
        quadrics to fit (default all; their neighbours may be any point).

    Returns:
        The LocalSurfaces (of the points at, in that order).
    """
    P = np.asarray(points, float).reshape(-1, 3)
    least = cfg.min_quadric if min_count is None else min_count
    nb = grid_neighbours(proj_index, rows, cols, _square(cfg.reach) if offsets is None else offsets)
    if at is not None:
        nb = nb[at]
    have0 = nb >= 0
    have = have0.copy()
    for it in range(cfg.trim_rounds + 1):
        # Frame and quadric of the kept neighbours (weighted normal equations, masked
        # neighbours, lightly damped for thin neighbourhoods).
        cen, E, _, cnt = _frames(P, np.where(have, nb, -1))
        L = np.einsum("nij,nkj->nki", E, P[np.maximum(nb, 0)] - cen[:, None, :])
        A = _monomials(L[..., 0], L[..., 1]) * have[..., None]
        z = L[..., 2] * have
        AtA = np.einsum("nki,nkj->nij", A, A) + 1e-18 * np.eye(6)
        coef = np.linalg.solve(AtA, np.einsum("nki,nk->ni", A, z)[..., None])[..., 0]
        res = np.abs(np.einsum("nki,ni->nk", _monomials(L[..., 0], L[..., 1]), coef) - L[..., 2])
        if it == cfg.trim_rounds:
            break
        # Trim: keep neighbours within trim_k robust sigmas (enough of them, else all).
        with warnings.catch_warnings():  # a dot with no neighbour left: NaN, handled below
            warnings.simplefilter("ignore", RuntimeWarning)
            med = (
                np.nanmedian(np.where(have, res, np.nan), axis=1)
                if have.any()
                else np.zeros(len(nb))
            )
        scale = _MAD_SCALE * np.nan_to_num(med, nan=np.inf)
        keep = have0 & (res <= cfg.trim_k * scale[:, None])
        have = np.where((keep.sum(axis=1) >= least)[:, None], keep, have0)
    res = np.where(have, res, 0.0)
    dof = np.maximum(cnt - 6, 1)
    rms = np.sqrt(np.sum(res**2, axis=1) / dof)
    ok = cnt >= least
    rms = np.where(ok, rms, np.inf)
    trimmed = (have0.sum(axis=1) - have.sum(axis=1)).astype(np.int64)
    surf = LocalSurfaces(cen, E, coef, rms, np.zeros(len(nb)), ok & (rms < cfg.clean_rms), trimmed)
    return replace(surf, residual=_surface_residual(surf, P if at is None else P[at]))


def _surface_residual(surf: LocalSurfaces, X: F64) -> F64:
    """Distance (metres, M) of each point X from its own local quadric (along its normal)."""
    own = np.einsum("nij,nj->ni", surf.frame, X - surf.centre)
    return np.abs(own[:, 2] - np.einsum("ni,ni->n", _monomials(own[:, 0], own[:, 1]), surf.coef))


def _with(
    a: LocalSurfaces, rows: npt.NDArray[np.int64], b: LocalSurfaces, sel: npt.ArrayLike
) -> LocalSurfaces:
    """a's surfaces with b's surfaces sel put at a's rows."""
    fields = []
    for x, y in zip(
        (a.centre, a.frame, a.coef, a.rms, a.residual, a.clean, a.trimmed),
        (b.centre, b.frame, b.coef, b.rms, b.residual, b.clean, b.trimmed),
        strict=True,
    ):
        x = x.copy()
        x[rows] = y[sel]
        fields.append(x)
    return LocalSurfaces(*fields)


def one_sided_surfaces(
    surf: LocalSurfaces,
    P: F64,
    proj_index: npt.ArrayLike,
    rows: int,
    cols: int,
    cfg: RefineConfig,
    lim: F64,
    at: npt.NDArray[np.int64],
) -> tuple[LocalSurfaces, npt.NDArray[np.bool_]]:
    """The surfaces surf with the points at (beside a crease) given one side of their
    neighbourhood.

    The quadrics of the four half-neighbourhoods one step deeper than cfg.reach (left, right,
    above, below in the matrix; at least cfg.side_min neighbours each) are fitted; a side counts
    where its rms is below lim and the point itself lies within lim of it (a dot whose spot
    reaches across the crease is biased off both sides). Of those the one the point lies
    nearest is taken; a point without one keeps its surface from surf.

    Args:
        surf: every matched point's LocalSurfaces. P: Mx3 matched points. proj_index: their
        projector dots. rows, cols: the matrix. cfg: the trimming and side_min. lim: M largest
        rms and residual (metres) of a side. at: the points to give a side.

    Returns:
        (the surfaces, M whether a side was found).
    """
    found = np.zeros(len(P), bool)
    near = np.full(len(at), np.inf)
    for off in _half_offsets(cfg.reach + 1):
        side = local_quadrics(P, proj_index, rows, cols, cfg, off, cfg.side_min, at)
        ok = np.isfinite(side.rms) & (side.rms < lim[at]) & (side.residual < lim[at])
        take = np.flatnonzero(ok & (side.residual < near))
        surf = _with(surf, at[take], side, take)
        near[take] = side.residual[take]
        found[at[ok]] = True
    return surf, found


def _half_offsets(reach: int) -> list[list[tuple[int, int]]]:
    """(row, col) offsets of the four half-neighbourhoods (left, right, above, below in the
    matrix, reach steps deep and 2 reach + 1 wide): a crease on one side leaves one clean."""
    span = range(-reach, reach + 1)
    out = []
    for axis in (0, 1):
        for sign in (-1, 1):
            out.append(
                [
                    (sign * a, b) if axis == 0 else (b, sign * a)
                    for a in range(1, reach + 1)
                    for b in span
                ]
            )
    return out


def _half_planes(
    P: F64, proj_index: npt.ArrayLike, rows: int, cols: int, cfg: RefineConfig
) -> tuple[F64, F64, F64, npt.NDArray[np.bool_]]:
    """The four half-neighbourhood planes of each point.

    Returns:
        (Mx4x3 centroids, Mx4x3x3 frames (rows e1 e2 n), Mx4 rms, Mx4 enough neighbours).
    """
    res = []
    for off in _half_offsets(cfg.reach):
        cen, E, rms, cnt = _frames(P, grid_neighbours(proj_index, rows, cols, off))
        res.append((cen, E, rms, cnt >= (len(off) + 1) // 2 + 1))
    return tuple(np.stack([r[i] for r in res], axis=1) for i in range(4))


def _half_plane_residual(
    P: F64, proj_index: npt.ArrayLike, rows: int, cols: int, clean: F64, cfg: RefineConfig
) -> F64:
    """Smallest distance of each point from its clean half-neighbourhood planes (rms below
    clean, M metres; inf if none)."""
    cen, E, rms, enough = _half_planes(P, proj_index, rows, cols, cfg)
    d = np.abs(np.einsum("nki,nki->nk", P[:, None, :] - cen, E[:, :, 2]))
    return np.where(enough & (rms < clean[:, None]), d, np.inf).min(axis=1)


def typical_rms(P: F64, surf: LocalSurfaces) -> F64:
    """Each point's typical local-quadric rms at its depth (metres, M): the scan's median of
    rms / z^2 (triangulation noise grows with depth squared) times z^2."""
    z2 = P[:, 2] ** 2
    ok = np.isfinite(surf.rms) & (z2 > 0)
    return (np.median(surf.rms[ok] / z2[ok]) if ok.any() else np.inf) * z2


def creased(P: F64, surf: LocalSurfaces, cfg: RefineConfig) -> npt.NDArray[np.bool_]:
    """Points whose neighbourhood is not one smooth surface: its quadric rms exceeds crease_k
    times the typical rms at the point's depth, or neighbours were trimmed (a depth jump) and
    the point itself lies off the kept surface by more than that (M)."""
    lim = cfg.crease_k * typical_rms(P, surf)
    off = (surf.trimmed > 0) & (surf.residual > lim)
    return np.isfinite(surf.rms) & ((surf.rms > lim) | off)


def _spot_samples(cfg: RefineConfig, sigma: float) -> tuple[F64, F64, float]:
    """Offsets (projector px, SxS grid, centre included), Gaussian weights, grid step."""
    n = cfg.samples | 1
    g = np.linspace(-cfg.spot_extent, cfg.spot_extent, n) * sigma
    du, dv = np.meshgrid(g, g)
    off = np.column_stack([du.ravel(), dv.ravel()])
    return off, np.exp(-np.sum(off**2, axis=1) / (2 * sigma**2)), float(g[1] - g[0])


def _cast(rig: ActiveRig, surf: LocalSurfaces, sel: F64, proj_uv: F64) -> tuple[F64, F64]:
    """Cast projector pixels (MxSx2) of the dots `sel` onto their local quadrics.

    Returns:
        (X MxSx3 surface points, MxSx3 unit normals), NaN where a ray misses its quadric.
    """
    m, s = proj_uv.shape[:2]
    xy = undistort_points(rig.projector, proj_uv.reshape(-1, 2))
    d = (normalised_to_rays(xy) @ rig.R).reshape(m, s, 3)
    E, cen, c = surf.frame[sel], surf.centre[sel], surf.coef[sel]
    o = np.einsum("mij,mj->mi", E, rig.projector_centre - cen)[:, None, :]
    d = np.einsum("mij,msj->msi", E, d)
    ox, oy, oz = o[..., 0], o[..., 1], o[..., 2]
    dx, dy, dz = d[..., 0], d[..., 1], d[..., 2]
    c0, c1, c2, c3, c4, c5 = (c[:, k, None] for k in range(6))
    # Ray o + t d against z = q(x, y): a quadratic in t; take the root nearest the plane's.
    A = c3 * dx * dx + c4 * dx * dy + c5 * dy * dy
    B = c1 * dx + c2 * dy + 2 * c3 * ox * dx + c4 * (ox * dy + oy * dx) + 2 * c5 * oy * dy - dz
    C = c0 + c1 * ox + c2 * oy + c3 * ox * ox + c4 * ox * oy + c5 * oy * oy - oz
    disc = B * B - 4 * A * C
    with np.errstate(invalid="ignore", divide="ignore"):
        t = -2 * C / (B + np.sign(B) * np.sqrt(disc))
    t[disc < 0] = np.nan
    L = o + t[..., None] * d
    x, y = L[..., 0], L[..., 1]
    nl = np.stack([-(c1 + 2 * c3 * x + c4 * y), -(c2 + c4 * x + 2 * c5 * y), np.ones_like(x)], -1)
    nl /= np.linalg.norm(nl, axis=-1, keepdims=True)
    X = cen[:, None, :] + np.einsum("mji,msj->msi", E, L)
    return X, np.einsum("mji,msj->msi", E, nl)


def spot_jacobians(rig: ActiveRig, surf: LocalSurfaces, sel: F64, proj_index: F64) -> F64:
    """Camera-pixel per projector-pixel Jacobians (Mx2x2) of dots on their local quadrics."""
    h = 0.5
    off = np.array([[0, 0], [h, 0], [0, h]])
    X, _ = _cast(rig, surf, sel, rig.dots[proj_index][:, None, :] + off)
    u = project_distorted(rig.camera, X.reshape(-1, 3)).reshape(len(sel), 3, 2)
    return np.stack([(u[:, 1] - u[:, 0]) / h, (u[:, 2] - u[:, 0]) / h], axis=-1)


def estimate_spot_sigma(J: F64, blob_cov: F64) -> float:
    """The projector spot's sigma (projector px) from blob covariances and spot Jacobians.

    A Gaussian spot of sigma s images as J J^T s^2 (camera blur folded in): s^2 is the median
    of trace(cov) / trace(J J^T) over the dots.

    Returns:
        The sigma, NaN without usable dots.
    """
    jj = np.einsum("nij,nij->n", J, J)
    tr = blob_cov[:, 0, 0] + blob_cov[:, 1, 1]
    ok = np.isfinite(jj) & np.isfinite(tr) & (jj > 0) & (tr > 0)
    return float(np.sqrt(np.median(tr[ok] / jj[ok]))) if ok.sum() >= 10 else float("nan")


def expected_offsets(
    rig: ActiveRig,
    surf: LocalSurfaces,
    sel: F64,
    proj_index: F64,
    spot_sigma: float,
    window_sigma: float,
    cfg: RefineConfig,
) -> F64:
    """Predicted offset (camera px, Mx2) of each dot's windowed centre of gravity from the image
    of its projector ray's hit, for a Gaussian spot on the dot's local quadric.

    The camera image of the spot is sampled in the projector plane: each sample carries the spot
    weight, Lambert's cosine, 1/d^2 from the projector and the area it covers in the camera
    (|det J|); the centre is the fixed point of the Gaussian-windowed (window_sigma px; 0 for the
    plain) centre of gravity, as in extraction.
    """
    off, g, step = _spot_samples(cfg, spot_sigma)
    n = int(round(np.sqrt(len(off))))
    X, nrm = _cast(rig, surf, sel, rig.dots[proj_index][:, None, :] + off)
    to_p = rig.projector_centre - X
    dist = np.linalg.norm(to_p, axis=-1)
    w = g * np.abs(np.einsum("msi,msi->ms", nrm, to_p)) / dist**3
    u = project_distorted(rig.camera, X.reshape(-1, 3)).reshape(len(sel), n, n, 2)
    du, dv = np.gradient(u, step, axis=2), np.gradient(u, step, axis=1)
    w = w * np.abs(du[..., 0] * dv[..., 1] - du[..., 1] * dv[..., 0]).reshape(len(sel), -1)
    u = u.reshape(len(sel), -1, 2)
    centre = u[:, len(off) // 2]
    w = np.where(np.isfinite(w), w, 0.0)
    u = np.where(np.isfinite(u), u, 0.0)
    c = windowed_centres(w, u, window_sigma)
    miss = (g[None, :] > 0.05) & ~np.isfinite(X[..., 0])
    return np.where(miss.any(axis=1)[:, None], np.nan, c - centre)


def windowed_centres(w: F64, u: F64, window_sigma: float, iterations: int = 10) -> F64:
    """The Gaussian-windowed centres of gravity (Mx2) of M sampled spots, as extraction takes
    them: w MxS sample weights, u MxSx2 their camera pixels; the fixed point of the window
    (window_sigma px; 0: the plain centre of gravity) iterated from the plain centre."""
    c = np.einsum("ms,msi->mi", w, u) / np.maximum(w.sum(axis=1), 1e-300)[:, None]
    for _ in range(iterations if window_sigma > 0 else 0):
        a = w * np.exp(-np.sum((u - c[:, None]) ** 2, axis=-1) / (2 * window_sigma**2))
        c = np.einsum("ms,msi->mi", a, u) / np.maximum(a.sum(axis=1), 1e-300)[:, None]
    return c


@dataclass(frozen=True)
class Refinement:
    """Result of `refine_points`: corrected points and centres, rejections, spot size.

    points: Mx3 corrected points. gap: M ray gaps. cam_uv: Mx2 corrected camera centres.
    cam_rays: Mx3 their unit rays. rejected: M off every clean local surface. corrected: M
    the shape correction was applied. spot_sigma_px: the projector spot size used.
    """

    points: F64
    gap: F64
    cam_uv: F64
    cam_rays: F64
    rejected: npt.NDArray[np.bool_]
    corrected: npt.NDArray[np.bool_]
    spot_sigma_px: float
    creased: npt.NDArray[np.bool_] | None = None


def refine_points(
    rig: ActiveRig,
    cam_uv: npt.ArrayLike,
    proj_index: npt.ArrayLike,
    points: npt.ArrayLike,
    blob_cov: npt.ArrayLike | None,
    window_sigma: float,
    cfg: RefineConfig | None = None,
) -> Refinement:
    """Correct matched dots for their expected shape, re-triangulate, reject off-surface ones.

    Args:
        rig: the active rig. cam_uv: Mx2 observed camera centres of the matched dots.
        proj_index: M their projector dots. points: Mx3 their first-pass points.
        blob_cov: Mx2x2 blob covariances (camera px^2; None: no shape correction).
        window_sigma: the extraction's centre window (px; 0 for the plain centre of gravity).
        cfg: second-pass parameters.

    Returns:
        The Refinement.
    """
    cfg = cfg or RefineConfig()
    uv0 = np.asarray(cam_uv, float).reshape(-1, 2)
    pi = np.asarray(proj_index, np.int64)
    P = np.asarray(points, float).reshape(-1, 3).copy()
    rows, cols = rig.dot_rows, rig.dot_cols
    o_p = rig.projector_centre
    d_p = normalised_to_rays(rig.dot_normalised[pi]) @ rig.R
    uv = uv0.copy()
    corrected = np.zeros(len(P), bool)
    rejected = np.zeros(len(P), bool)
    crease = np.zeros(len(P), bool)
    sigma = float("nan")
    gap = np.full(len(P), np.nan)
    if len(P) and cfg.correct and blob_cov is not None:
        cov = np.asarray(blob_cov, float).reshape(-1, 2, 2)
        ccfg = cfg.model_copy(update={"reach": cfg.correct_reach})
        for _ in range(cfg.rounds):
            # Local surfaces from the current points and the spot size from the blobs; only
            # smooth neighbourhoods (one surface, no crease) are corrected.
            surf = local_quadrics(P, pi, rows, cols, ccfg)
            sel = np.flatnonzero(surf.clean)
            if len(sel) < 10:
                break
            J = spot_jacobians(rig, surf, sel, pi[sel])
            sigma = estimate_spot_sigma(J, cov[sel])
            if not np.isfinite(sigma):
                break
            crease = creased(P, surf, cfg)
            typical = typical_rms(P, surf)
            side = np.zeros(len(P), bool)
            if cfg.one_sided and crease.any():
                # A crease dot on one clean side of its neighbourhood gets that side's surface.
                surf, side = one_sided_surfaces(
                    surf, P, pi, rows, cols, ccfg, cfg.crease_k * typical, np.flatnonzero(crease)
                )
            sel = np.flatnonzero((surf.clean & ~crease) | side)
            off = expected_offsets(rig, surf, sel, pi[sel], sigma, window_sigma, cfg)
            good = np.all(np.isfinite(off), axis=1) & (
                np.linalg.norm(off, axis=1) < cfg.max_offset_px
            )
            uv = uv0.copy()
            uv[sel[good]] -= off[good]
            Pn, gap, _, _ = triangulate(np.zeros(3), camera_rays(rig.camera, uv), o_p, d_p)
            # A correction must not take the point off its neighbours' surface (a spot model
            # that does not hold, e.g. a crease the quadric smoothed over): such dots stay as seen.
            allowed = np.maximum(surf.residual, cfg.crease_k * typical)
            undo = sel[good][_surface_residual(surf, Pn)[sel[good]] > allowed[sel[good]]]
            uv[undo] = uv0[undo]
            corrected[:] = False
            corrected[sel[good]] = True
            corrected[undo] = False
            crease &= ~(side & corrected)
            P, gap, _, _ = triangulate(np.zeros(3), camera_rays(rig.camera, uv), o_p, d_p)
    else:
        _, gap, _, _ = triangulate(np.zeros(3), camera_rays(rig.camera, uv), o_p, d_p)
    if len(P) and cfg.surface_tol > 0:
        # Surface check: every dot must lie within surface_tol of its neighbours' surface, its
        # own local quadric or one clean face beside it (a half-neighbourhood plane); a crease
        # dot (its spot cut, its centre no dot's, its quadric spanning two faces) only of a face.
        surf = local_quadrics(P, pi, rows, cols, cfg)
        clean = cfg.crease_k * typical_rms(P, surf)
        best = _half_plane_residual(P, pi, rows, cols, clean, cfg)
        cut = creased(P, surf, cfg)
        own = np.where(np.isfinite(surf.rms), surf.residual, np.inf)
        either = np.minimum(own, best)
        near = np.where(
            cut,
            either if cfg.crease_tol > 0 else best,
            own if cfg.strict_smooth else either,
        )
        tol = np.where(cut & (cfg.crease_tol > 0), cfg.crease_tol, cfg.surface_tol)
        rejected = np.isfinite(near) & (near > tol)
    log.debug(
        "refine_points: %d corrected (spot sigma %.2f px), %d off-surface",
        corrected.sum(),
        sigma,
        rejected.sum(),
    )
    return Refinement(P, gap, uv, camera_rays(rig.camera, uv), rejected, corrected, sigma, crease)
