"""Camera calibration from board images: boards, detection, mono/stereo/fisheye, stage (Tsai).

Pure functions over numpy images and point arrays; lengths in metres (board squares, stage
distances, translations). Board frame: x along the board's columns, y along its rows, z = x × y.

- `Board` + `detect_board(image, board)`: chessboard (findChessboardCornersSB, else the classic
  detector, then cornerSubPix at full resolution), symmetric and asymmetric circle grids, and
  ChArUco (cv2.aruco.CharucoDetector). Large images are searched on a downscaled copy and the
  corners refined at full resolution.
- `calibrate_camera(detections, size)`: pinhole (k1 k2 p1 p2 k3), rational (k1..k4 radial via
  OpenCV's rational model with k5 = k6 = 0, plus p1 p2) or fisheye (k1..k4, cv2.fisheye).
  Per-view and total RMS reprojection error; views whose RMS exceeds
  max(median + k * 1.4826 * MAD, 2 * median) (or an absolute threshold) are rejected and named,
  and the camera is recalibrated without them.
- `calibrate_camera(..., stage_z=Z)`: one board moved along a translation stage; the stage frame
  is the world frame (board at z = Z_i, x/y from the board grid) and all views form one rigid
  non-coplanar target seen from one fixed camera pose (Tsai): returns T_stage_camera.
- `calibrate_stereo(left, right, size)`: both cameras, then R, T (x_right = R x_left + T) refined
  jointly, with pair-wise outlier rejection and the rectification.
"""

from __future__ import annotations

import logging
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np
import numpy.typing as npt

from engine.camera import Rectification, pose_inverse, rectify_rig
from engine.errors import CalibrationError, InputError
from engine.geometry.colour import to_grey
from engine.geometry.rays import pixel_rays
from engine.types import F64, CameraModel, StereoRig

log = logging.getLogger(__name__)

BOARD_TYPES = ("chessboard", "circles", "acircles", "charuco")
MODELS = ("pinhole", "rational", "fisheye")
_GRID_BOARDS = ("chessboard", "circles")  # boards whose grid maps onto itself under flips
_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-9)
_SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-3)
_MODEL_FLAGS = {
    "pinhole": 0,
    "rational": cv2.CALIB_RATIONAL_MODEL | cv2.CALIB_FIX_K5 | cv2.CALIB_FIX_K6,
}
_MAD_SCALE = 1.4826  # MAD of a normal distribution -> standard deviation


@dataclass(frozen=True)
class Board:
    """A calibration target.

    cols/rows: inner corners (chessboard), circles (circle grids: the OpenCV pattern size) or
    squares (ChArUco, OpenCV's CharucoBoard convention). square: the square side (chessboard,
    ChArUco) or the circle spacing (grids; for asymmetric grids the spacing between rows), metres.
    kind: one of BOARD_TYPES. marker: ChArUco marker side (default 0.75 * square).
    dictionary: ChArUco ArUco dictionary name (cv2.aruco.DICT_*).
    """

    cols: int
    rows: int
    square: float
    kind: str = "chessboard"
    marker: float | None = None
    dictionary: str = "DICT_5X5_100"

    def __post_init__(self) -> None:
        if self.kind not in BOARD_TYPES:
            raise InputError(f"board type {self.kind!r}: expected one of {', '.join(BOARD_TYPES)}")
        if self.cols < 2 or self.rows < 2:
            raise InputError(f"board {self.cols}x{self.rows}: need at least 2x2")
        if not self.square > 0:
            raise InputError(f"square size must be positive, got {self.square}")

    @property
    def pattern_size(self) -> tuple[int, int]:
        """(cols, rows) as OpenCV's detectors take it."""
        return (self.cols, self.rows)

    def object_points(self) -> F64:
        """All board points in the board frame (Nx3, metres, z = 0), in detection order."""
        if self.kind == "charuco":
            return np.asarray(self.charuco().getChessboardCorners(), np.float64).reshape(-1, 3)
        j, i = np.meshgrid(np.arange(self.cols), np.arange(self.rows))
        x = (2 * j + i % 2) if self.kind == "acircles" else j
        pts = np.stack([x.ravel(), i.ravel(), np.zeros(i.size)], axis=1)
        return pts * self.square

    def charuco(self) -> cv2.aruco.CharucoBoard:
        """The cv2.aruco.CharucoBoard of a ChArUco target."""
        name = self.dictionary if self.dictionary.startswith("DICT_") else f"DICT_{self.dictionary}"
        if not hasattr(cv2.aruco, name):
            raise InputError(f"unknown ArUco dictionary {self.dictionary!r}")
        dic = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))
        marker = self.marker if self.marker is not None else 0.75 * self.square
        return cv2.aruco.CharucoBoard((self.cols, self.rows), self.square, marker, dic)


def parse_board(spec: str) -> tuple[int, int]:
    """Parse 'COLSxROWS' (e.g. '9x6').

    Args:
        spec: the --board value.

    Returns:
        (cols, rows).
    """
    m = re.fullmatch(r"\s*(\d+)\s*[xX*,]\s*(\d+)\s*", spec)
    if m is None:
        raise InputError(f"--board {spec!r}: expected COLSxROWS, e.g. 9x6")
    return int(m.group(1)), int(m.group(2))


@dataclass(frozen=True)
class Detection:
    """A board found in one image.

    image_points: Nx2 pixel positions (OpenCV pixel centres). ids: N indices into
    Board.object_points() (all of them, in order, for grid boards). size: (width, height).
    """

    image_points: F64
    ids: npt.NDArray[np.int64]
    size: tuple[int, int]

    def object_points(self, board: Board) -> F64:
        """The board-frame points (Nx3, metres) of the detected image points."""
        return board.object_points()[self.ids]


