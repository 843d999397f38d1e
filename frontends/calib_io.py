"""Read and write camera calibrations; every reader returns metres.

Formats read by `load_calibration` (dispatch on what the path is):

- OpenCV FileStorage YAML/XML, the format of record: K1, D1, K2, D2, R, T (right-from-left,
  x_right = R @ x_left + T), image_width, image_height, unit ("mm" or "m"), optional
  distortion_model ("pinhole" or "fisheye"). Aliases: M1/M2 for K1/K2 (OpenCV's stereo sample),
  camera_matrix/distortion_coefficients (OpenCV's calibration sample, mono) and
  camera_K/camera_D/camera_width/camera_height (mono). A stereo file with R/T must state its unit.
  A file with M1/D1/M2/D2 but no R/T (intrinsics only) gives the LEFT CameraModel (a warning is
  logged); use `load_camera(path, side="right")` for the other one.
- Kalibr camchain YAML (cam0/cam1, intrinsics [fu fv pu pv], radtan/equidistant, T_cn_cnm1, metres).
- EuRoC/ASL sensor.yaml (one camera per file, metres); a mav0 folder (or its parent) holding
  cam0/sensor.yaml and cam1/sensor.yaml gives the rig T_right_left = inv(T_B_C1) @ T_B_C0.
- Hamlyn / scikit-surgery text files in one folder (pass the folder or any calib.* file):
  calib.{left,right}.intrinsic(s).txt (3x3), calib.{left,right}.distortion.txt (OpenCV order),
  calib.l2r.4x4 / calib.l2r.txt = T_right_left (maps left coordinates to right ones), or
  calib.r2l.txt / calib.r2l.4x4 = T_left_right (inverted on read); millimetres. Both conventions
  were verified on the real data: with them Hamlyn f7 triangulates in front of the cameras
  (median z 64.5 mm) and the laparoscope chessboard corners rectify to equal rows (median
  |dy| 0.54 px) and triangulate to 3.07 mm squares (3 mm board); the opposite readings give
  negative depth, and 128 px row errors respectively.
- Middlebury calib.txt (cam0, cam1, baseline in mm, width, height) and KITTI calib.txt (P0, P1
  rectified projections, metres) as stereo rigs; a plain text file with a 3x3 K (9 numbers) or
  fx fy cx cy (4 numbers) as a distortion-free mono camera.
- JSON with the OpenCV keys (matrices as nested or flat lists).

Image size: taken from the file when it has one, else from `image_size=(width, height)`, else
from the images (png/jpg/bmp/tif) in the calibration's folder or, if none, in its first immediate
subfolder holding images: the most common size among up to 12 of them (logged). Otherwise
a CalibrationError.
"""

from __future__ import annotations

import json
import logging
import os
import re
import struct
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from engine.camera import check_camera, check_rig, pose_inverse
from engine.errors import CalibrationError, InputError
from engine.masks import check_mask
from engine.types import F64, CameraModel, StereoRig

log = logging.getLogger(__name__)

Calibration = StereoRig | CameraModel
ImageSize = tuple[int, int]

_UNIT_TO_M = {"mm": 1e-3, "m": 1.0}
_IMAGE_EXTS = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".ppm", ".pgm"}
_OPENCV_EXPECTED = (
    "OpenCV FileStorage with K1, D1 (+ K2, D2, R, T, unit for stereo), image_width, image_height"
)
_HAMLYN_INTRINSICS = ("calib.{}.intrinsic.txt", "calib.{}.intrinsics.txt")
_HAMLYN_L2R = ("calib.l2r.4x4", "calib.l2r.txt")
_HAMLYN_R2L = ("calib.r2l.4x4", "calib.r2l.txt")
_HAMLYN_PREFIXES = ("calib.left.", "calib.right.", "calib.l2r.", "calib.r2l.")
_KALIBR_MODELS = {"radtan": "pinhole", "radial-tangential": "pinhole", "equidistant": "fisheye"}


