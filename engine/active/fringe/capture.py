"""The capture contract (issue 17): what a projector or display shows, frame by frame.

`CaptureSpec.from_json` validates a capture.json dict exactly as the contract says and
`to_json` writes it back; `pattern_values` evaluates the contract's formulas at source pixel
coordinates (pixel centres at integers, a source pixel shows one value over its square, 0
outside the source) and `render_sequence` renders every frame over the source's pixel grid.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from engine.errors import InputError

FORMAT = "endofuse-capture/1"
KINDS = ("white", "black", "gray", "binary", "phase")
SOURCE_KINDS = ("projector", "display")
# The fields each kind takes (and needs; `inverse` is optional and defaults to false).
_FIELDS: dict[str, tuple[str, ...]] = {
    "white": (),
    "black": (),
    "gray": ("axis", "bit", "bits"),
    "binary": ("axis", "period"),
    "phase": ("axis", "period", "step", "steps"),
}
_OPTIONAL: dict[str, tuple[str, ...]] = {"gray": ("inverse",), "binary": ("inverse",)}


@dataclass(frozen=True)
class FrameSpec:
    """One frame of a capture: its pattern kind and the kind's fields (see the contract)."""

    kind: Literal["white", "black", "gray", "binary", "phase"]
    axis: Literal["x", "y"] | None = None
    bit: int | None = None
    bits: int | None = None
    period: float | None = None
    step: int | None = None
    steps: int | None = None
    inverse: bool = False

    @classmethod
    def from_json(
        cls, data: Any, path: object | None = None, frame: int | None = None
    ) -> FrameSpec:
        """A frame from its capture.json entry.

        Raises:
            InputError: not an object, an unknown kind, a missing, unknown or invalid field
                (naming the file and the frame index).
        """

        def fail(msg: str) -> InputError:
            return InputError(msg, path=path, frame=frame)

        if not isinstance(data, dict):
            raise fail(f"a frame must be a JSON object, got {type(data).__name__}")
        kind = data.get("kind")
        if kind not in KINDS:
            raise fail(f"unknown frame kind {kind!r}, expected one of {', '.join(KINDS)}")
        needed, optional = _FIELDS[kind], _OPTIONAL.get(kind, ())
        extra = sorted(set(data) - {"kind", *needed, *optional})
        if extra:
            raise fail(f"{kind} frame: unexpected field(s) {', '.join(extra)}")
        missing = [k for k in needed if k not in data]
        if missing:
            raise fail(f"{kind} frame: missing field(s) {', '.join(missing)}")
        f: dict[str, Any] = {"kind": kind}
        if "axis" in needed:
            if data["axis"] not in ("x", "y"):
                raise fail(f"{kind} frame: axis must be 'x' or 'y', got {data['axis']!r}")
            f["axis"] = data["axis"]
        if kind == "gray":
            bits, bit = _int(data["bits"], "bits", fail), _int(data["bit"], "bit", fail)
            if not 1 <= bits <= 30:
                raise fail(f"gray frame: bits must be in 1..30, got {bits}")
            if not 0 <= bit < bits:
                raise fail(f"gray frame: bit must be in 0..{bits - 1} (bits {bits}), got {bit}")
            f.update(bit=bit, bits=bits)
        if kind in ("binary", "phase"):
            p = data["period"]
            if (
                isinstance(p, bool)
                or not isinstance(p, int | float)
                or not math.isfinite(p)
                or p <= 0
            ):
                raise fail(f"{kind} frame: period must be a positive number of pixels, got {p!r}")
            f["period"] = float(p)
        if kind == "phase":
            steps, step = _int(data["steps"], "steps", fail), _int(data["step"], "step", fail)
            if steps < 3:
                raise fail(f"phase frame: steps must be at least 3, got {steps}")
            if not 0 <= step < steps:
                raise fail(
                    f"phase frame: step must be in 0..{steps - 1} (steps {steps}), got {step}"
                )
            f.update(step=step, steps=steps)
        if "inverse" in data:
            if not isinstance(data["inverse"], bool):
                raise fail(f"{kind} frame: inverse must be true or false, got {data['inverse']!r}")
            f["inverse"] = data["inverse"]
        return cls(**f)

    def to_json(self) -> dict:
        """The frame's capture.json entry (the contract's fields of its kind only)."""
        d: dict[str, Any] = {"kind": self.kind}
        if self.kind == "gray":
            d.update(axis=self.axis, bit=self.bit, bits=self.bits, inverse=self.inverse)
        elif self.kind == "binary":
            d.update(axis=self.axis, period=_num(self.period), inverse=self.inverse)
        elif self.kind == "phase":
            d.update(axis=self.axis, period=_num(self.period), step=self.step, steps=self.steps)
        return d