@dataclass(frozen=True)
class CameraCalibration:
    """The result of `calibrate_camera`.

    camera: the calibrated CameraModel. rms: total RMS reprojection error (px) over kept views.
    names/view_rms: the kept views and their RMS (px). rejected/rejected_rms: the outlier views
    and their RMS under the final model. T_cam_board: per kept view (4x4, metres; in stage mode
    the single camera-from-stage pose for every view). T_stage_camera: camera pose in the stage
    frame (stage mode only, metres).
    """

    camera: CameraModel
    rms: float
    names: tuple[str, ...]
    view_rms: F64
    rejected: tuple[str, ...] = ()
    rejected_rms: F64 = field(default_factory=lambda: np.zeros(0))
    T_cam_board: tuple[F64, ...] = ()
    T_stage_camera: F64 | None = None


@dataclass(frozen=True)
class StereoCalibration:
    """The result of `calibrate_stereo`.

    rig: the StereoRig (x_right = R x_left + T, metres). rms: total RMS over both images of the
    kept pairs (px). names/pair_rms: kept pairs (left name) and their RMS (px, both images).
    rejected: outlier pairs. left/right: the mono calibrations that initialised the rig.
    rectification: the rig's rectification (R1, R2, P1, P2, Q; baseline in metres).
    """

    rig: StereoRig
    rms: float
    names: tuple[str, ...]
    pair_rms: F64
    rejected: tuple[str, ...]
    left: CameraCalibration
    right: CameraCalibration
    rectification: Rectification


def detect_board(
    image: np.ndarray, board: Board, *, max_side: int = 1280, method: str = "auto"
) -> Detection | None:
    """Find the board in one image.

    Args:
        image: uint8 BGR or grey image.
        board: the target.
        max_side: images whose longer side exceeds this are searched on a downscaled copy;
            corners are refined at full resolution.
        method: chessboard only: "auto" (findChessboardCornersSB, else the classic detector),
            "sb" or "classic". Every chessboard result is refined with cornerSubPix.

    Returns:
        The Detection, or None when the board is not found.
    """
    gray = to_grey(image)
    if gray.dtype != np.uint8:  # other depths are rescaled to 0..255
        gray = cv2.normalize(gray.astype(np.float32), None, 0, 255, cv2.NORM_MINMAX)
        gray = gray.astype(np.uint8)
    h, w = gray.shape
    scale = min(1.0, max_side / max(h, w))
    small = (
        gray
        if scale == 1.0
        else cv2.resize(gray, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    )
    if board.kind == "charuco":
        return _detect_charuco(gray, board)
    if board.kind == "chessboard":
        pts = _find_chessboard(small, board.pattern_size, method)
    else:
        flags = (
            cv2.CALIB_CB_SYMMETRIC_GRID
            if board.kind == "circles"
            else (cv2.CALIB_CB_ASYMMETRIC_GRID)
        )
        ok, pts = cv2.findCirclesGrid(small, board.pattern_size, flags=flags)
        pts = pts.reshape(-1, 2).astype(np.float64) if ok else None
    if pts is None:
        return None
    # Back to full-resolution pixel coordinates (pixel centres at integers in both images).
    pts = (pts + 0.5) / scale - 0.5
    if board.kind == "chessboard":
        pts = _refine_corners(gray, pts, board.pattern_size)
    return Detection(image_points=pts, ids=np.arange(len(pts)), size=(w, h))


def _find_chessboard(gray: np.ndarray, pattern: tuple[int, int], method: str) -> F64 | None:
    """Chessboard corners (Nx2) with the SB detector and/or the classic one, else None."""
    if method not in ("auto", "sb", "classic"):
        raise InputError(f"chessboard method {method!r}: expected auto, sb or classic")
    if method in ("auto", "sb"):
        ok, c = cv2.findChessboardCornersSB(
            gray, pattern, flags=cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_EXHAUSTIVE
        )
        if ok:
            return c.reshape(-1, 2).astype(np.float64)
    if method in ("auto", "classic"):
        flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
        ok, c = cv2.findChessboardCorners(gray, pattern, flags=flags)
        if ok:
            return c.reshape(-1, 2).astype(np.float64)
    return None


def _refine_corners(gray: np.ndarray, pts: F64, pattern: tuple[int, int]) -> F64:
    """cornerSubPix with a window sized to the board's squares in this image."""
    grid = pts.reshape(pattern[1], pattern[0], 2)
    spacing = min(
        np.linalg.norm(np.diff(grid, axis=1), axis=2).min(),
        np.linalg.norm(np.diff(grid, axis=0), axis=2).min(),
    )
    half = int(np.clip(0.4 * spacing, 2, 11))
    c = pts.reshape(-1, 1, 2).astype(np.float32)
    c = cv2.cornerSubPix(gray, c, (half, half), (-1, -1), _SUBPIX_CRITERIA)
    return c.reshape(-1, 2).astype(np.float64)


def _detect_charuco(gray: np.ndarray, board: Board) -> Detection | None:
    """ChArUco corners with their ids (at least 6, else None)."""
    detector = cv2.aruco.CharucoDetector(board.charuco())
    corners, ids, _, _ = detector.detectBoard(gray)
    if ids is None or len(ids) < 6:
        return None
    h, w = gray.shape
    return Detection(
        image_points=corners.reshape(-1, 2).astype(np.float64),
        ids=ids.ravel().astype(np.int64),
        size=(w, h),
    )


def reprojection_rms(
    camera: CameraModel, object_points: F64, image_points: F64, T_cam_obj: F64
) -> float:
    """RMS reprojection error (px) of object points seen at a pose.

    Args:
        camera: the camera (pinhole or fisheye).
        object_points: Nx3 points in the object frame.
        image_points: Nx2 observed pixels.
        T_cam_obj: 4x4 camera-from-object pose.

    Returns:
        sqrt(mean squared pixel distance).
    """
    uv = _project(camera, object_points, T_cam_obj)
    return float(np.sqrt(np.mean(np.sum((uv - image_points) ** 2, axis=1))))


def _project(camera: CameraModel, obj: F64, T: F64) -> F64:
    rvec = cv2.Rodrigues(T[:3, :3])[0]
    tvec = np.ascontiguousarray(T[:3, 3]).reshape(3, 1)
    P = np.asarray(obj, np.float64).reshape(-1, 1, 3)
    if camera.model == "fisheye":
        uv, _ = cv2.fisheye.projectPoints(P, rvec, tvec, camera.K, camera.D[:4])
    else:
        uv, _ = cv2.projectPoints(P, rvec, tvec, camera.K, camera.D)
    return uv.reshape(-1, 2)


def _pose(rvec: np.ndarray, tvec: np.ndarray) -> F64:
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.asarray(rvec, np.float64).reshape(3))[0]
    T[:3, 3] = np.asarray(tvec, np.float64).reshape(3)
    return T


