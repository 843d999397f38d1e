"""Planes refitted with the dots whose spot falls across a crease (a piecewise-planar spot model).

`fitting.fit_planes` leaves out a dot whose projector spot reaches across the line where two
found planes meet: the spot falls on both faces, and its centre is biased along the epipolar
line, millimetres along its ray on a face seen obliquely. That bias is not noise: it follows from
the two faces' geometry. Here the spot (a Gaussian of the scan's spot sigma in the projector's
image plane) is cast onto the fitted faces (each face is its plane on the side of every other
non-parallel plane where its inliers lie; along each ray the first face counts; samples the
camera does not see, behind another face, drop out), imaged with Lambert's cosine, 1/d^2 from
the projector and the camera area each sample covers, and the same Gaussian-windowed centre of
gravity as extraction takes of it. Each plane that such dots touch is then refitted in turn, the
others held: its own kept points (their image positions, along their epipolar lines) and the
crease dots' observed centres against the model's (Huber), by Nelder-Mead over its two tilts
and its offset. On the step target seen 10 deg from edge-on, the riser keeps about 25 dots of
its own; its crease dots add about 15 more and hold most of what the riser's tilt can be known
from (the bench's Cramer-Rao bounds).

Metres; OpenCV camera frame; x_p = R x_c + T.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy.optimize import minimize

from engine.active.rays import ActiveRig, camera_rays, normalised_to_rays, triangulate
from engine.active.refine import windowed_centres
from engine.camera import project_distorted, undistort_points
from engine.config import CreaseConfig
from engine.geometry.fitting import (
    _PARALLEL_DEG,
    PlaneFit,
    perpendicular_basis,
    plane_tilt,
    robust_sigma,
)
from engine.types import F64

_STEP_PX = 0.05  # projector pixels: the finite step of each sample's camera-area Jacobian
_WINDOW_ITERATIONS = 15


@dataclass(frozen=True)
class CreaseRefit:
    """Result of `refit_planes`: the planes (inliers unchanged), the crease dots used (mask over
    the points), how many touch each plane, and the points with the crease dots' re-triangulated
    from their observed centres less the bias the model gives them on the refitted faces."""

    planes: list[PlaneFit]
    crease_dots: npt.NDArray[np.bool_]
    per_plane: list[int]
    points: F64


def _sides(planes: list[PlaneFit], P: F64) -> dict[tuple[int, int], float]:
    """(i, j) -> the side of plane j where plane i's inliers lie, for non-parallel pairs."""
    out = {}
    for i, f in enumerate(planes):
        for j, g in enumerate(planes):
            if j != i and plane_tilt(f, g) >= _PARALLEL_DEG and f.inliers.any():
                out[(i, j)] = float(np.sign(np.median(P[f.inliers] @ g.normal - g.d)))
    return out


def _first_face(
    normals: list[F64], ds: list[float], sides: dict, o: F64, d: F64
) -> tuple[F64, npt.NDArray[np.int64]]:
    """Ray parameter and face of the first face hit by each ray o + t d (inf, -1: none)."""
    best = np.full(len(d), np.inf)
    face = np.full(len(d), -1, np.int64)
    for k, (n, dk) in enumerate(zip(normals, ds, strict=True)):
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (dk - o @ n) / (d @ n)
            X = o + t[:, None] * d
        ok = np.isfinite(t) & (t > 1e-9)
        for (i, j), s in sides.items():
            if i == k:
                ok &= np.sign(X @ normals[j] - ds[j]) == s
        take = ok & (t < best)
        best[take] = t[take]
        face[take] = k
    return best, face


