"""Bilinear sampling of an image at scattered pixel positions (OpenCV's remap)."""

from __future__ import annotations

import cv2
import numpy as np
import numpy.typing as npt

F32 = npt.NDArray[np.float32]

# cv2.remap takes maps of fewer than 32768 rows and columns: the points are laid out in rows.
_ROW = 4096


def bilinear_sample(
    image: np.ndarray, uv: npt.ArrayLike, border: int = cv2.BORDER_REPLICATE
) -> F32:
    """Bilinear samples of an image at pixel positions (pixel centres at integers).

    The interpolation runs in the image's own dtype (a uint8 image gives rounded values, as
    cv2.remap does), the result is float32.

    Args:
        image: HxW or HxWxC image of a dtype cv2.remap takes.
        uv: (N, 2) positions (column, row).
        border: OpenCV border mode outside the image (replicated edges by default).

    Returns:
        (N, C) float32 samples (C = 1 for a grey image).
    """
    xy = np.asarray(uv, np.float32).reshape(-1, 2)
    n = len(xy)
    channels = image.shape[2] if image.ndim == 3 else 1
    if n == 0:
        return np.zeros((0, channels), np.float32)
    cols = min(n, _ROW)
    rows = -(-n // cols)
    pad = np.zeros((rows * cols, 2), np.float32)
    pad[:n] = xy
    m = pad.reshape(rows, cols, 2)
    out = cv2.remap(image, m[..., 0], m[..., 1], cv2.INTER_LINEAR, None, border)
    return out.reshape(rows * cols, channels)[:n].astype(np.float32)
