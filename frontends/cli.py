"""The endofuse command line (typer): run, stereo, eval."""

from __future__ import annotations

import json
import logging
import sys
import threading
from pathlib import Path
from typing import Annotated

import typer

from engine.errors import EndofuseError, InputError

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    help="endofuse: streaming SLAM and texture fusion for close-range video.",
)
eval_app = typer.Typer(no_args_is_help=True, help="Evaluate trajectories and disparities.")
app.add_typer(eval_app, name="eval")


def _mount() -> None:
    """The command groups that live in their own modules."""
    from frontends.cli_calibrate import app as calibrate_app
    from frontends.cli_fringe import calibrate_fringe, patterns, scan_fringe
    from frontends.cli_projector import app as projector_app
    from frontends.cli_scan import app as scan_app
    from frontends.cli_scan import fit_app
    from frontends.cli_texture import app as texture_app

    # `endofuse calibrate projector` sits beside `calibrate camera` and `calibrate stereo`.
    calibrate_app.registered_commands.extend(projector_app.registered_commands)
    app.add_typer(calibrate_app, name="calibrate")
    app.add_typer(texture_app, name="texture")
    app.add_typer(scan_app, name="scan")
    app.add_typer(fit_app, name="fit")
    # fringe projection (frontends/cli_fringe.py): plain functions registered on their groups
    app.command("patterns")(patterns)
    scan_app.command("fringe")(scan_fringe)
    calibrate_app.command("fringe")(calibrate_fringe)


_mount()
log = logging.getLogger("endofuse")


def _fail(e: EndofuseError) -> None:
    typer.echo(f"endofuse: error: {e}", err=True)
    raise typer.Exit(2)


def _latency_words(latency: dict[str, float] | None) -> str:
    if latency is None:
        return ""
    return (
        f", capture-to-pose latency p50 {latency['p50_ms']:.0f} / p95 {latency['p95_ms']:.0f} / "
        f"max {latency['max_ms']:.0f} ms"
    )