class _SpotModel:
    """The spot samples of a set of dots, cast onto a set of faces on demand.

    rig: the rig. window: the centre window (camera px). g: S sample weights of the spot. d:
    the samples' projector rays and those of their steps in u and v (3 arrays of (M*S)x3, dot
    by dot; fixed: only the faces move).
    """

    def __init__(self, rig: ActiveRig, window: float, g: F64, d: list[F64]) -> None:
        self.rig, self.window, self.g, self.k, self.d = rig, window, g, len(g), d

    @classmethod
    def cast(
        cls,
        rig: ActiveRig,
        proj_index: npt.ArrayLike,
        sigma: float,
        window: float,
        cfg: CreaseConfig,
    ) -> _SpotModel:
        """The model of dots proj_index: their spots (sigma, projector px) sampled."""
        n = cfg.samples | 1
        g = np.linspace(-cfg.extent, cfg.extent, n) * sigma
        du, dv = np.meshgrid(g, g)
        off = np.column_stack([du.ravel(), dv.ravel()])
        puv = (rig.dots[np.asarray(proj_index, np.int64)][:, None, :] + off[None]).reshape(-1, 2)
        d = [
            normalised_to_rays(undistort_points(rig.projector, puv + e)) @ rig.R
            for e in ([0, 0], [_STEP_PX, 0], [0, _STEP_PX])
        ]
        return cls(rig, window, np.exp(-np.sum(off**2, axis=1) / (2 * sigma**2)), d)

    def subset(self, keep: npt.NDArray[np.bool_]) -> _SpotModel:
        """The model of the dots `keep` (mask over this model's dots), without casting again."""
        d = [r.reshape(-1, self.k, 3)[keep].reshape(-1, 3) for r in self.d]
        return _SpotModel(self.rig, self.window, self.g, d)

    def centres(
        self, normals: list[F64], ds: list[float], sides: dict
    ) -> tuple[F64, np.ndarray, F64]:
        """Model windowed centres (Mx2 camera px, NaN where the dot's own ray hits no face),
        each dot's faces touched by its spot (MxF bool, samples above 5 % of the peak) and the
        image of its own ray's hit (Mx2)."""
        o = self.rig.projector_centre
        t, face = _first_face(normals, ds, sides, o, self.d[0])
        hit = np.isfinite(t)
        X = o + np.where(hit, t, 0)[:, None] * self.d[0]
        # Camera visibility: no face between the camera and the sample.
        dist = np.linalg.norm(X, axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            tc, _ = _first_face(normals, ds, sides, np.zeros(3), X / dist[:, None])
        seen = hit & (tc > dist * (1 - 1e-6))
        n = np.array(normals)[np.maximum(face, 0)]
        dk = np.array(ds)[np.maximum(face, 0)]
        Q = [X]
        for d in self.d[1:]:  # the steps' hits on the sample's own face
            with np.errstate(divide="ignore", invalid="ignore"):
                tt = (dk - o @ n.T) / np.einsum("ij,ij->i", d, n)
            Q.append(o + tt[:, None] * d)
        u0, u1, u2 = (project_distorted(self.rig.camera, q) for q in Q)
        J1, J2 = (u1 - u0) / _STEP_PX, (u2 - u0) / _STEP_PX
        area = np.abs(J1[:, 0] * J2[:, 1] - J1[:, 1] * J2[:, 0])
        to_p = o - X
        dp = np.linalg.norm(to_p, axis=1)
        lam = np.abs(np.einsum("ij,ij->i", to_p, n)) / dp**3  # Lambert cos / d^2
        m = len(t) // self.k
        w = np.where(seen, np.tile(self.g, m) * lam * area, 0.0).reshape(m, self.k)
        w = np.nan_to_num(w)
        u = np.nan_to_num(u0).reshape(m, self.k, 2)
        c = windowed_centres(w, u, self.window, _WINDOW_ITERATIONS)
        centre_hit = hit.reshape(m, self.k)[:, self.k // 2]
        c[~centre_hit | (w.sum(axis=1) <= 0)] = np.nan
        strong = (hit & (np.tile(self.g, m) > 0.05)).reshape(m, self.k)
        fk = face.reshape(m, self.k)
        touched = np.stack([np.any(strong & (fk == k), axis=1) for k in range(len(normals))], 1)
        return c, touched, u[:, self.k // 2]


def refit_planes(
    rig: ActiveRig,
    planes: list[PlaneFit],
    points: npt.ArrayLike,
    proj_index: npt.ArrayLike,
    cam_uv: npt.ArrayLike,
    spot_sigma_px: float,
    window_sigma_px: float,
    cfg: CreaseConfig | None = None,
) -> CreaseRefit:
    """Refit planes with the dots whose spot falls across a crease between them.

    Args:
        rig: the active rig. planes: `fitting.fit_planes` fits of `points` (with its spot test:
            their inliers are the dots clear of creases). points: Nx3 the scan's matched points.
        proj_index: N their projector dots. cam_uv: Nx2 their observed camera centres (before
            any shape correction). spot_sigma_px: the scan's projector spot sigma.
        window_sigma_px: the extraction's centre window (camera px).
        cfg: parameters.

    Returns:
        The CreaseRefit (planes in the input order).
    """
    cfg = cfg or CreaseConfig()
    P = np.asarray(points, float).reshape(-1, 3)
    pi = np.asarray(proj_index, np.int64)
    uv = np.asarray(cam_uv, float).reshape(-1, 2)
    out = list(planes)
    none = CreaseRefit(out, np.zeros(len(P), bool), [0] * len(planes), P.copy())
    sides = _sides(planes, P)
    if not sides or not np.isfinite(spot_sigma_px) or spot_sigma_px <= 0:
        return none
    used = np.zeros(len(P), bool)
    for f in planes:
        used |= f.inliers
    cand = np.flatnonzero(~used & np.all(np.isfinite(P), axis=1))
    if not len(cand):
        return none
    normals, ds = [f.normal for f in planes], [f.d for f in planes]
    model = _SpotModel.cast(rig, pi[cand], spot_sigma_px, window_sigma_px, cfg)
    c0, touched, _ = model.centres(normals, ds, sides)
    crease = np.isfinite(c0[:, 0]) & (touched.sum(axis=1) >= 2)
    cand, touched, model = cand[crease], touched[crease], model.subset(crease)
    # Epipolar directions: the image motion of each point along its projector ray.
    o = rig.projector_centre
    dirs = normalised_to_rays(rig.dot_normalised[pi]) @ rig.R
    uv_pt = project_distorted(rig.camera, P)
    e = project_distorted(rig.camera, P + 1e-5 * dirs) - uv_pt
    e /= np.maximum(np.linalg.norm(e, axis=1, keepdims=True), 1e-300)
    count = [int(touched[:, k].sum()) for k in range(len(planes))]
    sc = cfg.sigma_crease_px
    for k in sorted(range(len(planes)), key=lambda q: planes[q].inliers.sum()):
        own = np.flatnonzero(planes[k].inliers)
        if len(own) < 3 or count[k] < max(cfg.min_dots, cfg.min_fraction * len(own)):
            continue
        mine, spots_k = cand[touched[:, k]], model.subset(touched[:, k])
        b1, b2 = perpendicular_basis(out[k].normal)
        cen = P[own].mean(axis=0)

        def plane(x, k=k, b1=b1, b2=b2, cen=cen):
            n = out[k].normal + 1e-3 * (x[0] * b1 + x[1] * b2)
            n = n / np.linalg.norm(n)
            return n, float(n @ cen + 1e-5 * x[2])

        def residuals(x, k=k, own=own, mine=mine, plane=plane, spots_k=spots_k):
            n, d = plane(x)
            t = (d - o @ n) / (dirs[own] @ n)
            rk = np.einsum(
                "ij,ij->i",
                project_distorted(rig.camera, o + t[:, None] * dirs[own]) - uv_pt[own],
                e[own],
            )
            ns, dd = list(normals), list(ds)
            ns[k], dd[k] = n, d
            c, _, _ = spots_k.centres(ns, dd, sides)
            return rk, np.einsum("ij,ij->i", c - uv[mine], e[mine])

        rk0, _ = residuals(np.zeros(3))
        sk = max(robust_sigma(rk0), 1e-3)

        def cost(x, residuals=residuals, sk=sk):
            rk, rc = residuals(x)
            z = np.abs(np.nan_to_num(rc, nan=10 * sc)) / sc
            return 0.5 * np.sum((rk / sk) ** 2) + np.sum(np.where(z < 2, 0.5 * z**2, 2 * z - 2))

        best = None
        for a, b in cfg.starts:
            # A simplex of 2 mrad and 20 um: the cost is rough on a smaller scale (samples
            # change faces), and Nelder-Mead's default simplex about zero is far smaller.
            x0 = np.array([a, b, 0.0])
            simplex = np.vstack([x0, x0 + np.diag([2.0, 2.0, 2.0])])
            opts = {"xatol": 0.05, "fatol": 0.01, "maxiter": 400, "initial_simplex": simplex}
            r = minimize(cost, x0, method="Nelder-Mead", options=opts)
            if best is None or r.fun < best.fun:
                best = r
        n, d = plane(best.x)
        if np.degrees(np.arccos(min(1.0, abs(n @ out[k].normal)))) > cfg.max_change_deg:
            continue
        if d < 0:
            n, d = -n, -d
        res = P[own] @ n - d
        out[k] = PlaneFit(
            n, d, float(np.sqrt(np.mean(res**2))), float(np.max(np.abs(res))), planes[k].inliers
        )
        normals[k], ds[k] = out[k].normal, out[k].d
    # The crease dots' points, re-triangulated from their centres less the modelled bias.
    Pc = P.copy()
    if len(cand):
        c, _, ray = model.centres(normals, ds, sides)
        good = np.isfinite(c[:, 0])
        X, _, _, _ = triangulate(
            np.zeros(3), camera_rays(rig.camera, uv[cand] - (c - ray)), o, dirs[cand]
        )
        Pc[cand[good]] = X[good]
    mask = np.zeros(len(P), bool)
    mask[cand] = True
    return CreaseRefit(out, mask, count, Pc)