def load_calibration(path: str | Path, image_size: ImageSize | None = None) -> Calibration:
    """Load a calibration in any supported format (see the module docstring).

    Args:
        path: a calibration file, or a folder (EuRoC mav0, Hamlyn/scikit-surgery text files,
            Middlebury/KITTI calib.txt).
        image_size: (width, height) for formats that do not store it; overrides the images
            found beside the file. Ignored (but checked) when the file states its own size.

    Returns:
        A StereoRig (T in metres) for stereo calibrations, else a CameraModel.

    Raises:
        CalibrationError: missing file, unreadable or unknown format, missing key, bad unit.
    """
    p = Path(path)
    if not p.exists():
        raise CalibrationError("calibration file not found", path=p)
    if p.is_dir():
        return _load_folder(p, image_size)
    if p.name.startswith(_HAMLYN_PREFIXES) and _find_hamlyn(p.parent, "left") is not None:
        return _load_hamlyn(p.parent, image_size)
    suffix = p.suffix.lower()
    if suffix == ".json":
        return _from_mapping(_read_json(p), p, image_size)
    if suffix in (".yaml", ".yml", ".xml"):
        return _from_mapping(_read_yaml_or_xml(p), p, image_size)
    return _load_text(p, image_size)


def load_camera(
    path: str | Path, side: str = "left", image_size: ImageSize | None = None
) -> CameraModel:
    """Load one camera of a calibration (the mono camera, or one side of a rig).

    Args:
        path: as for `load_calibration`.
        side: "left" or "right" (the right camera of an intrinsics-only stereo file too).
        image_size: as for `load_calibration`.

    Returns:
        The CameraModel.
    """
    if side not in ("left", "right"):
        raise CalibrationError(f"side must be 'left' or 'right', got {side!r}", path=path)
    p = Path(path)
    if side == "right" and p.is_file() and p.suffix.lower() in (".yaml", ".yml", ".xml", ".json"):
        data = _read_json(p) if p.suffix.lower() == ".json" else _read_yaml_or_xml(p)
        k2 = _first_key(data, ("K2", "M2"))
        if k2 is not None and _first_key(data, ("R",)) is None:
            size = _mapping_size(data, p, image_size)
            return _camera(data[k2], data.get("D2"), size, p, _model_of(data, p), k2)
    calib = load_calibration(p, image_size)
    if isinstance(calib, StereoRig):
        return calib.left if side == "left" else calib.right
    if side == "right":
        raise CalibrationError("asked for the right camera of a mono calibration", path=p)
    return calib


def save_calibration(
    calib: Calibration,
    path: str | Path,
    unit: str = "mm",
    extra: Mapping[str, Any] | None = None,
) -> Path:
    """Write a calibration as OpenCV FileStorage YAML (the format of record), atomically.

    Args:
        calib: a StereoRig (T in metres) or a CameraModel.
        path: output file (.yaml/.yml; .xml writes XML).
        unit: "mm" or "m", the unit T is written in (stated in the file's `unit` key).
        extra: more keys written after the calibration (numbers, strings, lists of strings,
            numpy matrices), e.g. rectification matrices or calibration residuals. A mono file
            with extra keys also states `unit` (the unit of any lengths among them).

    Returns:
        The written path.
    """
    if unit not in _UNIT_TO_M:
        raise CalibrationError(f"unit must be 'mm' or 'm', got {unit!r}", path=path)
    p = Path(path)
    if p.suffix.lower() not in (".yaml", ".yml", ".xml"):
        raise CalibrationError("calibrations are saved as .yaml/.yml (or .xml)", path=p)
    if not p.parent.is_dir():
        raise CalibrationError("output folder does not exist", path=p)
    cams = [calib.left, calib.right] if isinstance(calib, StereoRig) else [calib]
    fd, tmp = tempfile.mkstemp(prefix=f".{p.stem}.", suffix=p.suffix, dir=p.parent)
    os.close(fd)
    try:
        fs = cv2.FileStorage(tmp, cv2.FILE_STORAGE_WRITE)
        fs.write("image_width", int(cams[0].width))
        fs.write("image_height", int(cams[0].height))
        fs.write("distortion_model", cams[0].model)
        for i, cam in enumerate(cams, start=1):
            fs.write(f"K{i}", np.asarray(cam.K, dtype=np.float64))
            fs.write(f"D{i}", np.asarray(cam.D, dtype=np.float64).reshape(1, -1))
        if isinstance(calib, StereoRig):
            fs.write("R", np.asarray(calib.R, dtype=np.float64))
            T = np.asarray(calib.T, dtype=np.float64).reshape(3, 1) / _UNIT_TO_M[unit]
            fs.write("T", T)
            fs.write("unit", unit)
        elif extra:
            fs.write("unit", unit)
        for key, value in (extra or {}).items():
            _write_node(fs, key, value)
        fs.release()
        os.replace(tmp, p)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return p


