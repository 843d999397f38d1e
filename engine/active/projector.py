"""Projector calibration as an inverse camera, from dots cast on plain screens at stage distances.

Each screen is the plane z_stage = Z of the stage frame (the camera's pose in it comes from the
stage camera calibration). The camera rays of the screen's dots meet that plane at their 3-D
positions (camera frame); the dots are labelled by walking the matrix from its centre. The
projector is then fitted like a camera whose image points are the ideal dot grid (the grating
makes the angular spacing uniform): one non-coplanar view, focal length (square pixels),
principal point, radial distortion k1 k2 k3 and the pose R, T, by Levenberg-Marquardt from a DLT
start. Finally the projector frame is rolled so that the baseline lies along its x axis and the
grid is turned by the same angle: the grid's angle against the baseline is reported.

That inverse camera only approximates a real grating: a grating spreads its beams at equal
angles or at equal direction-cosine steps, not on a pixel grid, and the fit of a 32x32 matrix to
a pixel grid then leaves about 1 px (the one-grid-step mismatches follow). So each dot's ray is
then fitted directly from its own screen points (`fit_dot_rays`): every ray through one common
projector centre, each dot's direction the mean of its points' directions from that centre, the
centre by least squares over all the points. The rig keeps the inverse camera's K, D and frame
(its pixels stay the projector's), and places each dot where its own ray meets that image, so a
rig of per-dot rays is the same ActiveRig (and rig file) as before. A dot seen on fewer than
`min_screens` screens takes the inverse camera's ray moved by its fitted neighbours' deviation
from it (extrapolated over the matrix). Where the inverse camera explains the screens as well as
the per-dot rays (an F test on the two residuals, MODEL_F), it is kept: the same rays up to the
noise, from 12 parameters instead of two per dot. The residual of the screen dots about the
rays kept, in projector pixels, is the calibration's residual scale (ActiveRig.calib_sigma_px).

3-D reprojection error: each channel's rays meet the known planes; the error is the mean of
|dx/r| and |dy/r| over the points (dx, dy in the channel's frame, r the distance to its centre).
"""

from __future__ import annotations

import logging
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, replace

import cv2
import numpy as np
import numpy.typing as npt
from scipy.optimize import least_squares
from scipy.spatial import cKDTree

from engine.active.dots import ExtractConfig, extract_dots, irregular_blobs
from engine.active.rays import ActiveRig, camera_rays, intersect_plane, projector_rays
from engine.camera import undistort_points
from engine.errors import CalibrationError
from engine.types import F64, CameraModel

log = logging.getLogger(__name__)

# The inverse camera is kept while its F ratio to the per-dot rays is below this. On the ideal
# grid calibrated from images the ratio is 1.7 (the per-dot rays also absorb the camera
# calibration's error at the screens), and per-dot rays there gave the bench's burst of the
# large cylinder 29.00 mm against 28.76 with the inverse camera; equal-angle beams give hundreds.
MODEL_F = 4.0


@dataclass(frozen=True)
class ScreenDots:
    """The labelled dots of one screen: index into the row-major matrix and 3-D camera points."""

    index: npt.NDArray[np.int64]
    points: F64
    normal: F64
    dist: float


@dataclass(frozen=True)
class ProjectorCalibration:
    """Result of `calibrate_projector`.

    rig: the ActiveRig. rms_px: RMS reprojection error of the screen dots in projector pixels,
    about the rig's rays. model_rms_px: the same about the inverse camera's
    ideal grid (the parametric model alone). error_3d: the projection channel's 3-D reprojection
    error (fraction). grid_angle_deg: the grid's angle against the baseline. n_points: dots used.
    per_screen: dots and 3-D error of each screen. n_model_rays: dots whose ray is not their
    own fit (seen on too few screens, or all when the inverse camera is kept). per_dot: the rig
    holds per-dot rays (False: the inverse camera explained the screens as well).
    """

    rig: ActiveRig
    rms_px: float
    error_3d: float
    grid_angle_deg: float
    n_points: int
    per_screen: tuple[tuple[int, float], ...]
    model_rms_px: float = float("nan")
    n_model_rays: int = 0
    per_dot: bool = True


def stage_plane(T_stage_cam: F64, stage_z: float) -> tuple[F64, float]:
    """The plane z_stage = stage_z in the camera frame as (unit normal n, d) with n . x_c = d."""
    n = T_stage_cam[2, :3].copy()  # the stage z axis in camera coordinates
    return n, float(stage_z - T_stage_cam[2, 3])


