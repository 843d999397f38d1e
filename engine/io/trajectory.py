"""Trajectory files: TUM, KITTI, EuRoC ground-truth csv and 7-Scenes per-frame 4x4 poses.

Every reader returns ``(timestamps, poses)``: timestamps (N,) float64 in seconds and poses (N, 4, 4)
float64 ``T_world_cam`` (world-from-camera, or world-from-body for EuRoC: maps body coordinates to
world coordinates), lengths in metres. Bad input raises ``InputError`` naming the file, the line and
what was expected.

Quaternions: the files and this module use Hamilton unit quaternions. TUM lines and scipy's
``Rotation.from_quat`` order them ``qx qy qz qw`` (scalar last); EuRoC csv orders them
``qw qx qy qz``.
"""

from __future__ import annotations

import logging
import os
import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation

from engine import units
from engine.errors import InputError
from engine.io.atomic import atomic_open
from engine.types import F64

logger = logging.getLogger(__name__)


def tum_header(unit: str = units.METRES) -> str:
    """The convention line of a TUM file this module writes (without the leading "# ").

    Args:
        unit: the translations' length unit (engine/units.py: metres or arbitrary).
    """
    return (
        "timestamp tx ty tz qx qy qz qw | T_world_cam (world-from-camera), "
        f"timestamp in seconds, translation in {units.unit_words(unit)}, "
        "unit quaternion scalar-last"
    )


# Tolerances for accepting a pose read from a file (printed values carry few digits).
_QUAT_NORM_TOL = 0.1
_ORTHO_TOL = 1e-2


def quat_xyzw_to_matrix(q_xyzw: npt.ArrayLike) -> F64:
    """Convert unit quaternions (scalar last) to rotation matrices.

    Args:
        q_xyzw: (4,) or (N, 4) quaternions ``qx qy qz qw``; they are normalised.

    Returns:
        (3, 3) or (N, 3, 3) float64 rotation matrices.
    """
    return Rotation.from_quat(np.asarray(q_xyzw, dtype=np.float64)).as_matrix()


def matrix_to_quat_xyzw(R: npt.ArrayLike) -> F64:
    """Convert rotation matrices to unit quaternions (scalar last, ``qw >= 0``).

    Args:
        R: (3, 3) or (N, 3, 3) rotation matrices.

    Returns:
        (4,) or (N, 4) float64 quaternions ``qx qy qz qw`` with non-negative ``qw``.
    """
    q = Rotation.from_matrix(np.asarray(R, dtype=np.float64)).as_quat()
    return np.where(q[..., 3:4] < 0.0, -q, q)


def poses_from_tq(t_xyz: npt.ArrayLike, q_xyzw: npt.ArrayLike) -> F64:
    """Build 4x4 poses from translations and scalar-last quaternions.

    Args:
        t_xyz: (N, 3) translations.
        q_xyzw: (N, 4) quaternions ``qx qy qz qw``.

    Returns:
        (N, 4, 4) float64 homogeneous poses.
    """
    t = np.asarray(t_xyz, dtype=np.float64).reshape(-1, 3)
    poses = np.tile(np.eye(4), (len(t), 1, 1))
    if len(t):
        poses[:, :3, :3] = quat_xyzw_to_matrix(np.asarray(q_xyzw, dtype=np.float64).reshape(-1, 4))
    poses[:, :3, 3] = t
    return poses