def outlier_mask(
    view_rms: npt.ArrayLike, k: float = 3.0, max_rms: float | None = None
) -> np.ndarray:
    """Which views are outliers by their RMS.

    Args:
        view_rms: per-view RMS (px).
        k: a view is an outlier above max(median + k * 1.4826 * MAD, 2 * median).
        max_rms: also an outlier above this absolute RMS (px), if given.

    Returns:
        Boolean mask, True for outliers.
    """
    r = np.asarray(view_rms, np.float64)
    med = float(np.median(r))
    mad = _MAD_SCALE * float(np.median(np.abs(r - med)))
    bad = r > max(med + k * mad, 2.0 * med)
    if max_rms is not None:
        bad |= r > max_rms
    return bad


def _reject_outliers(
    fit: Callable[[np.ndarray], tuple[object, F64]],
    names: Sequence[str],
    reject_k: float,
    max_view_rms: float | None,
    too_few: Callable[[np.ndarray], str | None],
    what: str,
) -> tuple[object, np.ndarray, F64]:
    """Fit on every view, reject the outliers by `outlier_mask`, refit, until none is left
    (at most 3 rounds of rejection).

    Args:
        fit: kept view indices -> (the fit, per-view RMS of those views in px).
        names: a name per view. reject_k, max_view_rms: as for `outlier_mask`.
        too_few: view indices that would be left -> None when they still suffice, else why not
            (the outliers are then kept, with a warning).
        what: the views' name in the log ("outlier views", "stereo: outlier pairs").

    Returns:
        (the last fit, the kept indices, their RMS).
    """
    kept = np.ones(len(names), bool)
    for rnd in range(4):
        idx = np.flatnonzero(kept)
        result, rms = fit(idx)
        bad = outlier_mask(rms, reject_k, max_view_rms)
        if rnd == 3 or not bad.any():
            break
        why = too_few(idx[~bad])
        if why is not None:
            log.warning("%s %s kept: rejecting them would leave %s", what,
                        [names[i] for i in idx[bad]], why)  # fmt: skip
            break
        kept[idx[bad]] = False
        log.info("rejected %s %s (RMS %s px)", what, [names[i] for i in idx[bad]],
                 np.round(rms[bad], 3).tolist())  # fmt: skip
    return result, idx, rms


def calibrate_camera(
    detections: Sequence[Detection | None],
    board: Board,
    names: Sequence[str] | None = None,
    *,
    model: str = "pinhole",
    stage_z: Sequence[float] | None = None,
    reject_k: float = 3.0,
    max_view_rms: float | None = None,
    min_views: int = 3,
    flags: int = 0,
) -> CameraCalibration:
    """Calibrate one camera from board detections.

    Args:
        detections: one per image (None where the board was not found: skipped, logged).
        board: the target (square in metres).
        names: a name per image (file names), used in messages and results.
        model: "pinhole" (k1 k2 p1 p2 k3), "rational" (k1..k4 + p1 p2) or "fisheye" (k1..k4).
        stage_z: one stage distance per image (metres): calibrate as one non-coplanar target in
            the stage frame (board at z = Z_i) and return T_stage_camera.
        reject_k: outlier threshold factor on the per-view RMS (see `outlier_mask`).
        max_view_rms: absolute per-view RMS threshold (px), or None.
        min_views: fewest views to calibrate from (stage mode: 2, at two distinct distances).
        flags: extra OpenCV calibration flags (e.g. cv2.CALIB_FIX_ASPECT_RATIO).

    Returns:
        The CameraCalibration.

    Raises:
        CalibrationError: no board in any image, too few views, differing image sizes, or a
        failed optimisation.
    """
    if model not in MODELS:
        raise CalibrationError(f"model {model!r}: expected one of {', '.join(MODELS)}")
    names = _names(names, len(detections))
    if stage_z is not None and len(stage_z) != len(detections):
        raise CalibrationError(
            f"{len(stage_z)} stage distances for {len(detections)} images: give one per image"
        )
    keep = [i for i, d in enumerate(detections) if d is not None]
    _check_found(keep, names, min_views if stage_z is None else 2)
    size = _common_size([detections[i] for i in keep], [names[i] for i in keep])
    dets = [detections[i] for i in keep]
    kept_names = [names[i] for i in keep]
    if stage_z is not None:
        zs = np.asarray(stage_z, np.float64)[keep]
        return _calibrate_stage(
            dets, board, kept_names, zs, size, model, reject_k, max_view_rms, flags
        )
    obj = [d.object_points(board) for d in dets]
    img = [d.image_points for d in dets]
    return _calibrate_with_rejection(
        obj, img, kept_names, size, model, reject_k, max_view_rms, min_views, flags
    )


