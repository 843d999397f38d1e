"""`endofuse calibrate projector`: the dot projector's rays (per dot, or an inverse camera where
that explains the screens as well), written as RIG.yaml.

The lead mounts this app's `projector` command under `endofuse calibrate`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import cv2
import numpy as np
import typer

from engine.active.projector import calibrate_projector
from engine.config import Config
from engine.errors import CalibrationError, EndofuseError, InputError
from engine.io.atomic import write_text
from frontends.calib_io import load_camera, load_stage_pose
from frontends.cli_calibrate import config_path, expand_images, split_stage_z
from frontends.rig_io import save_rig

app = typer.Typer(help="Calibrate the dot projector of an active rig.", no_args_is_help=True)
_UNIT_TO_M = {"mm": 1e-3, "m": 1.0}


def _fail(e: EndofuseError) -> None:
    typer.echo(f"endofuse: error: {e}", err=True)
    raise typer.Exit(2)


@app.command()
def projector(
    images: Annotated[list[str] | None, typer.Argument(help="more screen images")] = None,
    camera: Annotated[Path, typer.Option(help="CAM.yaml from `calibrate camera --stage-z`")] = None,
    screens: Annotated[
        list[str] | None, typer.Option(help="screen images: --screens A B C ... (or repeated)")
    ] = None,
    stage_z: Annotated[
        list[str] | None,
        typer.Option(help="stage distance of each screen, in --unit: --stage-z Z1 Z2 ..."),
    ] = None,
    dot_rows: Annotated[
        int | None, typer.Option(help="rows of the dot matrix", show_default="32")
    ] = None,
    dot_cols: Annotated[
        int | None, typer.Option(help="columns of the dot matrix", show_default="32")
    ] = None,
    out: Annotated[Path, typer.Option(help="output RIG.yaml")] = None,
    unit: Annotated[
        str | None,
        typer.Option(help="unit of --stage-z and of the rig file: mm or m", show_default="mm"),
    ] = None,
    size: Annotated[
        str | None,
        typer.Option(help="projector virtual image WIDTHxHEIGHT", show_default="512x512"),
    ] = None,
    config: Annotated[
        Path | None,
        typer.Option(
            help="TOML config: its calibration.projector and dots.extract sections (options "
            "given override it)"
        ),
    ] = None,
) -> None:
    """Calibrate the projector from its dots on plain screens; write RIG.yaml and
    RIG.config.toml."""
    try:
        if camera is None or out is None:
            raise InputError("--camera CAM.yaml and --out RIG.yaml are required")
        if unit is not None and unit not in _UNIT_TO_M:
            raise InputError(f"--unit {unit!r}: expected mm or m")
        given = {"dot_rows": dot_rows, "dot_cols": dot_cols, "unit": unit, "size": size}
        cfg = Config.load(config, overrides={"calibration": {"projector": given}})
        pc = cfg.calibration.projector
        unit = pc.unit
        args = list(screens or []) + list(images or [])
        paths, zs = split_stage_z(args, stage_z)
        if zs is None:
            raise InputError("--stage-z is required: one stage distance per screen image")
        files = expand_images(paths)
        if len(files) != len(zs):
            raise InputError(f"{len(files)} screen images but {len(zs)} stage distances")
        cam = load_camera(camera)
        T_stage_cam = load_stage_pose(camera)
        if T_stage_cam is None:
            raise CalibrationError(
                "no R_stage_camera/t_stage_camera: calibrate the camera with --stage-z first",
                path=camera,
            )
        imgs = []
        for f in files:
            im = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
            if im is None:
                raise InputError("cannot read image", path=f)
            if im.shape[::-1] != (cam.width, cam.height):
                raise InputError(
                    f"image is {im.shape[1]}x{im.shape[0]}; the camera is {cam.width}x{cam.height}",
                    path=f,
                )
            imgs.append(im)
        w, h = (int(v) for v in pc.size.lower().split("x"))
        res = calibrate_projector(
            cam,
            T_stage_cam,
            imgs,
            [z * _UNIT_TO_M[unit] for z in zs],
            pc.dot_rows,
            pc.dot_cols,
            size=(w, h),
            names=[f.name for f in files],
            extract=cfg.dots.extract,
        )
        save_rig(out, res.rig, unit)
        write_text(config_path(out), cfg.to_toml())
    except EndofuseError as e:
        _fail(e)
    except ValueError as e:
        _fail(InputError(f"bad argument: {e}"))
    for f, (n, e3) in zip(files, res.per_screen, strict=False):
        typer.echo(f"{f.name}: {n} dots, 3-D error {100 * e3:.4f} %")
    c = np.round(res.rig.projector_centre / _UNIT_TO_M[unit], 4).tolist()
    typer.echo(
        f"projector: f {res.rig.projector.fx:.3f} px, centre {c} {unit}, grid at "
        f"{res.grid_angle_deg:.3f} deg to the baseline"
    )
    rays = "per-dot rays" if res.per_dot else "inverse camera"
    typer.echo(
        f"{rays}: RMS {res.rms_px:.4f} px (inverse camera alone {res.model_rms_px:.4f} px), "
        f"residual scale {res.rig.calib_sigma_px:.4f} px, 3-D reprojection error "
        f"{100 * res.error_3d:.4f} % over {res.n_points} dots -> {out}"
    )


if __name__ == "__main__":
    app()