@app.command()
def run(
    source: Annotated[
        str | None,
        typer.Argument(
            help="video, image folder, dataset folder, recording folder, device index or stream "
            "URL; default: the embedded recording"
        ),
    ] = None,
    right: Annotated[Path | None, typer.Option(help="right video/folder for stereo")] = None,
    layout: Annotated[
        str | None, typer.Option(help="one video holding both views: side-by-side or top-bottom")
    ] = None,
    mode: Annotated[
        str | None, typer.Option(help="stereo, rgbd or mono (default: the source's)")
    ] = None,
    calib: Annotated[
        Path | None, typer.Option(help="calibration file (overrides the source's)")
    ] = None,
    mask: Annotated[Path | None, typer.Option(help="valid-region mask PNG (255 = valid)")] = None,
    fps: Annotated[
        float | None, typer.Option(help="frame rate for sources without timestamps")
    ] = None,
    out: Annotated[
        Path,
        typer.Option(help="run directory (new or empty, or an earlier run's with --overwrite)"),
    ] = Path("out/run"),
    overwrite: Annotated[
        bool, typer.Option("--overwrite", help="clear the earlier run in --out first")
    ] = False,
    rerun: Annotated[
        Path | None, typer.Option("--rerun", help="save a Rerun recording (.rrd)")
    ] = None,
    spawn: Annotated[bool, typer.Option(help="open a Rerun viewer")] = False,
    serve: Annotated[bool, typer.Option(help="serve the Rerun web viewer")] = False,
    host: Annotated[
        str,
        typer.Option(
            help="--serve, --spawn: address the viewer servers bind (default loopback only; "
            "0.0.0.0 exposes the video to the network)"
        ),
    ] = "127.0.0.1",
    port: Annotated[int, typer.Option(help="--serve: web viewer port")] = 9090,
    grpc_port: Annotated[
        int | None,
        typer.Option(help="--serve: Rerun gRPC (data) port [default: 9876, 9877 with --spawn]"),
    ] = None,
    max_frames: Annotated[int | None, typer.Option(help="stop after N frames")] = None,
    live_queue: Annotated[
        int, typer.Option(help="live sources: frames buffered before the oldest is dropped")
    ] = 4,
    config: Annotated[
        Path | None, typer.Option(help="TOML config (missing keys: defaults)")
    ] = None,
    progress: Annotated[
        bool, typer.Option(help="show a progress bar (only when stderr is a terminal)")
    ] = True,
    texture: Annotated[
        bool, typer.Option("--texture", help="texture the fused mesh at the end (RUN_DIR/textured)")
    ] = False,
    odometry: Annotated[
        str | None,
        typer.Option(help="RGB-D frame pose: features (KLT + PnP) or kiss-icp (ICP on the depth)"),
    ] = None,
) -> None:
    """Track, build keyframes, compute dense depth and fuse a mesh; write the run directory."""
    from engine import units
    from engine.config import Config
    from engine.run_dir import RunDir
    from engine.slam.api import make_engine
    from frontends.calib_io import save_calibration
    from frontends.rerun_sink import open_sink
    from frontends.runner import Runner, check_run_dir, clear_run_dir
    from frontends.sources.registry import open_source

    try:
        # Refuse a reused --out before any work; clear it (if asked) only once the inputs are good.
        stale = check_run_dir(out, overwrite, inputs=(source, right, calib, mask, config))
        src = open_source(
            source,
            right=right,
            layout=layout,
            mode=mode,
            calib=calib,
            fps=fps,
            mask=mask,
            live_queue=live_queue,
        )
        cfg = Config.load(
            config,
            mode or src.mode,
            overrides={"run": {"max_frames": max_frames}, "tracking": {"odometry": odometry}},
        )
        if getattr(src, "live", False):
            cfg.run.deterministic = False  # latency first; it drops frames when behind anyway
        if src.calibration is None:
            raise InputError("the source has no calibration: pass --calib FILE", path=source)
        engine = make_engine(cfg, src.calibration, mask=getattr(src, "mask", None))
        if stale:
            clear_run_dir(out)
        out.mkdir(parents=True, exist_ok=True)
        save_calibration(src.calibration, RunDir(out).calibration)
        sink = open_sink(
            rerun, spawn=spawn, serve=serve, host=host, web_port=port, grpc_port=grpc_port
        )
        runner = Runner(
            engine,
            src,
            out,
            cfg,
            sink=sink,
            max_frames=cfg.run.max_frames,
            progress=progress and sys.stderr.isatty(),
            source_name=str(source or "default recording"),
        )
        s = runner.run()
    except EndofuseError as e:
        _fail(e)
    scale = "" if s.length_unit == units.METRES else " (arbitrary scale: no known_scale_m)"
    typer.echo(
        f"{s.status}: {s.frames} frames, {s.keyframes} keyframes, {s.tracking_losses} "
        f"tracking losses, {s.dropped_frames} dropped, {s.fps:.1f} fps over the whole run "
        f"({s.wall_s:.1f} s){_latency_words(s.latency())} -> {out}{scale}"
        + (f"; {s.end_reason}" if s.end_reason else "")
    )
    rates = ", ".join(f"{k} {v:.1f}" for k, v in s.stage_fps().items())
    typer.echo(f"fps each stage alone allows: {rates}")
    if texture and s.status == "complete":
        from texture.run import main as texture_main

        try:
            typer.echo(f"textured -> {texture_main(out, cfg)}")
        except EndofuseError as e:
            _fail(e)
    if serve and s.status == "complete":
        typer.echo(
            f"serving the Rerun web viewer at {getattr(sink, 'web_url', '?')}; Ctrl-C to stop"
        )
        try:
            threading.Event().wait()
        except KeyboardInterrupt:
            pass
    if s.status == "interrupted":
        raise typer.Exit(130)


@app.command()
def stereo(
    left: Annotated[Path, typer.Argument(help="left image")],
    right: Annotated[Path, typer.Argument(help="right image")],
    out: Annotated[Path, typer.Option(help="output folder")],
    calib: Annotated[
        Path | None, typer.Option(help="stereo calibration; none: pair is rectified")
    ] = None,
    max_disparity: Annotated[
        int | None,
        typer.Option(
            help="disparity search range (px, rounded up to a multiple of 16)",
            show_default="the config's depth.max_disparity, 128",
        ),
    ] = None,
    config: Annotated[
        Path | None, typer.Option(help="TOML config (its depth section; options override it)")
    ] = None,
) -> None:
    """Dense stereo on one pair: disparity.pfm, config.toml (+ depth.npy, points.ply with a
    calibration)."""
    from frontends.stereo_cmd import run_stereo

    try:
        written = run_stereo(
            left, right, out, calib=calib, max_disparity=max_disparity, config=config
        )
    except EndofuseError as e:
        _fail(e)
    for p in written:
        typer.echo(str(p))


