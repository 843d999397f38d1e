"""`endofuse calibrate camera|stereo`: calibrate from board images, write OpenCV YAML with unit.

CAM.yaml (camera): K1/D1 (the calibration of record) and the aliases camera_K, camera_D,
camera_width, camera_height; unit; with --stage-z also R_stage_camera, t_stage_camera (the
camera's pose in the stage frame: x_stage = R_stage_camera x_cam + t_stage_camera, in unit);
calibration residuals (rms, views, view_rms, rejected, rejected_rms).
STEREO.yaml (stereo): K1 D1 K2 D2 R T image_width image_height unit, the rectification R1 R2 P1
P2 Q (P2 and Q in unit), baseline (in unit) and the residuals.
"""

from __future__ import annotations

import glob
import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Annotated, Any

import cv2
import numpy as np
import typer

from engine.calib.calibrate import (
    BOARD_TYPES,
    MODELS,
    Board,
    CameraCalibration,
    Detection,
    StereoCalibration,
    calibrate_camera,
    calibrate_stereo,
    detect_board,
    parse_board,
)
from engine.config import Config
from engine.errors import EndofuseError, InputError
from engine.io.atomic import write_text
from frontends.calib_io import save_calibration

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    help="Calibrate cameras and stereo rigs from chessboard, circle-grid or ChArUco images.",
)
log = logging.getLogger("endofuse")

_UNIT_TO_M = {"mm": 1e-3, "m": 1.0}
_IMAGE_EXTS = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".ppm", ".pgm"}

# Options default to "not given" (None): the config's calibration section, then its defaults.
BoardOpt = Annotated[
    str | None,
    typer.Option(
        help="COLSxROWS: inner corners (chessboard), circles (grids) or squares (ChArUco); "
        "required here or in the config"
    ),
]
SquareOpt = Annotated[
    float | None,
    typer.Option(
        help="square side (grids: circle spacing), in --unit; required here or in the config"
    ),
]
UnitOpt = Annotated[
    str | None,
    typer.Option(help="unit of --square, --stage-z and the output: mm or m", show_default="mm"),
]
ModelOpt = Annotated[
    str | None,
    typer.Option(
        help="pinhole (k1 k2 p1 p2 k3), rational (k1..k4 radial + p1 p2) or fisheye (k1..k4)",
        show_default="pinhole",
    ),
]
TypeOpt = Annotated[
    str | None,
    typer.Option(help="chessboard, circles, acircles or charuco", show_default="chessboard"),
]
MarkerOpt = Annotated[
    float | None, typer.Option(help="ChArUco marker side in --unit (default 0.75 x square)")
]
DictOpt = Annotated[
    str | None,
    typer.Option(help="ChArUco dictionary, e.g. DICT_5X5_100", show_default="DICT_5X5_100"),
]
RejectOpt = Annotated[
    float | None,
    typer.Option(
        help="reject views whose RMS exceeds max(median + K x MAD, 2 x median)", show_default="3"
    ),
]
MaxRmsOpt = Annotated[float | None, typer.Option(help="also reject views above this RMS (px)")]
MaxSideOpt = Annotated[
    int | None,
    typer.Option(
        help="search boards on a copy downscaled to this longer side (refined at full size)",
        show_default="1280",
    ),
]
ProgressOpt = Annotated[bool, typer.Option(help="show a progress bar")]
FixK3Opt = Annotated[
    bool | None,
    typer.Option(help="pinhole with k1 k2 p1 p2 only (k3 = 0)", show_default="no-fix-k3"),
]
ConfigOpt = Annotated[
    Path | None,
    typer.Option(help="TOML config: its calibration section (options given override it)"),
]


def _fail(e: EndofuseError) -> None:
    typer.echo(f"endofuse: error: {e}", err=True)
    raise typer.Exit(2)


