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


def _camera_list(text: str | None) -> list[int] | None:
    """--cameras "I,J" as indices (None: all)."""
    if text is None:
        return None
    try:
        ids = [int(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise InputError(f"--cameras must be camera indices like 0,2, got {text!r}") from None
    if not ids:
        raise InputError(f"--cameras must name at least one camera, got {text!r}")
    return ids


def _check_rig(rig, cap, rig_path: Path, capture: Path) -> None:
    """The rig's camera count and image sizes, and its projector's size, against the capture."""
    from engine.errors import CalibrationError

    n_rig, n_cap = len(rig.cameras), len(cap.images)
    if n_rig != n_cap:
        raise CalibrationError(
            f"the rig {rig_path} has {n_rig} cameras, the capture {capture} has {n_cap}"
        )
    for i, (c, img) in enumerate(zip(rig.cameras, cap.images, strict=True)):
        h, w = img.shape[1:]
        if (c.width, c.height) != (w, h):
            raise CalibrationError(
                f"camera {i} of the rig {rig_path} is {c.width}x{c.height}, its images in the "
                f"capture {capture} are {w}x{h}"
            )
    p = rig.projector
    if (p.width, p.height) != (cap.spec.width, cap.spec.height):
        raise CalibrationError(
            f"the projector of the rig {rig_path} is {p.width}x{p.height}, the capture "
            f"{capture}'s source is {cap.spec.width}x{cap.spec.height}"
        )


def _write_tiff(path: Path, img) -> None:
    """A float32 TIFF, atomically."""
    import cv2
    import numpy as np

    from engine.io.atomic import atomic_open

    ok, buf = cv2.imencode(".tiff", np.ascontiguousarray(img, dtype=np.float32))
    if not ok:
        raise InputError("could not encode the range image as TIFF", path=path)
    with atomic_open(path, "wb") as fh:
        fh.write(buf.tobytes())


def scan_fringe(
    capture: Annotated[Path, typer.Argument(help="CAPTURE folder (capture.json, cam0/ ..)")],
    rig: Annotated[Path, typer.Option(help="RIG_DIR from `endofuse calibrate fringe`")],
    out: Annotated[Path, typer.Option(help="output folder")],
    max_rays: Annotated[
        int | None,
        typer.Option(help="the projector ray + the K-1 cameras of highest modulation per point"),
    ] = None,
    cameras: Annotated[
        str | None, typer.Option(help="use only these cameras, e.g. 0,2 (one: its branch)")
    ] = None,
    rerun: Annotated[
        Path | None,
        typer.Option(help="also log phase maps, masks, rays, range images, points to FILE.rrd"),
    ] = None,
    config: Annotated[
        Path | None, typer.Option(help="TOML config: its fringe.decode and fringe.scan sections")
    ] = None,
) -> None:
    """Reconstruct a multi-camera fringe capture: DIR/points.ply (metres, world frame; per point
    n_rays, modulation, residual_um), DIR/range.tiff (float32 world z in metres on the projector
    grid, NaN where none), DIR/report.json and DIR/config.toml (the resolved config)."""
    import json
    import time

    import numpy as np

    from engine.active.fringe.decode import decode
    from engine.active.fringe.reconstruct import reconstruct
    from engine.config import Config
    from engine.io.atomic import write_text
    from engine.io.ply import write_ply
    from frontends.fringe_io import read_capture
    from frontends.fringe_rig_io import read_rig

    try:
        cfg = Config.load(config, overrides={"fringe": {"scan": {"max_rays": max_rays}}})
        ids = _camera_list(cameras)
        cap = read_capture(capture)
        r = read_rig(rig)
        _check_rig(r, cap, rig, capture)
        # 1. Decode every camera (the branches' checks use the cameras left out too).
        t0 = time.perf_counter()
        decoded = []
        for i, (images, sat) in enumerate(zip(cap.images, cap.saturated, strict=True)):
            try:
                decoded.append(decode(cap.spec, images, cfg.fringe.decode, sat))
            except EndofuseError as e:
                raise type(e)(e.message, path=capture / f"cam{i}", frame=e.frame) from e
        t_decode = time.perf_counter() - t0
        # 2. Homologous points, intersections, merging.
        res = reconstruct(r, decoded, cfg.fringe.scan, cameras=ids)
        t_total = time.perf_counter() - t0
        # 3. The outputs, each written atomically.
        out.mkdir(parents=True, exist_ok=True)
        write_ply(
            out / "points.ply",
            res.points,
            comments=("unit metres", "frame world (the calibration target in pose0)"),
            extra={
                "n_rays": res.n_rays.astype(np.int32),
                "modulation": res.modulation,
                "residual_um": res.residual_um,
            },
        )
        _write_tiff(out / "range.tiff", res.range_image)
        report = {
            "capture": str(capture),
            "rig": str(rig),
            "unit": "m",
            "range_image": "world z (m) of the merged points on the projector grid, NaN where none",
            "decoded_valid": {f"cam{i}": float(d.valid.mean()) for i, d in enumerate(decoded)},
            **res.report,
        }
        report["timings_s"] = {
            "decode": round(t_decode, 4),
            **res.report["timings_s"],
            "decode_and_reconstruct": round(t_total, 4),
        }
        write_text(out / "report.json", json.dumps(report, indent=2) + "\n")
        write_text(out / "config.toml", cfg.to_toml())
    except EndofuseError as e:
        _fail(e)
    if rerun is not None:
        from frontends.rerun_fringe import log_scan  # rerun is a heavy import

        if log_scan(rerun, decoded, r, res):
            typer.echo(f"rerun recording -> {rerun}")
        else:
            typer.echo(f"endofuse: warning: could not write the rerun recording {rerun}", err=True)
    cov = res.report["coverage"]
    branches = ", ".join(f"{k} {v:.1%}" for k, v in cov["branches"].items())
    typer.echo(
        f"{len(res.points)} points, coverage merged {cov['merged']:.1%} (branches {branches}), "
        f"decode + reconstruct {t_total:.2f} s -> {out / 'points.ply'}"
    )


def _read_target(calib: Path) -> dict:
    """CALIB/target.json: {"kind": "display", "width", "height", "pitch"} (metres)."""
    import json

    from engine.errors import CalibrationError

    f = calib / "target.json"
    if not f.is_file():
        raise CalibrationError("no target.json (expected a calibration folder)", path=calib)
    try:
        t = json.loads(f.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise CalibrationError(f"not readable JSON ({e})", path=f) from None
    ok = isinstance(t, dict) and t.get("kind") == "display"
    ok = ok and all(
        isinstance(t.get(k), int) and not isinstance(t.get(k), bool) and t[k] > 0
        for k in ("width", "height")
    )
    pitch = t.get("pitch") if isinstance(t, dict) else None
    if not ok or not isinstance(pitch, int | float) or isinstance(pitch, bool) or pitch <= 0:
        raise CalibrationError(
            'expected {"kind": "display", "width": W, "height": H, "pitch": metres} with '
            "positive integer sizes and a positive pitch",
            path=f,
        )
    return {"kind": "display", "width": t["width"], "height": t["height"], "pitch": float(pitch)}


def calibrate_fringe(
    calib: Annotated[Path, typer.Argument(help="CALIB folder: target.json, pose0/ pose1/ ..")],
    out: Annotated[Path, typer.Option(help="output RIG_DIR (rig.json, config.toml)")],
    config: Annotated[
        Path | None, typer.Option(help="TOML config: its fringe.calib and fringe.decode sections")
    ] = None,
) -> None:
    """Calibrate a fringe rig from a display target in 3 or more unknown poses: the cameras'
    and the projector's per-pixel ray fields, the poses, the residuals (um) -> RIG_DIR."""
    import re
    import time

    from engine.active.fringe.calibrate import PoseCapture, calibrate
    from engine.config import Config
    from engine.errors import CalibrationError
    from frontends.fringe_io import read_capture
    from frontends.fringe_rig_io import write_rig

    t0 = time.perf_counter()

    def say(line: str) -> None:
        typer.echo(f"[{time.perf_counter() - t0:6.1f} s] {line}", err=True)

    try:
        cfg = Config.load(config)
        if not calib.is_dir():
            raise InputError("calibration folder not found", path=calib)
        target = _read_target(calib)
        names = sorted(
            (p for p in calib.iterdir() if p.is_dir() and re.fullmatch(r"pose\d+", p.name)),
            key=lambda p: int(p.name[4:]),
        )
        if [int(p.name[4:]) for p in names] != list(range(len(names))):
            raise CalibrationError(
                "pose folders must be pose0, pose1, .. without gaps, got "
                + ", ".join(p.name for p in names),
                path=calib,
            )
        if len(names) < 3:
            raise CalibrationError(
                f"{len(names)} pose folders: expected at least 3 (pose0, pose1, pose2 ..)",
                path=calib,
            )
        captures = []
        for p in names:
            d = read_capture(p / "display")
            if d.spec.source_kind != "display":
                raise CalibrationError(
                    f"source kind {d.spec.source_kind!r}: expected 'display'", path=p / "display"
                )
            pr = read_capture(p / "projector")
            if pr.spec.source_kind != "projector":
                raise CalibrationError(
                    f"source kind {pr.spec.source_kind!r}: expected 'projector'",
                    path=p / "projector",
                )
            captures.append(PoseCapture(d.spec, d.images, pr.spec, pr.images, pr.saturated))
            say(f"read {p.name}: {len(d.images)} cameras")
        rig = calibrate(target, captures, cfg.fringe.calib, cfg.fringe.decode, progress=say)
        write_rig(out, rig, cfg.to_toml())
    except EndofuseError as e:
        _fail(e)
    res = rig.residuals_um
    cams = ", ".join(
        f"{k} {v['rms_um']:.2f}/{v['p95_um']:.2f}" for k, v in res.items() if k != "projector"
    )
    typer.echo(
        f"{len(rig.cameras)} cameras, {len(rig.poses)} poses; ray residuals RMS/p95 um: {cams}, "
        f"projector {res['projector']['rms_um']:.2f}/{res['projector']['p95_um']:.2f} "
        f"-> {out / 'rig.json'}"
    )