def _names(names: Sequence[str] | None, n: int) -> list[str]:
    if names is None:
        return [f"image {i}" for i in range(n)]
    if len(names) != n:
        raise CalibrationError(f"{len(names)} names for {n} images")
    return [str(s) for s in names]


def _check_found(keep: list[int], names: list[str], min_views: int) -> None:
    if not keep:
        shown = ", ".join(names[:10]) + (", ..." if len(names) > 10 else "")
        raise CalibrationError(
            f"no board found in any image ({shown}): check --board and --board-type"
        )
    if len(keep) < min_views:
        found = ", ".join(names[i] for i in keep)
        raise CalibrationError(
            f"too few views: the board was found in {len(keep)} of {len(names)} images ({found});"
            f" need at least {min_views}"
        )


def _common_size(dets: Sequence[Detection], names: Sequence[str]) -> tuple[int, int]:
    size = dets[0].size
    for d, n in zip(dets, names, strict=True):
        if d.size != size:
            raise CalibrationError(
                f"image size {d.size[0]}x{d.size[1]} differs from {size[0]}x{size[1]} ({names[0]})",
                path=n,
            )
    return size


def _calibrate_with_rejection(
    obj: list[F64],
    img: list[F64],
    names: list[str],
    size: tuple[int, int],
    model: str,
    reject_k: float,
    max_view_rms: float | None,
    min_views: int,
    flags: int,
) -> CameraCalibration:
    """Calibrate, reject outlier views, recalibrate until none is left (at most 3 rounds)."""

    def fit(idx: np.ndarray) -> tuple[tuple[CameraModel, list[F64]], F64]:
        cam, poses = _calibrate_views(
            [obj[i] for i in idx], [img[i] for i in idx], size, model, flags
        )
        rms = [reprojection_rms(cam, obj[i], img[i], T) for i, T in zip(idx, poses, strict=True)]
        return (cam, poses), np.array(rms)

    def too_few(rest: np.ndarray) -> str | None:
        return None if len(rest) >= min_views else f"fewer than {min_views} views"

    (cam, poses), idx, rms = _reject_outliers(
        fit, names, reject_k, max_view_rms, too_few, "outlier views"
    )
    rejected = np.setdiff1d(np.arange(len(obj)), idx)
    rej_rms = np.array([_view_rms_free(cam, obj[i], img[i]) for i in rejected])
    n = np.array([len(obj[i]) for i in idx])
    return _kept_result(cam, names, idx, rms, n, rej_rms, tuple(poses))


def _kept_result(
    cam: CameraModel,
    names: Sequence[str],
    idx: np.ndarray,
    rms: F64,
    n_points: np.ndarray,
    rejected_rms: F64,
    T_cam_board: tuple[F64, ...],
    T_stage_camera: F64 | None = None,
) -> CameraCalibration:
    """The CameraCalibration of the kept views idx (the others rejected); the overall RMS pools
    the views' squared errors by their point counts."""
    rejected = np.setdiff1d(np.arange(len(names)), idx)
    return CameraCalibration(
        camera=cam,
        rms=float(np.sqrt(np.sum(rms**2 * n_points) / n_points.sum())),
        names=tuple(names[i] for i in idx),
        view_rms=rms,
        rejected=tuple(names[i] for i in rejected),
        rejected_rms=rejected_rms,
        T_cam_board=T_cam_board,
        T_stage_camera=T_stage_camera,
    )


def _calibrate_views(
    obj: list[F64], img: list[F64], size: tuple[int, int], model: str, flags: int
) -> tuple[CameraModel, list[F64]]:
    """One OpenCV calibration run: the camera and the per-view poses."""
    o = [np.asarray(p, np.float64).reshape(-1, 1, 3) for p in obj]
    i = [np.asarray(p, np.float64).reshape(-1, 1, 2) for p in img]
    try:
        if model == "fisheye":
            f = (cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW) | flags
            _, K, D, rvecs, tvecs = cv2.fisheye.calibrate(
                o, i, size, np.eye(3), np.zeros(4), flags=f, criteria=_CRITERIA
            )
        else:
            f = _MODEL_FLAGS[model] | flags
            o32 = [p.astype(np.float32) for p in o]
            i32 = [p.astype(np.float32) for p in i]
            _, K, D, rvecs, tvecs = cv2.calibrateCamera(
                o32, i32, size, None, None, flags=f, criteria=_CRITERIA
            )
    except cv2.error as exc:
        raise CalibrationError(f"calibration failed ({model}): {exc.err or exc}") from exc
    cam = _camera_model(K, D, size, model)
    return cam, [_pose(r, t) for r, t in zip(rvecs, tvecs, strict=True)]


def _camera_model(K: np.ndarray, D: np.ndarray, size: tuple[int, int], model: str) -> CameraModel:
    D = np.asarray(D, np.float64).ravel()
    if model == "rational":
        D = D[:8]
    elif model == "pinhole":
        D = D[:5]
    return CameraModel(
        K=np.asarray(K, np.float64),
        D=D,
        width=size[0],
        height=size[1],
        model="fisheye" if model == "fisheye" else "pinhole",
    )


def _view_rms_free(cam: CameraModel, obj: F64, img: F64) -> float:
    """RMS of a view under a fixed camera with its own best pose (for rejected views)."""
    T = _solve_pose(cam, obj, img)
    return reprojection_rms(cam, obj, img, T)


