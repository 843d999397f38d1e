"""The general ray model of a fringe rig: every camera pixel and every projector pixel is a 3-D ray.

A `RayField` holds one device's rays as four smooth fields over its pixel grid: the ray's crossing
(ox, oy) of the plane z = 0 and its slopes (sx, sy), direction (sx, sy, 1) normalised. Each field is
a tensor-product cubic B-spline on uniform knots (a few hundred coefficients, not a table of
noise). The model is linear in its coefficients: a 3-D point X seen at pixel (u, v) gives
X.x = ox + sx X.z and X.y = oy + sy X.z, so fitting it is linear least squares.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
import numpy.typing as npt
import scipy.sparse as sp

from engine.errors import CalibrationError

FIELDS = ("ox", "oy", "sx", "sy")


def bspline_basis(x: npt.ArrayLike, lo: float, hi: float, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Uniform cubic B-spline basis on [lo, hi] cut into n intervals (n + 3 functions).

    The knots run on past both ends at the same spacing, so every function is the same shifted
    cubic and points outside [lo, hi] are extrapolated by the end intervals' polynomials.

    Args:
        x: coordinates (any shape). lo, hi: the domain. n: intervals.

    Returns:
        (first, w): per point the index of its first non-zero function (x.shape, int) and the four
        non-zero values (x.shape + (4,)), functions first .. first + 3.
    """
    h = (hi - lo) / n
    s = (np.asarray(x, dtype=np.float64) - lo) / h
    first = np.clip(np.floor(s), 0, n - 1).astype(np.intp)
    t = s - first
    t2 = t * t
    t3 = t2 * t
    w = (
        np.stack([(1 - t) ** 3, 3 * t3 - 6 * t2 + 4, -3 * t3 + 3 * t2 + 3 * t + 1, t3], axis=-1)
        / 6.0
    )
    return first, w


def _dense_basis(x: np.ndarray, lo: float, hi: float, n: int) -> np.ndarray:
    """The basis as a dense (len(x), n + 3) matrix."""
    first, w = bspline_basis(x, lo, hi, n)
    out = np.zeros((len(x), n + 3))
    for j in range(4):
        out[np.arange(len(x)), first + j] = w[:, j]
    return out


def _second_differences(n: int) -> sp.csr_matrix:
    """(n - 2) x n second-difference operator."""
    if n < 3:
        return sp.csr_matrix((0, n))
    return sp.diags([1.0, -2.0, 1.0], [0, 1, 2], shape=(n - 2, n), format="csr")


