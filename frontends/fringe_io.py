"""Capture folders of the fringe contract (issue 17): read, write, and the real captures' adapter.

A capture folder holds capture.json and one folder per camera, cam0..camN-1, with frame i of
capture.json's "frames" in a grey PNG (8 or 16 bit) named with at least 3 digits from 000. A
folder written by `endofuse patterns` also holds source/000.png.. (what the projector or display
shows); readers ignore it. Writes are atomic: the folder is built beside its target under a
temporary name and renamed into place.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import tempfile
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from engine.active.fringe.capture import CaptureSpec, FrameSpec, pattern_values
from engine.errors import InputError

_FRAME = re.compile(r"^(\d{3,})\.png$")
_CAM = re.compile(r"^cam(\d+)$")
SOURCE_DIR = "source"


@dataclass(frozen=True)
class Capture:
    """A capture folder read into memory."""

    path: Path
    spec: CaptureSpec
    images: list[np.ndarray]  # per camera (F, H, W) float32 grey levels in [0, 1]
    saturated: list[np.ndarray]  # per camera (H, W) bool: any frame at the top code
    bit_depth: int  # 8 or 16


def read_spec(path: str | os.PathLike) -> CaptureSpec:
    """capture.json of a capture folder (or the file itself), validated."""
    p = Path(path)
    f = p / "capture.json" if p.is_dir() else p
    if not f.is_file():
        raise InputError("capture.json not found (a capture folder holds capture.json)", path=f)
    try:
        data = json.loads(f.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise InputError(f"not readable JSON ({e})", path=f) from None
    return CaptureSpec.from_json(data, f)


def _camera_dirs(root: Path) -> list[Path]:
    found = {}
    for d in root.iterdir():
        m = _CAM.match(d.name)
        if m and d.is_dir():
            found[int(m.group(1))] = d
    if not found:
        raise InputError("no camera folders (expected cam0, cam1, ...)", path=root)
    for i in range(max(found) + 1):
        if i not in found:
            raise InputError(
                f"cam{i} missing (camera folders are cam0..cam{max(found)})", path=root
            )
    return [found[i] for i in range(len(found))]


def _frame_files(cam: Path, n_frames: int) -> list[Path]:
    frames: dict[int, Path] = {}
    for f in cam.iterdir():
        m = _FRAME.match(f.name)
        if m:
            i = int(m.group(1))
            if i in frames:
                raise InputError(f"frame {i} twice ({frames[i].name}, {f.name})", path=cam)
            frames[i] = f
    if len(frames) != n_frames:
        raise InputError(
            f"{len(frames)} frame PNGs but capture.json has {n_frames} frames", path=cam
        )
    for i in range(n_frames):
        if i not in frames:
            raise InputError(f"frame file missing (expected {i:03d}.png)", path=cam, frame=i)
    return [frames[i] for i in range(n_frames)]


def _read_grey(f: Path, frame: int) -> np.ndarray:
    img = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError("unreadable PNG", path=f, frame=frame)
    if img.ndim != 2:
        raise InputError(
            f"not a grey PNG ({img.shape[2]} channels; expected 8- or 16-bit grey)",
            path=f,
            frame=frame,
        )
    if img.dtype not in (np.uint8, np.uint16):
        raise InputError(f"{img.dtype} PNG; expected 8- or 16-bit grey", path=f, frame=frame)
    return img


def read_capture(path: str | os.PathLike) -> Capture:
    """Read a capture folder.

    Raises:
        InputError: (one line, naming the file) a missing capture.json or frame file, a frame
            count that differs from capture.json, a colour or unreadable PNG, image sizes or bit
            depths that differ, no camera folders, a capture whose lit pixels are all saturated.
    """
    root = Path(path)
    if not root.is_dir():
        raise InputError("capture folder not found", path=root)
    spec = read_spec(root)
    n = len(spec.frames)
    images, saturated = [], []
    shape = depth = None
    for cam in _camera_dirs(root):
        files = _frame_files(cam, n)
        stack = None
        top = None
        for i, f in enumerate(files):
            raw = _read_grey(f, i)
            if shape is None:
                shape, depth = raw.shape, raw.dtype
            if raw.shape != shape:
                raise InputError(
                    f"image size {raw.shape[1]}x{raw.shape[0]} differs from the capture's "
                    f"{shape[1]}x{shape[0]}",
                    path=f,
                    frame=i,
                )
            if raw.dtype != depth:
                raise InputError(f"bit depth {raw.dtype} differs from {depth}", path=f, frame=i)
            if stack is None:
                stack = np.empty((n, *shape), np.float32)
                top = np.zeros(shape, bool)
            code = np.iinfo(raw.dtype).max
            top |= raw == code
            np.multiply(raw, np.float32(1.0 / code), out=stack[i])
        # lit pixels: those the patterns change by at least 5 % of full scale
        lit = (stack.max(axis=0) - stack.min(axis=0)) >= 0.05
        if lit.any() and top[lit].all():
            raise InputError(
                f"every lit pixel is saturated in some frame (top code {np.iinfo(depth).max}): "
                "lower the exposure or the source's brightness",
                path=cam,
            )
        images.append(stack)
        saturated.append(top)
    return Capture(root, spec, images, saturated, 8 if depth == np.uint8 else 16)


@contextlib.contextmanager
def atomic_dir(path: str | os.PathLike) -> Iterator[Path]:
    """Build a folder under a temporary sibling name; it replaces `path` only when the block
    succeeds (an existing folder is replaced only when it is empty or holds a capture.json)."""
    path = Path(path)
    if path.exists():
        if not path.is_dir():
            raise InputError("exists and is not a folder", path=path)
        if any(path.iterdir()) and not (path / "capture.json").exists():
            raise InputError(
                "exists, is not empty and holds no capture.json: not replaced", path=path
            )
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
    try:
        yield tmp
        old = None
        if path.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".old", dir=path.parent))
            os.replace(path, old / path.name)
        os.replace(tmp, path)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _codes(img: np.ndarray, bit_depth: int) -> np.ndarray:
    dtype = np.uint8 if bit_depth == 8 else np.uint16
    img = np.asarray(img)
    if np.issubdtype(img.dtype, np.integer):
        if img.min(initial=0) < 0 or img.max(initial=0) > np.iinfo(dtype).max:
            raise InputError(f"integer image outside 0..{np.iinfo(dtype).max}")
        return img.astype(dtype)
    top = np.iinfo(dtype).max
    return np.round(np.clip(img, 0.0, 1.0) * top).astype(dtype)


def _write_png(f: Path, img: np.ndarray) -> None:
    if not cv2.imwrite(str(f), img):
        raise InputError("could not write PNG", path=f)


def _write_json(folder: Path, spec: CaptureSpec) -> None:
    (folder / "capture.json").write_text(json.dumps(spec.to_json(), indent=1) + "\n")


def write_capture(
    path: str | os.PathLike,
    spec: CaptureSpec,
    images: Sequence[np.ndarray],
    bit_depth: int = 8,
) -> Path:
    """Write a capture folder atomically.

    Args:
        path: the folder (replaced when it already is a capture folder).
        spec: the capture's contract.
        images: per camera (F, H, W): floats in [0, 1] or integer codes.
        bit_depth: 8 or 16.

    Raises:
        InputError: no cameras, a frame count that differs from spec, sizes that differ.
    """
    if bit_depth not in (8, 16):
        raise InputError(f"bit depth must be 8 or 16, got {bit_depth}")
    if not len(images):
        raise InputError("no camera images to write")
    shapes = {np.shape(c)[1:] for c in images}
    if len(shapes) != 1:
        raise InputError(f"camera image sizes differ: {sorted(shapes)}")
    for k, cam in enumerate(images):
        if np.ndim(cam) != 3 or len(cam) != len(spec.frames):
            raise InputError(f"cam{k}: {len(cam)} images for {len(spec.frames)} frames")
    with atomic_dir(path) as tmp:
        _write_json(tmp, spec)
        for k, cam in enumerate(images):
            d = tmp / f"cam{k}"
            d.mkdir()
            for i, img in enumerate(cam):
                _write_png(d / f"{i:03d}.png", _codes(img, bit_depth))
    return Path(path)


def write_patterns(path: str | os.PathLike, spec: CaptureSpec) -> Path:
    """Write what a source shows: path/capture.json and path/source/000.png.. (8-bit grey, the
    contract's pattern values), atomically. Camera frames added later as path/cam0/000.png..
    make it a capture folder."""
    ys, xs = np.mgrid[0 : spec.height, 0 : spec.width].astype(np.float64)
    with atomic_dir(path) as tmp:
        _write_json(tmp, spec)
        d = tmp / SOURCE_DIR
        d.mkdir()
        for i, f in enumerate(spec.frames):
            img = pattern_values(f, spec.width, spec.height, xs, ys)
            _write_png(d / f"{i:03d}.png", _codes(img, 8))
    return Path(path)


# The real capture ../shared/data/structured-light/fringe-4step-multifreq/raw: 4-step phase
# shifts at 4, 8, 16 and 32 periods across a 1920x1080 projector, scan_f* along x (columns),
# scanh_f* along y, frames nNN = step NN (I_n = A + B cos(phi - 2 pi n / 4)); no Gray code, no
# white or black frame. The projector size: 32 periods of the author's proj_u (proj_v) match the
# finest phase at a period of 59.97 (33.74) projector pixels, i.e. 1920 / 32 and 1080 / 32.
FRINGE4_SOURCE = (1920, 1080)
FRINGE4_FREQUENCIES = (4, 8, 16, 32)


def link_fringe4_capture(raw: str | os.PathLike, out: str | os.PathLike) -> Path:
    """A capture folder for the fringe-4step-multifreq frames: out/capture.json and symlinks
    out/cam0/NNN.png to the raw files (the real folder is only read).

    Raises:
        InputError: a raw frame file is missing.
    """
    raw = Path(raw)
    w, h = FRINGE4_SOURCE
    frames, files = [], []
    for prefix, axis, length in (("scan", "x", w), ("scanh", "y", h)):
        for f in FRINGE4_FREQUENCIES:
            for n in range(4):
                src = raw / f"{prefix}_f{f:03d}_n{n:02d}.png"
                if not src.is_file():
                    raise InputError("raw frame missing", path=src)
                frames.append(FrameSpec("phase", axis=axis, period=length / f, step=n, steps=4))
                files.append(src.resolve())
    spec = CaptureSpec("projector", w, h, tuple(frames))
    with atomic_dir(out) as tmp:
        _write_json(tmp, spec)
        (tmp / "cam0").mkdir()
        for i, src in enumerate(files):
            (tmp / "cam0" / f"{i:03d}.png").symlink_to(src)
    return Path(out)
