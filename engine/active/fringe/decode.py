"""Decoding a fringe capture: wrapped phase and modulation, Gray code, unwrapping, validity.

Per camera pixel: the wrapped phase of every phase set (one axis and period) by least squares
over its frames' own step values, the Gray-code stripe of each axis, then the absolute source
coordinate: the longest period unwrapped by the Gray stripe (or absolute when it covers the
source), every finer period by the coarser coordinate (multi-frequency temporal unwrapping).
Pixels with low modulation, low white/black contrast, a saturated frame or a coarse-fine
disagreement are marked invalid.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from engine.active.fringe.capture import CaptureSpec, FrameSpec
from engine.config import FringeDecodeConfig
from engine.errors import InputError

TWO_PI = 2.0 * np.pi


@dataclass(frozen=True)
class Decoded:
    """One camera's decoded capture; all arrays H x W."""

    x: np.ndarray  # source x coordinate (float64, pixels), NaN where not valid or axis absent
    y: np.ndarray  # source y coordinate
    modulation: np.ndarray  # fringe modulation B (fraction of full scale), min over the axes
    valid: np.ndarray  # bool: every axis the capture codes is valid
    white: np.ndarray | None  # normalised images, when the capture has them
    black: np.ndarray | None
    wrapped: dict[str, np.ndarray]  # "x:20" -> wrapped phase in [0, 2 pi) of axis x, period 20
    masks: dict[str, np.ndarray]  # "saturated", "low_modulation", "low_contrast", "unwrap"


