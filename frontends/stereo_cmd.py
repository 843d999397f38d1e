"""`endofuse stereo` and `endofuse eval disparity`: one pair in, disparity/depth/points out."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from engine.camera import rectify_rig
from engine.config import Config
from engine.depth.stereo import depth_from_stereo, make_stereo_matcher
from engine.errors import InputError
from engine.eval.disparity import disparity_metrics
from engine.io.atomic import atomic_open, write_text
from engine.io.pfm import read_pfm, write_pfm
from engine.io.ply import write_ply
from engine.types import StereoRig


def read_image(path: Path) -> np.ndarray:
    """Read an image or raise InputError naming it."""
    if not Path(path).is_file():
        raise InputError("image not found", path=path)
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise InputError("not a readable image (expected PNG/JPEG/TIFF/PPM)", path=path)
    return img


def run_stereo(
    left: Path,
    right: Path,
    out: Path,
    calib: Path | None = None,
    max_disparity: int | None = None,
    config: Path | None = None,
) -> list[Path]:
    """Dense stereo on one pair.

    Writes disparity.pfm (left view, px, rectified frame, NaN unknown) and config.toml (the
    resolved configuration); with a calibration also depth.npy (metres, rectified left frame)
    and points.ply (metres, unrectified left camera frame).

    Args:
        left, right: the images. out: the output folder. calib: a stereo calibration (None: the
            pair is rectified). max_disparity: search range in px (None: the config's
            depth.max_disparity); rounded up to a multiple of 16. config: a TOML config.

    Returns:
        The written paths.
    """
    from frontends.calib_io import check_image_size, load_calibration

    cfg = Config.load(config, overrides={"depth": {"max_disparity": max_disparity}})
    cfg.depth.max_disparity = int(np.ceil(cfg.depth.max_disparity / 16) * 16)
    L, R = read_image(left), read_image(right)
    if L.shape != R.shape:
        raise InputError(
            f"left is {L.shape[1]}x{L.shape[0]} but right is {R.shape[1]}x{R.shape[0]}", path=right
        )
    matcher = make_stereo_matcher(cfg.depth)
    out.mkdir(parents=True, exist_ok=True)
    written = [write_text(out / "config.toml", cfg.to_toml())]
    if calib is None:
        disp, _conf = matcher.compute(L, R)
        write_pfm(out / "disparity.pfm", disp)
        return [out / "disparity.pfm", *written]
    rig = load_calibration(calib)
    if not isinstance(rig, StereoRig):
        raise InputError("expected a stereo calibration (K1, D1, K2, D2, R, T)", path=calib)
    check_image_size(rig, L.shape[1], L.shape[0], path=left)
    rect = rectify_rig(rig)
    Lr, Rr = rect.rectify(L, R)
    dm = depth_from_stereo(Lr, Rr, rect, matcher)
    write_pfm(out / "disparity.pfm", dm.disparity)
    written.append(out / "disparity.pfm")
    with atomic_open(out / "depth.npy", "wb") as f:
        np.save(f, dm.depth.astype(np.float32))
    written.append(out / "depth.npy")
    # Points in the unrectified left camera frame: x_cam = R_cam_depth @ x_rect.
    h, w = dm.depth.shape
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    ok = np.isfinite(dm.depth)
    z = dm.depth[ok]
    x = (u[ok] - rect.K[0, 2]) / rect.K[0, 0] * z
    y = (v[ok] - rect.K[1, 2]) / rect.K[1, 1] * z
    P = np.stack([x, y, z], 1) @ dm.R_cam_depth.T
    colors = cv2.cvtColor(Lr, cv2.COLOR_BGR2RGB)[ok]
    write_ply(
        out / "points.ply",
        P,
        colors=colors,
        comments=("unit metres", "frame: unrectified left camera (OpenCV x right, y down, z fwd)"),
    )
    written.append(out / "points.ply")
    return written


def read_disparity(path: Path, scale: float = 1.0) -> np.ndarray:
    """A disparity map from PFM (NaN/inf unknown) or an image (value / scale; 0 unknown)."""
    p = Path(path)
    if not p.is_file():
        raise InputError("disparity file not found", path=p)
    if p.suffix.lower() == ".pfm":
        d = read_pfm(p).astype(np.float32)
        d = d[..., 0] if d.ndim == 3 else d
        return d / np.float32(scale)
    img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError("not a readable disparity image (expected PFM, PNG or TIFF)", path=p)
    img = img[..., 0] if img.ndim == 3 else img
    d = img.astype(np.float32) / np.float32(scale)
    d[img == 0] = np.nan
    return d


def evaluate_disparity_files(est: Path, gt: Path, scale: float = 1.0) -> dict:
    """EPE and bad-1/2/4 (holes count as errors) of an estimated disparity file against GT."""
    e = read_disparity(est)
    g = read_disparity(gt, scale)
    if e.shape != g.shape:
        raise InputError(
            f"estimate is {e.shape[1]}x{e.shape[0]}, GT is {g.shape[1]}x{g.shape[0]}", path=est
        )
    return {"estimate": str(est), "reference": str(gt), "scale": scale, **disparity_metrics(e, g)}