def _solve_pose(cam: CameraModel, obj: F64, img: F64) -> F64:
    """Camera-from-object pose by PnP through the camera's distortion model."""
    if cam.model == "fisheye":
        und = cv2.fisheye.undistortPoints(img.reshape(-1, 1, 2), cam.K, cam.D[:4])
        ok, r, t = cv2.solvePnP(obj.reshape(-1, 1, 3), und, np.eye(3), None)
    else:
        ok, r, t = cv2.solvePnP(obj.reshape(-1, 1, 3), img.reshape(-1, 1, 2), cam.K, cam.D)
    if not ok:
        raise CalibrationError("PnP failed for a view")
    return _pose(r, t)


# ---------------------------------------------------------------------------------------------
# Stage (non-coplanar, Tsai-style) calibration


def _calibrate_stage(
    dets: list[Detection],
    board: Board,
    names: list[str],
    zs: F64,
    size: tuple[int, int],
    model: str,
    reject_k: float,
    max_view_rms: float | None,
    flags: int,
) -> CameraCalibration:
    """Board at z = Z_i of the stage frame in every image; one fixed camera pose."""
    if model == "fisheye":
        raise CalibrationError("--stage-z supports the pinhole and rational models, not fisheye")
    if len(np.unique(zs)) < 2:
        raise CalibrationError(
            "stage calibration needs views at two or more distinct distances; have "
            + ", ".join(f"{n} (z={z:g})" for n, z in zip(names, zs, strict=True))
        )

    def fit(idx: np.ndarray) -> tuple[tuple[CameraModel, F64, list[F64]], F64]:
        cam, T_cam_stage, obj, img = _stage_solve(
            [dets[i] for i in idx], board, zs[idx], size, model, flags
        )
        rms = [reprojection_rms(cam, o, p, T_cam_stage) for o, p in zip(obj, img, strict=True)]
        return (cam, T_cam_stage, obj), np.array(rms)

    def too_few(rest: np.ndarray) -> str | None:
        return None if len(np.unique(zs[rest])) >= 2 else "fewer than two distinct distances"

    (cam, T_cam_stage, obj), idx, rms = _reject_outliers(
        fit, names, reject_k, max_view_rms, too_few, "stage: outlier views"
    )
    rejected = np.setdiff1d(np.arange(len(dets)), idx)
    rej_rms = []
    for i in rejected:
        o, p = _stage_points(dets[i], board, zs[i], T_cam_stage, cam)
        rej_rms.append(reprojection_rms(cam, o, p, T_cam_stage))
    n = np.array([len(o) for o in obj])
    T_cam_board = tuple(T_cam_stage for _ in idx)
    return _kept_result(
        cam, names, idx, rms, n, np.array(rej_rms), T_cam_board, pose_inverse(T_cam_stage)
    )


def _stage_solve(
    dets: list[Detection], board: Board, zs: F64, size: tuple[int, int], model: str, flags: int
) -> tuple[CameraModel, F64, list[F64], list[F64]]:
    """Joint non-coplanar calibration: returns the camera, T_cam_stage and the per-view
    stage-frame object points and image points (reordered to the stage's board frame)."""
    planar = [d.object_points(board) for d in dets]
    img = [d.image_points for d in dets]
    # Rough intrinsics for orienting the views: principal point at the centre, one focal length
    # from the homographies (about 53 degrees of view when those are degenerate: parallel planes).
    K0 = cv2.initCameraMatrix2D(
        [p.astype(np.float32) for p in planar],
        [p.astype(np.float32) for p in img],
        size,
        aspectRatio=1.0,
    )
    if not 0.2 * max(size) < K0[0, 0] < 20 * max(size):
        K0 = np.array(
            [[max(size), 0, (size[0] - 1) / 2], [0, max(size), (size[1] - 1) / 2], [0, 0, 1.0]]
        )
    cam0 = CameraModel(K=K0, D=np.zeros(5), width=size[0], height=size[1])
    poses = [_solve_pose(cam0, o, p) for o, p in zip(planar, img, strict=True)]
    # The stage's motion direction in the camera frame, from the board centres against Z.
    centre = planar[0].mean(axis=0)
    c = np.array([T[:3, :3] @ centre + T[:3, 3] for T in poses])
    A = np.stack([np.ones_like(zs), zs], axis=1)
    d = np.linalg.lstsq(A, c, rcond=None)[0][1]
    speed = float(np.linalg.norm(d))
    log.info("stage: board centre moves %.3f x the stage distance (expected about 1)", speed)
    d = d / speed
    # Orient every view's board frame so that z follows the motion and x agrees with view 0.
    obj, img2 = [], []
    x_ref = None
    for det, T, z in zip(dets, poses, zs, strict=True):
        o2, p2, x_ref = _orient_view(det, board, T, d, x_ref)
        obj.append(np.column_stack([o2[:, :2], np.full(len(o2), z)]))
        img2.append(p2)
    # Joint solve of the stacked non-coplanar target (one view), from the DLT's intrinsics.
    X, x = np.concatenate(obj), np.concatenate(img2)
    o = [X.astype(np.float32).reshape(-1, 1, 3)]
    p = [x.astype(np.float32).reshape(-1, 1, 2)]
    f = _MODEL_FLAGS[model] | flags | cv2.CALIB_USE_INTRINSIC_GUESS
    K, D = _dlt_intrinsics(X, x), np.zeros(8 if model == "rational" else 5)
    try:
        # First with k1 only (robust start), then with the full model.
        stage1 = (
            f
            | cv2.CALIB_FIX_K2
            | cv2.CALIB_FIX_K3
            | cv2.CALIB_FIX_K4
            | (cv2.CALIB_ZERO_TANGENT_DIST)
        )
        _, K, D, _, _ = cv2.calibrateCamera(o, p, size, K, D, flags=stage1, criteria=_CRITERIA)
        _, K, D, rvecs, tvecs = cv2.calibrateCamera(o, p, size, K, D, flags=f, criteria=_CRITERIA)
    except cv2.error as exc:
        raise CalibrationError(f"stage calibration failed: {exc.err or exc}") from exc
    cam = _camera_model(K, D, size, model)
    return cam, _pose(rvecs[0], tvecs[0]), obj, img2


