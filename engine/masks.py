"""Image masks: the scope's valid (lit) region and specular highlights. Pure numpy/OpenCV.

Masks are uint8 HxW with 255 where the property holds (valid, highlight) and 0 elsewhere.
Reading a mask file lives in frontends.calib_io.load_mask (engine/ does no file I/O); it uses
`check_mask` from here.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence

import cv2
import numpy as np
import numpy.typing as npt

from engine.errors import InputError
from engine.types import U8

log = logging.getLogger(__name__)


def _frames(image_or_images: npt.ArrayLike | Sequence[npt.ArrayLike]) -> list[np.ndarray]:
    """One image (HxW, HxWx3/4) or several (a sequence, NxHxW or NxHxWx3) as a list."""
    if isinstance(image_or_images, np.ndarray):
        a = image_or_images
        single = a.ndim == 2 or (a.ndim == 3 and a.shape[-1] in (3, 4))
        return [a] if single else list(a)
    return [np.asarray(f) for f in image_or_images]


def _brightness(img: np.ndarray) -> np.ndarray:
    """Per-pixel max over colour channels (grey images unchanged), uint8."""
    a = np.asarray(img)
    if a.dtype != np.uint8:
        raise InputError(f"expected uint8 images, got {a.dtype}")
    if a.ndim != 3:
        return a
    return cv2.max(cv2.max(a[..., 0], a[..., 1]), a[..., 2])


def _disk(radius: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))


def _fill_holes(mask: np.ndarray) -> np.ndarray:
    """Set every background pixel not connected to the image border to 255."""
    h, w = mask.shape
    padded = np.zeros((h + 2, w + 2), np.uint8)
    padded[1:-1, 1:-1] = mask
    outside = padded.copy()
    flood = np.zeros((h + 4, w + 4), np.uint8)
    cv2.floodFill(outside, flood, (0, 0), 255)
    holes = outside[1:-1, 1:-1] == 0
    out = mask.copy()
    out[holes] = 255
    return out


def valid_region_mask(
    image_or_images: npt.ArrayLike | Sequence[npt.ArrayLike],
    threshold: int = 15,
    erode_px: int = 3,
    max_frames: int = 8,
    convex: bool = True,
) -> U8:
    """The lit region of an endoscope image (inside the dark border / vignette).

    Args:
        image_or_images: one uint8 image (grey or BGR) or several frames of the same size.
        threshold: grey level (of the blurred per-pixel max over channels and frames) above
            which a pixel is lit.
        erode_px: pixels removed from the region's edge (not at the image border).
        max_frames: at most this many frames (evenly spread) are used.
        convex: replace the region by its convex hull (scope apertures are convex: circles,
            rounded rectangles), so that dark tissue at the rim is not cut out.

    Returns:
        HxW uint8 mask, 255 = valid. All 255 for an image without a dark border; all 0 when
        nothing is lit.
    """
    frames = _frames(image_or_images)
    if not frames:
        raise InputError("valid_region_mask needs at least one image")
    step = max(1, len(frames) // max_frames)
    # Blurred brightness, maximum over the frames: a pixel is valid if it is ever lit.
    acc = None
    for f in frames[::step][:max_frames]:
        b = cv2.GaussianBlur(_brightness(f), (5, 5), 0)
        if acc is not None and b.shape != acc.shape:
            raise InputError(f"frames differ in size: {b.shape} vs {acc.shape}")
        acc = b if acc is None else np.maximum(acc, b)
    lit = (acc > threshold).astype(np.uint8)
    # Keep the largest connected lit component (drops overlays and noise in the border).
    n, labels, stats, _ = cv2.connectedComponentsWithStats(lit, connectivity=8)
    if n <= 1:
        log.info("valid_region_mask: no pixel above %d: nothing is lit", threshold)
        return np.zeros(acc.shape, np.uint8)
    biggest = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    mask = np.where(labels == biggest, 255, 0).astype(np.uint8)
    # Fill holes (dark tissue inside the aperture), or take the convex hull.
    if convex:
        contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        hull = cv2.convexHull(np.concatenate(contours))
        cv2.fillConvexPoly(mask, hull, 255)
    mask = _fill_holes(mask)
    # Erode the rim (soft vignette edge); the image border itself is not eroded.
    if erode_px > 0:
        mask = cv2.erode(mask, _disk(erode_px), borderType=cv2.BORDER_REPLICATE)
    return mask


def specular_mask(
    image: npt.ArrayLike, threshold: int = 245, dilate_px: int = 3, max_saturation: float = 0.25
) -> U8:
    """Specular highlights: near-saturated pixels of low colour saturation, dilated.

    Args:
        image: uint8 BGR (or grey) image.
        threshold: minimum of the per-pixel max over channels (HSV value) for a highlight.
        dilate_px: radius by which the highlights are grown (their halos are unreliable too).
        max_saturation: maximum (max - min) / max over channels; grey images skip this test.

    Returns:
        HxW uint8 mask, 255 = highlight.
    """
    a = np.asarray(image)
    v = _brightness(a)
    mask = np.zeros(v.shape, np.uint8)
    ys, xs = np.nonzero(v >= threshold)  # saturation is only needed at the (few) bright pixels
    if len(ys):
        if a.ndim == 3:
            px = a[ys, xs, :3].astype(np.float32)
            hi = px.max(axis=1)
            ok = (hi - px.min(axis=1)) / np.maximum(hi, 1.0) <= max_saturation
            ys, xs = ys[ok], xs[ok]
        mask[ys, xs] = 255
    if dilate_px > 0:
        mask = cv2.dilate(mask, _disk(dilate_px))
    return mask


def check_mask(mask: npt.ArrayLike, width: int, height: int, path: object = None) -> U8:
    """Check a mask's size and binarise it (> 127 -> 255).

    Args:
        mask: HxW (or HxWxC, first channel used) array.
        width, height: the frame size the mask must match.
        path: the mask file, named in errors.

    Returns:
        HxW uint8 mask with values 0 and 255.

    Raises:
        InputError: naming the file and both sizes when they differ.
    """
    m = np.asarray(mask)
    if m.ndim == 3:
        m = m[..., 0]
    if m.ndim != 2:
        raise InputError(f"a mask must be a 2-D image, got shape {m.shape}", path=path)
    if m.shape != (height, width):
        raise InputError(
            f"mask is {m.shape[1]}x{m.shape[0]} but the frames are {width}x{height}", path=path
        )
    return np.where(m > 127, 255, 0).astype(np.uint8)
