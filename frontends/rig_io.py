"""The active rig file: OpenCV FileStorage YAML, the format of record.

Keys: camera_K, camera_D, camera_width, camera_height; projector_K, projector_D,
projector_width, projector_height (the projector's virtual image plane, in which the dot centres
lie); R, T (projector-from-camera: x_p = R x_c + T); unit ('mm' or 'm', applies to T); dots
(N x 2 dot centres in projector pixels, row-major over the matrix), dot_rows, dot_cols.
Each dot's ray is its own (the dots need not lie on a grid), so a calibration of per-dot rays
through one centre is stored by the same keys. Optional: calib_sigma_px, the projector
calibration's residual scale (projector pixels; older files lack it). Readers return metres.
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from engine.active.rays import ActiveRig
from engine.errors import CalibrationError, InputError
from engine.io.atomic import atomic_open
from engine.types import CameraModel

_UNIT_TO_M = {"mm": 1e-3, "m": 1.0}
KEYS = (
    "camera_K",
    "camera_D",
    "camera_width",
    "camera_height",
    "projector_K",
    "projector_D",
    "projector_width",
    "projector_height",
    "R",
    "T",
    "unit",
    "dots",
    "dot_rows",
    "dot_cols",
)


def save_rig(path: str | os.PathLike, rig: ActiveRig, unit: str = "mm") -> Path:
    """Write the rig file (atomically).

    Args:
        path: a .yaml/.yml file. rig: the rig (metres). unit: the file's length unit.

    Returns:
        The written path.
    """
    if unit not in _UNIT_TO_M:
        raise CalibrationError(f"unit {unit!r}: expected 'mm' or 'm'", path=path)
    p = Path(path)
    if p.suffix.lower() not in (".yaml", ".yml"):
        raise InputError("the rig file must end in .yaml or .yml", path=path)
    tmp = p.with_name(p.name + ".tmp.yaml")
    fs = cv2.FileStorage(str(tmp), cv2.FILE_STORAGE_WRITE)
    fs.write("camera_K", rig.camera.K)
    fs.write("camera_D", np.asarray(rig.camera.D, float).reshape(1, -1))
    fs.write("camera_width", int(rig.camera.width))
    fs.write("camera_height", int(rig.camera.height))
    fs.write("projector_K", rig.projector.K)
    fs.write("projector_D", np.asarray(rig.projector.D, float).reshape(1, -1))
    fs.write("projector_width", int(rig.projector.width))
    fs.write("projector_height", int(rig.projector.height))
    fs.write("R", np.asarray(rig.R, float))
    fs.write("T", np.ravel(rig.T).reshape(3, 1) / _UNIT_TO_M[unit])
    fs.write("unit", unit)
    fs.write("dots", np.asarray(rig.dots, float))
    fs.write("dot_rows", int(rig.dot_rows))
    fs.write("dot_cols", int(rig.dot_cols))
    if rig.calib_sigma_px is not None:
        fs.write("calib_sigma_px", float(rig.calib_sigma_px))
    fs.release()
    data = tmp.read_bytes()
    tmp.unlink()
    with atomic_open(p, "wb") as fh:
        fh.write(data)
    return p


def load_rig(path: str | os.PathLike) -> ActiveRig:
    """Read a rig file.

    Returns:
        The ActiveRig in metres.

    Raises:
        InputError: the file is missing. CalibrationError: a key is missing or a matrix has the
        wrong size.
    """
    p = Path(path)
    if not p.is_file():
        raise InputError("rig file not found", path=p)
    fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_READ)
    if not fs.isOpened():
        raise CalibrationError("not an OpenCV FileStorage file", path=p)
    try:
        missing = [k for k in KEYS if fs.getNode(k).empty()]
        if missing:
            raise CalibrationError(
                f"missing keys {', '.join(missing)}; expected {', '.join(KEYS)}", path=p
            )

        def mat(key: str, shape: tuple[int, ...] | None) -> np.ndarray:
            m = fs.getNode(key).mat()
            if m is None:
                raise CalibrationError(f"{key} is not a matrix", path=p)
            m = np.asarray(m, float)
            if shape is not None and m.size != int(np.prod(shape)):
                raise CalibrationError(
                    f"{key} has {m.size} values; expected {'x'.join(map(str, shape))}", path=p
                )
            return m.reshape(shape) if shape is not None else m.ravel()

        unit = fs.getNode("unit").string()
        if unit not in _UNIT_TO_M:
            raise CalibrationError(f"unit {unit!r}: expected 'mm' or 'm'", path=p)
        rows, cols = int(fs.getNode("dot_rows").real()), int(fs.getNode("dot_cols").real())
        camera = CameraModel(
            K=mat("camera_K", (3, 3)),
            D=mat("camera_D", None),
            width=int(fs.getNode("camera_width").real()),
            height=int(fs.getNode("camera_height").real()),
        )
        projector = CameraModel(
            K=mat("projector_K", (3, 3)),
            D=mat("projector_D", None),
            width=int(fs.getNode("projector_width").real()),
            height=int(fs.getNode("projector_height").real()),
        )
        dots = mat("dots", None)
        if dots.size != 2 * rows * cols:
            raise CalibrationError(
                f"dots has {dots.size // 2} points; expected dot_rows x "
                f"dot_cols = {rows}x{cols} = {rows * cols}",
                path=p,
            )
        sigma = fs.getNode("calib_sigma_px")
        if not sigma.empty() and not (sigma.isReal() and np.isfinite(sigma.real())):
            raise CalibrationError("calib_sigma_px is not a number", path=p)
        return ActiveRig(
            camera=camera,
            projector=projector,
            R=mat("R", (3, 3)),
            T=mat("T", (3,)) * _UNIT_TO_M[unit],
            dots=dots.reshape(-1, 2),
            dot_rows=rows,
            dot_cols=cols,
            calib_sigma_px=None if sigma.empty() else float(sigma.real()),
        )
    finally:
        fs.release()