def _dlt_intrinsics(X: F64, x: F64) -> F64:
    """Intrinsics (zero skew) of the normalised DLT projection matrix of non-coplanar points."""

    # Hartley normalisation of both point sets.
    def norm(p: F64) -> F64:
        c = p.mean(axis=0)
        s = np.sqrt(p.shape[1]) / np.mean(np.linalg.norm(p - c, axis=1))
        N = np.eye(p.shape[1] + 1)
        N[:-1, :-1] *= s
        N[:-1, -1] = -s * c
        return N

    N3, N2 = norm(X), norm(x)
    Xh = (N3 @ np.column_stack([X, np.ones(len(X))]).T).T
    xh = (N2 @ np.column_stack([x, np.ones(len(x))]).T).T
    A = np.zeros((2 * len(X), 12))
    A[0::2, 0:4], A[0::2, 8:12] = Xh, -xh[:, :1] * Xh
    A[1::2, 4:8], A[1::2, 8:12] = Xh, -xh[:, 1:2] * Xh
    P = np.linalg.inv(N2) @ np.linalg.svd(A)[2][-1].reshape(3, 4) @ N3
    K = cv2.decomposeProjectionMatrix(P)[0]
    K = K / K[2, 2]
    # RQ leaves the signs of the focal lengths free: make them positive, drop the skew.
    K = np.array([[abs(K[0, 0]), 0.0, K[0, 2]], [0.0, abs(K[1, 1]), K[1, 2]], [0.0, 0.0, 1.0]])
    return K


def _orient_view(
    det: Detection, board: Board, T: F64, d: F64, x_ref: F64 | None
) -> tuple[F64, F64, F64]:
    """Board-frame points and image points of a view re-expressed so that the board frame's z
    axis points along the stage motion d and its x axis agrees with x_ref (the first view's).

    Grid boards are re-indexed by flipping rows and/or columns (their grid maps onto itself);
    ChArUco and asymmetric grids keep their ids and mirror y instead when z opposes d.
    Returns (points, image points, the chosen x axis in the camera frame)."""
    R = T[:3, :3]
    obj = det.object_points(board)
    if board.kind not in _GRID_BOARDS:
        s = 1.0 if R[:, 2] @ d > 0 else -1.0
        return obj * np.array([1.0, s, 1.0]), det.image_points, R[:, 0]
    # Each flip (rows, cols) turns the board frame's axes (x, y, z) by the signs below.
    candidates = []
    for fr, fc in ((False, False), (True, False), (False, True), (True, True)):
        sx, sz = (-1.0 if fc else 1.0), (-1.0 if fr != fc else 1.0)
        x_axis, z_axis = sx * R[:, 0], sz * R[:, 2]
        if z_axis @ d <= 0:
            continue
        score = x_axis @ x_ref if x_ref is not None else x_axis[0]
        candidates.append((score, fr, fc, x_axis))
    _, fr, fc, x_axis = max(candidates, key=lambda c: c[0])
    grid = det.image_points.reshape(board.rows, board.cols, 2)
    if fr:
        grid = grid[::-1]
    if fc:
        grid = grid[:, ::-1]
    return board.object_points(), grid.reshape(-1, 2), x_axis


def _stage_points(
    det: Detection, board: Board, z: float, T_cam_stage: F64, cam: CameraModel
) -> tuple[F64, F64]:
    """A (rejected) view's stage-frame points, oriented against the final stage pose."""
    T = _solve_pose(cam, det.object_points(board), det.image_points)
    d = T_cam_stage[:3, 2]
    o, p, _ = _orient_view(det, board, T, d, T_cam_stage[:3, 0])
    return np.column_stack([o[:, :2], np.full(len(o), z)]), p


# ---------------------------------------------------------------------------------------------
# Stereo


