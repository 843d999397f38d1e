"""PFM (portable float map) reading and writing, as used by Middlebury for disparity.

The PFM header is ``PF`` (3 channels) or ``Pf`` (1 channel), then ``width height``, then a scale
whose sign gives the byte order (negative = little-endian). Rows are stored bottom to top.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import numpy.typing as npt

from engine.errors import InputError
from frontends.atomic import atomic_open


def _read_token(f) -> bytes:
    tok = b""
    while True:
        c = f.read(1)
        if not c:
            return tok
        if c.isspace():
            if tok:
                return tok
            continue
        tok += c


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
    with p.open("rb") as f:
        magic = _read_token(f)
        if magic not in (b"PF", b"Pf"):
            raise InputError(f"not a PFM file (magic {magic!r}, expected PF or Pf)", path=p)
        try:
            w, h = int(_read_token(f)), int(_read_token(f))
            scale = float(_read_token(f))
        except ValueError as e:
            raise InputError(f"bad PFM header: {e}", path=p) from e
        channels = 3 if magic == b"PF" else 1
        dtype = np.dtype("<f4") if scale < 0 else np.dtype(">f4")
        count = w * h * channels
        data = np.frombuffer(f.read(count * 4), dtype=dtype)
    if data.size != count:
        raise InputError(f"PFM data truncated: {data.size} of {count} floats", path=p)
    shape = (h, w, channels) if channels == 3 else (h, w)
    return np.ascontiguousarray(np.flipud(data.reshape(shape)).astype(np.float32))


def write_pfm(path: str | Path, array: npt.ArrayLike) -> None:
    """Write a float array as little-endian PFM (rows bottom to top), atomically.

    Args:
        path: destination; written to a temporary file beside it and renamed into place.
        array: HxW or HxWx3 numbers (converted to float32; NaN and inf preserved).
    """
    a = np.asarray(array, dtype=np.float32)
    if a.ndim == 2:
        magic = b"Pf"
    elif a.ndim == 3 and a.shape[2] == 3:
        magic = b"PF"
    else:
        raise ValueError(f"PFM holds HxW or HxWx3 arrays, got shape {a.shape}")
    p = Path(path)
    h, w = a.shape[:2]
    header = magic + b"\n" + f"{w} {h}\n-1.0\n".encode()
    body = np.ascontiguousarray(np.flipud(a)).astype("<f4").tobytes()
    with atomic_open(p, "wb") as f:
        f.write(header + body)