def load_stage_pose(path: str | Path) -> F64 | None:
    """The camera's pose in a translation stage's frame, from a stage-calibrated CAM.yaml.

    Args:
        path: an OpenCV YAML/XML file written by `endofuse calibrate camera --stage-z`
            (keys R_stage_camera, t_stage_camera in the file's `unit`).

    Returns:
        T_stage_camera (4x4, metres; maps camera coordinates to stage coordinates), or None when
        the file has no stage pose.
    """
    p = Path(path)
    if not p.is_file():
        raise CalibrationError("calibration file not found", path=p)
    data = _read_yaml_or_xml(p)
    if "R_stage_camera" not in data and "t_stage_camera" not in data:
        return None
    unit = data.get("unit")
    if unit not in _UNIT_TO_M:
        raise CalibrationError(
            f"missing or bad key unit ({unit!r}): expected 'mm' or 'm', the unit of t_stage_camera",
            path=p,
        )
    for key in ("R_stage_camera", "t_stage_camera"):
        if key not in data:
            raise CalibrationError(f"missing key {key} (stage calibration)", path=p)
    T = np.eye(4)
    T[:3, :3] = _matrix(data["R_stage_camera"], (3, 3), "R_stage_camera", p)
    T[:3, 3] = _matrix(data["t_stage_camera"], (3,), "t_stage_camera", p) * _UNIT_TO_M[unit]
    return T


def _write_node(fs: cv2.FileStorage, key: str, value: Any) -> None:
    """Write one value to a FileStorage: number, string, list of strings/numbers or matrix."""
    if isinstance(value, (str, int, float, np.integer, np.floating)):
        fs.write(key, value.item() if isinstance(value, np.generic) else value)
    elif isinstance(value, (list, tuple)) and all(isinstance(v, str) for v in value):
        fs.startWriteStruct(key, cv2.FileNode_SEQ)
        for v in value:
            fs.write("", v)
        fs.endWriteStruct()
    else:
        fs.write(key, np.asarray(value, dtype=np.float64))


def check_image_size(calib: Calibration, width: int, height: int, path: object = None) -> None:
    """Raise when frames of width x height do not match the calibration.

    Args:
        calib: the calibration (for a rig, the left camera's size is checked).
        width, height: the size of the frames.
        path: the calibration file or the source, named in the message.

    Raises:
        CalibrationError: naming both sizes, and the likely cause when the frames are 2x or 0.5x
        the calibrated size (or half height only: de-interlaced fields).
    """
    cam = calib.left if isinstance(calib, StereoRig) else calib
    if (int(width), int(height)) == (cam.width, cam.height):
        return
    msg = f"frames are {width}x{height} but the calibration is for {cam.width}x{cam.height}"
    rx, ry = width / cam.width, height / cam.height
    for factor, words in ((2.0, "2x"), (0.5, "0.5x")):
        if abs(rx - factor) < 0.02 and abs(ry - factor) < 0.02:
            msg += f" (the frames are {words} the calibrated size: rescale K or the frames)"
    if abs(rx - 1.0) < 0.02 and abs(ry - 0.5) < 0.02:
        msg += " (half height: de-interlaced fields? halve fy and cy or use full frames)"
    elif abs(rx - 1.0) < 0.02 and abs(ry - 2.0) < 0.02:
        msg += " (double height: calibrated on de-interlaced fields?)"
    raise CalibrationError(msg, path=path)


def load_mask(path: str | Path, width: int, height: int) -> np.ndarray:
    """Read a mask image (PNG, BMP...) and check it matches the frames.

    Args:
        path: the mask file (any non-zero grey above 127 is valid).
        width, height: the frame size.

    Returns:
        HxW uint8 mask with values 0 and 255.

    Raises:
        InputError: missing/unreadable file, or a size that differs from width x height.
    """
    p = Path(path)
    if not p.is_file():
        raise InputError("mask file not found", path=p)
    m = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
    if m is None:
        raise InputError("not a readable image (expected a PNG/BMP mask)", path=p)
    return check_mask(m, width, height, path=p)