@app.command()
def camera(
    images: Annotated[list[str], typer.Argument(help="board images (files, folders or globs)")],
    out: Annotated[Path, typer.Option(help="output CAM.yaml")],
    board: BoardOpt = None,
    square: SquareOpt = None,
    unit: UnitOpt = None,
    model: ModelOpt = None,
    board_type: TypeOpt = None,
    stage_z: Annotated[
        list[str] | None,
        typer.Option(
            help="stage distance of each image, in --unit, in image order: --stage-z Z1 Z2 ... "
            "(also Z1,Z2 or repeated); the board is moved along a translation stage and the "
            "stage frame becomes the world frame"
        ),
    ] = None,
    marker: MarkerOpt = None,
    dictionary: DictOpt = None,
    reject_k: RejectOpt = None,
    max_view_rms: MaxRmsOpt = None,
    max_side: MaxSideOpt = None,
    fix_k3: FixK3Opt = None,
    progress: ProgressOpt = True,
    config: ConfigOpt = None,
) -> None:
    """Calibrate one camera; write CAM.yaml (OpenCV YAML with unit) and CAM.config.toml."""
    given = locals()
    try:
        cfg = _config(config, given)
        c = cfg.calibration
        paths, zs = split_stage_z(images, stage_z)
        files = expand_images(paths)
        b = _board(c.board, c.square, c.unit, c.board_type, c.marker, c.dictionary)
        dets = detect_files(files, b, max_side=c.max_side, progress=progress)
        z_m = None if zs is None else [z * _UNIT_TO_M[c.unit] for z in zs]
        res = calibrate_camera(
            dets,
            b,
            [f.name for f in files],
            model=c.model,
            stage_z=z_m,
            reject_k=c.reject_k,
            max_view_rms=c.max_view_rms,
            flags=cv2.CALIB_FIX_K3 if c.fix_k3 else 0,
        )
        write_camera_yaml(res, out, c.unit, c.model, b)
        write_text(config_path(out), cfg.to_toml())
    except EndofuseError as e:
        _fail(e)
    _report_missing(files, dets)
    _report_views(res.names, res.view_rms, res.rejected, res.rejected_rms)
    cam, unit = res.camera, c.unit
    typer.echo(
        f"{c.model}: fx {cam.fx:.3f} fy {cam.fy:.3f} cx {cam.cx:.3f} cy {cam.cy:.3f} "
        f"D {np.array2string(cam.D, precision=5, separator=' ')}"
    )
    if res.T_stage_camera is not None:
        t = res.T_stage_camera[:3, 3] / _UNIT_TO_M[unit]
        typer.echo(f"camera in the stage frame: t_stage_camera {np.round(t, 4).tolist()} {unit}")
    typer.echo(f"RMS {res.rms:.4f} px over {len(res.names)} views -> {out}")