def label_grid(xy: npt.ArrayLike, rows: int, cols: int) -> npt.NDArray[np.int64]:
    """Label the points of a (distorted) dot lattice with their row-major matrix index.

    The walk starts at the point nearest the centroid, steps to the four lattice neighbours
    predicted by the local basis (updated from each observed step) and gives the column axis to
    the lattice direction nearest the image x axis.

    Args:
        xy: Nx2 positions (e.g. undistorted normalised camera coordinates of screen dots).
        rows, cols: the matrix size.

    Returns:
        N indices (row * cols + col), -1 for points off the lattice.

    Raises:
        CalibrationError: too few points or a lattice that is not rows x cols.
    """
    P = np.asarray(xy, float).reshape(-1, 2)
    if len(P) < max(9, rows * cols // 2):
        raise CalibrationError(
            f"only {len(P)} dots found; expected about {rows * cols} ({rows}x{cols})"
        )
    tree = cKDTree(P)
    start = int(np.argmin(np.linalg.norm(P - np.median(P, axis=0), axis=1)))
    _, nn = tree.query(P[start], k=5)
    vecs = P[nn[1:]] - P[start]
    a = vecs[np.argmax(np.abs(vecs[:, 0]) / np.linalg.norm(vecs, axis=1))]
    a = a if a[0] > 0 else -a
    b = vecs[np.argmax(np.abs(vecs[:, 1]) / np.linalg.norm(vecs, axis=1))]
    b = b if b[1] > 0 else -b
    lab = np.full((len(P), 2), np.iinfo(np.int64).min, np.int64)
    lab[start] = 0
    queue = deque([(start, a, b)])
    # Breadth-first walk: predict each neighbour with the local basis, take the nearest point.
    while queue:
        p, la, lb = queue.popleft()
        for step, v in (((1, 0), la), ((-1, 0), -la), ((0, 1), lb), ((0, -1), -lb)):
            d, q = tree.query(P[p] + v)
            if d > 0.3 * np.linalg.norm(v):
                continue
            want = lab[p] + step
            if lab[q, 0] == np.iinfo(np.int64).min:
                lab[q] = want
                obs = P[q] - P[p]
                na = obs * step[0] if step[0] else la
                nb = obs * step[1] if step[1] else lb
                queue.append((q, na, nb))
            elif not np.array_equal(lab[q], want):
                raise CalibrationError(
                    "the dot lattice is inconsistent (a dot reached with two "
                    "labels): check for glints or a tilted screen"
                )
    ok = lab[:, 0] != np.iinfo(np.int64).min
    lo = lab[ok].min(axis=0)
    span = lab[ok].max(axis=0) - lo + 1
    if span[0] != cols or span[1] != rows:
        raise CalibrationError(
            f"the dot lattice found is {span[0]} columns x {span[1]} rows; "
            f"expected {cols}x{rows} (--dot-cols/--dot-rows)"
        )
    out = np.full(len(P), -1, np.int64)
    rel = lab[ok] - lo
    out[ok] = rel[:, 1] * cols + rel[:, 0]
    return out


def screen_dots(
    camera: CameraModel,
    T_stage_cam: F64,
    image: np.ndarray,
    stage_z: float,
    rows: int,
    cols: int,
    extract: ExtractConfig | None = None,
) -> ScreenDots:
    """Extract, label and place in 3-D the dots of one screen image.

    Args:
        camera: the calibrated camera. T_stage_cam: its pose in the stage frame (4x4, metres).
        image: the screen image. stage_z: the screen's stage distance (metres).
        rows, cols: the dot matrix size. extract: extraction parameters.

    Returns:
        The ScreenDots.
    """
    det = extract_dots(image, extract)
    keep = ~irregular_blobs(det)
    uv = det.uv[keep]
    idx = label_grid(undistort_points(camera, uv), rows, cols) if len(uv) else np.zeros(0, int)
    n, d = stage_plane(T_stage_cam, stage_z)
    ok = idx >= 0
    X = intersect_plane(np.zeros(3), camera_rays(camera, uv[ok]), n, d)
    return ScreenDots(index=idx[ok], points=X, normal=n, dist=d)


def error_3d(est: F64, ref: F64, R_frame: F64 | None = None, origin: F64 | None = None) -> float:
    """3-D reprojection error: mean of |dx/r| and |dy/r| (fraction) in a channel's frame.

    Args:
        est, ref: Nx3 estimated and reference points (camera frame).
        R_frame, origin: rotation and centre of the channel (x_ch = R (x - origin)); identity and
            the camera centre by default.

    Returns:
        The error as a fraction (0.021 is 2.1 %).
    """
    R = np.eye(3) if R_frame is None else R_frame
    o = np.zeros(3) if origin is None else origin
    d = (est - ref) @ R.T
    r = np.linalg.norm(ref - o, axis=1)
    return float(np.mean(np.abs(d[:, :2]) / r[:, None]))


def ideal_grid(rows: int, cols: int, size: tuple[int, int], pitch_px: float) -> F64:
    """The axis-aligned ideal dot grid centred in a virtual image of `size`, row-major (Nx2)."""
    jj, ii = np.mgrid[0:rows, 0:cols]
    g = np.column_stack([ii.ravel() - (cols - 1) / 2, jj.ravel() - (rows - 1) / 2]) * pitch_px
    return g + np.array([size[0] / 2 - 0.5, size[1] / 2 - 0.5])


def _project(params: F64, X: F64) -> tuple[F64, F64]:
    """Projector pixels of camera-frame points and their Jacobian (2N x 12) w.r.t. the params
    [f, cx, cy, k1, k2, k3, rvec, tvec]."""
    f, cx, cy, k1, k2, k3 = params[:6]
    K = np.array([[f, 0, cx], [0, f, cy], [0, 0, 1.0]])
    uv, J = cv2.projectPoints(
        X.reshape(-1, 1, 3), params[6:9], params[9:12], K, np.array([k1, k2, 0.0, 0.0, k3])
    )
    # OpenCV's Jacobian columns: rvec(3) tvec(3) fx fy cx cy k1 k2 p1 p2 k3.
    Jp = np.column_stack(
        [J[:, 6] + J[:, 7], J[:, 8], J[:, 9], J[:, 10], J[:, 11], J[:, 14], J[:, 0:3], J[:, 3:6]]
    )
    return uv.reshape(-1, 2), Jp


def _dlt(X: F64, uv: F64) -> F64:
    """Initial [f, cx, cy, 0, 0, 0, rvec, tvec] from a direct linear transform."""
    n = len(X)
    A = np.zeros((2 * n, 12))
    Xh = np.column_stack([X, np.ones(n)])
    A[0::2, 0:4] = Xh
    A[0::2, 8:12] = -uv[:, :1] * Xh
    A[1::2, 4:8] = Xh
    A[1::2, 8:12] = -uv[:, 1:] * Xh
    P = np.linalg.svd(A, full_matrices=False)[2][-1].reshape(3, 4)
    if np.linalg.det(P[:, :3]) < 0:
        P = -P
    K, R, C = cv2.decomposeProjectionMatrix(P)[:3]
    K = K / K[2, 2]
    # Make the focal lengths positive (decomposition sign ambiguity).
    S = np.diag(np.sign(np.diag(K)))
    K, R = K @ S, S @ R
    c = (C[:3] / C[3]).ravel()
    t = -R @ c
    f = 0.5 * (K[0, 0] + K[1, 1])
    return np.concatenate([[f, K[0, 2], K[1, 2], 0, 0, 0], cv2.Rodrigues(R)[0].ravel(), t])


def fit_dot_rays(
    index: npt.ArrayLike, points: F64, n_dots: int, centre: F64, min_screens: int = 2
) -> tuple[F64, F64, npt.NDArray[np.bool_]]:
    """Per-dot rays through one common centre, fitted to the dots' 3-D screen points.

    Each dot's direction is the normalised mean of its points' unit directions from the centre
    (it minimises their chordal angular distances to it); the centre minimises those distances
    over all the points (Levenberg-Marquardt, the directions eliminated at each step).

    Args:
        index: N dot index of each point (row-major over the matrix). points: Nx3 camera-frame
            points. n_dots: the matrix's dots. centre: a start for the common centre (3,).
        min_screens: fewest points of a dot for its own ray.

    Returns:
        (centre (3,), n_dots x 3 unit directions (NaN where not fitted), n_dots mask of the
        fitted dots).

    Raises:
        CalibrationError: no dot seen on min_screens screens.
    """
    idx = np.asarray(index, np.int64)
    counts = np.bincount(idx, minlength=n_dots)
    fitted = counts >= min_screens
    use = fitted[idx]
    if not use.any():
        raise CalibrationError(f"no dot is seen on {min_screens} or more screens")
    i, X = idx[use], points[use]

    def directions(c: F64) -> tuple[F64, F64]:
        u = X - c
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        acc = np.zeros((n_dots, 3))
        np.add.at(acc, i, u)
        with np.errstate(invalid="ignore"):
            return u, acc / np.linalg.norm(acc, axis=1, keepdims=True)

    def residual(c: F64) -> F64:
        u, d = directions(c)
        return (u - d[i]).ravel()

    res = least_squares(residual, np.asarray(centre, float), method="lm", x_scale=1e-3)
    c = res.x
    d = directions(c)[1]
    d[~fitted] = np.nan
    return c, d, fitted


def _extrapolated(dots: F64, model_dots: F64, fitted: npt.NDArray[np.bool_], cols: int) -> F64:
    """The dots not fitted (seen on too few screens) moved from the inverse camera's positions
    by the per-dot rays' deviation from it, extrapolated over the matrix: a plane in the (col,
    row) indices fitted to the deviations of the 8 nearest fitted dots (the deviation of a
    grating from the inverse camera is smooth over the matrix)."""
    g = np.column_stack([np.arange(len(dots)) % cols, np.arange(len(dots)) // cols]).astype(float)
    dev = dots - model_dots
    fi = np.flatnonzero(fitted)
    out = dots.copy()
    _, nn = cKDTree(g[fi]).query(g[~fitted], k=min(8, len(fi)))
    for k, row in zip(np.flatnonzero(~fitted), np.atleast_2d(nn), strict=True):
        A = np.column_stack([np.ones(len(row)), g[fi[row]] - g[k]])
        coef = np.linalg.lstsq(A, dev[fi[row]], rcond=None)[0]
        out[k] = model_dots[k] + coef[0]
    return out


def _projector_pixels(rig: ActiveRig, X: F64) -> F64:
    """Projector pixels of camera-frame points through the rig's projector model."""
    xp = X @ rig.R.T + np.ravel(rig.T)
    uv, _ = cv2.projectPoints(
        (xp / xp[:, 2:]).reshape(-1, 1, 3),
        np.zeros(3),
        np.zeros(3),
        rig.projector.K,
        np.asarray(rig.projector.D, float),
    )
    return uv.reshape(-1, 2)


def calibrate_projector(
    camera: CameraModel,
    T_stage_cam: F64,
    images: Sequence[np.ndarray],
    stage_z: Sequence[float],
    dot_rows: int,
    dot_cols: int,
    *,
    size: tuple[int, int] = (512, 512),
    pitch_px: float | None = None,
    names: Sequence[str] | None = None,
    extract: ExtractConfig | None = None,
    min_screens: int = 2,
) -> ProjectorCalibration:
    """Calibrate the dot projector: an inverse camera, then each dot's own ray.

    Args:
        camera: the calibrated camera. T_stage_cam: the camera's pose in the stage frame.
        images: one dot image per screen. stage_z: the screens' stage distances (metres).
        dot_rows, dot_cols: the dot matrix. size: the projector's virtual image (width, height).
        pitch_px: the ideal grid pitch in that image (default: the matrix spans 70 % of it).
        names: image names for messages. extract: dot extraction parameters.
        min_screens: fewest screens a dot must be seen on for its own ray (fewer: the
            inverse camera's ray).

    Returns:
        The ProjectorCalibration.

    Raises:
        CalibrationError: too few screens, a screen whose dots cannot be labelled, or a failed fit.
    """
    names = list(names) if names is not None else [f"screen {i}" for i in range(len(images))]
    if len(images) != len(stage_z):
        raise CalibrationError(f"{len(stage_z)} stage distances for {len(images)} screens")
    if len(set(np.round(stage_z, 9))) < 2:
        raise CalibrationError("projector calibration needs screens at two or more distances")
    pitch = pitch_px or 0.7 * size[0] / (dot_cols - 1)
    grid = ideal_grid(dot_rows, dot_cols, size, pitch)
    screens = []
    for img, z, name in zip(images, stage_z, names, strict=False):
        try:
            screens.append(screen_dots(camera, T_stage_cam, img, z, dot_rows, dot_cols, extract))
        except CalibrationError as e:
            raise CalibrationError(e.message, path=name) from e
        log.info("%s: %d dots at stage z %.2f mm", name, len(screens[-1].index), z * 1e3)
    X = np.concatenate([s.points for s in screens])
    uv = grid[np.concatenate([s.index for s in screens])]
    # Fit: DLT start, then Levenberg-Marquardt over focal, centre, k1..k3 and the pose.
    p0 = _dlt(X, uv)
    res = least_squares(
        lambda p: (_project(p, X)[0] - uv).ravel(),
        p0,
        jac=lambda p: _project(p, X)[1],
        method="lm",
        x_scale="jac",
        max_nfev=500,
    )
    if not res.success:
        raise CalibrationError(f"projector fit failed: {res.message}")
    p = res.x
    model_rms = float(np.sqrt(np.mean(np.sum((_project(p, X)[0] - uv) ** 2, axis=1))))
    R0 = cv2.Rodrigues(p[6:9])[0]
    T0 = p[9:12]
    # Roll the projector frame so the camera centre (T) lies on its -x axis: baseline along x.
    rho = np.pi - np.arctan2(T0[1], T0[0])
    Rz = np.array([[np.cos(rho), -np.sin(rho), 0], [np.sin(rho), np.cos(rho), 0], [0, 0, 1]])
    K = np.array([[p[0], 0, p[1]], [0, p[0], p[2]], [0, 0, 1.0]])
    dots = (grid - p[1:3]) @ Rz[:2, :2].T + p[1:3]
    proj = CameraModel(K=K, D=np.array([p[3], p[4], 0, 0, p[5]]), width=size[0], height=size[1])
    model = ActiveRig(
        camera=camera,
        projector=proj,
        R=Rz @ R0,
        T=Rz @ T0,
        dots=dots,
        dot_rows=dot_rows,
        dot_cols=dot_cols,
    )
    # Per-dot rays through one centre, from the inverse camera's start; each placed in its image.
    index = np.concatenate([s.index for s in screens])
    n = dot_rows * dot_cols
    c, d, fitted = fit_dot_rays(index, X, n, model.projector_centre, min_screens)
    d[~fitted] = projector_rays(model, np.flatnonzero(~fitted))[1]
    rig = replace(model, T=-model.R @ c)
    rig = replace(rig, dots=_projector_pixels(rig, c + d))
    if (~fitted).any():
        rig = replace(rig, dots=_extrapolated(rig.dots, model.dots, fitted, dot_cols))
    e = _projector_pixels(rig, X) - rig.dots[index]
    ss, ss_model = float(np.sum(e**2)), float(np.sum((_project(p, X)[0] - uv) ** 2))
    dof = max(2 * len(X) - 2 * int(fitted.sum()) - 3, 1)
    # The inverse camera where it explains the screens as well as the per-dot rays do (F test:
    # its extra residual per extra degree of freedom within MODEL_F of the noise): fewer
    # parameters, the same rays up to the noise.
    extra = max(2 * int(fitted.sum()) + 3 - 12, 1)
    f_ratio = ((ss_model - ss) / extra) / max(ss / dof, 1e-30)
    per_dot = bool(f_ratio > MODEL_F)
    if not per_dot:
        rig, e = model, _project(p, X)[0] - uv
        dof = max(2 * len(X) - 12, 1)
    rms = float(np.sqrt(np.mean(np.sum(e**2, axis=1))))
    rig = replace(rig, calib_sigma_px=float(np.sqrt(np.sum(e**2) / dof)))
    # 3-D error of the projection channel: its rays meet the screen planes.
    per, est_all, ref_all = [], [], []
    o, _ = projector_rays(rig)
    for s in screens:
        _, d = projector_rays(rig, s.index)
        est = intersect_plane(o, d, s.normal, s.dist)
        per.append((len(s.index), error_3d(est, s.points, rig.R, o)))
        est_all.append(est)
        ref_all.append(s.points)
    e3 = error_3d(np.concatenate(est_all), np.concatenate(ref_all), rig.R, o)
    angle = float(np.degrees(np.arctan2(np.sin(rho), np.cos(rho))))
    angle = (angle + 45.0) % 90.0 - 45.0  # the grid's angle, modulo its quarter-turn symmetry
    log.info(
        "projector: %s rays, RMS %.4f px (%.3f px about the inverse camera, F %.2f), 3-D "
        "error %.4f %%, grid at %.2f deg to the baseline, %d dots extrapolated",
        "per-dot" if per_dot else "inverse-camera",
        rms,
        model_rms,
        f_ratio,
        100 * e3,
        angle,
        int((~fitted).sum()),
    )
    return ProjectorCalibration(
        rig=rig,
        rms_px=rms,
        error_3d=e3,
        grid_angle_deg=angle,
        n_points=len(X),
        per_screen=tuple(per),
        model_rms_px=model_rms,
        n_model_rays=int((~fitted).sum()) if per_dot else n,
        per_dot=per_dot,
    )