def _numeric_rows(
    path: Path, ncols: int | None, min_cols: int, delim: str | None, expected: str
) -> tuple[F64, list[int]]:
    """Parse a text file of numbers: the (N, C) matrix and the 1-based line number of each row."""
    if not path.is_file():
        raise InputError(f"trajectory file not found (expected {expected})", path=path)
    rows: list[list[float]] = []
    line_nos: list[int] = []
    with open(path, encoding="utf-8-sig") as f:
        for line_no, line in enumerate(f, start=1):
            text = line.strip()
            if not text or text.startswith("#"):
                continue
            fields = text.split(delim) if delim else text.split()
            fields = [s.strip() for s in fields]
            n = len(fields)
            if (ncols is not None and n != ncols) or n < min_cols:
                want = f"{ncols}" if ncols is not None else f"at least {min_cols}"
                raise InputError(
                    f"line {line_no}: expected {want} numbers ({expected}), got {n}", path=path
                )
            try:
                values = [float(s) for s in fields]
            except ValueError:
                raise InputError(
                    f"line {line_no}: expected numbers ({expected}), got {text[:80]!r}", path=path
                ) from None
            if not np.all(np.isfinite(values)):
                raise InputError(f"line {line_no}: non-finite value ({expected})", path=path)
            rows.append(values)
            line_nos.append(line_no)
    if not rows:
        raise InputError(f"no poses found (expected lines of {expected})", path=path)
    width = ncols if ncols is not None else min(len(r) for r in rows)
    return np.array([r[:width] for r in rows], dtype=np.float64), line_nos


def _check_timestamps(t: F64, line_nos: list[int], path: Path) -> None:
    """Require non-decreasing timestamps (real files repeat a stamp now and then: logged)."""
    d = np.diff(t)
    bad = np.flatnonzero(d < 0.0)
    if bad.size:
        k = int(bad[0]) + 1
        raise InputError(
            f"line {line_nos[k]}: timestamp {float(t[k])!r} is earlier than the previous one "
            f"({float(t[k - 1])!r}); expected timestamps in increasing order",
            path=path,
        )
    repeats = np.flatnonzero(d == 0.0)
    if repeats.size:
        logger.warning(
            "%s: %d repeated timestamps (first at line %d)",
            path,
            repeats.size,
            line_nos[int(repeats[0]) + 1],
        )


def _check_quaternions(q: F64, line_nos: list[int], path: Path) -> None:
    """Require quaternions of (nearly) unit norm; name the first offending line."""
    norms = np.linalg.norm(q, axis=1)
    bad = np.flatnonzero(np.abs(norms - 1.0) > _QUAT_NORM_TOL)
    if bad.size:
        k = int(bad[0])
        raise InputError(
            f"line {line_nos[k]}: quaternion norm {norms[k]:.4g}, expected a unit quaternion",
            path=path,
        )


def _check_rotations(poses: F64, where: Sequence[str], path: Path | None) -> None:
    """Require the 3x3 blocks to be rotations (orthonormal, det +1) within the file's precision."""
    R = poses[:, :3, :3]
    ortho = np.linalg.norm(np.swapaxes(R, 1, 2) @ R - np.eye(3), axis=(1, 2))
    det = np.linalg.det(R)
    bad = np.flatnonzero((ortho > _ORTHO_TOL) | (det <= 0.0))
    if bad.size:
        k = int(bad[0])
        raise InputError(
            f"{where[k]}: the 3x3 block is not a rotation (|R^T R - I| = {ortho[k]:.3g}, "
            f"det = {det[k]:.4g}); expected a rigid world-from-camera pose",
            path=path,
        )


def read_tum(path: str | os.PathLike) -> tuple[F64, F64]:
    """Read a TUM trajectory: lines ``timestamp tx ty tz qx qy qz qw``, ``#`` comments.

    Args:
        path: text file; world-from-camera poses, seconds and metres.

    Returns:
        (timestamps (N,) s, T_world_cam (N, 4, 4)).
    """
    path = Path(path)
    mat, line_nos = _numeric_rows(path, 8, 8, None, "timestamp tx ty tz qx qy qz qw")
    _check_timestamps(mat[:, 0], line_nos, path)
    _check_quaternions(mat[:, 4:8], line_nos, path)
    return mat[:, 0].copy(), poses_from_tq(mat[:, 1:4], mat[:, 4:8])