@app.command()
def stereo(
    left: Annotated[list[str], typer.Argument(help="left board images (files, folders or globs)")],
    right: Annotated[
        list[str],
        typer.Option(
            help="right images, in the same order: --right R1 R2 ... (after the left images), a "
            "folder or a glob"
        ),
    ],
    out: Annotated[Path, typer.Option(help="output STEREO.yaml")],
    board: BoardOpt = None,
    square: SquareOpt = None,
    unit: UnitOpt = None,
    model: ModelOpt = None,
    board_type: TypeOpt = None,
    marker: MarkerOpt = None,
    dictionary: DictOpt = None,
    reject_k: RejectOpt = None,
    max_view_rms: MaxRmsOpt = None,
    max_side: MaxSideOpt = None,
    fix_k3: FixK3Opt = None,
    fix_intrinsics: Annotated[
        bool | None,
        typer.Option(
            "--fix-intrinsics/--joint",
            help="keep each camera's mono calibration and fit only R, T (the default; it meets "
            "the laparoscope set's reference baseline within 0.4 %), or refine all jointly",
            show_default="fix-intrinsics",
        ),
    ] = None,
    progress: ProgressOpt = True,
    config: ConfigOpt = None,
) -> None:
    """Calibrate a stereo rig; write STEREO.yaml (K1 D1 K2 D2 R T, rectification, baseline)
    and STEREO.config.toml."""
    given = locals()
    try:
        cfg = _config(config, given)
        c = cfg.calibration
        lpaths, rpaths = split_right(left, right)
        lfiles, rfiles = expand_images(lpaths), expand_images(rpaths)
        if len(lfiles) != len(rfiles):
            raise InputError(f"{len(lfiles)} left images but {len(rfiles)} right images")
        b = _board(c.board, c.square, c.unit, c.board_type, c.marker, c.dictionary)
        dl = detect_files(lfiles, b, max_side=c.max_side, progress=progress, desc="left")
        dr = detect_files(rfiles, b, max_side=c.max_side, progress=progress, desc="right")
        res = calibrate_stereo(
            dl,
            dr,
            b,
            [f.name for f in lfiles],
            model=c.model,
            reject_k=c.reject_k,
            max_view_rms=c.max_view_rms,
            flags=cv2.CALIB_FIX_K3 if c.fix_k3 else 0,
            fix_intrinsics=c.fix_intrinsics,
        )
        write_stereo_yaml(res, out, c.unit, c.model, b)
        write_text(config_path(out), cfg.to_toml())
    except EndofuseError as e:
        _fail(e)
    _report_missing(lfiles + rfiles, dl + dr)
    _report_views(res.names, res.pair_rms, res.rejected, None)
    for side, cam in (("left", res.rig.left), ("right", res.rig.right)):
        typer.echo(f"{side}: fx {cam.fx:.3f} fy {cam.fy:.3f} cx {cam.cx:.3f} cy {cam.cy:.3f}")
    base = res.rig.baseline / _UNIT_TO_M[c.unit]
    typer.echo(
        f"baseline {base:.4f} {c.unit}; RMS {res.rms:.4f} px over {len(res.names)} pairs -> {out}"
    )


_CALIBRATION_OPTIONS = (
    "board", "square", "unit", "model", "board_type", "marker", "dictionary", "reject_k",
    "max_view_rms", "max_side", "fix_k3", "fix_intrinsics",
)  # fmt: skip


def _config(config: Path | None, given: dict[str, Any]) -> Config:
    """The config file (None: defaults) with the calibration options given over it; an option
    given with a bad value is named as the option."""
    opts = {k: given[k] for k in _CALIBRATION_OPTIONS if k in given}
    checks = (("unit", tuple(_UNIT_TO_M)), ("board_type", BOARD_TYPES), ("model", MODELS))
    for key, allowed in checks:
        v = opts.get(key)
        if v is not None and v not in allowed:
            expected = " or ".join(allowed) if key == "unit" else f"one of {', '.join(allowed)}"
            raise InputError(f"--{key.replace('_', '-')} {v!r}: expected {expected}")
    cfg = Config.load(config, overrides={"calibration": opts})
    for key in ("board", "square"):
        if getattr(cfg.calibration, key) is None:
            raise InputError(f"--{key} is required (or {key} in the config's calibration section)")
    return cfg


def config_path(out: Path) -> Path:
    """Where the resolved config of an output file goes: beside it, OUT.config.toml."""
    return Path(out).with_suffix(".config.toml")


def split_stage_z(
    images: Sequence[str], stage_z: Sequence[str] | None
) -> tuple[list[str], list[float] | None]:
    """Separate `--stage-z Z1 Z2 ...` values from the image list.

    The command line parser gives --stage-z its first value only; the others land among the
    images. Every image argument that is a number and not an existing file is taken as a stage
    distance, in order. Each --stage-z value may also hold several numbers (comma/space).

    Args:
        images: the positional arguments.
        stage_z: the --stage-z values (or None).

    Returns:
        (image arguments, stage distances or None).
    """
    if not stage_z:
        return list(images), None
    zs = [float(v) for s in stage_z for v in s.replace(",", " ").split()]
    paths = []
    for a in images:
        if not Path(a).exists() and _is_number(a):
            zs.append(float(a))
        else:
            paths.append(a)
    return paths, zs


