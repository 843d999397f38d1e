"""OpenCV's structured_light module as the fringe decoder's peer (bench/bench_fringe.py).

- Gray code: `cv2.structured_light.GrayCodePattern` codes every projector column and row (a
  stripe is one pixel), each bit followed by its inverse, columns first. A capture's Gray frames
  of K_x and K_y bits with their inverses are such a set for a projector of 2^K_x x 2^K_y
  stripes, so OpenCV decodes the same frames: per camera pixel with `getProjPixel` (its Python
  API's single-camera decoder) and for a camera pair with `decode` (its C++ 3DUNDERWORLD path).
- Sinusoidal: `cv2.structured_light.SinusoidalPattern` wraps the phase by FTP (one frame),
  PSP or FAPS (three frames shifted by 2 pi / 3); `unwrapPhaseMap` unwraps it spatially.

`opencv_graycode_sequence` returns OpenCV's own Gray pattern set with the contract's
CaptureSpec describing it (the source padded to powers of two: stripe c = pixel).
"""

from __future__ import annotations

import math
import time

import cv2
import numpy as np

from engine.active.fringe.capture import CaptureSpec, FrameSpec

_SL = cv2.structured_light
_METHODS = {"ftp": _SL.FTP, "psp": _SL.PSP, "faps": _SL.FAPS}


def _gray_frames(width: int, height: int) -> list[FrameSpec]:
    kx, ky = math.ceil(math.log2(width)), math.ceil(math.log2(height))
    frames = []
    for axis, k in (("x", kx), ("y", ky)):
        for b in range(k):
            frames.append(FrameSpec("gray", axis=axis, bit=b, bits=k))
            frames.append(FrameSpec("gray", axis=axis, bit=b, bits=k, inverse=True))
    return frames


def opencv_graycode_sequence(width: int, height: int) -> tuple[CaptureSpec, list[np.ndarray]]:
    """OpenCV's Gray pattern set for a width x height projector, then white and black, and the
    capture.json describing it (source 2^ceil(log2 W) x 2^ceil(log2 H): stripe c = pixel)."""
    g = _SL.GrayCodePattern.create(width, height)
    ok, patterns = g.generate()
    black, white = g.getImagesForShadowMasks(
        np.zeros((height, width), np.uint8), np.zeros((height, width), np.uint8)
    )
    frames = [*_gray_frames(width, height), FrameSpec("white"), FrameSpec("black")]
    spec = CaptureSpec(
        "projector",
        2 ** math.ceil(math.log2(width)),
        2 ** math.ceil(math.log2(height)),
        tuple(frames),
    )
    return spec, [*patterns, white, black]


def opencv_sinusoidal_patterns(
    width: int, height: int, n_periods: int, horizontal: bool = False, method: str = "psp"
) -> list[np.ndarray]:
    """OpenCV's sinusoidal patterns (three, shifted by 2 pi / 3; no markers)."""
    return list(_sinusoidal(width, height, n_periods, horizontal, method).generate()[1])


def _sinusoidal(width, height, n_periods, horizontal, method):
    p = cv2.structured_light_SinusoidalPattern_Params()
    p.width, p.height, p.nbrOfPeriods = width, height, n_periods
    p.horizontal, p.setMarkers, p.methodId = horizontal, False, _METHODS[method]
    p.shiftValue = 2 * np.pi / 3
    return _SL.SinusoidalPattern_create(p)


def opencv_peer_decode(
    method: str,
    frames: list[np.ndarray],
    width: int,
    height: int,
    *,
    n_periods: int = 1,
    horizontal: bool = False,
    pixels: np.ndarray | None = None,
    white_threshold: int = 5,
    black_threshold: int = 40,
) -> dict:
    """Decode one camera's frames with OpenCV.

    Args:
        method: "graycode" (frames: the Gray pattern images as `opencv_graycode_sequence`
            orders them, then white and black), or "ftp" / "psp" / "faps" (frames: the camera
            images of the three sinusoidal patterns; FTP uses the first, but OpenCV 5.1's
            computePhaseMap crashes when given fewer than three).
        frames: 8-bit grey camera images.
        width, height: the projector's size (Gray: its stripes per axis).
        n_periods, horizontal: the sinusoidal patterns' periods across the source, direction.
        pixels: Gray only, (N, 2) camera pixels (u, v) to decode (default: every pixel whose
            white - black exceeds black_threshold).
        white_threshold, black_threshold: OpenCV's Gray-code thresholds (grey levels).

    Returns:
        Gray: {"x", "y": (H, W) float, NaN where not decoded, "seconds", "pixels"};
        sinusoidal: {"wrapped": OpenCV's wrapped phase, "unwrapped": its spatial unwrapping,
        "shadow": its mask, "seconds"}.
    """
    frames = [np.ascontiguousarray(f, np.uint8) for f in frames]
    if method != "graycode" and len(frames) != 3:
        raise ValueError(f"{method}: OpenCV's sinusoidal decoder needs 3 frames, got {len(frames)}")
    if method == "graycode":
        g = _SL.GrayCodePattern.create(width, height)
        g.setWhiteThreshold(white_threshold)
        g.setBlackThreshold(black_threshold)
        patterns, white, black = frames[:-2], frames[-2], frames[-1]
        if pixels is None:
            lit = white.astype(np.int32) - black.astype(np.int32) > black_threshold
            pixels = np.argwhere(lit)[:, ::-1]
        x = np.full(white.shape, np.nan)
        y = np.full(white.shape, np.nan)
        t0 = time.perf_counter()
        for u, v in pixels:
            err, proj = g.getProjPixel(patterns, int(u), int(v))
            if not err:
                x[v, u], y[v, u] = proj
        return {"x": x, "y": y, "seconds": time.perf_counter() - t0, "pixels": len(pixels)}
    s = _sinusoidal(width, height, n_periods, horizontal, method)
    t0 = time.perf_counter()
    wrapped, shadow = s.computePhaseMap(frames)
    size = (frames[0].shape[1], frames[0].shape[0])
    unwrapped = s.unwrapPhaseMap(wrapped, size, shadowMask=shadow)
    return {
        "wrapped": wrapped,
        "unwrapped": unwrapped,
        "shadow": shadow,
        "seconds": time.perf_counter() - t0,
    }


