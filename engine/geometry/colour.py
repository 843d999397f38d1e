"""Grey conversion of the images that travel between stages (uint8 BGR, BGRA or grey)."""

from __future__ import annotations

import cv2
import numpy as np

from engine.errors import FrameError


def to_grey(image: np.ndarray) -> np.ndarray:
    """Grey image (OpenCV's BT.601 luma) of a BGR, BGRA, one-channel or grey array.

    Args:
        image: HxW, HxWx1, HxWx3 (BGR) or HxWx4 (BGRA), uint8, uint16 or float32.

    Returns:
        HxW grey of the same dtype (a grey input is returned as it is).

    Raises:
        FrameError: another shape.
    """
    img = np.asarray(image)
    if img.ndim == 2:
        return img
    if img.ndim != 3 or img.shape[2] not in (1, 3, 4):
        raise FrameError(f"expected a grey, BGR or BGRA image, got shape {img.shape}")
    if img.shape[2] == 1:
        return img[..., 0]
    return cv2.cvtColor(img, cv2.COLOR_BGRA2GRAY if img.shape[2] == 4 else cv2.COLOR_BGR2GRAY)
