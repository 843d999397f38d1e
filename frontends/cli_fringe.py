"""Fringe-projection commands (issue 17): `endofuse patterns` here; `calibrate fringe` and
`scan fringe` beside it.

Each command is a plain function that frontends/cli.py `_mount()` registers on its group, e.g.
`app.command("patterns")(patterns)`; add `calibrate fringe` as a function `calibrate_fringe`
here and register it with `calibrate_app.command("fringe")(calibrate_fringe)` (likewise
`scan_app.command("fringe")(scan_fringe)`).

`endofuse patterns` writes DIR/capture.json and DIR/source/000.png.. (8-bit grey, what the
projector or display shows, frame i = capture.json "frames"[i]). Put the cameras' frames in
DIR/cam0/000.png.., DIR/cam1/.. and DIR is a capture folder for `scan fringe`.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated

import typer

from engine.active.fringe.capture import CaptureSpec, FrameSpec
from engine.errors import EndofuseError, InputError
from frontends.fringe_io import write_patterns


def _fail(e: EndofuseError) -> None:
    typer.echo(f"endofuse: error: {e}", err=True)
    raise typer.Exit(2)


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(t) for t in text.lower().split("x"))
    except ValueError:
        raise InputError(f"--size must be WIDTHxHEIGHT (e.g. 640x400), got {text!r}") from None
    if w < 1 or h < 1:
        raise InputError(f"--size must be positive, got {text!r}")
    return w, h


def _numbers(text: str, name: str) -> list[float]:
    try:
        vals = [float(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise InputError(f"{name} must be numbers separated by commas, got {text!r}") from None
    if not vals or any(not math.isfinite(v) or v <= 0 for v in vals):
        raise InputError(f"{name} must be positive numbers of source pixels, got {text!r}")
    return vals


def pattern_sequence(
    width: int,
    height: int,
    periods: list[float],
    steps: int = 4,
    gray: bool = False,
    binary: float | None = None,
    axes: tuple[str, ...] = ("x", "y"),
    source_kind: str = "projector",
) -> CaptureSpec:
    """The sequence `endofuse patterns` writes: white, black, then per axis its Gray code (each
    bit and its inverse; stripes at most half the longest period wide), complementary binary
    fringes of period `binary`, and the phase sets from the longest period to the shortest.

    Raises:
        InputError: steps < 3, nothing to show, or periods that cannot be unwrapped (no Gray
            code and a longest period shorter than the source).
    """
    if steps < 3:
        raise InputError(f"--steps must be at least 3, got {steps}")
    if not periods and not gray and binary is None:
        raise InputError("nothing to show: give --periods, --gray or --binary")
    frames = [FrameSpec("white"), FrameSpec("black")]
    for axis in axes:
        length = width if axis == "x" else height
        if periods and not gray and max(periods) < length:
            raise InputError(
                f"axis {axis}: the longest period {max(periods):g} px is shorter than the source "
                f"({length} px): add --gray or a period of at least {length}"
            )
        if gray:
            stripe = max(periods) / 2 if periods else 1.0
            bits = max(1, math.ceil(math.log2(length / stripe)))
            for b in range(bits):
                frames.append(FrameSpec("gray", axis=axis, bit=b, bits=bits))
                frames.append(FrameSpec("gray", axis=axis, bit=b, bits=bits, inverse=True))
        if binary is not None:
            frames.append(FrameSpec("binary", axis=axis, period=binary))
            frames.append(FrameSpec("binary", axis=axis, period=binary, inverse=True))
        for p in sorted(periods, reverse=True):
            frames += [
                FrameSpec("phase", axis=axis, period=p, step=n, steps=steps) for n in range(steps)
            ]
    spec = CaptureSpec(source_kind, width, height, tuple(frames))
    return CaptureSpec.from_json(spec.to_json())  # the contract's own check


def patterns(
    size: Annotated[str, typer.Option(help="the source's pixels, WIDTHxHEIGHT (e.g. 640x400)")],
    periods: Annotated[
        str | None, typer.Option(help="fringe periods in source pixels, e.g. 20 or 20,32,640")
    ] = None,
    steps: Annotated[int, typer.Option(help="phase steps per period (3 or more)")] = 4,
    gray: Annotated[
        bool, typer.Option("--gray", help="Gray code (with inverse frames) for unwrapping")
    ] = False,
    binary: Annotated[
        float | None, typer.Option(help="complementary binary fringes of this period (pixels)")
    ] = None,
    axes: Annotated[str, typer.Option(help="fringe axes: x, y or x,y")] = "x,y",
    display: Annotated[
        bool, typer.Option("--display", help="source kind display (a calibration target)")
    ] = False,
    out: Annotated[Path, typer.Option(help="output folder")] = Path("patterns"),
) -> None:
    """Write the pattern images a projector or display shows (OUT/source/000.png.., 8-bit grey)
    and the matching OUT/capture.json; the cameras' frames go to OUT/cam0/000.png.."""
    try:
        w, h = _size(size)
        ax = tuple(a.strip() for a in axes.split(",") if a.strip())
        if not ax or any(a not in ("x", "y") for a in ax) or len(set(ax)) != len(ax):
            raise InputError(f"--axes must be x, y or x,y, got {axes!r}")
        spec = pattern_sequence(
            w,
            h,
            _numbers(periods, "--periods") if periods else [],
            steps,
            gray,
            None if binary is None else _numbers(str(binary), "--binary")[0],
            ax,
            "display" if display else "projector",
        )
        write_patterns(out, spec)
    except EndofuseError as e:
        _fail(e)
    typer.echo(f"wrote {len(spec.frames)} patterns ({w}x{h}) to {out}/source and capture.json")
