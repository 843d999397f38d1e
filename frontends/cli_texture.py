"""`endofuse texture RUN_DIR`: texture the surface of a saved run.

The command is the typer app's callback, so `app.add_typer(cli_texture.app, name="texture")` in
cli.py gives `endofuse texture RUN_DIR [options]` (and `python -m frontends.cli_texture RUN_DIR`).
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Annotated

import typer

from engine.errors import EndofuseError, InputError

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    help="Texture a run's surface from its keyframe images.",
)
log = logging.getLogger("endofuse")


# Options may follow RUN_DIR (a group callback stops at the first positional by default).
@app.callback(invoke_without_command=True, context_settings={"allow_interspersed_args": True})
def texture(
    run_dir: Annotated[Path, typer.Argument(help="run directory written by `endofuse run`")],
    surface: Annotated[
        str | None,
        typer.Option(
            help="tsdf (the run's mesh) or poisson (Poisson surface of the fused points)",
            show_default="tsdf",
        ),
    ] = None,
    faces: Annotated[int | None, typer.Option(help="decimate to at most N faces")] = None,
    texel_mm: Annotated[
        float | None,
        typer.Option(help="texels per millimetre (default: the images' resolution on the surface)"),
    ] = None,
    texels_per_unit: Annotated[
        float | None,
        typer.Option(
            help="texels per unit of the run's length (a metre, or the arbitrary unit of a mono "
            "run without known_scale_m), instead of --texel-mm"
        ),
    ] = None,
    color_correction: Annotated[
        bool | None,
        typer.Option(
            "--color-correction/--no-color-correction",
            help="global colour correction and seam levelling",
            show_default="color-correction",
        ),
    ] = None,
    seam_blend: Annotated[
        bool | None,
        typer.Option(
            "--seam-blend/--no-seam-blend",
            help="local Poisson blending of a strip along region borders (with --albedo)",
            show_default="seam-blend",
        ),
    ] = None,
    albedo: Annotated[
        bool | None,
        typer.Option(
            "--albedo/--no-albedo",
            help="for a light that moves with the camera (scope tip): flatten it, one view per "
            "face (default: blend the views, looks like the video)",
            show_default="no-albedo",
        ),
    ] = None,
    rerun: Annotated[
        Path | None,
        typer.Option(
            "--rerun",
            help="save a Rerun recording (.rrd): regions, gain fields, model before/after",
        ),
    ] = None,
    config: Annotated[
        Path | None,
        typer.Option(help="TOML config: its texture section (options given here override it)"),
    ] = None,
) -> None:
    """Choose a source image per region, correct colours, bake an atlas; write RUN_DIR/textured/."""
    from engine.config import Config
    from engine.run_dir import RunDir
    from texture.run import SURFACES, main

    try:
        if surface is not None and surface not in SURFACES:
            raise InputError(f"--surface must be one of {', '.join(SURFACES)}, got {surface!r}")
        if faces is not None and faces <= 0:
            raise InputError(f"--faces must be positive, got {faces}")
        if texel_mm is not None and texel_mm <= 0:
            raise InputError(f"--texel-mm must be positive, got {texel_mm}")
        if texels_per_unit is not None and texels_per_unit <= 0:
            raise InputError(f"--texels-per-unit must be positive, got {texels_per_unit}")
        cfg = Config.load(config)
        sink = None
        if rerun is not None:
            from frontends.rerun_sink import RerunSink

            sink = RerunSink(path=rerun, application_id="endofuse_texture")
        try:
            out = main(
                run_dir,
                cfg,
                sink=sink,
                surface=surface,
                faces=faces,
                texel_mm=texel_mm,
                texels_per_unit=texels_per_unit,
                color_correction=color_correction,
                seam_blend=seam_blend,
                albedo=albedo,
            )
        finally:
            if sink is not None:
                sink.close()
    except EndofuseError as e:
        typer.echo(f"endofuse: error: {e}", err=True)
        raise typer.Exit(2) from None
    fig = json.loads(RunDir(run_dir).texture_figures.read_text())
    jump = fig["border_color_jump_before"]
    after = fig["border_color_jump_after"]
    # A run of arbitrary scale (mono without known_scale_m) states its density per scene unit.
    density = (
        f"{fig['texels_per_mm']} texels/mm"
        if "texels_per_mm" in fig
        else f"{fig['texels_per_unit']} texels per scene unit (arbitrary scale)"
    )
    typer.echo(
        f"textured {fig['faces']} faces from {fig['keyframes']} keyframes: "
        f"{fig['charts']} charts, {fig['atlases']} atlas(es) "
        f"{fig['atlas_size'][0]}x{fig['atlas_size'][1]} at {density}, "
        f"border jump {jump}"
        + ("" if after is None else f" -> {after}")
        + f", {fig['seconds_total']} s -> {out}"
    )


if __name__ == "__main__":
    app()