def wrapped_phase(
    images: np.ndarray, steps: Sequence[int] | Sequence[float], n_steps: int | Sequence[int]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Least-squares phase of I_n = A + B cos(phi - 2 pi step_n / n_steps).

    Args:
        images: (N, H, W) frames of one phase set (any order, any subset of 3 or more distinct
            steps).
        steps: each frame's step.
        n_steps: the steps of a full cycle (one value, or one per frame).

    Returns:
        phi in [0, 2 pi), modulation B and offset A, each (H, W).

    Raises:
        ValueError: fewer than 3 distinct phase shifts.
    """
    images = np.asarray(images)
    delta = TWO_PI * np.asarray(steps, np.float64) / np.asarray(n_steps, np.float64)
    if len(np.unique(np.round(np.mod(delta, TWO_PI), 9))) < 3:
        raise ValueError("a phase set needs at least 3 distinct phase shifts")
    # I_n = A + C cos(delta_n) + S sin(delta_n) with C = B cos(phi), S = B sin(phi); float32
    # arithmetic (1e-7 rad) halves the time of the per-pixel passes
    design = np.stack([np.ones_like(delta), np.cos(delta), np.sin(delta)], axis=1)
    pinv = np.linalg.pinv(design).astype(np.float32)
    flat = images.reshape(len(images), -1).astype(np.float32, copy=False)
    a, c, s = (pinv @ flat).reshape((3, *images.shape[1:]))
    phi = np.arctan2(s, c)
    np.add(phi, np.float32(TWO_PI), out=phi, where=phi < 0)
    return phi, np.hypot(c, s), a


def gray_to_stripe(bits: np.ndarray) -> np.ndarray:
    """Stripe index c from Gray bits (K, H, W) bool, bit 0 the most significant."""
    b = np.zeros(bits.shape[1:], bool)
    c = np.zeros(bits.shape[1:], np.int32)
    for g in bits:
        b = b ^ g  # binary bit i = binary bit i-1 XOR gray bit i
        c = (c << 1) | b
    return c


def _gray_frames(spec: CaptureSpec, axis: str) -> tuple[int, dict[int, int], dict[int, int]]:
    """(bits K decoded, {bit: frame}, {bit: inverse frame}) of one axis' Gray code."""
    normal: dict[int, int] = {}
    inverse: dict[int, int] = {}
    nbits = set()
    for i, f in enumerate(spec.frames):
        if f.kind == "gray" and f.axis == axis:
            nbits.add(f.bits)
            (inverse if f.inverse else normal)[f.bit] = i
    if not nbits:
        return 0, {}, {}
    if len(nbits) > 1:
        raise InputError(f"axis {axis}: Gray frames disagree on bits ({sorted(nbits)})")
    for bit, i in inverse.items():
        if bit not in normal:  # an inverse frame alone: its complement is the normal frame
            normal[bit] = i
    k = 0
    while k in normal:
        k += 1
    if k == 0:
        raise InputError(f"axis {axis}: the Gray code lacks its most significant bit 0")
    return k, normal, inverse


def _gray_read(
    spec: CaptureSpec,
    images: np.ndarray,
    axis: str,
    white: np.ndarray | None,
    black: np.ndarray | None,
) -> tuple[int, np.ndarray | None, np.ndarray | None]:
    """(bits K, Gray bits (K, H, W) bool, each bit's margin (K, H, W): |I - threshold| as a
    fraction of the white - black contrast, or of the largest bit swing without them)."""
    k, normal, inverse = _gray_frames(spec, axis)
    if k == 0:
        return 0, None, None
    if white is not None and black is not None:
        ref = 0.5 * (white + black)
    elif white is not None:
        ref = 0.5 * white
    else:
        ref = np.mean([images[normal[b]] for b in range(k)], axis=0)
    bits, diffs = [], []
    for b in range(k):
        frame = spec.frames[normal[b]]
        img = images[normal[b]]
        if b in inverse and inverse[b] != normal[b]:
            d = img - images[inverse[b]]
        else:
            d = img - ref
        bits.append((d > 0) != frame.inverse)
        diffs.append(np.abs(d))
    margin = np.stack(diffs).astype(np.float32)
    if white is not None and black is not None:
        scale = np.maximum(white - black, 1e-6)
    else:
        scale = np.maximum(margin.max(axis=0), 1e-6)
    return k, np.stack(bits), margin / scale


def decode_gray(
    spec: CaptureSpec,
    images: np.ndarray,
    axis: str,
    white: np.ndarray | None = None,
    black: np.ndarray | None = None,
) -> tuple[np.ndarray, int]:
    """Gray-code stripes of one axis.

    Each bit is read against its inverse frame when the capture has one (I > I_inv), else
    against the white/black mean, else against the white image's half, else against the mean of
    the axis' Gray frames.

    Returns:
        (stripe index c per pixel int32 (-1 where the axis has no Gray code), decoded bits K):
        the stripe covers source pixels s with floor(s * 2^K / L) == c.
    """
    k, bits, _ = _gray_read(spec, images, axis, white, black)
    if k == 0:
        return np.full(images.shape[1:], -1, np.int32), 0
    return gray_to_stripe(bits), k


def _uncertain_edge(
    stripe: np.ndarray, margin: np.ndarray, k: int, edge_margin: float
) -> np.ndarray:
    """Per pixel, the stripe across the Gray edge it lies near, or -1: the stripe with its
    least certain bit flipped, where that margin is below edge_margin and the stripe is the
    neighbour (in a Gray code, neighbours differ in one bit). Flipping Gray bit j (0 the most
    significant) flips binary bits K-1-j and below: c ^ (2^(K-j) - 1)."""
    j = np.argmin(margin, axis=0)
    other = stripe ^ ((np.int32(2) << (k - 1 - j).astype(np.int32)) - 1)
    near = (np.take_along_axis(margin, j[None], 0)[0] < edge_margin) & (np.abs(other - stripe) == 1)
    return np.where(near, other, -1)


def _binary_refine(
    spec: CaptureSpec,
    images: np.ndarray,
    axis: str,
    lo: np.ndarray,
    hi: np.ndarray,
    white: np.ndarray | None,
    black: np.ndarray | None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Narrow source intervals [lo, hi] by the axis' binary fringes.

    A binary frame (read against its inverse, else the white/black mean) says whether a pixel
    lies in the lit or the dark half of its period: source pixels with s mod P < P / 2 are lit.
    Where that half meets [lo, hi] in one piece, the interval shrinks to it; where it meets it
    nowhere, the pixel's codes disagree (returned as clash).

    Returns:
        (lo, hi, clash).
    """
    pairs: dict[float, dict[bool, int]] = {}
    for i, f in enumerate(spec.frames):
        if f.kind == "binary" and f.axis == axis:
            pairs.setdefault(float(f.period), {})[f.inverse] = i
    clash = np.zeros(lo.shape, bool)
    ref = None if white is None or black is None else 0.5 * (white + black)
    for p, fr in sorted(pairs.items(), reverse=True):
        if False in fr and True in fr:
            lit = images[fr[False]] > images[fr[True]]
        elif ref is not None:
            i = next(iter(fr.values()))
            lit = (images[i] > ref) != spec.frames[i].inverse
        else:
            continue
        # the lit and dark halves of period m, as pixel squares: lit pixels ceil(m P) ..
        # ceil(m P + P / 2) - 1, dark pixels up to ceil((m + 1) P) - 1
        m0 = np.floor((lo + 0.5) / p) - 1
        pieces = np.zeros(lo.shape, np.int8)
        new_lo, new_hi = lo.copy(), hi.copy()
        for dm in range(int(np.ceil(np.max(hi - lo, initial=0) / p)) + 3):
            m = m0 + dm
            a = np.where(lit, np.ceil(m * p), np.ceil(m * p + p / 2)) - 0.5
            b = np.where(lit, np.ceil(m * p + p / 2), np.ceil((m + 1) * p)) - 0.5
            a, b = np.maximum(a, lo), np.minimum(b, hi)
            some = b - a > 1e-6
            first = some & (pieces == 0)
            new_lo, new_hi = np.where(first, a, new_lo), np.where(first, b, new_hi)
            pieces += some
        one = pieces == 1
        lo, hi = np.where(one, new_lo, lo), np.where(one, new_hi, hi)
        clash |= pieces == 0
    return lo.astype(np.float32), hi.astype(np.float32), clash


def _stripe_interval(c: np.ndarray, k: int, length: int) -> tuple[np.ndarray, np.ndarray]:
    """The source interval [lo, hi] covered by the pixel squares of stripe c (K bits)."""
    w = length / 2.0**k
    lo = (np.ceil(c * w) - 0.5).astype(np.float32)
    return lo, (np.ceil((c + 1) * w) - 0.5).astype(np.float32)


def unwrap_with_interval(
    phi: np.ndarray, period: float, lo: np.ndarray, hi: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Absolute coordinate s = phi P / 2 pi + k P with k minimising the distance of s to [lo, hi].

    Works for a Gray stripe as wide as the period or a fraction of it.

    Returns:
        (s, distance of s to the interval in periods).
    """
    s0 = phi * np.float32(period / TWO_PI)
    # the first candidate at or above lo; inside when it is also at most hi, else the nearer of
    # it and the one below lo
    above = s0 + np.ceil((lo - s0) / period) * period
    below = above - period
    d_above = np.maximum(above - hi, 0.0)
    d_below = lo - below
    take_above = d_above <= d_below
    return np.where(take_above, above, below), np.where(take_above, d_above, d_below) / period


def unwrap_temporal(
    coarse: np.ndarray, phases: Sequence[np.ndarray], periods: Sequence[float]
) -> tuple[np.ndarray, np.ndarray]:
    """Hierarchical temporal unwrapping from a coarse absolute coordinate.

    Args:
        coarse: absolute source coordinate (pixels) at least as good as the first period needs.
        phases: wrapped phases, longest period first.
        periods: their periods (source pixels), decreasing.

    Returns:
        (coordinate from the finest period, largest coarse-fine disagreement in fine periods).
    """
    s = coarse
    worst = np.zeros(coarse.shape, np.float32)
    for phi, p in zip(phases, periods, strict=True):
        s0 = phi * np.float32(p / TWO_PI)
        fine = s0 + np.round((s - s0) / p) * p
        worst = np.maximum(worst, np.abs(fine - s) / p)
        s = fine
    return s, worst


def _absolute_wrap(s: np.ndarray, period: float, length: int) -> np.ndarray:
    """A wrapped coordinate of a period covering the source: s or s - P, whichever lies nearer
    the source's span [-0.5, L - 0.5]."""
    lo, hi = -0.5, length - 0.5
    alt = s - period
    d_s = np.maximum(np.maximum(lo - s, s - hi), 0.0)
    d_alt = np.maximum(np.maximum(lo - alt, alt - hi), 0.0)
    return np.where(d_alt < d_s, alt, s)


def _phase_sets(spec: CaptureSpec, axis: str) -> dict[float, list[tuple[int, FrameSpec]]]:
    sets: dict[float, list[tuple[int, FrameSpec]]] = {}
    for i, f in enumerate(spec.frames):
        if f.kind == "phase" and f.axis == axis:
            sets.setdefault(float(f.period), []).append((i, f))
    return sets


def decode(
    spec: CaptureSpec,
    images: np.ndarray,
    cfg: FringeDecodeConfig,
    saturated: np.ndarray | None = None,
    coarse: Mapping[str, npt.ArrayLike] | None = None,
) -> Decoded:
    """Decode one camera's capture to source coordinates.

    Args:
        spec: the capture's contract.
        images: (F, H, W) float grey levels in [0, 1], in spec.frames order.
        cfg: the [fringe.decode] section.
        saturated: (H, W) bool, any frame at its top code (decided on the raw codes).
        coarse: per axis, an absolute source coordinate known from elsewhere (a scalar, e.g.
            the centre of the longest period's known period index, or an (H, W) map) within
            half the longest period of the truth; used only for an axis whose own frames
            cannot unwrap its longest period (no Gray code, longest period < the source).

    Returns:
        The decoded coordinates, modulation, valid mask and diagnostics.

    Raises:
        InputError: the image count differs from the frames, a phase set with fewer than 3
            distinct steps, an axis that cannot be unwrapped (no Gray code and a longest
            period shorter than the source), no coded axis at all.
    """
    images = np.asarray(images)
    if images.ndim != 3 or images.shape[0] != len(spec.frames):
        raise InputError(
            f"{images.shape[0] if images.ndim == 3 else '?'} images for "
            f"{len(spec.frames)} frames in capture.json"
        )
    shape = images.shape[1:]
    kinds = [f.kind for f in spec.frames]
    white, black = (
        np.mean([images[i] for i, k in enumerate(kinds) if k == name], axis=0)
        if name in kinds
        else None
        for name in ("white", "black")
    )
    sat = np.zeros(shape, bool) if saturated is None else np.asarray(saturated, bool)

    coords: dict[str, np.ndarray] = {}
    wrapped: dict[str, np.ndarray] = {}
    unwrap_bad = np.zeros(shape, bool)
    modulation = np.full(shape, np.inf, np.float32)
    for axis, length in (("x", spec.width), ("y", spec.height)):
        sets = _phase_sets(spec, axis)
        k, bits, margin = _gray_read(spec, images, axis, white, black)
        stripe = gray_to_stripe(bits) if k else None
        if not sets and k == 0:
            continue
        if not sets:
            # Gray code alone: the stripe's centre, narrowed by the binary fringes' halves
            lo, hi = _stripe_interval(stripe, k, length)
            lo, hi, clash = _binary_refine(spec, images, axis, lo, hi, white, black)
            coords[axis] = 0.5 * (lo + hi)
            unwrap_bad |= clash
            continue
        periods = sorted(sets, reverse=True)
        phases = []
        for p in periods:
            frames = sets[p]
            try:
                phi, b, _ = wrapped_phase(
                    np.stack([images[i] for i, _ in frames]),
                    [f.step for _, f in frames],
                    [f.steps for _, f in frames],
                )
            except ValueError:
                raise InputError(
                    f"axis {axis}, period {p:g}: a phase set needs at least 3 distinct steps, "
                    f"got {len({f.step for _, f in frames})}"
                ) from None
            wrapped[f"{axis}:{p:g}"] = phi
            phases.append(phi)
        modulation = np.minimum(modulation, b)  # the finest period's (the last in the loop)
        # the longest period: absolute from the Gray stripe, or by itself when it covers the source
        if k > 0 and length / 2.0**k <= periods[0] + 1e-9:
            lo, hi = _stripe_interval(stripe, k, length)
            s, err = unwrap_with_interval(phases[0], periods[0], lo, hi)
            # near a Gray edge the stripe may be misread by one; the phase is unwrapped against
            # the edge's position there (the edge lies between pixels: ceil(c w) - 0.5)
            other = _uncertain_edge(stripe, margin, k, cfg.edge_margin)
            near = other >= 0
            if near.any():
                edge = np.float32(np.ceil(np.maximum(stripe, other) * (length / 2.0**k)) - 0.5)
                s0 = phases[0] * np.float32(periods[0] / TWO_PI)
                s_edge = s0 + np.round((edge - s0) / periods[0]) * periods[0]
                s = np.where(near, s_edge, s)
                err = np.where(near, np.abs(s_edge - edge) / periods[0], err)
        elif periods[0] >= length:
            s = _absolute_wrap(phases[0] * periods[0] / TWO_PI, periods[0], length)
            err = np.zeros(shape, np.float32)
        elif coarse is not None and axis in coarse:
            ref = np.broadcast_to(np.asarray(coarse[axis], np.float32), shape)
            s, _ = unwrap_temporal(ref, phases[:1], periods[:1])
            err = np.zeros(shape, np.float32)
        else:
            raise InputError(
                f"axis {axis}: the longest period {periods[0]:g} px is shorter than the source "
                f"({length} px) and no Gray code of stripes at most that wide: cannot unwrap"
            )
        s, err2 = unwrap_temporal(s, phases[1:], periods[1:])
        unwrap_bad |= np.maximum(err, err2) > cfg.max_unwrap_error
        unwrap_bad |= (s < -0.5) | (s > length - 0.5)
        coords[axis] = s
    if not coords and not any(f.kind == "binary" for f in spec.frames):
        raise InputError("the capture codes neither axis (no phase, Gray or binary frames)")

    has_phase = np.isfinite(modulation)
    modulation = np.where(has_phase, modulation.astype(np.float64), np.nan)
    low_mod = (modulation < cfg.min_modulation) if has_phase.any() else np.zeros(shape, bool)
    low_contrast = (
        (white - black) < cfg.min_contrast
        if white is not None and black is not None
        else np.zeros(shape, bool)
    )
    masks = {
        "saturated": sat,
        "low_modulation": low_mod,
        "low_contrast": low_contrast,
        "unwrap": unwrap_bad,
    }
    valid = ~(sat | low_mod | low_contrast | unwrap_bad) & bool(coords)  # binary alone: none
    nan = np.full(shape, np.nan)
    x, y = (
        np.where(valid, coords[a].astype(np.float64), np.nan) if a in coords else nan
        for a in ("x", "y")
    )
    return Decoded(x, y, modulation, valid, white, black, wrapped, masks)