def tum_unit(path: str | os.PathLike) -> str:
    """The length unit a TUM file states in its first line, as write_tum writes it.

    Args:
        path: a TUM file.

    Returns:
        units.ARBITRARY when the convention line says arbitrary units, else units.METRES (files
        of other tools say nothing: TUM is metres).
    """
    try:
        with open(path, encoding="utf-8-sig") as f:
            first = f.readline().strip()
    except (OSError, UnicodeDecodeError):
        return units.METRES
    return units.ARBITRARY if first == f"# {tum_header(units.ARBITRARY)}" else units.METRES


def write_tum(
    path: str | os.PathLike,
    timestamps: npt.ArrayLike,
    poses: npt.ArrayLike,
    header: str = "",
    unit: str = units.METRES,
) -> Path:
    """Write a TUM trajectory atomically (temp file in the same folder, then ``os.replace``).

    Args:
        path: destination file.
        timestamps: (N,) seconds.
        poses: (N, 4, 4) T_world_cam in metres (or the arbitrary unit of a monocular run).
        header: optional extra comment line written after the convention line.
        unit: the translations' unit, stated in the convention line (engine/units.py).

    Returns:
        The written path.
    """
    path = Path(path)
    t = np.asarray(timestamps, dtype=np.float64).reshape(-1)
    P = np.asarray(poses, dtype=np.float64)
    if P.ndim != 3 or P.shape[1:] != (4, 4) or len(P) != len(t):
        raise InputError(
            f"expected N timestamps and (N, 4, 4) poses, got {t.shape} and {P.shape}", path=path
        )
    q = matrix_to_quat_xyzw(P[:, :3, :3]) if len(P) else np.zeros((0, 4))
    lines = [f"# {tum_header(unit)}\n"]
    if header:
        lines.extend(f"# {h}\n" for h in header.splitlines())
    # repr() of a float64 is the shortest text that reads back to the same value.
    for ti, xyz, qi in zip(t, P[:, :3, 3], q, strict=True):
        values = [ti, *xyz, *qi]
        lines.append(" ".join(repr(float(v)) for v in values) + "\n")
    with atomic_open(path, "w") as f:
        f.writelines(lines)
    return path


def read_kitti(
    path: str | os.PathLike,
    times_path: str | os.PathLike | None = None,
    rate_hz: float = 10.0,
) -> tuple[F64, F64]:
    """Read KITTI odometry poses: 12 numbers a line, row-major 3x4 world-from-camera, metres.

    Args:
        path: poses file.
        times_path: optional ``times.txt`` (one time in seconds a line). It may hold more lines
            than the poses file (a truncated pose file): the first N times are used.
        rate_hz: frame rate used for timestamps when ``times_path`` is None (KITTI: 10 Hz).

    Returns:
        (timestamps (N,) s, T_world_cam (N, 4, 4)).
    """
    path = Path(path)
    mat, line_nos = _numeric_rows(path, 12, 12, None, "12 numbers: row-major 3x4 pose")
    poses = np.tile(np.eye(4), (len(mat), 1, 1))
    poses[:, :3, :] = mat.reshape(-1, 3, 4)
    _check_rotations(poses, [f"line {n}" for n in line_nos], path)
    if times_path is None:
        return np.arange(len(poses), dtype=np.float64) / rate_hz, poses
    times_path = Path(times_path)
    tmat, t_lines = _numeric_rows(times_path, 1, 1, None, "one time in seconds")
    if len(tmat) < len(poses):
        raise InputError(
            f"{len(tmat)} times for {len(poses)} poses in {path}; expected at least one per pose",
            path=times_path,
        )
    if len(tmat) > len(poses):
        logger.info("%s: using the first %d of %d times", times_path, len(poses), len(tmat))
    t = tmat[: len(poses), 0].copy()
    _check_timestamps(t, t_lines, times_path)
    return t, poses