def calibrate_stereo(
    left: Sequence[Detection | None],
    right: Sequence[Detection | None],
    board: Board,
    names: Sequence[str] | None = None,
    *,
    model: str = "pinhole",
    reject_k: float = 3.0,
    max_view_rms: float | None = None,
    min_views: int = 3,
    flags: int = 0,
    fix_intrinsics: bool = False,
) -> StereoCalibration:
    """Calibrate a stereo rig from board detections in image pairs.

    Args:
        left, right: one detection per image of each side (None where not found).
        board: the target (square in metres).
        names: a name per pair (e.g. the left file names).
        model: "pinhole", "rational" or "fisheye" (both cameras).
        reject_k, max_view_rms, min_views, flags: as for `calibrate_camera` (a pair is an
            outlier when its RMS over both images is).
        fix_intrinsics: keep each camera's mono calibration and fit only R, T (the default
            refines intrinsics and extrinsics jointly, the maximum-likelihood rig).

    Returns:
        The StereoCalibration (R, T right-from-left, metres; rectification).

    Raises:
        CalibrationError: as for `calibrate_camera`, and when the two sides differ in size.
    """
    if len(left) != len(right):
        raise CalibrationError(f"{len(left)} left images but {len(right)} right images")
    names = _names(names, len(left))
    # Pairs where both sides see the board, with the points both sides share.
    pairs = []
    for i, (dl, dr) in enumerate(zip(left, right, strict=True)):
        if dl is None or dr is None:
            if (dl is None) != (dr is None):
                log.info("%s: board found on one side only: pair skipped", names[i])
            continue
        dl, dr = _common_points(dl, dr, board)
        if len(dl.ids) >= 6:
            pairs.append((i, dl, dr))
    _check_found([i for i, _, _ in pairs], names, min_views)
    idx_all = [i for i, _, _ in pairs]
    size = _common_size(
        [p[1] for p in pairs] + [p[2] for p in pairs], [names[i] for i in idx_all] * 2
    )
    obj = [dl.object_points(board) for _, dl, _ in pairs]
    pl = [dl.image_points for _, dl, _ in pairs]
    pr = [dr.image_points for _, _, dr in pairs]
    pair_names = [names[i] for i in idx_all]

    def fit(idx: np.ndarray) -> tuple[tuple[StereoRig, CameraCalibration, CameraCalibration], F64]:
        sub = [obj[i] for i in idx], [pl[i] for i in idx], [pr[i] for i in idx]
        # Each camera alone on the kept pairs (no rejection here: pairs are rejected jointly).
        cl, cr = (
            _calibrate_with_rejection(
                sub[0],
                side,
                [pair_names[i] for i in idx],
                size,
                model,
                np.inf,
                None,
                min_views,
                flags,
            )
            for side in (sub[1], sub[2])
        )
        stereo_flags = flags | (cv2.CALIB_FIX_INTRINSIC if fix_intrinsics else 0)
        rig, rms = _stereo_refine(cl.camera, cr.camera, *sub, size, model, stereo_flags)
        return (rig, cl, cr), rms

    def too_few(rest: np.ndarray) -> str | None:
        return None if len(rest) >= min_views else f"fewer than {min_views} pairs"

    (rig, cl, cr), idx, rms = _reject_outliers(
        fit, pair_names, reject_k, max_view_rms, too_few, "stereo: outlier pairs"
    )
    n = np.array([2 * len(obj[i]) for i in idx])
    total = float(np.sqrt(np.sum(rms**2 * n) / n.sum()))
    return StereoCalibration(
        rig=rig,
        rms=total,
        names=tuple(pair_names[i] for i in idx),
        pair_rms=rms,
        rejected=tuple(pair_names[i] for i in np.setdiff1d(np.arange(len(pairs)), idx)),
        left=cl,
        right=cr,
        rectification=rectify_rig(rig),
    )


def _common_points(dl: Detection, dr: Detection, board: Board) -> tuple[Detection, Detection]:
    """Restrict a pair to shared ids; re-index a grid board's right side when its detector
    ordering is turned 180 degrees (or flipped) against the left side."""
    if board.kind in _GRID_BOARDS:
        grid = dr.image_points.reshape(board.rows, board.cols, 2)
        shape_l = dl.image_points - dl.image_points.mean(axis=0)
        best = None
        for g in (grid, grid[::-1], grid[:, ::-1], grid[::-1, ::-1]):
            p = g.reshape(-1, 2)
            err = np.sum((p - p.mean(axis=0) - shape_l) ** 2)
            if best is None or err < best[0]:
                best = (err, p)
        return dl, Detection(image_points=best[1], ids=dr.ids, size=dr.size)
    common, il, ir = np.intersect1d(dl.ids, dr.ids, return_indices=True)
    return (
        Detection(image_points=dl.image_points[il], ids=common, size=dl.size),
        Detection(image_points=dr.image_points[ir], ids=common, size=dr.size),
    )


def _stereo_refine(
    cl: CameraModel,
    cr: CameraModel,
    obj: list[F64],
    pl: list[F64],
    pr: list[F64],
    size: tuple[int, int],
    model: str,
    flags: int,
) -> tuple[StereoRig, F64]:
    """Joint stereo refinement from the mono calibrations: the rig and per-pair RMS (px)."""
    o = [np.asarray(p, np.float64).reshape(-1, 1, 3) for p in obj]
    a = [np.asarray(p, np.float64).reshape(-1, 1, 2) for p in pl]
    b = [np.asarray(p, np.float64).reshape(-1, 1, 2) for p in pr]
    try:
        if model == "fisheye":
            f = cv2.fisheye.CALIB_FIX_SKEW | cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC
            if flags & cv2.CALIB_FIX_INTRINSIC:
                f |= cv2.fisheye.CALIB_FIX_INTRINSIC
            else:
                f |= cv2.fisheye.CALIB_USE_INTRINSIC_GUESS
            _, K1, D1, K2, D2, R, T, rvecs, tvecs = cv2.fisheye.stereoCalibrate(
                o, a, b, cl.K, cl.D[:4], cr.K, cr.D[:4], size, flags=f, criteria=_CRITERIA
            )
        else:
            f = _MODEL_FLAGS[model] | flags
            if not f & cv2.CALIB_FIX_INTRINSIC:
                f |= cv2.CALIB_USE_INTRINSIC_GUESS
            o32 = [p.astype(np.float32) for p in o]
            _, K1, D1, K2, D2, R, T, _, _, rvecs, tvecs, _ = cv2.stereoCalibrateExtended(
                o32,
                [p.astype(np.float32) for p in a],
                [p.astype(np.float32) for p in b],
                cl.K.copy(),
                cl.D.copy(),
                cr.K.copy(),
                cr.D.copy(),
                size,
                None,
                None,
                flags=f,
                criteria=_CRITERIA,
            )
    except cv2.error as exc:
        raise CalibrationError(f"stereo calibration failed ({model}): {exc.err or exc}") from exc
    left = _camera_model(K1, D1, size, model)
    right = _camera_model(K2, D2, size, model)
    rig = StereoRig(
        left=left, right=right, R=np.asarray(R, np.float64), T=np.asarray(T, np.float64).ravel()
    )
    rms = []
    for i in range(len(o)):
        T_l = _pose(rvecs[i], tvecs[i])
        T_r = rig.T_right_left @ T_l
        e1 = _project(left, obj[i], T_l) - pl[i]
        e2 = _project(right, obj[i], T_r) - pr[i]
        rms.append(np.sqrt(np.mean(np.concatenate([np.sum(e1**2, 1), np.sum(e2**2, 1)]))))
    return rig, np.array(rms)