def opencv_pair_decode(cam0: list[np.ndarray], cam1: list[np.ndarray], width: int, height: int):
    """OpenCV's C++ Gray decoder (3DUNDERWORLD) on two cameras' frames (patterns, white,
    black each): (disparity map, seconds)."""
    g = _SL.GrayCodePattern.create(width, height)
    pats = [[np.ascontiguousarray(f, np.uint8) for f in c[:-2]] for c in (cam0, cam1)]
    whites = [np.ascontiguousarray(c[-2], np.uint8) for c in (cam0, cam1)]
    blacks = [np.ascontiguousarray(c[-1], np.uint8) for c in (cam0, cam1)]
    t0 = time.perf_counter()
    ok, disparity = g.decode(pats, blackImages=blacks, whiteImages=whites)
    return disparity, time.perf_counter() - t0


def _gray_layout(spec: CaptureSpec) -> tuple[list[int], int, int] | None:
    """Frame indices of the capture's Gray frames in OpenCV's order (x then y, each bit then its
    inverse, white, black), and the stripes per axis; None when the capture lacks them."""
    index = {}
    for i, f in enumerate(spec.frames):
        key = (f.kind, f.axis, f.bit, f.inverse)
        index.setdefault(key, i)
    bits = {
        a: next((f.bits for f in spec.frames if f.kind == "gray" and f.axis == a), 0) for a in "xy"
    }
    order = []
    for a in "xy":
        for b in range(bits[a]):
            for inv in (False, True):
                if ("gray", a, b, inv) not in index:
                    return None
                order.append(index[("gray", a, b, inv)])
    if not bits["x"] or not bits["y"] or ("white", None, None, False) not in index:
        return None
    if ("black", None, None, False) not in index:
        return None
    order += [index[("white", None, None, False)], index[("black", None, None, False)]]
    return order, 2 ** bits["x"], 2 ** bits["y"]


def main(capture, camera: int = 0, max_pixels: int = 20000) -> dict:
    """Time OpenCV's decoders on a capture's own frames (bench/bench_fringe.py `speed`).

    Gray code: `getProjPixel` on up to max_pixels lit pixels of one camera (seconds and per
    pixel), and `decode` on cameras 0 and 1. Sinusoidal: FTP on one frame and PSP on three
    frames of the finest x phase set (PSP assumes 2 pi / 3 shifts: with another step count its
    phase is timed, not compared; FTP is given the same three frames and uses the first).
    """
    spec = capture.spec
    imgs = [np.round(np.asarray(c) * 255).astype(np.uint8) for c in capture.images]
    out: dict = {"camera": camera}
    layout = _gray_layout(spec)
    if layout is None:
        out["graycode"] = {"skipped": "the capture lacks Gray x and y with inverses, white, black"}
    else:
        order, wx, wy = layout
        frames = [imgs[camera][i] for i in order]
        lit = np.argwhere(frames[-2].astype(int) - frames[-1].astype(int) > 40)[:, ::-1]
        pick = lit[:: max(1, len(lit) // max_pixels)]
        r = opencv_peer_decode("graycode", frames, wx, wy, pixels=pick)
        g = {
            "getProjPixel_s": round(r["seconds"], 3),
            "getProjPixel_pixels": int(r["pixels"]),
            "getProjPixel_us_per_pixel": round(1e6 * r["seconds"] / max(1, r["pixels"]), 2),
            "decoded_fraction": round(float(np.isfinite(r["x"][pick[:, 1], pick[:, 0]]).mean()), 4)
            if len(pick)
            else None,
        }
        if len(imgs) > 1:
            _, sec = opencv_pair_decode(frames, [imgs[1][i] for i in order], wx, wy)
            g["decode_pair_s"] = round(sec, 3)
        out["graycode"] = g
    phase = [(i, f) for i, f in enumerate(spec.frames) if f.kind == "phase" and f.axis == "x"]
    if phase:
        p = min(f.period for _, f in phase)
        fs = [i for i, f in phase if f.period == p][:3]
        n = max(1, round(spec.width / p))
        ftp = opencv_peer_decode(
            "ftp", [imgs[camera][i] for i in fs], spec.width, spec.height, n_periods=n
        )
        psp = opencv_peer_decode(
            "psp", [imgs[camera][i] for i in fs], spec.width, spec.height, n_periods=n
        )
        out["sinusoidal"] = {"ftp_s": round(ftp["seconds"], 3), "psp_s": round(psp["seconds"], 3)}
    return out