def read_euroc_csv(path: str | os.PathLike) -> tuple[F64, F64]:
    """Read an EuRoC ``state_groundtruth_estimate0/data.csv`` (or a csv with the same 8 columns).

    Columns: timestamp [ns], p_RS_R x y z [m], q_RS w x y z, then anything (velocities, biases).

    Args:
        path: csv file, ``#`` header line.

    Returns:
        (timestamps (N,) s, T_R_S (N, 4, 4): world (R) from body/IMU (S)).
    """
    path = Path(path)
    mat, line_nos = _numeric_rows(
        path, None, 8, ",", "timestamp_ns, px, py, pz, qw, qx, qy, qz, ..."
    )
    t = mat[:, 0] / 1e9
    _check_timestamps(t, line_nos, path)
    q_wxyz = mat[:, 4:8]
    _check_quaternions(q_wxyz, line_nos, path)
    return t, poses_from_tq(mat[:, 1:4], np.roll(q_wxyz, -1, axis=1))


def read_pose_files(
    paths: str | os.PathLike | Sequence[str | os.PathLike], rate_hz: float = 30.0
) -> tuple[F64, F64]:
    """Read 7-Scenes style per-frame pose files: each holds one 4x4 world-from-camera matrix.

    Args:
        paths: a folder (its ``*.pose.txt`` files, sorted by the frame number in the name) or
            a sequence of files in frame order.
        rate_hz: frame rate for the timestamps (the files carry none; 7-Scenes: 30 Hz).

    Returns:
        (timestamps (N,) s = index / rate_hz, T_world_cam (N, 4, 4)).
    """
    if isinstance(paths, (str, os.PathLike)):
        folder = Path(paths)
        if not folder.is_dir():
            raise InputError("expected a folder of *.pose.txt files", path=folder)
        files = sorted(folder.glob("*.pose.txt"), key=_frame_sort_key)
        if not files:
            raise InputError("no *.pose.txt files in folder", path=folder)
    else:
        files = [Path(p) for p in paths]
        if not files:
            raise InputError("empty list of pose files")
    poses = np.empty((len(files), 4, 4))
    for k, f in enumerate(files):
        mat, line_nos = _numeric_rows(f, 4, 4, None, "4 rows of 4 numbers: a 4x4 pose")
        if len(mat) != 4:
            raise InputError(f"expected 4 rows of 4 numbers, got {len(mat)} rows", path=f)
        if np.max(np.abs(mat[3] - [0.0, 0.0, 0.0, 1.0])) > 1e-6:
            raise InputError(f"line {line_nos[3]}: expected the last row 0 0 0 1", path=f)
        _check_rotations(mat[None], [f"lines {line_nos[0]}-{line_nos[2]}"], f)
        poses[k] = mat
    return np.arange(len(files), dtype=np.float64) / rate_hz, poses


def read_trajectory(
    path: str | os.PathLike, times_path: str | os.PathLike | None = None
) -> tuple[F64, F64]:
    """Read a trajectory, choosing the format from the path and the first data line.

    A folder is read as 7-Scenes pose files, ``*.csv`` as EuRoC, a text file with 12 numbers a
    line as KITTI and one with 8 as TUM.

    Args:
        path: file or folder.
        times_path: KITTI ``times.txt`` (used only for KITTI files).

    Returns:
        (timestamps (N,) s, poses (N, 4, 4)).
    """
    path = Path(path)
    if path.is_dir():
        return read_pose_files(path)
    if path.suffix.lower() == ".csv":
        return read_euroc_csv(path)
    if not path.is_file():
        raise InputError("trajectory file not found", path=path)
    with open(path, encoding="utf-8-sig") as f:
        first = next((s for s in f if s.strip() and not s.lstrip().startswith("#")), "")
    n = len(first.split())
    if n == 12:
        return read_kitti(path, times_path)
    if n == 8:
        return read_tum(path)
    raise InputError(
        f"cannot tell the format: first data line has {n} fields; expected 8 (TUM) or 12 (KITTI)",
        path=path,
    )


def _frame_sort_key(p: Path) -> tuple[int, str]:
    """Sort ``frame-000012.pose.txt`` by its number, then by name."""
    m = re.search(r"(\d+)", p.name)
    return (int(m.group(1)) if m else -1, p.name)