@dataclass(frozen=True)
class CaptureSpec:
    """A capture's source (projector or display, its pixel size) and its frames in order."""

    source_kind: Literal["projector", "display"]
    width: int
    height: int
    frames: tuple[FrameSpec, ...]

    @classmethod
    def from_json(cls, data: Any, path: object | None = None) -> CaptureSpec:
        """Validate a parsed capture.json.

        Args:
            data: the parsed JSON document.
            path: the file, named in errors.

        Raises:
            InputError: any violation of the contract, naming the file (and the frame index).
        """
        if not isinstance(data, dict):
            raise InputError("capture.json must be a JSON object", path=path)
        if data.get("format") != FORMAT:
            raise InputError(f"format must be {FORMAT!r}, got {data.get('format')!r}", path=path)
        src = data.get("source")
        if not isinstance(src, dict):
            raise InputError("missing 'source' object {kind, width, height}", path=path)
        if src.get("kind") not in SOURCE_KINDS:
            raise InputError(
                f"source kind must be 'projector' or 'display', got {src.get('kind')!r}", path=path
            )
        size = []
        for key in ("width", "height"):
            v = src.get(key)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise InputError(f"source {key} must be a positive integer, got {v!r}", path=path)
            size.append(v)
        frames = data.get("frames")
        if not isinstance(frames, list) or not frames:
            raise InputError("'frames' must be a non-empty list", path=path)
        specs = tuple(FrameSpec.from_json(f, path, i) for i, f in enumerate(frames))
        return cls(src["kind"], size[0], size[1], specs)

    def to_json(self) -> dict:
        """The capture.json document (the contract's format)."""
        return {
            "format": FORMAT,
            "source": {"kind": self.source_kind, "width": self.width, "height": self.height},
            "frames": [f.to_json() for f in self.frames],
        }


def _int(v: Any, name: str, fail) -> int:
    if isinstance(v, bool) or not isinstance(v, int | float) or v != int(v):
        raise fail(f"{name} must be an integer, got {v!r}")
    return int(v)


def _num(v: float | None) -> int | float | None:
    return int(v) if v is not None and float(v).is_integer() else v


def pattern_values(
    frame: FrameSpec, width: int, height: int, xs: npt.ArrayLike, ys: npt.ArrayLike
) -> np.ndarray:
    """The contract's pattern value of a frame at source coordinates.

    Args:
        frame: the frame.
        width, height: the source's size in pixels (L of the gray formula).
        xs, ys: source pixel coordinates (float arrays of one shape; pixel centres at integers).
            A source pixel shows one value over its square [x-0.5, x+0.5) x [y-0.5, y+0.5).

    Returns:
        float64 values in [0, 1] of the shape of xs; 0 outside the source's pixels.
    """
    xs, ys = np.broadcast_arrays(np.asarray(xs, np.float64), np.asarray(ys, np.float64))
    with np.errstate(invalid="ignore"):
        px, py = np.floor(xs + 0.5), np.floor(ys + 0.5)
    inside = (px >= 0) & (px < width) & (py >= 0) & (py < height)
    px, py = np.where(inside, px, 0.0), np.where(inside, py, 0.0)
    s, length = (px, width) if frame.axis == "x" else (py, height)
    if frame.kind == "white":
        v = np.ones_like(px)
    elif frame.kind == "black":
        v = np.zeros_like(px)
    elif frame.kind == "phase":
        v = 0.5 + 0.5 * np.cos(2 * np.pi * s / frame.period - 2 * np.pi * frame.step / frame.steps)
    elif frame.kind == "gray":
        c = np.floor(s * 2.0**frame.bits / length).astype(np.int64)
        g = c ^ (c >> 1)
        v = ((g >> (frame.bits - 1 - frame.bit)) & 1).astype(np.float64)
    else:  # binary
        v = (np.mod(s, frame.period) < frame.period / 2).astype(np.float64)
    if frame.inverse:
        v = 1.0 - v
    return np.where(inside, v, 0.0)


def render_sequence(spec: CaptureSpec) -> np.ndarray:
    """Every frame over the source's pixel grid: (F, height, width) float64 in [0, 1]."""
    ys, xs = np.mgrid[0 : spec.height, 0 : spec.width].astype(np.float64)
    return np.stack([pattern_values(f, spec.width, spec.height, xs, ys) for f in spec.frames])