@dataclass(frozen=True, eq=False)
class RayField:
    """Rays of one device's pixels (u, v) (integers at pixel centres): ray(u, v) = o + t d with o on
    the plane z = 0 and d = (sx, sy, 1) normalised; ox, oy in metres, sx, sy unitless.

    coef has shape (ky + 3, kx + 3, 4): the B-spline coefficients of (ox, oy, sx, sy) over rows (v)
    then columns (u); the domain is [-0.5, width - 0.5] x [-0.5, height - 0.5].
    """

    width: int
    height: int
    knots: tuple[int, int]
    coef: np.ndarray = field(repr=False)

    def __post_init__(self) -> None:
        kx, ky = self.knots
        if self.coef.shape != (ky + 3, kx + 3, 4):
            raise CalibrationError(
                f"ray field coefficients of shape {self.coef.shape}: expected {(ky + 3, kx + 3, 4)}"
            )

    @cached_property
    def _grid(self) -> np.ndarray:
        """The fields at every pixel centre, (4, height * width) float32 (sub-nanometre here)."""
        kx, ky = self.knots
        bu = _dense_basis(np.arange(self.width), -0.5, self.width - 0.5, kx)
        bv = _dense_basis(np.arange(self.height), -0.5, self.height - 0.5, ky)
        g = np.einsum("va,abk,ub->kvu", bv, self.coef, bu, optimize=True)  # two matmuls
        return np.ascontiguousarray(g.reshape(4, -1), dtype=np.float32)

    def values(self, u: npt.ArrayLike, v: npt.ArrayLike) -> np.ndarray:
        """The fields (ox, oy, sx, sy) at pixels (u, v): array of shape u.shape + (4,).

        Exact at pixel centres; between them interpolated bilinearly from the pixel grid (the
        fields are cubics over ~100 pixels, so the difference is far below a nanometre); outside
        the grid extrapolated linearly from its edge.
        """
        u, v = np.broadcast_arrays(np.asarray(u, np.float64), np.asarray(v, np.float64))
        shape = u.shape
        u, v = u.ravel(), v.ravel()
        iu = np.clip(np.floor(u), 0, max(self.width - 2, 0)).astype(np.intp)
        iv = np.clip(np.floor(v), 0, max(self.height - 2, 0)).astype(np.intp)
        fu, fv = u - iu, v - iv
        du = 1 if self.width > 1 else 0
        dv = self.width if self.height > 1 else 0
        i00 = iv * self.width + iu
        out = np.empty((u.size, 4))
        for k, g in enumerate(self._grid):
            a = np.take(g, i00) * (1 - fu) + np.take(g, i00 + du) * fu
            b = np.take(g, i00 + dv) * (1 - fu) + np.take(g, i00 + dv + du) * fu
            out[:, k] = a + (b - a) * fv
        return out.reshape(shape + (4,))

    def rays(self, u: npt.ArrayLike, v: npt.ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        """Rays of pixels (u, v) (arrays of one shape, N points).

        Returns:
            (origins, dirs): (N, 3) origins on z = 0 (metres) and (N, 3) unit directions (+z).
        """
        f = self.values(u, v).reshape(-1, 4)
        origins = np.column_stack([f[:, 0], f[:, 1], np.zeros(len(f))])
        dirs = np.column_stack([f[:, 2], f[:, 3], np.ones(len(f))])
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        return origins, dirs

    def at_z(self, u: npt.ArrayLike, v: npt.ArrayLike, z: npt.ArrayLike) -> np.ndarray:
        """Where the rays of pixels (u, v) cross the heights z: (N, 3) points (metres)."""
        f = self.values(u, v).reshape(-1, 4)
        z = np.broadcast_to(np.asarray(z, np.float64).ravel(), (len(f),))
        return np.column_stack([f[:, 0] + f[:, 2] * z, f[:, 1] + f[:, 3] * z, z])

    @classmethod
    def fit(
        cls,
        u: npt.ArrayLike,
        v: npt.ArrayLike,
        points: npt.ArrayLike,
        width: int,
        height: int,
        knots: tuple[int, int],
        smoothing: float,
        weights: npt.ArrayLike | None = None,
    ) -> RayField:
        """Least-squares ray field through 3-D points seen at pixels (u, v) (see `RayDesign`).

        Args:
            u, v: (N,) pixel coordinates. points: (N, 3) metres. width, height: the pixel grid.
            knots: B-spline intervals (across u, across v). smoothing: penalty weight (>= 0).
            weights: (N,) >= 0, or None for equal weights.

        Returns:
            The fitted RayField.
        """
        return RayDesign(u, v, width, height, knots).fit(points, smoothing, weights)

    def to_dict(self) -> dict:
        """JSON-able: sizes, knots and the coefficients per field (rows v, columns u)."""
        return {
            "width": self.width,
            "height": self.height,
            "knots": list(self.knots),
            **{name: self.coef[:, :, i].tolist() for i, name in enumerate(FIELDS)},
        }

    @classmethod
    def from_dict(cls, d: dict) -> RayField:
        """Inverse of to_dict; CalibrationError names what is missing or malformed."""
        try:
            width, height = int(d["width"]), int(d["height"])
            kx, ky = (int(k) for k in d["knots"])
            coef = np.stack([np.asarray(d[name], np.float64) for name in FIELDS], axis=-1)
        except (KeyError, TypeError, ValueError) as e:
            raise CalibrationError(
                f"ray field: expected width, height, knots and {', '.join(FIELDS)} ({e})"
            ) from None
        if width < 1 or height < 1:
            raise CalibrationError(f"ray field of size {width}x{height}: expected positive")
        if not np.isfinite(coef).all():
            raise CalibrationError("ray field: coefficients not finite")
        return cls(width, height, (kx, ky), coef)


@dataclass(frozen=True, eq=False)
class FringeRig:
    """A calibrated fringe rig, world frame = the target's frame in pose0, metres."""

    cameras: tuple[RayField, ...]
    projector: RayField
    parametric: dict
    residuals_um: dict
    poses: list[np.ndarray]


class RayDesign:
    """The fixed part of fitting ray fields to points seen at pixels (u, v): the B-spline design
    matrix and the curvature penalty, built once and reused while the points move (pose
    refinement refits the same pixels many times).

    `fit` minimises sum_i w_i |(X_i.x - ox - sx X_i.z, X_i.y - oy - sy X_i.z)|^2 / sum_i w_i plus
    `smoothing` times the squared second differences of the coefficients along both grid axes
    (ox, oy in metres; sx, sy scaled by the points' depth spread, so in metres too). The penalty
    carries the fields smoothly over pixels without points.
    """

    def __init__(
        self, u: npt.ArrayLike, v: npt.ArrayLike, width: int, height: int, knots: tuple[int, int]
    ):
        self.u = np.asarray(u, np.float64).ravel()
        self.v = np.asarray(v, np.float64).ravel()
        self.width, self.height = int(width), int(height)
        kx, ky = int(knots[0]), int(knots[1])
        if len(self.u) != len(self.v):
            raise CalibrationError(
                f"ray fit: {len(self.u)} u, {len(self.v)} v: expected equal counts"
            )
        if kx < 1 or ky < 1:
            raise CalibrationError(f"ray fit: knots {knots}: expected at least 1 interval each")
        self.knots = (kx, ky)
        nu, nv = kx + 3, ky + 3
        self.finite = np.isfinite(self.u) & np.isfinite(self.v)
        u, v = np.where(self.finite, self.u, 0.0), np.where(self.finite, self.v, 0.0)
        # row-wise Kronecker product of the two axes' bases: (N, nv * nu), 16 non-zeros a row
        iu, wu = bspline_basis(u, -0.5, width - 0.5, kx)
        iv, wv = bspline_basis(v, -0.5, height - 0.5, ky)
        n = len(u)
        cols = (
            (iv[:, None, None] + np.arange(4)[None, :, None]) * nu
            + iu[:, None, None]
            + np.arange(4)[None, None, :]
        ).reshape(n, 16)
        vals = (wv[:, :, None] * wu[:, None, :]).reshape(n, 16)
        rows = np.repeat(np.arange(n), 16)
        self.B = sp.csr_matrix((vals.ravel(), (rows, cols.ravel())), shape=(n, nu * nv))
        # second differences along u and along v of each field's coefficient grid
        D = sp.vstack(
            [
                sp.kron(sp.identity(nv), _second_differences(nu)),
                sp.kron(_second_differences(nv), sp.identity(nu)),
            ]
        )
        self.P = (D.T @ D).toarray()

    def values(self, field: RayField) -> np.ndarray:
        """A field's (ox, oy, sx, sy) at this design's pixels, (N, 4), from its B-splines."""
        return self.B @ field.coef.reshape(-1, 4)

    def fit(
        self, points: npt.ArrayLike, smoothing: float, weights: npt.ArrayLike | None = None
    ) -> RayField:
        """The ray field through `points` (N, 3) seen at this design's pixels; weights (N,) >= 0
        (0 leaves a point out), None for equal weights."""
        X = np.asarray(points, np.float64).reshape(-1, 3)
        n = len(self.u)
        w = np.ones(n) if weights is None else np.asarray(weights, np.float64).ravel()
        if not (len(X) == len(w) == n):
            raise CalibrationError(
                f"ray fit: {n} pixels, {len(X)} points, {len(w)} weights: expected equal counts"
            )
        kx, ky = self.knots
        nu, nv = kx + 3, ky + 3
        w = np.where(self.finite & np.isfinite(X).all(axis=1) & (w > 0), w, 0.0)
        X = np.where(w[:, None] > 0, X, 0.0)
        if np.count_nonzero(w) < 3 * nu * nv:
            raise CalibrationError(
                f"ray fit: {np.count_nonzero(w)} points for a {kx} x {ky} interval field: "
                f"expected at least {3 * nu * nv}"
            )
        # the depth is centred and scaled so both unknown blocks are metres and well conditioned
        z0 = float(np.average(X[:, 2], weights=w))
        zs = float(np.sqrt(np.average((X[:, 2] - z0) ** 2, weights=w)))
        if zs <= 1e-9:
            raise CalibrationError("ray fit: all points at one depth; rays need 2 or more depths")
        zeta = (X[:, 2] - z0) / zs
        A = sp.hstack([self.B, self.B.multiply(zeta[:, None])], format="csr")
        AtW = A.T.multiply((w / w.sum())[None, :]).tocsr()
        N = (AtW @ A).toarray() + smoothing * np.kron(np.eye(2), self.P)
        sol = np.linalg.solve(N, AtW @ X[:, :2])
        offset, slope = sol[: nu * nv], sol[nu * nv :] / zs
        coef = np.concatenate([offset - slope * z0, slope], axis=1)  # crossings of z = 0
        return RayField(self.width, self.height, (kx, ky), coef.reshape(nv, nu, 4))
