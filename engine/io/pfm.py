"""PFM (portable float map) reading and writing, as used by Middlebury for disparity, by OpenCV.

The PFM header is ``PF`` (3 channels) or ``Pf`` (1 channel), then ``width height``, then a scale
whose sign gives the byte order (negative = little-endian). Rows are stored bottom to top; OpenCV's
codec handles both byte orders and the row order. Channels are returned and written in the file's
order (R, G, B for ``PF``), not OpenCV's BGR.
"""

from __future__ import annotations

import re
from pathlib import Path

import cv2
import numpy as np
import numpy.typing as npt

from engine.errors import InputError
from engine.io.atomic import atomic_open

_HEADER = re.compile(rb"(PF|Pf)\s+(\d+)\s+(\d+)\s+([-+0-9.eE]+)\s")


def read_pfm(path: str | Path) -> npt.NDArray[np.float32]:
    """Read a PFM file.

    Args:
        path: file to read.

    Returns:
        float32 array HxW (``Pf``) or HxWx3 (``PF``), top row first; inf/NaN kept as stored.
    """
    p = Path(path)
    if not p.is_file():
        raise InputError("PFM file not found", path=p)
    data = p.read_bytes()
    if data[:2] not in (b"PF", b"Pf"):
        raise InputError(f"not a PFM file (magic {data[:2]!r}, expected PF or Pf)", path=p)
    # The size check here gives one clear line instead of OpenCV's log of a short read.
    head = _HEADER.match(data)
    if head is None:
        raise InputError("bad PFM header: expected PF|Pf, width, height, scale", path=p)
    w, h = int(head[2]), int(head[3])
    count = w * h * (3 if head[1] == b"PF" else 1)
    if len(data) - head.end() < 4 * count:
        have = (len(data) - head.end()) // 4
        raise InputError(f"PFM data truncated: {have} of {count} floats", path=p)
    a = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if a is None or a.dtype != np.float32:
        raise InputError("unreadable PFM file (bad header or truncated data)", path=p)
    # OpenCV divides the values by the header's |scale|; the file's own values (Middlebury's
    # convention: the scale's sign gives the byte order only) are the stored floats
    scale = abs(float(head[4]))
    if scale not in (0.0, 1.0):
        a = a * np.float32(scale)
    # OpenCV hands 3 channels over as BGR; the file holds RGB.
    return np.ascontiguousarray(a[..., ::-1] if a.ndim == 3 else a)


def write_pfm(path: str | Path, array: npt.ArrayLike) -> None:
    """Write a float array as little-endian PFM (rows bottom to top), atomically.

    Args:
        path: destination; written to a temporary file beside it and renamed into place.
        array: HxW or HxWx3 numbers (converted to float32; NaN and inf preserved).
    """
    a = np.asarray(array, dtype=np.float32)
    if not (a.ndim == 2 or (a.ndim == 3 and a.shape[2] == 3)):
        raise ValueError(f"PFM holds HxW or HxWx3 arrays, got shape {a.shape}")
    # OpenCV takes 3 channels as BGR and stores RGB: hand it the array reversed.
    ok, buf = cv2.imencode(".pfm", np.ascontiguousarray(a[..., ::-1] if a.ndim == 3 else a))
    if not ok:
        raise InputError("PFM encoding failed", path=Path(path))
    with atomic_open(path, "wb") as f:
        f.write(buf.tobytes())
