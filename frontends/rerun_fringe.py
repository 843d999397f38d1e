"""Rerun logging of a multi-view fringe scan: phase maps, modulation, masks, rays, range images,
points.

All entity paths of a fringe scan live in this module. The 3-D scene is the rig's world frame
(the calibration target's frame in pose0, metres: x along display columns, y along rows, z away
from the rig, hence ViewCoordinates RDF). Images are per camera in its pixel grid; range images
on the projector grid (world z, metres, NaN where none) as tensors with one shared value range.

Entity tree:
    fringe                               ViewCoordinates RDF + AnnotationContext of n_rays (static)
    fringe/cam{i}/wrapped/{axis}_{period} Image (float32): wrapped phase in [0, 2 pi)
    fringe/cam{i}/x, fringe/cam{i}/y     Image (float32): absolute source coordinate (pixels)
    fringe/cam{i}/modulation             Image (float32): fringe modulation (fraction of scale)
    fringe/cam{i}/valid                  SegmentationImage: 1 valid, 0 not
    fringe/cam{i}/masks/{name}           SegmentationImage: 1 where that test rejected
    fringe/rays/projector                LineStrips3D: a subsample of the projector rays used
    fringe/rays/cam{i}                   LineStrips3D: the same points' rays of camera i
    fringe/range/merged                  Tensor (y, x): the merged range image (m)
    fringe/range/cam{i}                  Tensor (y, x): branch i's range image (m)
    fringe/points                        Points3D coloured by n_rays (class ids), AnyValues z_m,
                                         modulation, residual_um, n_rays per point
    fringe/summary                       TextDocument (markdown) of the report
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from engine.active.fringe.reconstruct import ScanResult

log = logging.getLogger(__name__)

# Entity paths (the only place they are spelled out).
ROOT = "fringe"
RAYS = "fringe/rays"
RAYS_PROJECTOR = "fringe/rays/projector"
RANGE = "fringe/range"
RANGE_MERGED = "fringe/range/merged"
POINTS = "fringe/points"
SUMMARY = "fringe/summary"


def cam(i: int) -> str:
    """The entity of camera i's images."""
    return f"{ROOT}/cam{i}"


def rays_cam(i: int) -> str:
    return f"{RAYS}/cam{i}"


def range_cam(i: int) -> str:
    return f"{RANGE}/cam{i}"


def wrapped_entity(i: int, key: str) -> str:
    """Camera i's wrapped phase of decode key "x:20" -> fringe/cam{i}/wrapped/x_20."""
    return f"{cam(i)}/wrapped/{key.replace(':', '_').replace('.', 'p')}"


# Class ids of the points: their ray count; colours from few (orange) to many (blue).
RAY_COLORS = {2: (255, 150, 0), 3: (230, 230, 60), 4: (80, 220, 120), 5: (60, 140, 255)}
PROJ_RAY_COLOR = (255, 170, 0)
CAM_RAY_COLOR = (80, 160, 255)
RAY_LENGTH_M = 2e-3  # rays drawn from each point this far back towards the rig


def make_blueprint(n_cameras: int) -> rrb.Blueprint:
    """The viewer layout: the 3-D points | the merged and branch range images | per camera maps."""
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(origin=ROOT, name="points", contents=[f"{POINTS}", f"{RAYS}/**"]),
            rrb.Vertical(
                rrb.TensorView(origin=RANGE_MERGED, name="merged range"),
                rrb.Grid(*[rrb.TensorView(origin=range_cam(i)) for i in range(n_cameras)]),
                rrb.TextDocumentView(origin=SUMMARY, name="summary"),
            ),
            rrb.Grid(*[rrb.Spatial2DView(origin=cam(i), name=f"cam{i}") for i in range(n_cameras)]),
        ),
        collapse_panels=True,
    )


def _f32(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float32)


def _mask(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.uint8)


