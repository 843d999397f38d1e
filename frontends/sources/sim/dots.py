"""Simulated active-stereo endoscope: an imaging channel and a dot-matrix projector 2 mm apart.

The rig follows the published miniaturised 3-D endoscope: both channels have a 50 deg full view
and strong wide-angle (barrel) radial distortion; the camera is 768x576; the projector casts a
32x32 dot matrix (a quarter of a 64x64 grating's output, whose 0.145 deg pitch the projection
optics magnify so that the matrix spans about 35 deg) into a dark field, turned by 11 deg against
the baseline (3-12 deg selectable). The beam model is selectable (BEAMS):
- "grid": the dots lie on an ideal grid in the projector's distorted virtual image plane
  (512x512 px), i.e. an ideal pixel grid seen through the projection lens's distortion;
- "equal_angle": a grating spreading its beams at equal angles, x/z = tan(i da), y/z = tan(j da);
- "direction_cosine": a diffraction grating's equal direction-cosine steps, dx = i s, dy = j s,
  dz = sqrt(1 - dx^2 - dy^2);
the two grating models optionally with the projection lens's radial distortion on top (the
beams enter the lens at those directions and leave it distorted). Each model's step is set so
that the matrix spans 35 deg as it leaves the projector.

Rendering is analytic ray casting: each camera pixel (2x2 supersampled) is unprojected through
the true distorted camera, hits the first target primitive (finite planes, cylinders), is tested
for visibility from the projector (shadows), projected into the projector's distorted image
plane and lit by the nearest dot's Gaussian spot. Radiometry: uneven dot brightness (x0.55..1),
Lambert cos(incidence) and 1/d^2 fall-off (weaker far dots), optical blur, dark-field offset,
a few stray specular glints, shot + read noise. Also renders checkerboards on the translation
stage (the camera calibration) and plain screens at stage distances (the projector calibration).

Conventions: metres, OpenCV camera frame (x right, y down, z forward); the projector maps
camera coordinates as x_p = R @ x_c + T; the stage frame is the checkerboard's frame (first inner
corner at the origin, x along the columns, y along the rows, z along the stage); T_stage_cam maps
camera coordinates to stage coordinates.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import cv2
import numpy as np
import numpy.typing as npt
from scipy.optimize import brentq
from scipy.spatial import cKDTree

from engine.active.rays import ActiveRig
from engine.calib.calibrate import Board, chessboard_shade
from engine.camera import undistort_points
from engine.geometry.rays import subsample_rays
from engine.types import F64, CameraModel

MM = 1e-3
CAMERA_SIZE = (768, 576)
PROJECTOR_SIZE = (512, 512)
FULL_VIEW_DEG = 50.0
BASELINE = 2.0 * MM
DOT_ROWS = DOT_COLS = 32
GRATING_PITCH_DEG = 0.145
MATRIX_SPAN_DEG = 35.0
GRID_ANGLE_DEG = 11.0
BEAMS = ("grid", "equal_angle", "direction_cosine")
STAGE_Z_CAMERA = (19.75 * MM, 24.75 * MM)
STAGE_Z_SCREENS = tuple(z * MM for z in (16.0, 22.0, 28.0, 34.0, 40.0, 46.0))
BOARD = (15, 11)  # inner corners (cols, rows)
SQUARE = 0.9 * MM


def _rot(axis: str, deg: float) -> F64:
    """Rotation matrix about a coordinate axis by deg degrees."""
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    if axis == "x":
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    if axis == "y":
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _focal_for_view(half_width_px: float, k1: float, k2: float) -> float:
    """Focal length (px) putting the image edge at half the full view after radial distortion."""
    t = np.tan(np.radians(FULL_VIEW_DEG / 2))
    return half_width_px / (t * (1 + k1 * t**2 + k2 * t**4))


@dataclass(frozen=True)
class DotRig(ActiveRig):
    """The simulator's true rig: an ActiveRig (camera, projector, R, T, dots) plus what only the
    simulation knows. T_stage_cam: the camera's pose in the stage frame. dot_gain: per-dot
    brightness factor. grid_angle_deg: the grid's turn against the baseline. grid_pitch_px: the
    ideal grid's pitch in the projector image ("grid"), the grating's step otherwise (radians of
    angle for "equal_angle", of direction cosine for "direction_cosine"). beams: the beam model.
    """

    T_stage_cam: F64
    dot_gain: F64
    grid_angle_deg: float
    grid_pitch_px: float
    beams: str = "grid"


def _grating_xy(beams: str, step: float, rows: int, cols: int, angle_deg: float) -> F64:
    """Normalised directions (x/z, y/z) of a grating's beams, row-major, turned by angle_deg
    about the projector axis: equal angles (tan(i da), tan(j da)) or equal direction-cosine
    steps (i s, j s, sqrt(1 - (i s)^2 - (j s)^2))."""
    jj, ii = np.mgrid[0:rows, 0:cols]
    i, j = (ii.ravel() - (cols - 1) / 2) * step, (jj.ravel() - (rows - 1) / 2) * step
    if beams == "equal_angle":
        d = np.column_stack([np.tan(i), np.tan(j), np.ones_like(i)])
    else:
        d = np.column_stack([i, j, np.sqrt(1 - i**2 - j**2)])
    d = d @ _rot("z", angle_deg).T
    return d[:, :2] / d[:, 2:]


def _ray_xy(cam: CameraModel, xy: F64) -> F64:
    """Normalised directions of the rays leaving a lens whose virtual image points are K [xy 1]
    (the lens's distortion applied on top of the beams entering it)."""
    return undistort_points(cam, np.asarray(xy) * [cam.fx, cam.fy] + [cam.cx, cam.cy])


def default_rig(
    seed: int = 0,
    beams: str = "grid",
    grid_angle_deg: float = GRID_ANGLE_DEG,
    distortion: bool = True,
) -> DotRig:
    """The simulated endoscope with its true parameters.

    Args:
        seed: random seed for the per-dot brightness.
        beams: the beam model (BEAMS): "grid" (an ideal pixel grid through the distorted
            projector image), "equal_angle" or "direction_cosine" (a grating's beams).
        grid_angle_deg: the dot grid's turn against the baseline.
        distortion: the grating models' beams pass the projection lens's radial distortion
            (without it the projector is distortion-free); "grid" always has it.

    Returns:
        The DotRig.

    Raises:
        ValueError: an unknown beam model.
    """
    if beams not in BEAMS:
        raise ValueError(f"beams {beams!r}: expected one of {', '.join(BEAMS)}")
    w, h = CAMERA_SIZE
    kc = (-0.32, 0.12)
    fc = _focal_for_view(w / 2, *kc)
    camera = CameraModel(
        K=np.array([[fc, 0, w / 2 - 0.5 + 2.5], [0, fc, h / 2 - 0.5 - 1.8], [0, 0, 1]]),
        D=np.array([kc[0], kc[1], 0.0, 0.0, 0.0]),
        width=w,
        height=h,
    )
    pw, ph = PROJECTOR_SIZE
    kp = (-0.28, 0.10) if distortion or beams == "grid" else (0.0, 0.0)
    fp = _focal_for_view(pw / 2, *kp)
    projector = CameraModel(
        K=np.array([[fp, 0, pw / 2 - 0.5 + 3.0], [0, fp, ph / 2 - 0.5 - 2.0], [0, 0, 1]]),
        D=np.array([kp[0], kp[1], 0.0, 0.0, 0.0]),
        width=pw,
        height=ph,
    )
    t = np.tan(np.radians(MATRIX_SPAN_DEG / 2))
    if beams == "grid":
        # Grid pitch: the matrix's outer dots at +-span/2 through the distorted projector optics.
        half = fp * t * (1 + kp[0] * t**2 + kp[1] * t**4)
        pitch = half / ((DOT_COLS - 1) / 2)
        jj, ii = np.mgrid[0:DOT_ROWS, 0:DOT_COLS]
        g = np.stack([ii - (DOT_COLS - 1) / 2, jj - (DOT_ROWS - 1) / 2], -1).reshape(-1, 2) * pitch
        dots = g @ _rot("z", grid_angle_deg)[:2, :2].T + np.array([pw / 2 - 0.5, ph / 2 - 0.5])
    else:
        # Grating step: the middle row's outer beam leaves the lens at span/2 off its axis.
        def outer(step: float) -> float:
            xy = _grating_xy(beams, step, 1, DOT_COLS, 0.0)[-1:]
            return float(np.hypot(*_ray_xy(projector, xy)[0]) - t)

        pitch = brentq(outer, 1e-4, 0.03)
        xy = _grating_xy(beams, pitch, DOT_ROWS, DOT_COLS, grid_angle_deg)
        dots = xy * [fp, fp] + projector.K[:2, 2]
    # Projector 2 mm to the right of the camera, toed in to meet its axis at ~30 mm, slightly
    # rolled and tilted.
    R = _rot("z", 0.4) @ _rot("x", 0.3) @ _rot("y", 3.8)
    c_p = np.array([BASELINE, 0.02 * MM, 0.05 * MM])
    T = -R @ c_p
    # Camera on the stage: looking along +z, tilted by a few degrees, centred on the board.
    T_stage_cam = np.eye(4)
    T_stage_cam[:3, :3] = _rot("y", 4.0) @ _rot("x", -3.0)
    T_stage_cam[:3, 3] = [(BOARD[0] - 1) * SQUARE / 2, (BOARD[1] - 1) * SQUARE / 2, 0.0]
    rng = np.random.default_rng(seed)
    return DotRig(
        camera=camera,
        projector=projector,
        R=R,
        T=T,
        dots=dots,
        dot_rows=DOT_ROWS,
        dot_cols=DOT_COLS,
        T_stage_cam=T_stage_cam,
        dot_gain=rng.uniform(0.55, 1.0, DOT_ROWS * DOT_COLS),
        grid_angle_deg=float(grid_angle_deg),
        grid_pitch_px=float(pitch),
        beams=beams,
    )


# ----------------------------------------------------------------------------- targets


@dataclass(frozen=True)
class Rect:
    """A finite plane: centre, unit normal, in-plane unit axes u, v and half sizes (metres)."""

    centre: F64
    normal: F64
    u: F64
    v: F64
    half_u: float
    half_v: float


@dataclass(frozen=True)
class Cylinder:
    """A cylinder: a point on the axis, unit axis direction, radius, half length (metres)."""

    centre: F64
    axis: F64
    radius: float
    half_length: float


Primitive = Rect | Cylinder


@dataclass(frozen=True)
class Target:
    """A target scene in the camera frame with its ground truth description."""

    name: str
    primitives: tuple[Primitive, ...]
    truth: dict = field(default_factory=dict)


def _rect(centre, normal, u, half_u, half_v) -> Rect:
    n = np.asarray(normal, float) / np.linalg.norm(normal)
    u = np.asarray(u, float)
    u = u - n * (u @ n)
    u /= np.linalg.norm(u)
    return Rect(np.asarray(centre, float), n, u, np.cross(n, u), half_u, half_v)


def plane_target(distance: float, tilt_deg: tuple[float, float] = (6.0, -4.0)) -> Target:
    """A flat plane crossing the optical axis at `distance` (metres), tilted about x and y.

    Returns:
        Target with truth {normal, d} (points X on the plane satisfy normal . X = d, d > 0).
    """
    n = _rot("y", tilt_deg[1]) @ _rot("x", tilt_deg[0]) @ np.array([0.0, 0.0, -1.0])
    c = np.array([0.0, 0.0, distance])
    prim = _rect(c, n, [1, 0, 0], 0.1, 0.1)
    return Target(f"plane_{distance / MM:g}mm", (prim,), {"normal": -n, "d": float(-n @ c)})


def step_target(
    rotation_deg: float, axis_distance: float = 43.0 * MM, base_tilt_deg: float = 10.0
) -> Target:
    """The step target: planes A and B 9.2 mm apart joined by the perpendicular riser C.

    A vertical rotation axis `axis_distance` in front of the camera passes through the middle of
    the riser: A (the near plane, left) and B (the far plane, right) lie 4.6 mm before and behind
    the axis, the riser joins their edges. The target is turned about that axis by
    base_tilt_deg + rotation_deg (the small base tilt lets the camera see the riser at 0 deg).

    Returns:
        Target with truth {planes: [(normal, d)] for A, B, C, separation, angle}.
    """
    a = np.array([0.0, 0.0, axis_distance])
    Rr = _rot("y", base_tilt_deg + rotation_deg)
    sep = 9.2 * MM
    big = 30.0 * MM
    # Relative to the axis, unrotated: A at z=-sep/2 for x<0, B at z=+sep/2 for x>0, the riser
    # at x=0 facing +x.
    A = (np.array([-big / 2, 0, -sep / 2]), np.array([0, 0, -1.0]), big / 2)
    B = (np.array([big / 2, 0, sep / 2]), np.array([0, 0, -1.0]), big / 2)
    C = (np.zeros(3), np.array([1.0, 0, 0]), sep / 2)
    prims, planes = [], []
    for centre, n, hu in (A, B, C):
        c = a + Rr @ centre
        nn = Rr @ n
        u = Rr @ (np.array([1.0, 0, 0]) if abs(n[0]) < 0.5 else np.array([0, 0, 1.0]))
        prims.append(_rect(c, nn, u, hu, 20.0 * MM))
        planes.append((nn, float(nn @ c)))
    truth = {"planes": planes, "separation": sep, "angle": 90.0, "axis": a}
    return Target(f"step_{rotation_deg:g}deg", tuple(prims), truth)


def cylinders_target(front: float = 31.0 * MM) -> Target:
    """Two touching vertical cylinders of 12.34 and 28.77 mm diameter, fronts at 30-40 mm.

    Returns:
        Target with truth {cylinders: [(centre, axis, radius)]}.
    """
    r1, r2 = 12.34 * MM / 2, 28.77 * MM / 2
    z1 = front + r1
    z2 = z1 + 13.2 * MM
    dx = np.sqrt((r1 + r2) ** 2 - (z2 - z1) ** 2)
    x1 = -r1 * dx / (r1 + r2)
    c1 = np.array([x1, 0.0, z1])
    c2 = np.array([x1 + dx, 0.0, z2])
    axis = np.array([0.0, 1.0, 0.0])
    prims = (Cylinder(c1, axis, r1, 0.03), Cylinder(c2, axis, r2, 0.03))
    truth = {"cylinders": [(c1, axis, r1), (c2, axis, r2)]}
    return Target("cylinders", prims, truth)


def screen_target(rig: DotRig, stage_z: float) -> Target:
    """A plain screen (plane z_stage = stage_z) in the camera frame."""
    R_sc, t_sc = rig.T_stage_cam[:3, :3], rig.T_stage_cam[:3, 3]
    n = R_sc.T @ np.array([0.0, 0.0, 1.0])  # stage z axis in the camera frame
    d = stage_z - t_sc[2]  # n . x_c = z_stage - t_z
    c = n * d
    prim = _rect(c, -n, R_sc.T @ np.array([1.0, 0, 0]), 0.1, 0.1)
    return Target(f"screen_{stage_z / MM:g}mm", (prim,), {"normal": n, "d": float(d)})


# ----------------------------------------------------------------------------- ray casting


def intersect(
    prims: tuple[Primitive, ...], origins: npt.ArrayLike, dirs: npt.ArrayLike
) -> tuple[F64, npt.NDArray[np.int64], F64]:
    """First hit of rays with the primitives.

    Args:
        prims: the target primitives. origins: Nx3 (or 3). dirs: Nx3 unit directions.

    Returns:
        (t, index, normal): ray parameter (inf for a miss), primitive index (-1 for a miss) and
        the unit surface normal at the hit (facing the ray origin), Nx3.
    """
    d = np.asarray(dirs, float).reshape(-1, 3)
    o = np.broadcast_to(np.asarray(origins, float), d.shape)
    n = len(d)
    best = np.full(n, np.inf)
    idx = np.full(n, -1, np.int64)
    nrm = np.zeros((n, 3))
    for k, p in enumerate(prims):
        if isinstance(p, Rect):
            den = d @ p.normal
            with np.errstate(divide="ignore", invalid="ignore"):
                t = ((p.centre - o) @ p.normal) / den
            q = o + t[:, None] * d - p.centre
            ok = (t > 1e-9) & (np.abs(q @ p.u) <= p.half_u) & (np.abs(q @ p.v) <= p.half_v)
            nk = np.broadcast_to(p.normal, d.shape)
        else:
            # Solve |(o + t d - c) x a| = r for the nearer positive root.
            w = o - p.centre
            dp = d - np.outer(d @ p.axis, p.axis)
            wp = w - np.outer(w @ p.axis, p.axis)
            qa = np.einsum("ij,ij->i", dp, dp)
            qb = 2 * np.einsum("ij,ij->i", dp, wp)
            qc = np.einsum("ij,ij->i", wp, wp) - p.radius**2
            disc = qb**2 - 4 * qa * qc
            sq = np.sqrt(np.maximum(disc, 0))
            with np.errstate(divide="ignore", invalid="ignore"):
                t0 = (-qb - sq) / (2 * qa)
                t1 = (-qb + sq) / (2 * qa)
            t = np.where(t0 > 1e-9, t0, t1)
            h = o + t[:, None] * d - p.centre
            along = h @ p.axis
            ok = (disc >= 0) & (t > 1e-9) & (np.abs(along) <= p.half_length)
            nk = (h - np.outer(along, p.axis)) / p.radius
        take = ok & (t < best)
        best[take] = t[take]
        idx[take] = k
        nrm[take] = nk[take]
    flip = np.einsum("ij,ij->i", nrm, d) > 0
    nrm[flip] *= -1
    return best, idx, nrm


@lru_cache(maxsize=8)
def _dot_tree(dots_bytes: bytes) -> cKDTree:
    """A k-d tree of the dots' projector pixels (Nx2 float64, as bytes)."""
    return cKDTree(np.frombuffer(dots_bytes).reshape(-1, 2))


def distort(cam: CameraModel, xy: npt.ArrayLike) -> F64:
    """Pixels of normalised undistorted coordinates through the OpenCV radial-tangential model."""
    xy = np.asarray(xy, float).reshape(-1, 2)
    D = np.zeros(8)
    D[: min(8, len(cam.D))] = np.asarray(cam.D, float)[:8]
    k1, k2, p1, p2, k3, k4, k5, k6 = D
    x, y = xy[:, 0], xy[:, 1]
    r2 = x * x + y * y
    rad = (1 + k1 * r2 + k2 * r2**2 + k3 * r2**3) / (1 + k4 * r2 + k5 * r2**2 + k6 * r2**3)
    xd = x * rad + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * rad + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return np.stack([cam.fx * xd + cam.cx, cam.fy * yd + cam.cy], 1)


# ----------------------------------------------------------------------------- rendering


@dataclass(frozen=True)
class DotNoise:
    """Simulation noise of a dot image (the benchmark states these).

    spot_sigma_px: dot spot radius (Gaussian sigma) in projector pixels. blur_px: optical blur
    sigma in camera pixels. read_noise: Gaussian read noise sigma (DN). shot: shot-noise factor
    (sigma = shot * sqrt(signal DN)). dark: dark-field offset (DN). peak: peak dot level (DN) of a
    full-brightness dot at 25 mm facing the projector (1/d^2 otherwise; clipped at 255).
    glints: number of stray specular glints.
    """

    spot_sigma_px: float = 1.6
    blur_px: float = 0.7
    read_noise: float = 2.0
    shot: float = 0.5
    dark: float = 4.0
    peak: float = 200.0
    glints: int = 4


@dataclass(frozen=True)
class DotShot:
    """A rendered dot image and its truth.

    image: HxW uint8 grey. dot_xyz: (rows*cols)x3 true lit point of each dot in the camera frame
    (NaN when the dot hits nothing). dot_visible: the lit point is seen by the camera inside the
    image. dot_uv: the lit point's camera pixel. dot_prim: primitive index of each dot's hit.
    dot_signal: the dot's expected peak level before blur (DN). glints_uv: the glints' centres.
    burst: a burst's frames (HxW uint8 each, the first is image), None for one frame.
    """

    image: npt.NDArray[np.uint8]
    dot_xyz: F64
    dot_visible: npt.NDArray[np.bool_]
    dot_uv: F64
    dot_prim: npt.NDArray[np.int64]
    dot_signal: F64
    glints_uv: F64
    burst: list[npt.NDArray[np.uint8]] | None = None


def _lit(rig: DotRig, target: Target, X: F64) -> npt.NDArray[np.bool_]:
    """Whether camera-frame points are seen from the projector (not in its shadow)."""
    c_p = rig.projector_centre
    v = X - c_p
    dist = np.linalg.norm(v, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        t, _, _ = intersect(target.primitives, c_p, v / dist[:, None])
    return np.abs(t - dist) < 1e-7


def _seen(rig: DotRig, target: Target, X: F64) -> npt.NDArray[np.bool_]:
    """Whether camera-frame points are the first hit along their camera ray."""
    dist = np.linalg.norm(X, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        t, _, _ = intersect(target.primitives, np.zeros(3), X / dist[:, None])
    return np.abs(t - dist) < 1e-7


def dot_truth(rig: DotRig, target: Target) -> tuple[F64, npt.NDArray[np.bool_], F64, np.ndarray]:
    """Each dot's true lit point, whether the camera sees it, its camera pixel and primitive.

    Returns:
        (xyz, visible, uv, prim) as in DotShot.
    """
    xy = undistort_points(rig.projector, rig.dots)
    rp = np.concatenate([xy, np.ones((len(xy), 1))], 1) @ rig.R  # R^T applied row-wise
    rp /= np.linalg.norm(rp, axis=1, keepdims=True)
    t, prim, _ = intersect(target.primitives, rig.projector_centre, rp)
    X = rig.projector_centre + t[:, None] * rp
    X[~np.isfinite(t)] = np.nan
    uv = np.full((len(X), 2), np.nan)
    hit = np.isfinite(t)
    visible = np.zeros(len(X), bool)
    if hit.any():
        uv[hit] = distort(rig.camera, X[hit, :2] / X[hit, 2:])
        inside = (
            (uv[hit, 0] > 2)
            & (uv[hit, 0] < rig.camera.width - 3)
            & (uv[hit, 1] > 2)
            & (uv[hit, 1] < rig.camera.height - 3)
            & (X[hit, 2] > 0)
        )
        visible[hit] = inside & _seen(rig, target, X[hit])
    return X, visible, uv, prim


def render_dots(
    rig: DotRig,
    target: Target,
    noise: DotNoise | None = None,
    seed: int = 0,
    ss: int = 2,
    frames: int = 1,
) -> DotShot:
    """Render the camera image of the dot matrix cast onto a target.

    Args:
        rig: the true rig. target: the scene. noise: simulation noise (default DotNoise()).
        seed: noise seed. ss: supersampling per pixel axis. frames: frames of a burst of the
            still scene: the same glints, independent shot and read noise in each (frame 0 is the
            image of frames=1).

    Returns:
        The DotShot (image and per-dot truth; with frames > 1 also burst, the frames).
    """
    noise = noise or DotNoise()
    rng = np.random.default_rng(seed)
    cam = rig.camera
    w, h = cam.width, cam.height
    rays = subsample_rays(cam, ss)
    # Cast the camera rays, then keep the hits that the projector lights.
    t, _, nrm = intersect(target.primitives, np.zeros(3), rays)
    hit = np.isfinite(t)
    X = rays[hit] * t[hit, None]
    lit = _lit(rig, target, X)
    X, nrm_h = X[lit], nrm[hit][lit]
    sel = np.flatnonzero(hit)[lit]
    # Projector pixel of each lit point and its nearest dot (any beam model).
    xp = X @ rig.R.T + rig.T
    uvp = distort(rig.projector, xp[:, :2] / xp[:, 2:])
    d, k = _dot_tree(rig.dots.tobytes()).query(uvp)
    d2 = d**2
    # Radiometry: spot profile, dot gain, Lambert at the surface and 1/d^2 from the projector.
    to_p = rig.projector_centre - X
    dist = np.linalg.norm(to_p, axis=1)
    cos_i = np.abs(np.einsum("ij,ij->i", nrm_h, to_p)) / dist
    val = noise.peak * rig.dot_gain[k] * np.exp(-d2 / (2 * noise.spot_sigma_px**2))
    val *= cos_i * (25.0 * MM / dist) ** 2
    sub = np.zeros(len(rays))
    sub[sel] = val
    img = sub.reshape(h, w, ss * ss).mean(axis=2)
    # Stray glints: small bright elliptical blobs anywhere on the image.
    glints = np.stack(
        [rng.uniform(20, w - 20, noise.glints), rng.uniform(20, h - 20, noise.glints)], 1
    )
    vv, uu = np.mgrid[0:h, 0:w]
    for gu, gv in glints:
        sx, sy = rng.uniform(1.0, 3.5, 2)
        img += rng.uniform(120, 400) * np.exp(
            -((uu - gu) ** 2 / (2 * sx**2) + (vv - gv) ** 2 / (2 * sy**2))
        )
    # Optics blur, dark field, shot and read noise.
    img = cv2.GaussianBlur(img, (0, 0), noise.blur_px) + noise.dark
    sd = np.sqrt(noise.read_noise**2 + noise.shot**2 * img)
    burst = [
        np.clip(np.rint(img + r.normal(0, 1, img.shape) * sd), 0, 255).astype(np.uint8)
        for r in [rng] + [np.random.default_rng([seed, f]) for f in range(1, frames)]
    ]
    xyz, visible, uv, prim = dot_truth(rig, target)
    signal = np.zeros(len(xyz))
    hit = prim >= 0
    if hit.any():
        to_p = rig.projector_centre - xyz[hit]
        dist = np.linalg.norm(to_p, axis=1)
        _, _, n_hit = intersect(target.primitives, rig.projector_centre, -to_p / dist[:, None])
        cos_i = np.abs(np.einsum("ij,ij->i", n_hit, to_p)) / dist
        signal[hit] = noise.peak * rig.dot_gain[hit] * cos_i * (25.0 * MM / dist) ** 2
    many = burst if frames > 1 else None
    return DotShot(burst[0], xyz, visible, uv, prim, signal, glints, many)


def surface_distance(target: Target, points: npt.ArrayLike) -> F64:
    """Distance (metres) of each point to the nearest target surface (unbounded primitives)."""
    P = np.asarray(points, float).reshape(-1, 3)
    best = np.full(len(P), np.inf)
    for p in target.primitives:
        if isinstance(p, Rect):
            d = np.abs((P - p.centre) @ p.normal)
        else:
            w = P - p.centre
            d = np.abs(np.linalg.norm(w - np.outer(w @ p.axis, p.axis), axis=1) - p.radius)
        best = np.minimum(best, d)
    return best


def board_points(
    board: tuple[int, int] = BOARD, square: float = SQUARE, stage_z: float = 0.0
) -> F64:
    """Inner-corner positions of the checkerboard in the stage frame, row-major, (cols*rows)x3."""
    jj, ii = np.mgrid[0 : board[1], 0 : board[0]]
    return np.stack([ii.ravel() * square, jj.ravel() * square, np.full(ii.size, stage_z)], 1)


def render_checkerboard(
    rig: DotRig,
    stage_z: float,
    board: tuple[int, int] = BOARD,
    square: float = SQUARE,
    seed: int = 0,
    noise: DotNoise | None = None,
) -> npt.NDArray[np.uint8]:
    """Render the camera's view of the checkerboard moved along the stage to stage_z.

    The board has `board` inner corners (cols, rows) of `square` metres, a white margin of one
    square and a grey mount beyond; it is evenly lit (a calibration light), then blurred and noised.

    Returns:
        HxWx3 uint8 BGR image.
    """
    noise = noise or DotNoise()
    rng = np.random.default_rng(seed)
    cam = rig.camera
    ss = 2
    rays = subsample_rays(cam, ss)
    R_sc, t_sc = rig.T_stage_cam[:3, :3], rig.T_stage_cam[:3, 3]
    d = rays @ R_sc.T
    t = (stage_z - t_sc[2]) / d[:, 2]
    P = t_sc[:2] + t[:, None] * d[:, :2]
    # The board lies in the stage plane z = stage_z: its frame is the stage frame shifted.
    val = chessboard_shade(Board(*board, square), P[:, 0], P[:, 1], (25.0, 210.0), mount=90.0)
    img = val.reshape(cam.height, cam.width, ss * ss).mean(axis=2)
    img = cv2.GaussianBlur(img, (0, 0), noise.blur_px)
    img += rng.normal(0, 1, img.shape) * np.sqrt(noise.read_noise**2 + noise.shot**2 * img)
    grey = np.clip(np.rint(img), 0, 255).astype(np.uint8)
    return cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR)


def render_screen(
    rig: DotRig, stage_z: float, seed: int = 0, noise: DotNoise | None = None
) -> DotShot:
    """Render the dots on a plain screen at stage distance stage_z (no glints)."""
    n = noise or DotNoise()
    n = DotNoise(**{**n.__dict__, "glints": 0})
    return render_dots(rig, screen_target(rig, stage_z), n, seed=seed)