# ---------------------------------------------------------------------------------------------
# Synthetic board images (tests, simulators)


def chessboard_shade(
    board: Board,
    x: npt.ArrayLike,
    y: npt.ArrayLike,
    levels: tuple[float, float] = (0.0, 255.0),
    mount: float | None = None,
) -> F64:
    """Grey level of a printed chessboard at board-frame points: black and white squares around
    the inner corners, one square of white margin, the mount beyond it.

    Args:
        board: the chessboard. x, y: board-frame coordinates (metres), any shape.
        levels: (black, white) grey levels. mount: grey beyond the margin (None: white).

    Returns:
        The grey levels, the shape of x.
    """
    qx = np.floor(np.asarray(x, np.float64) / board.square)
    qy = np.floor(np.asarray(y, np.float64) / board.square)
    cols, rows = board.cols, board.rows
    squares = (qx >= -1) & (qx < cols) & (qy >= -1) & (qy < rows)
    black = squares & ((qx + qy) % 2 == 0)
    val = np.where(black, levels[0], levels[1])
    if mount is not None:
        paper = (qx >= -2) & (qx < cols + 1) & (qy >= -2) & (qy < rows + 1)
        val = np.where(paper, val, mount)
    return val


def board_texture(board: Board, px_per_square: int = 48) -> tuple[np.ndarray, float, float]:
    """A grey image of the board's printed pattern, one square of white margin around it.

    Args:
        board: the target.
        px_per_square: texels per square (or grid spacing).

    Returns:
        (texture uint8 HxW, x0, y0): the board-frame position (metres) of the texture's
        top-left texel corner; texel size is board.square / px_per_square.
    """
    s, n = board.square, px_per_square
    if board.kind == "charuco":
        w, h = (board.cols + 2) * n, (board.rows + 2) * n
        tex = board.charuco().generateImage((w, h), marginSize=n, borderBits=1)
        return tex, -s, -s
    pts = board.object_points()[:, :2]
    lo, hi = pts.min(axis=0) - 2 * s, pts.max(axis=0) + 2 * s
    w, h = np.round((hi - lo) / s * n).astype(int)
    # Texel centres in board coordinates.
    u, v = np.meshgrid((np.arange(w) + 0.5) * s / n + lo[0], (np.arange(h) + 0.5) * s / n + lo[1])
    if board.kind == "chessboard":
        tex = chessboard_shade(board, u, v).astype(np.uint8)
    else:
        tex = np.full((h, w), 255, np.uint8)
        radius = (0.25 if board.kind == "circles" else 0.3) * s * n / s
        for x, y in pts:
            c = ((x - lo[0]) / s * n - 0.5, (y - lo[1]) / s * n - 0.5)
            cv2.circle(
                tex,
                (round(c[0] * 16), round(c[1] * 16)),
                round(radius * 16),
                0,
                -1,
                cv2.LINE_AA,
                shift=4,
            )
    return tex, float(lo[0]), float(lo[1])


def render_board(
    board: Board,
    camera: CameraModel,
    T_cam_board: F64,
    *,
    supersample: int = 3,
    background: int = 110,
    px_per_square: int = 48,
) -> np.ndarray:
    """Render a board seen by a distorted camera (pinhole or fisheye), antialiased.

    Args:
        board: the target.
        camera: the camera (its distortion is applied exactly: every pixel's ray is traced).
        T_cam_board: 4x4 camera-from-board pose (metres).
        supersample: rays per pixel along each axis (area-averaged).
        background: grey level where the ray misses the board.
        px_per_square: texture resolution.

    Returns:
        uint8 grey image, camera.height x camera.width.
    """
    tex, x0, y0 = board_texture(board, px_per_square)
    s = supersample
    w, h = camera.width, camera.height
    rays = pixel_rays(camera, s).reshape(-1, 3)
    # Intersect each ray with the board plane (z = 0 in the board frame).
    R, t = T_cam_board[:3, :3], T_cam_board[:3, 3]
    n = R[:, 2]
    x, y = rays[:, 0], rays[:, 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = (n @ t) / (x * n[0] + y * n[1] + n[2])
    # Board-frame coordinates R^T (lam * ray - t), column by column (faster than a matmul).
    px, py, pz = x * lam - t[0], y * lam - t[1], lam - t[2]
    texel = board.square / px_per_square
    bx = px * R[0, 0] + py * R[1, 0] + pz * R[2, 0]
    by = px * R[0, 1] + py * R[1, 1] + pz * R[2, 1]
    mx = ((bx - x0) / texel - 0.5).astype(np.float32)
    my = ((by - y0) / texel - 0.5).astype(np.float32)
    bad = ~(lam > 0)
    mx[bad], my[bad] = -1e6, -1e6
    img = cv2.remap(
        tex,
        mx.reshape(h * s, w * s),
        my.reshape(h * s, w * s),
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=background,
    )
    return cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