def _load_folder(d: Path, image_size: ImageSize | None) -> Calibration:
    """Dispatch a folder: EuRoC mav0, Hamlyn text files, Kalibr camchain, calib.txt."""
    for mav in (d, d / "mav0"):
        if (mav / "cam0" / "sensor.yaml").is_file():
            return _load_euroc_folder(mav)
    if _find_hamlyn(d, "left") is not None:
        return _load_hamlyn(d, image_size)
    chains = sorted(d.glob("*camchain*.yaml"))
    if chains:
        return load_calibration(chains[0], image_size)
    for name in ("calib.yaml", "calib.yml", "calib.json", "calib.txt"):
        if (d / name).is_file():
            return load_calibration(d / name, image_size)
    raise CalibrationError(
        "no calibration found in folder (expected mav0/cam0/sensor.yaml, calib.left.intrinsic.txt,"
        " *camchain*.yaml, calib.yaml/json/txt)",
        path=d,
    )


def _read_yaml_or_xml(p: Path) -> dict[str, Any]:
    """Parse a file with OpenCV FileStorage (YAML 1.0 / XML), or plain YAML (Kalibr)."""
    head = p.read_bytes()[:64].lstrip()
    if head.startswith(b"%YAML") or head.startswith(b"<?xml") or head.startswith(b"<opencv"):
        try:
            fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_READ)
        except (cv2.error, SystemError) as exc:
            cause = exc.__cause__ or exc
            raise CalibrationError(f"unreadable OpenCV FileStorage: {cause}", path=p) from exc
        root = fs.root()
        data = {k: _node_to_python(root.getNode(k)) for k in root.keys()}
        fs.release()
        return data
    try:
        import yaml
    except ImportError as exc:
        raise CalibrationError(
            "plain YAML (Kalibr) needs PyYAML: pip install pyyaml", path=p
        ) from exc
    try:
        data = yaml.safe_load(p.read_text())
    except yaml.YAMLError as exc:
        raise CalibrationError(f"unreadable YAML: {exc}", path=p) from exc
    if not isinstance(data, dict):
        raise CalibrationError(f"expected a YAML mapping ({_OPENCV_EXPECTED})", path=p)
    return data


def _node_to_python(n: cv2.FileNode) -> Any:
    """Convert a FileNode tree to dicts, lists, numbers, strings and numpy matrices."""
    if n.isMap():
        keys = n.keys()
        if {"rows", "cols", "dt", "data"} <= set(keys):
            return n.mat()
        return {k: _node_to_python(n.getNode(k)) for k in keys}
    if n.isSeq():
        return [_node_to_python(n.at(i)) for i in range(n.size())]
    if n.isString():
        return n.string()
    if n.isInt():
        return int(n.real())
    if n.isReal():
        return n.real()
    return None