def split_right(left: Sequence[str], right: Sequence[str]) -> tuple[list[str], list[str]]:
    """Separate `LEFT... --right R1 R2 ...`: the parser gives --right its first value only and
    the other right images end the positional list. With fewer right than left arguments and an
    even total, the last (total / 2 - len(right)) positional arguments are right images. A
    --right that is a folder or a glob is left as it is.

    Args:
        left: the positional arguments.
        right: the --right values.

    Returns:
        (left arguments, right arguments).
    """
    left, right = list(left), list(right)
    n_right_files = sum(1 for r in right if Path(r).is_file())
    if n_right_files == len(right) and len(right) < len(left) and (len(left) + len(right)) % 2 == 0:
        n = (len(left) + len(right)) // 2
        return left[:n], right + left[n:]
    return left, right


def _is_number(s: str) -> bool:
    try:
        float(s)
    except ValueError:
        return False
    return True


def expand_images(args: Sequence[str]) -> list[Path]:
    """Image files from arguments that are files, folders (their images, sorted) or globs.

    Args:
        args: the arguments.

    Returns:
        The image files, in argument order.

    Raises:
        InputError: an argument matching no image.
    """
    files: list[Path] = []
    for a in args:
        p = Path(a)
        if p.is_dir():
            found = sorted(f for f in p.iterdir() if f.suffix.lower() in _IMAGE_EXTS)
        elif p.is_file():
            found = [p]
        else:
            found = [Path(f) for f in sorted(glob.glob(a)) if Path(f).suffix.lower() in _IMAGE_EXTS]
        if not found:
            raise InputError("no image found (expected an image file, a folder or a glob)", path=a)
        files.extend(found)
    return files


def detect_files(
    files: Sequence[Path],
    board: Board,
    *,
    max_side: int = 1280,
    progress: bool = True,
    desc: str = "detect",
) -> list[Detection | None]:
    """Read each image and find the board (a tqdm progress bar over the images).

    Args:
        files: image files.
        board: the target.
        max_side: see `engine.calib.calibrate.detect_board`.
        progress: show the progress bar.
        desc: the bar's label.

    Returns:
        One Detection (or None) per file.

    Raises:
        InputError: an unreadable image (named).
    """
    from tqdm import tqdm

    dets = []
    for f in tqdm(files, desc=desc, unit="img", disable=not progress, leave=False):
        img = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise InputError("not a readable image", path=f)
        dets.append(detect_board(img, board, max_side=max_side))
    return dets


def _board(
    spec: str, square: float, unit: str, kind: str, marker: float | None, dictionary: str
) -> Board:
    if unit not in _UNIT_TO_M:
        raise InputError(f"--unit {unit!r}: expected mm or m")
    if kind not in BOARD_TYPES:
        raise InputError(f"--board-type {kind!r}: expected one of {', '.join(BOARD_TYPES)}")
    cols, rows = parse_board(spec)
    s = _UNIT_TO_M[unit]
    return Board(
        cols,
        rows,
        square * s,
        kind=kind,
        marker=None if marker is None else marker * s,
        dictionary=dictionary,
    )


def _common_keys(model: str, board: Board, unit: str) -> dict[str, Any]:
    s = 1.0 / _UNIT_TO_M[unit]
    return {
        "calibration_model": model,
        "board_type": board.kind,
        "board_cols": board.cols,
        "board_rows": board.rows,
        "square_size": board.square * s,
    }


