"""Camera and projector rays, and closest-point triangulation between them.

The active rig is an imaging channel (camera) and a projection channel modelled as an inverse
camera (its virtual image plane holds the dot centres). Metres; OpenCV camera frame; the
projector maps camera coordinates as x_p = R @ x_c + T.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
import numpy.typing as npt

from engine.camera import undistort_points
from engine.errors import CalibrationError
from engine.types import F64, CameraModel


@dataclass(frozen=True)
class ActiveRig:
    """A camera and a dot-matrix projector (an inverse camera).

    camera/projector: CameraModel (the projector's is its virtual image plane). R, T:
    projector-from-camera (x_p = R x_c + T, T in metres). dots: (rows*cols)x2 dot centres in
    projector pixels, row-major over the matrix. dot_rows/dot_cols: the matrix size.
    Each dot's ray is its own: the dots need not lie on any grid (a grating's beams do not), so a
    rig of per-dot rays through one centre is this same model. calib_sigma_px: the calibration's
    residual scale (1 sigma, projector pixels, of a screen dot about its ray); None when unknown
    (an older rig file).
    """

    camera: CameraModel
    projector: CameraModel
    R: F64
    T: F64
    dots: F64
    dot_rows: int
    dot_cols: int
    calib_sigma_px: float | None = field(default=None, kw_only=True)

    def __post_init__(self) -> None:
        n = self.dot_rows * self.dot_cols
        if np.shape(self.dots) != (n, 2):
            raise CalibrationError(
                f"dots has shape {np.shape(self.dots)}; expected {n}x2 for a "
                f"{self.dot_rows}x{self.dot_cols} matrix"
            )
        if np.shape(self.R) != (3, 3) or np.size(self.T) != 3:
            raise CalibrationError(
                f"R must be 3x3 and T 3 values, got {np.shape(self.R)}, {np.shape(self.T)}"
            )

    @property
    def projector_centre(self) -> F64:
        """The projector's centre in the camera frame (metres)."""
        return -self.R.T @ np.ravel(self.T)

    @property
    def baseline(self) -> float:
        """Distance between the two centres (metres)."""
        return float(np.linalg.norm(self.T))

    @cached_property
    def dot_normalised(self) -> F64:
        """The dots' undistorted normalised projector coordinates (x/z, y/z), Nx2."""
        return undistort_points(self.projector, self.dots)


def normalised_to_rays(xy: npt.ArrayLike) -> F64:
    """Unit rays (Nx3) through normalised image coordinates (x/z, y/z)."""
    xy = np.asarray(xy, float).reshape(-1, 2)
    r = np.column_stack([xy, np.ones(len(xy))])
    return r / np.linalg.norm(r, axis=1, keepdims=True)


def camera_rays(camera: CameraModel, uv: npt.ArrayLike) -> F64:
    """Unit camera-frame rays through distorted camera pixels.

    Args:
        camera: the camera model. uv: Nx2 pixel positions.

    Returns:
        Nx3 unit directions (the rays start at the camera centre, the origin).
    """
    return normalised_to_rays(undistort_points(camera, uv))


def projector_rays(rig: ActiveRig, dot_index: npt.ArrayLike | None = None) -> tuple[F64, F64]:
    """Projector rays of dots, in the camera frame.

    Args:
        rig: the active rig. dot_index: indices into rig.dots (all dots when None).

    Returns:
        (origin (3,), Nx3 unit directions), both in the camera frame.
    """
    xy = rig.dot_normalised if dot_index is None else rig.dot_normalised[np.asarray(dot_index)]
    return rig.projector_centre, normalised_to_rays(xy) @ rig.R  # rows: R^T d


def triangulate(
    o1: npt.ArrayLike, d1: npt.ArrayLike, o2: npt.ArrayLike, d2: npt.ArrayLike
) -> tuple[F64, F64, F64, F64]:
    """Closest points between pairs of rays; the midpoint is the 3-D point.

    Args:
        o1, o2: origins (3 or Nx3). d1, d2: Nx3 unit directions.

    Returns:
        (points Nx3 midpoints, gap N distances between the rays at their closest points,
        s N and t N distances along ray 1 and ray 2; NaN for parallel rays).
    """
    d1 = np.asarray(d1, float).reshape(-1, 3)
    d2 = np.asarray(d2, float).reshape(-1, 3)
    o1 = np.broadcast_to(np.asarray(o1, float), d1.shape)
    o2 = np.broadcast_to(np.asarray(o2, float), d2.shape)
    w = o1 - o2
    b = np.einsum("ij,ij->i", d1, d2)
    d = np.einsum("ij,ij->i", d1, w)
    e = np.einsum("ij,ij->i", d2, w)
    den = 1.0 - b * b
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (b * e - d) / den
        t = (e - b * d) / den
    bad = den < 1e-14
    s[bad] = np.nan
    t[bad] = np.nan
    p1 = o1 + s[:, None] * d1
    p2 = o2 + t[:, None] * d2
    return 0.5 * (p1 + p2), np.linalg.norm(p1 - p2, axis=1), s, t


def intersect_plane(o: npt.ArrayLike, d: npt.ArrayLike, normal: npt.ArrayLike, dist: float) -> F64:
    """Points where rays meet the plane normal . X = dist (NaN where parallel or behind).

    Args:
        o: ray origin(s) (3 or Nx3). d: Nx3 directions. normal: the plane's unit normal.
        dist: the plane's offset along the normal.

    Returns:
        Nx3 points.
    """
    d = np.asarray(d, float).reshape(-1, 3)
    o = np.broadcast_to(np.asarray(o, float), d.shape)
    n = np.asarray(normal, float)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (dist - o @ n) / (d @ n)
    t[~(t > 0)] = np.nan
    return o + t[:, None] * d