@eval_app.command("traj")
def eval_traj(
    est: Annotated[Path, typer.Argument(help="estimated trajectory (TUM)")],
    gt: Annotated[Path, typer.Argument(help="reference trajectory (TUM)")],
    align: Annotated[str | None, typer.Option(help="se3, sim3 or none", show_default="se3")] = None,
    max_diff: Annotated[
        float | None, typer.Option(help="max timestamp difference (s)", show_default="0.02")
    ] = None,
    out: Annotated[Path | None, typer.Option(help="JSON output (default: EST.eval.json)")] = None,
    config: Annotated[
        Path | None, typer.Option(help="TOML config: its eval section (options override it)")
    ] = None,
) -> None:
    """ATE RMSE and RPE of EST against GT, associated by timestamp."""
    from engine import units
    from engine.config import Config
    from engine.eval.trajectory import evaluate
    from engine.io.atomic import write_text
    from engine.io.trajectory import read_tum, tum_unit

    try:
        if align is not None and align not in ("se3", "sim3", "none"):
            raise InputError(f"--align must be se3, sim3 or none, not {align!r}")
        ec = Config.load(config, overrides={"eval": {"align": align, "max_diff": max_diff}}).eval
        align, max_diff = ec.align, ec.max_diff
        te, Pe = read_tum(est)
        if align != "sim3" and tum_unit(est) == units.ARBITRARY:
            raise InputError(
                f"the estimate has an arbitrary scale (mono without known_scale_m): an ATE in "
                f"metres needs --align sim3, not {align}",
                path=est,
            )
        tg, Pg = read_tum(gt)
        res = evaluate(te, Pe, tg, Pg, align=align, max_diff=max_diff)
    except EndofuseError as e:
        _fail(e)
    res = {"estimate": str(est), "reference": str(gt), **res}
    dest = out or est.with_suffix(".eval.json")
    write_text(dest, json.dumps(res, indent=2))
    a = res["ate"]
    rpe = res["rpe"] or {}
    line = (
        f"ATE RMSE {a['rmse'] * 1e3:.3f} mm ({res['ate_percent'] or float('nan'):.3f} % of a "
        f"{res['path_length_ref_m']:.3f} m path) over {res['n_matched']} poses, align {align}"
    )
    if rpe:
        line += (
            f"; RPE trans RMSE {rpe['trans']['rmse'] * 1e3:.3f} mm, "
            f"rot RMSE {rpe['rot_deg']['rmse']:.3f} deg"
        )
    typer.echo(f"{line} -> {dest}")


@eval_app.command("disparity")
def eval_disparity(
    est: Annotated[Path, typer.Argument(help="estimated disparity (PFM, NaN = unknown)")],
    gt: Annotated[Path, typer.Argument(help="ground-truth disparity (PFM, PNG or TIFF)")],
    scale: Annotated[
        float | None,
        typer.Option(help="GT image value per pixel of disparity", show_default="1"),
    ] = None,
    out: Annotated[Path | None, typer.Option(help="JSON output (default: EST.eval.json)")] = None,
    config: Annotated[
        Path | None, typer.Option(help="TOML config: its eval section (options override it)")
    ] = None,
) -> None:
    """EPE and bad-1/2/4 (holes count as errors) of EST against GT."""
    from engine.config import Config
    from engine.io.atomic import write_text
    from frontends.stereo_cmd import evaluate_disparity_files

    try:
        scale = Config.load(config, overrides={"eval": {"scale": scale}}).eval.scale
        res = evaluate_disparity_files(est, gt, scale)
    except EndofuseError as e:
        _fail(e)
    dest = out or est.with_suffix(".eval.json")
    write_text(dest, json.dumps(res, indent=2))
    typer.echo(
        " ".join(
            f"{k} {v:.3f}" if isinstance(v, float) else f"{k} {v}"
            for k, v in res.items()
            if not isinstance(v, dict | str)
        )
        + f" -> {dest}"
    )


def main() -> None:
    """Console-script entry point."""
    from frontends.terminal import crash_line, keep_native_stderr_off_terminal, silence_opencv

    # libpng, FFmpeg, OpenCV and Rust messages stay off the terminal (DEBUG log); before logging.
    keep_native_stderr_off_terminal()
    silence_opencv()
    logging.basicConfig(
        level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr
    )
    try:
        app()
    except Exception as e:  # a bug, not bad input: one line here, the traceback in a file
        typer.echo(f"endofuse: internal error: {crash_line(e)}", err=True)
        raise SystemExit(3) from None


if __name__ == "__main__":
    main()