def write_camera_yaml(
    res: CameraCalibration, out: Path, unit: str, model: str, board: Board
) -> Path:
    """Write CAM.yaml: the mono calibration of record, its camera_* aliases, the stage pose
    (if any) and the residuals.

    Args:
        res: the calibration.
        out: the output path (.yaml).
        unit: unit of lengths in the file ("mm" or "m").
        model: the calibration model name.
        board: the target.

    Returns:
        The written path.
    """
    if model not in MODELS:
        raise InputError(f"--model {model!r}: expected one of {', '.join(MODELS)}")
    c = res.camera
    extra: dict[str, Any] = {
        "camera_K": c.K,
        "camera_D": c.D.reshape(1, -1),
        "camera_width": c.width,
        "camera_height": c.height,
        **_common_keys(model, board, unit),
    }
    if res.T_stage_camera is not None:
        extra["R_stage_camera"] = res.T_stage_camera[:3, :3]
        extra["t_stage_camera"] = res.T_stage_camera[:3, 3].reshape(3, 1) / _UNIT_TO_M[unit]
    extra.update(_residual_keys(res.rms, res.names, res.view_rms, res.rejected, res.rejected_rms))
    return save_calibration(c, out, unit=unit, extra=extra)


def write_stereo_yaml(
    res: StereoCalibration, out: Path, unit: str, model: str, board: Board
) -> Path:
    """Write STEREO.yaml: K1 D1 K2 D2 R T (unit), rectification R1 R2 P1 P2 Q, baseline.

    Args:
        res: the StereoCalibration.
        out: the output path (.yaml).
        unit: unit of T, P2, Q and the baseline ("mm" or "m").
        model: the calibration model name.
        board: the target.

    Returns:
        The written path.
    """
    s = 1.0 / _UNIT_TO_M[unit]
    r = res.rectification
    P2 = r.P2.copy()
    P2[:, 3] *= s
    Q = r.Q.copy()
    Q[3, :] /= s  # Q maps (u, v, d, 1) to homogeneous points in unit: its last row scales by 1/s
    extra: dict[str, Any] = {
        "R1": r.R1,
        "R2": r.R2,
        "P1": r.P1,
        "P2": P2,
        "Q": Q,
        "baseline": res.rig.baseline * s,
        "baseline_unit": unit,
        **_common_keys(model, board, unit),
    }
    extra.update(_residual_keys(res.rms, res.names, res.pair_rms, res.rejected, None))
    return save_calibration(res.rig, out, unit=unit, extra=extra)


def _residual_keys(
    rms: float,
    names: Sequence[str],
    view_rms: np.ndarray,
    rejected: Sequence[str],
    rejected_rms: np.ndarray | None,
) -> dict[str, Any]:
    keys: dict[str, Any] = {
        "rms": float(rms),
        "views": list(names),
        "view_rms": np.asarray(view_rms, np.float64).reshape(-1, 1),
        "rejected": list(rejected),
    }
    if rejected_rms is not None and len(rejected_rms):
        keys["rejected_rms"] = np.asarray(rejected_rms, np.float64).reshape(-1, 1)
    return keys


def _report_missing(files: Sequence[Path], dets: Sequence[Detection | None]) -> None:
    missing = [f.name for f, d in zip(files, dets, strict=True) if d is None]
    if missing:
        typer.echo(f"no board found in {len(missing)} image(s): {', '.join(missing)}")


def _report_views(
    names: Sequence[str], rms: np.ndarray, rejected: Sequence[str], rejected_rms: np.ndarray | None
) -> None:
    for n, r in zip(names, rms, strict=True):
        typer.echo(f"  {n}: RMS {r:.4f} px")
    if rejected:
        if rejected_rms is not None and len(rejected_rms) == len(rejected):
            shown = ", ".join(
                f"{n} ({r:.3f} px)" for n, r in zip(rejected, rejected_rms, strict=True)
            )
        else:
            shown = ", ".join(rejected)
        typer.echo(f"rejected outlier views: {shown}")


if __name__ == "__main__":
    app()