def _read_json(p: Path) -> dict[str, Any]:
    try:
        data = json.loads(p.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CalibrationError(f"unreadable JSON: {exc}", path=p) from exc
    if not isinstance(data, dict):
        raise CalibrationError(f"expected a JSON object ({_OPENCV_EXPECTED})", path=p)
    return data


def _first_key(data: Mapping[str, Any], names: tuple[str, ...]) -> str | None:
    return next((k for k in names if k in data and data[k] is not None), None)


def _from_mapping(data: dict[str, Any], p: Path, image_size: ImageSize | None) -> Calibration:
    """Interpret a parsed YAML/XML/JSON mapping: Kalibr, EuRoC or OpenCV keys."""
    if "cam0" in data:
        return _from_kalibr(data, p)
    if "sensor_type" in data:
        return _from_euroc(data, p)
    if "images" in data and _first_key(data, ("K1", "M1", "camera_matrix", "camera_K")) is None:
        raise CalibrationError(
            f"this is an image list, not a calibration ({_OPENCV_EXPECTED})", path=p
        )
    k1 = _first_key(data, ("K1", "M1", "camera_matrix", "camera_K"))
    if k1 is None:
        raise CalibrationError(_missing_keys_message(data), path=p)
    d1 = {
        "K1": "D1",
        "M1": "D1",
        "camera_matrix": "distortion_coefficients",
        "camera_K": "camera_D",
    }
    size = _mapping_size(data, p, image_size)
    model = _model_of(data, p)
    left = _camera(data[k1], data.get(d1[k1]), size, p, model, k1)
    k2 = _first_key(data, ("K2", "M2"))
    has_rt = "R" in data or "T" in data
    if k2 is None:
        if has_rt:
            raise CalibrationError(_missing_keys_message(data), path=p)
        return left
    if not has_rt:
        log.warning("%s: intrinsics only (no R, T): returning the left camera", p)
        return left
    for key in ("R", "T"):
        if key not in data:
            raise CalibrationError(f"missing key {key} (right-from-left extrinsics)", path=p)
    unit = data.get("unit")
    if unit not in _UNIT_TO_M:
        raise CalibrationError(
            f"missing or bad key unit ({unit!r}): expected 'mm' or 'm', the unit of T", path=p
        )
    right = _camera(data[k2], data.get("D2"), size, p, model, k2)
    R = _matrix(data["R"], (3, 3), "R", p)
    T = _matrix(data["T"], (3,), "T", p) * _UNIT_TO_M[unit]
    return _rig(left, right, R, T, p)


def _missing_keys_message(data: Mapping[str, Any]) -> str:
    """Which OpenCV keys a mapping lacks (the stereo set when it has any stereo key), and the
    keys it has instead."""
    has = {k for k in data if data[k] is not None}
    groups = [
        ("K1", "M1", "camera_matrix", "camera_K"),
        ("D1", "distortion_coefficients", "camera_D"),
    ]
    if has & {"K2", "M2", "D2", "R", "T"}:
        groups += [("K2", "M2"), ("D2",), ("R",), ("T",), ("unit",)]
    groups.append(("image_width", "camera_width", "image_size"))
    groups.append(("image_height", "camera_height", "image_size"))
    missing = [g[0] for g in groups if not has & set(g)]
    found = ", ".join(sorted(has)) or "none"
    word = "key" if len(missing) == 1 else "keys"
    return f"missing {word} {', '.join(missing)} (keys found: {found}); expected {_OPENCV_EXPECTED}"


def _mapping_size(data: Mapping[str, Any], p: Path, image_size: ImageSize | None) -> ImageSize:
    """Image size from the mapping's keys, else the argument, else images beside the file."""
    for wk, hk in (("image_width", "image_height"), ("camera_width", "camera_height")):
        if wk in data and hk in data:
            size = (int(data[wk]), int(data[hk]))
            if image_size is not None and tuple(image_size) != size:
                raise CalibrationError(
                    f"the file says {size[0]}x{size[1]} but image_size="
                    f"{image_size[0]}x{image_size[1]} was given",
                    path=p,
                )
            return size
    if "image_size" in data:
        w, h = np.ravel(np.asarray(data["image_size"], dtype=np.int64))[:2]
        return (int(w), int(h))
    return _size_from_images(p.parent, image_size, p)


def _model_of(data: Mapping[str, Any], p: Path) -> str:
    model = str(data.get("distortion_model", "pinhole"))
    model = {"radtan": "pinhole", "equidistant": "fisheye"}.get(model, model)
    if model not in ("pinhole", "fisheye"):
        raise CalibrationError(
            f"distortion_model {model!r} not supported (expected pinhole or fisheye)", path=p
        )
    return model


def _matrix(value: Any, shape: tuple[int, ...], name: str, p: Path) -> F64:
    """A float64 array of the given shape from nested/flat lists, numpy arrays or OpenCV
    matrix mappings ({"rows", "cols", "data"}, as in FileStorage JSON)."""
    if isinstance(value, Mapping) and "data" in value:
        value = value["data"]
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise CalibrationError(f"key {name} is not numeric", path=p) from exc
    if a.size != int(np.prod(shape)):
        raise CalibrationError(
            f"key {name} has {a.size} values, expected {'x'.join(map(str, shape))}", path=p
        )
    return np.ascontiguousarray(a.reshape(shape))


def _camera(
    K: Any, D: Any, size: ImageSize, p: Path, model: str = "pinhole", name: str = "K"
) -> CameraModel:
    """Build a CameraModel, checking K (called `name` in the file) and the distortion length."""
    Km = _matrix(K, (3, 3), name, p)
    if D is None:
        Dv = np.zeros(4 if model == "fisheye" else 5)
    else:
        try:
            Dv = np.asarray(D["data"] if isinstance(D, Mapping) else D, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise CalibrationError("distortion coefficients are not numeric", path=p) from exc
    Dv = np.ascontiguousarray(Dv.reshape(-1))
    allowed = (4,) if model == "fisheye" else (4, 5, 8, 12, 14)
    if Dv.size not in allowed:
        raise CalibrationError(
            f"{Dv.size} distortion coefficients for a {model} camera (expected one of {allowed})",
            path=p,
        )
    cam = CameraModel(K=Km, D=Dv, width=int(size[0]), height=int(size[1]), model=model)
    check_camera(cam, p, name)
    return cam


def _rig(left: CameraModel, right: CameraModel, R: F64, T: F64, p: Path) -> StereoRig:
    """Build a StereoRig, checking that R is a rotation and the baseline is finite, not zero."""
    R = np.ascontiguousarray(R, dtype=np.float64)
    T = np.ascontiguousarray(np.ravel(T), dtype=np.float64)
    rig = StereoRig(left=left, right=right, R=R, T=T)
    check_rig(rig, p)
    return rig


def _from_kalibr(data: dict[str, Any], p: Path) -> Calibration:
    """Kalibr camchain: cam0 (+ cam1 with T_cn_cnm1 = T_cam1_cam0), metres."""
    cams = [_kalibr_camera(data["cam0"], "cam0", p)]
    if "cam1" not in data:
        return cams[0]
    cams.append(_kalibr_camera(data["cam1"], "cam1", p))
    if "T_cn_cnm1" not in data["cam1"]:
        raise CalibrationError("missing key cam1.T_cn_cnm1 (cam1-from-cam0 transform)", path=p)
    T_c1_c0 = _matrix(data["cam1"]["T_cn_cnm1"], (4, 4), "cam1.T_cn_cnm1", p)
    return _rig(cams[0], cams[1], T_c1_c0[:3, :3], T_c1_c0[:3, 3], p)


def _kalibr_camera(c: Mapping[str, Any], name: str, p: Path) -> CameraModel:
    """One Kalibr/EuRoC camera: intrinsics [fu fv pu pv], distortion, resolution [w h]."""
    dist_key = "distortion_coeffs" if "distortion_coeffs" in c else "distortion_coefficients"
    for key in ("intrinsics", "resolution", dist_key, "distortion_model"):
        if key not in c:
            raise CalibrationError(f"missing key {name}.{key} (Kalibr/EuRoC camera)", path=p)
    if c.get("camera_model", "pinhole") != "pinhole":
        raise CalibrationError(
            f"{name}.camera_model {c['camera_model']!r} not supported (expected pinhole)", path=p
        )
    dm = str(c["distortion_model"])
    if dm not in _KALIBR_MODELS:
        raise CalibrationError(
            f"{name}.distortion_model {dm!r} not supported (expected radtan or equidistant)",
            path=p,
        )
    fu, fv, pu, pv = _matrix(c["intrinsics"], (4,), f"{name}.intrinsics", p)
    K = np.array([[fu, 0.0, pu], [0.0, fv, pv], [0.0, 0.0, 1.0]])
    w, h = _matrix(c["resolution"], (2,), f"{name}.resolution", p).astype(int)
    return _camera(K, c[dist_key], (int(w), int(h)), p, _KALIBR_MODELS[dm], f"{name}.intrinsics")


def _from_euroc(data: dict[str, Any], p: Path) -> CameraModel:
    """EuRoC/ASL sensor.yaml of one camera."""
    if data["sensor_type"] != "camera":
        raise CalibrationError(
            f"sensor_type is {data['sensor_type']!r}, expected a camera sensor.yaml", path=p
        )
    return _kalibr_camera(data, "sensor", p)


def _euroc_T_BS(p: Path) -> F64:
    data = _read_yaml_or_xml(p)
    if "T_BS" not in data:
        raise CalibrationError("missing key T_BS (body-from-sensor 4x4)", path=p)
    tbs = data["T_BS"]
    return _matrix(tbs["data"] if isinstance(tbs, dict) else tbs, (4, 4), "T_BS", p)


def _load_euroc_folder(mav: Path) -> Calibration:
    """EuRoC mav0: cam0 (+ cam1) sensor.yaml; T_right_left = inv(T_B_C1) @ T_B_C0, metres."""
    f0, f1 = mav / "cam0" / "sensor.yaml", mav / "cam1" / "sensor.yaml"
    left = _from_euroc(_read_yaml_or_xml(f0), f0)
    if not f1.is_file():
        return left
    right = _from_euroc(_read_yaml_or_xml(f1), f1)
    T_c1_c0 = pose_inverse(_euroc_T_BS(f1)) @ _euroc_T_BS(f0)
    return _rig(left, right, T_c1_c0[:3, :3], T_c1_c0[:3, 3], mav)


def _find_hamlyn(d: Path, side: str) -> Path | None:
    return next(
        (d / n.format(side) for n in _HAMLYN_INTRINSICS if (d / n.format(side)).is_file()), None
    )


def _loadtxt(p: Path) -> F64:
    try:
        return np.loadtxt(p, dtype=np.float64, ndmin=2)
    except ValueError as exc:
        raise CalibrationError(f"not a whitespace-separated number table: {exc}", path=p) from exc


def _hamlyn_extrinsics(p: Path) -> F64:
    """A 4x4, 3x4 or 4x3 (3x3 R then a row t) table as a 4x4 transform."""
    a = _loadtxt(p)
    M = np.eye(4)
    if a.shape in ((4, 4), (3, 4)):
        M[:3, :] = a[:3, :]
    elif a.shape == (4, 3):
        M[:3, :3], M[:3, 3] = a[:3, :], a[3, :]
    else:
        raise CalibrationError(f"extrinsics table is {a.shape}, expected 4x4, 3x4 or 4x3", path=p)
    return M


def _load_hamlyn(d: Path, image_size: ImageSize | None) -> Calibration:
    """Hamlyn / scikit-surgery calib.* text files (millimetres)."""
    size = _size_from_images(d, image_size, d)
    cams = []
    for side in ("left", "right"):
        kf = _find_hamlyn(d, side)
        if kf is None:
            cams.append(None)
            continue
        df = d / f"calib.{side}.distortion.txt"
        D = _loadtxt(df).ravel() if df.is_file() else None
        cams.append(_camera(_loadtxt(kf), D, size, kf))
    left, right = cams
    l2r = next((d / n for n in _HAMLYN_L2R if (d / n).is_file()), None)
    r2l = next((d / n for n in _HAMLYN_R2L if (d / n).is_file()), None)
    if right is None or (l2r is None and r2l is None):
        if right is not None or l2r is not None or r2l is not None:
            raise CalibrationError(
                "incomplete stereo calibration: need calib.right.intrinsic.txt and calib.l2r.4x4"
                " (or calib.l2r.txt / calib.r2l.txt)",
                path=d,
            )
        return left
    # l2r maps left-camera coordinates to right ones (T_right_left); r2l is its inverse.
    T_r_l = _hamlyn_extrinsics(l2r) if l2r is not None else pose_inverse(_hamlyn_extrinsics(r2l))
    return _rig(left, right, T_r_l[:3, :3], T_r_l[:3, 3] * _UNIT_TO_M["mm"], l2r or r2l)


def _load_text(p: Path, image_size: ImageSize | None) -> Calibration:
    """Middlebury or KITTI calib.txt, or a bare K (9 numbers) / fx fy cx cy (4 numbers)."""
    try:
        text = p.read_text()
    except UnicodeDecodeError as exc:
        raise CalibrationError(
            "binary file: not a supported calibration (expected OpenCV YAML/XML, Kalibr/EuRoC"
            " YAML, JSON or text)",
            path=p,
        ) from exc
    if re.search(r"^cam0\s*=", text, re.M):
        return _from_middlebury(text, p, image_size)
    if re.search(r"^P0\s*:", text, re.M):
        return _from_kitti(text, p, image_size)
    try:
        values = np.array(text.split(), dtype=np.float64)
    except ValueError as exc:
        raise CalibrationError(
            "unknown calibration format (expected OpenCV YAML/XML, Kalibr/EuRoC YAML, JSON,"
            " Hamlyn calib.* text, Middlebury/KITTI calib.txt or a 3x3 K)",
            path=p,
        ) from exc
    if values.size == 9:
        K = values.reshape(3, 3)
    elif values.size == 4:
        fx, fy, cx, cy = values
        K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    else:
        raise CalibrationError(
            f"{values.size} numbers: expected a 3x3 K (9) or fx fy cx cy (4)", path=p
        )
    return _camera(K, None, _size_from_images(p.parent, image_size, p), p)


def _from_middlebury(text: str, p: Path, image_size: ImageSize | None) -> StereoRig:
    """Middlebury 2014 calib.txt: rectified cam0/cam1, baseline in mm along +x."""
    fields = dict(re.findall(r"^(\w+)\s*=\s*(.+?)\s*$", text, re.M))
    for key in ("cam0", "cam1", "baseline"):
        if key not in fields:
            raise CalibrationError(f"missing key {key} (Middlebury calib.txt)", path=p)
    Ks = [
        np.array(fields[k].strip("[]").replace(";", " ").split(), float) for k in ("cam0", "cam1")
    ]
    if "width" in fields and "height" in fields:
        size = (int(fields["width"]), int(fields["height"]))
    else:
        size = _size_from_images(p.parent, image_size, p)
    left, right = (
        _camera(K, None, size, p, name=k) for K, k in zip(Ks, ("cam0", "cam1"), strict=True)
    )
    # Rectified rig: the right camera sits at +baseline on x, so x_right = x_left - (B, 0, 0).
    T = np.array([-float(fields["baseline"]) * _UNIT_TO_M["mm"], 0.0, 0.0])
    return _rig(left, right, np.eye(3), T, p)


def _from_kitti(text: str, p: Path, image_size: ImageSize | None) -> StereoRig:
    """KITTI odometry calib.txt: P0 (left grey) and P1 (right grey) = K [I | t], metres."""
    rows = dict(re.findall(r"^(P\d)\s*:\s*(.+?)\s*$", text, re.M))
    if "P1" not in rows:
        raise CalibrationError("missing key P1 (KITTI calib.txt)", path=p)
    P0, P1 = (np.array(rows[k].split(), float).reshape(3, 4) for k in ("P0", "P1"))
    size = _size_from_images(p.parent, image_size, p)
    left = _camera(P0[:, :3], None, size, p, name="P0")
    right = _camera(P1[:, :3], None, size, p, name="P1")
    T = np.linalg.solve(P1[:, :3], P1[:, 3]) - np.linalg.solve(P0[:, :3], P0[:, 3])
    return _rig(left, right, np.eye(3), T, p)


def _size_from_images(d: Path, image_size: ImageSize | None, p: Path) -> ImageSize:
    """The given size, else the size of the first image in d (or its immediate subfolders)."""
    if image_size is not None:
        w, h = (int(v) for v in image_size)
        return (w, h)
    candidates = sorted(f for f in d.iterdir() if f.suffix.lower() in _IMAGE_EXTS)
    if not candidates:
        subdirs = sorted(s for s in d.iterdir() if s.is_dir())
        for s in subdirs:
            candidates = sorted(f for f in s.iterdir() if f.suffix.lower() in _IMAGE_EXTS)
            if candidates:
                break
    # Read the headers of up to 12 images spread over the sorted list; take the most common size.
    picks = candidates[:: max(1, len(candidates) // 12)][:12]
    sizes: dict[ImageSize, list[Path]] = {}
    for f in picks:
        size = _image_file_size(f)
        if size is not None:
            sizes.setdefault(size, []).append(f)
    if sizes:
        size, files = max(sizes.items(), key=lambda kv: len(kv[1]))
        log.info("%s: image size %dx%d taken from %s", p, size[0], size[1], files[0])
        if len(sizes) > 1:
            log.warning("%s: images beside it have several sizes %s", p, sorted(sizes))
        return size
    raise CalibrationError(
        "no image size: the file states none and no image was found beside it (expected "
        "image_width and image_height in an OpenCV YAML, or one image of the calibrated size "
        "beside the file)",
        path=p,
    )


def _image_file_size(f: Path) -> ImageSize | None:
    """(width, height) from a PNG/BMP/JPEG header, else by decoding; None if unreadable."""
    with open(f, "rb") as fh:
        head = fh.read(65536)
    if head[:8] == b"\x89PNG\r\n\x1a\n" and len(head) >= 24:
        w, h = struct.unpack(">II", head[16:24])
        return (int(w), int(h))
    if head[:2] == b"BM" and len(head) >= 26:
        w, h = struct.unpack("<ii", head[18:26])
        return (int(w), abs(int(h)))
    if head[:2] == b"\xff\xd8":
        i = 2
        while i + 9 < len(head) and head[i] == 0xFF:
            marker = head[i + 1]
            seg = struct.unpack(">H", head[i + 2 : i + 4])[0]
            if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
                h, w = struct.unpack(">HH", head[i + 5 : i + 9])
                return (int(w), int(h))
            i += 2 + seg
    img = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
    return None if img is None else (int(img.shape[1]), int(img.shape[0]))