def _strips(P: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Segments from each point RAY_LENGTH_M back along its ray (towards the rig, -z)."""
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    d = d * np.sign(d[:, 2:3] + 1e-300)  # point the directions away from the rig (+z)
    return np.stack([P - RAY_LENGTH_M * d, P], axis=1).astype(np.float32)


def _summary_markdown(report: dict) -> str:
    cov = report["coverage"]
    lines = ["| coverage | fraction |", "|---|---|", f"| merged | {cov['merged']:.4f} |"]
    lines += [f"| {k} | {v:.4f} |" for k, v in cov["branches"].items()]
    lines += ["", "| rays per point | points |", "|---|---|"]
    lines += [f"| {k} | {v} |" for k, v in report["rays_per_point"].items()]
    r = report["residual_um"]
    lines += ["", "| residual | um |", "|---|---|"]
    lines += [f"| {k} | {'-' if v is None else f'{v:.3f}'} |" for k, v in r.items()]
    lines += ["", "```json", json.dumps(report.get("timings_s", {})), "```"]
    return "\n".join(lines)


def _log(
    s: rr.RecordingStream,
    decoded: Sequence,
    rig,
    result: ScanResult,
    n_rays_shown: int,
) -> None:
    C = len(decoded)
    s.send_blueprint(make_blueprint(C))
    s.log(ROOT, rr.ViewCoordinates.RDF, static=True)
    s.log(
        ROOT,
        rr.AnnotationContext([(k, f"{k} rays", c) for k, c in RAY_COLORS.items()]),
        static=True,
    )
    # Per camera: wrapped phases, absolute source coordinates, modulation, masks.
    for i, dec in enumerate(decoded):
        for key, phi in dec.wrapped.items():
            s.log(wrapped_entity(i, key), rr.Image(_f32(phi)))
        s.log(f"{cam(i)}/x", rr.Image(_f32(dec.x)))
        s.log(f"{cam(i)}/y", rr.Image(_f32(dec.y)))
        s.log(f"{cam(i)}/modulation", rr.Image(_f32(dec.modulation)))
        s.log(f"{cam(i)}/valid", rr.SegmentationImage(_mask(dec.valid)))
        for name, m in dec.masks.items():
            s.log(f"{cam(i)}/masks/{name}", rr.SegmentationImage(_mask(m)))
    # Range images: merged and per branch, one value range so they compare.
    ims = [result.range_image, *result.branch_range.values()]
    finite = np.concatenate([a[np.isfinite(a)] for a in ims])
    vr = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 1.0)
    s.log(RANGE_MERGED, rr.Tensor(_f32(result.range_image), dim_names=("y", "x"), value_range=vr))
    for i, img in result.branch_range.items():
        s.log(range_cam(i), rr.Tensor(_f32(img), dim_names=("y", "x"), value_range=vr))
    # Points by ray count, with their values per instance.
    P = result.points
    s.log(
        POINTS,
        rr.Points3D(_f32(P), class_ids=result.n_rays.astype(np.uint16), radii=-1.5),
        rr.AnyValues(
            z_m=P[:, 2],
            modulation=result.modulation,
            residual_um=result.residual_um,
            n_rays=result.n_rays,
        ),
    )
    # A subsample of the rays: the projector's and each used camera's, at the same points.
    if len(P):
        pick = np.linspace(0, len(P) - 1, min(n_rays_shown, len(P))).astype(np.int64)
        xy = result.proj_xy[pick].astype(float)
        _, d = rig.projector.rays(xy[:, 0], xy[:, 1])
        s.log(
            RAYS_PROJECTOR,
            rr.LineStrips3D(_strips(P[pick], d), colors=[PROJ_RAY_COLOR], radii=-0.5),
        )
        for k, i in enumerate(result.camera_ids):
            use = pick[result.cameras[pick, k]]
            if not len(use):
                continue
            uv = result.cam_uv[use, k]
            _, d = rig.cameras[i].rays(uv[:, 0], uv[:, 1])
            s.log(
                rays_cam(i),
                rr.LineStrips3D(_strips(P[use], d), colors=[CAM_RAY_COLOR], radii=-0.5),
            )
    s.log(SUMMARY, rr.TextDocument(_summary_markdown(result.report), media_type="text/markdown"))


def log_scan(
    stream_or_path: rr.RecordingStream | str | os.PathLike,
    decoded: Sequence,
    rig,
    result: ScanResult,
    n_rays_shown: int = 300,
) -> bool:
    """Log one fringe scan to a Rerun stream or a new .rrd file (never raises: failures warn).

    Args:
        stream_or_path: an rr.RecordingStream, or an .rrd path (written and closed here).
        decoded: the Decoded of every rig camera, in capture order.
        rig: the FringeRig the scan used. result: what reconstruct returned.
        n_rays_shown: points whose rays are drawn (evenly over the points).

    Returns:
        True when the scan was logged (and the file finished), False otherwise.
    """
    try:
        if isinstance(stream_or_path, rr.RecordingStream):
            stream, owned = stream_or_path, False
        else:
            path = Path(stream_or_path)
            path.parent.mkdir(parents=True, exist_ok=True)
            stream, owned = rr.RecordingStream("endofuse-fringe"), True
            stream.set_sinks(rr.FileSink(str(path)))
        _log(stream, decoded, rig, result, n_rays_shown)
        stream.flush()
        if owned:
            stream.disconnect()
        return True
    except Exception:
        log.warning("rerun logging of the fringe scan failed", exc_info=True)
        return False
