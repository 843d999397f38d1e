"""The fringe rig folder written by `endofuse calibrate fringe` and read by `scan fringe`.

RIG_DIR/rig.json (format "endofuse-fringe-rig/1", units metres): the cameras' and the
projector's ray fields (sizes, B-spline knots, coefficients of ox, oy, sx, sy), the parametric
start models, the residuals (micrometres) and the recovered target poses T_world_target (world =
the target in pose0). RIG_DIR/config.toml beside it: the resolved config of the calibration.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from engine.active.fringe.raymodel import FringeRig, RayField
from engine.errors import CalibrationError, InputError
from engine.io.atomic import write_text

FORMAT = "endofuse-fringe-rig/1"
RIG_FILE = "rig.json"


def rig_to_dict(rig: FringeRig) -> dict:
    """The rig.json document."""
    return {
        "format": FORMAT,
        "units": "metres",
        "world": "the calibration target's frame in pose0 (x along display columns, y rows)",
        "cameras": [c.to_dict() for c in rig.cameras],
        "projector": rig.projector.to_dict(),
        "parametric": rig.parametric,
        "residuals_um": rig.residuals_um,
        "poses": [np.asarray(T).tolist() for T in rig.poses],
    }


def write_rig(path: str | os.PathLike, rig: FringeRig, config_toml: str | None = None) -> Path:
    """Write RIG_DIR/rig.json (atomically) and, given, RIG_DIR/config.toml.

    Returns:
        The rig folder.
    """
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise InputError("the rig output must be a folder", path=out)
    out.mkdir(parents=True, exist_ok=True)
    write_text(out / RIG_FILE, json.dumps(rig_to_dict(rig), indent=1) + "\n")
    if config_toml is not None:
        write_text(out / "config.toml", config_toml)
    return out


def read_rig(path: str | os.PathLike) -> FringeRig:
    """Read a rig folder (or its rig.json).

    Raises:
        InputError: the folder or rig.json is missing or not JSON.
        CalibrationError: rig.json is not a fringe rig or a field is missing or malformed.
    """
    p = Path(path)
    f = p / RIG_FILE if p.is_dir() or not p.suffix else p
    if not f.is_file():
        raise InputError(f"no {RIG_FILE} (expected a rig folder from `calibrate fringe`)", path=p)
    try:
        d = json.loads(f.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise InputError(f"not readable JSON ({e})", path=f) from None
    if not isinstance(d, dict) or d.get("format") != FORMAT:
        got = d.get("format") if isinstance(d, dict) else type(d).__name__
        raise CalibrationError(f"format {got!r}: expected {FORMAT!r}", path=f)
    if d.get("units") != "metres":
        raise CalibrationError(f"units {d.get('units')!r}: expected 'metres'", path=f)
    try:
        cams = d["cameras"]
        if not isinstance(cams, list) or not cams:
            raise CalibrationError("'cameras' must be a non-empty list", path=f)
        cameras = []
        for i, c in enumerate(cams):
            try:
                cameras.append(RayField.from_dict(c))
            except CalibrationError as e:
                raise CalibrationError(f"camera {i}: {e.message}", path=f) from None
        try:
            projector = RayField.from_dict(d["projector"])
        except CalibrationError as e:
            raise CalibrationError(f"projector: {e.message}", path=f) from None
        poses = [np.asarray(T, np.float64) for T in d["poses"]]
        if any(T.shape != (4, 4) or not np.isfinite(T).all() for T in poses):
            raise CalibrationError("'poses' must be finite 4x4 matrices", path=f)
        return FringeRig(
            tuple(cameras), projector, dict(d["parametric"]), dict(d["residuals_um"]), poses
        )
    except (KeyError, TypeError, ValueError) as e:
        raise CalibrationError(f"missing or malformed entry ({e!r})", path=f) from None
