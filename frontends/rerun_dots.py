"""Rerun logging of a dot-matrix scan: dots, epipolar lines, matches, rays and points.

All entity paths of a scan live in this module. Everything is in the camera frame (metres, OpenCV
x right / y down / z forward, hence ViewCoordinates RDF); the projector maps camera coordinates as
x_p = R x_c + T, so its pose in the camera frame is the inverse, T_cam_proj. The Pinholes are the
channels' linear models (K only): the images and the epipolar lines are drawn in distorted pixels
as the rig measures them, so in the 3-D view they sit near, not exactly on, their rays.

Entity tree:
    scan                           ViewCoordinates RDF + AnnotationContext of the statuses (static)
    scan/camera/image              Pinhole(camera K) (static) + the camera image
    scan/camera/image/dots         Points2D of every detected blob, class id = status (see STATUS)
    scan/projector                 Transform3D T_cam_proj, the projector's pose (static)
    scan/projector/image           Pinhole(projector K, its virtual image plane) (static)
    scan/projector/image/grid      Points2D of the whole dot matrix (static)
    scan/projector/image/epipolar  LineStrips2D: every regular camera dot's epipolar
                                   segment (working depths), coloured by the dot's status
    scan/projector/image/matches   Points2D of the projector dots chosen by the matched camera dots
    scan/rays/camera               LineStrips3D camera centre -> triangulated point (matched dots)
    scan/rays/projector            LineStrips3D projector centre -> triangulated point
    scan/points                    Points3D of the triangulated points, coloured by ray gap
                                   (+ AnyValues gap_m, projector_dot, camera_dot per point)
    scan/summary                   TextDocument (markdown) of the counts and ray-gap statistics
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import cv2
import numpy as np
import numpy.typing as npt
import rerun as rr
import rerun.blueprint as rrb

from engine.active.dots import STATUS_NAMES, DotDetections, DotMatches
from engine.active.rays import ActiveRig
from engine.camera import pose_inverse
from engine.types import CameraModel
from frontends.rerun_sink import sink_guarded

log = logging.getLogger(__name__)

# Entity paths (the only place they are spelled out).
SCAN = "scan"
CAM_IMAGE = "scan/camera/image"
CAM_DOTS = "scan/camera/image/dots"
PROJECTOR = "scan/projector"
PROJ_IMAGE = "scan/projector/image"
PROJ_GRID = "scan/projector/image/grid"
PROJ_EPIPOLAR = "scan/projector/image/epipolar"
PROJ_MATCHES = "scan/projector/image/matches"
RAYS = "scan/rays"
RAYS_CAMERA = "scan/rays/camera"
RAYS_PROJECTOR = "scan/rays/projector"
POINTS = "scan/points"
SUMMARY = "scan/summary"

# Timeline: one step per scanned image.
SCAN_TIMELINE = "scan"

# Dot status class ids: the engine's codes, plus the blobs left out of matching as irregular.
IRREGULAR = max(STATUS_NAMES) + 1
STATUS = {**STATUS_NAMES, IRREGULAR: "irregular"}
STATUS_COLORS = {
    "matched": (60, 220, 60),
    "no candidate": (150, 150, 150),
    "inconsistent": (255, 140, 0),
    "duplicate": (230, 60, 230),
    "irregular": (255, 40, 40),
}
GRID_COLOR = (110, 110, 140)
MATCH_COLOR = (60, 255, 120)
CAM_RAY_COLOR = (80, 160, 255)
PROJ_RAY_COLOR = (255, 170, 0)
IMAGE_PLANE_M = 0.01  # depth at which the viewer draws the two image planes


def make_blueprint() -> rrb.Blueprint:
    """The viewer layout: the 3-D scene | camera image, projector image plane, summary.

    Returns:
        The blueprint sent with the first scan of a recording.
    """
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(origin=SCAN, name="scan"),
            rrb.Vertical(
                rrb.Spatial2DView(origin=CAM_IMAGE, name="camera"),
                rrb.Spatial2DView(origin=PROJ_IMAGE, name="projector"),
                rrb.TextDocumentView(origin=SUMMARY, name="summary"),
                row_shares=[3, 3, 1],
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )


def dot_status(
    det: DotDetections, matches: DotMatches, irregular: npt.ArrayLike | None = None
) -> npt.NDArray[np.int64]:
    """The status class id of every detected blob.

    Args:
        det: the detections. matches: the matches of the regular blobs (det.uv[~irregular]).
        irregular: mask over the detections of the blobs left out of matching; None infers it
            from which detections the matches hold.

    Returns:
        N class ids (keys of STATUS).
    """
    n = len(det.uv)
    if irregular is None:
        held = {tuple(p) for p in np.asarray(matches.cam_uv).tolist()}
        irr = np.array([tuple(p) not in held for p in det.uv.tolist()], dtype=bool)
    else:
        irr = np.asarray(irregular, dtype=bool).reshape(-1)
    if len(irr) != n or int((~irr).sum()) != len(matches.status):
        raise ValueError(
            f"{n} detections with {int((~irr).sum())} regular ones, but "
            f"{len(matches.status)} matches"
        )
    out = np.full(n, IRREGULAR, np.int64)
    out[~irr] = matches.status
    return out


def gap_colors(gap: npt.ArrayLike, scale: float) -> npt.NDArray[np.uint8]:
    """Turbo colours of ray gaps: 0 blue .. `scale` and above red.

    Args:
        gap: N gaps (metres). scale: the gap shown as the top of the colour map (metres).

    Returns:
        Nx3 RGB uint8.
    """
    g = np.nan_to_num(np.asarray(gap, dtype=np.float64).reshape(-1), nan=scale)
    q = np.round(np.clip(g / max(scale, 1e-15), 0.0, 1.0) * 255).astype(np.uint8)
    bgr = cv2.applyColorMap(q.reshape(-1, 1), cv2.COLORMAP_TURBO).reshape(-1, 3)
    return bgr[:, ::-1].copy()


def _summary_markdown(summary: dict, n_irregular: int, gap_scale: float) -> str:
    """The scan's counts and ray-gap statistics as a markdown table."""
    rows = [("found", summary["found"] + n_irregular), ("irregular", n_irregular)]
    rows += [(name, summary[name]) for name in STATUS_NAMES.values()]
    lines = ["| dots | count |", "|---|---|", *(f"| {k} | {v} |" for k, v in rows)]
    gaps = summary["gap_m"]
    lines += ["", "| ray gap | µm |", "|---|---|"]
    lines += [f"| {k} | {'-' if v is None else f'{v * 1e6:.3f}'} |" for k, v in gaps.items()]
    lines += ["", f"Points coloured by ray gap (turbo), red at {gap_scale * 1e6:.3f} µm and above."]
    return "\n".join(lines)


def _pinhole(cam: CameraModel, color: tuple[int, int, int]) -> rr.Pinhole:
    """A channel's linear model (K, size) as a Pinhole, its frustum drawn in `color`."""
    return rr.Pinhole(
        image_from_camera=cam.K,
        resolution=[cam.width, cam.height],
        camera_xyz=rr.ViewCoordinates.RDF,
        image_plane_distance=IMAGE_PLANE_M,
        color=color,
    )


class DotScanRecorder:
    """Logs dot scans to a Rerun recording (see the module docstring for the entity tree).

    Args:
        stream_or_path: an rr.RecordingStream to log into, or an .rrd path to save to (parent
            folders are created; close() finishes the file).
        application_id: the Rerun application id of a recording created here.
        send_blueprint: send the viewer layout with the first scan.
    """

    def __init__(
        self,
        stream_or_path: rr.RecordingStream | str | os.PathLike,
        application_id: str = "endofuse-scan",
        send_blueprint: bool = True,
    ) -> None:
        self._warned: set[str] = set()
        self._static_rig: ActiveRig | None = None
        self._send_blueprint = send_blueprint
        self._closed = False
        if isinstance(stream_or_path, rr.RecordingStream):
            self.stream, self.path, self._owned = stream_or_path, None, False
        else:
            self.path = Path(stream_or_path)
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.stream = rr.RecordingStream(application_id)
            self.stream.set_sinks(rr.FileSink(str(self.path)))
            self._owned = True

    def _log_static(self, rig: ActiveRig) -> None:
        """Log what does not change between scans of one rig: frames, pinholes, the dot grid."""
        if self._send_blueprint:
            self.stream.send_blueprint(make_blueprint())
            self._send_blueprint = False
        s = self.stream
        s.log(SCAN, rr.ViewCoordinates.RDF, static=True)
        s.log(
            SCAN,
            rr.AnnotationContext(
                [(k, name, STATUS_COLORS[name]) for k, name in sorted(STATUS.items())]
            ),
            static=True,
        )
        s.log(CAM_IMAGE, _pinhole(rig.camera, CAM_RAY_COLOR), static=True)
        # The projector's pose in the camera frame: the inverse of x_p = R x_c + T.
        T_proj_cam = np.eye(4)
        T_proj_cam[:3, :3] = rig.R
        T_proj_cam[:3, 3] = np.ravel(rig.T)
        T_cam_proj = pose_inverse(T_proj_cam)
        s.log(
            PROJECTOR,
            rr.Transform3D(translation=T_cam_proj[:3, 3], mat3x3=T_cam_proj[:3, :3]),
            static=True,
        )
        s.log(PROJ_IMAGE, _pinhole(rig.projector, PROJ_RAY_COLOR), static=True)
        s.log(
            PROJ_GRID,
            rr.Points2D(np.asarray(rig.dots, np.float32), colors=[GRID_COLOR], radii=1.5),
            static=True,
        )
        self._static_rig = rig

    @sink_guarded
    def log(
        self,
        image: npt.ArrayLike,
        rig: ActiveRig,
        det: DotDetections,
        matches: DotMatches,
        irregular: npt.ArrayLike | None = None,
        index: int = 0,
        gap_scale_m: float | None = None,
    ) -> bool:
        """Log one scan at step `index` of the scan timeline (never raises: failures warn once).

        Args:
            image: the camera image (grey or BGR uint8) the dots were found in.
            rig: the rig used. det, matches, irregular: what engine.active.dots.scan returned
                (irregular None: inferred from the matches).
            index: the scan's step on the "scan" timeline.
            gap_scale_m: ray gap shown red; None: the 95th percentile of this scan's gaps.

        Returns:
            True when logged (None, with a warning, when logging failed).
        """
        status = dot_status(det, matches, irregular)
        img = np.asarray(image)
        if rig is not self._static_rig:
            self._log_static(rig)
        s = self.stream
        s.set_time(SCAN_TIMELINE, sequence=int(index))
        # Camera image and every blob, coloured by status.
        s.log(CAM_IMAGE, rr.Image(img, color_model="BGR" if img.ndim == 3 else "L"))
        s.log(
            CAM_DOTS,
            rr.Points2D(
                np.asarray(det.uv, np.float32).reshape(-1, 2),
                class_ids=status.astype(np.uint16),
                radii=2.5,
            ),
        )
        # Epipolar segments in the projector's image plane, and the chosen projector dots.
        ok = matches.matched
        s.log(
            PROJ_EPIPOLAR,
            rr.LineStrips2D(
                np.asarray(matches.epipolar_uv, np.float32),
                class_ids=matches.status.astype(np.uint16),
                radii=0.4,
                draw_order=5.0,
            ),
        )
        chosen = matches.proj_index[ok]
        s.log(
            PROJ_MATCHES,
            rr.Points2D(
                np.asarray(rig.dots, np.float32)[chosen],
                colors=[MATCH_COLOR],
                radii=3.0,
                draw_order=40.0,
            ),
        )
        # Rays to the triangulated points (camera frame, metres): camera, then projector.
        P = matches.points[ok]
        c_p = rig.projector_centre
        cam_strips = np.stack([np.zeros_like(P), P], axis=1).astype(np.float32)
        proj_strips = np.stack([np.broadcast_to(c_p, P.shape), P], axis=1).astype(np.float32)
        s.log(RAYS_CAMERA, rr.LineStrips3D(cam_strips, colors=[CAM_RAY_COLOR], radii=-0.5))
        s.log(RAYS_PROJECTOR, rr.LineStrips3D(proj_strips, colors=[PROJ_RAY_COLOR], radii=-0.5))
        # Points coloured by ray gap, with their gap and dot indices per instance.
        gap = matches.gap[ok]
        summary = matches.summary()
        scale = gap_scale_m if gap_scale_m is not None else summary["gap_m"]["p95"] or 1e-6
        s.log(
            POINTS,
            rr.Points3D(P.astype(np.float32), colors=gap_colors(gap, scale), radii=-2.5),
            rr.AnyValues(gap_m=gap, projector_dot=chosen, camera_dot=np.flatnonzero(ok)),
        )
        text = _summary_markdown(summary, int((status == IRREGULAR).sum()), scale)
        s.log(SUMMARY, rr.TextDocument(text, media_type=rr.MediaType.MARKDOWN))
        return True

    @sink_guarded
    def close(self) -> None:
        """Flush; finish the .rrd file of a recording created here."""
        if self._closed:
            return
        self._closed = True
        self.stream.flush()
        if self._owned:
            self.stream.disconnect()


def log_scan(
    stream_or_path: rr.RecordingStream | str | os.PathLike,
    image: npt.ArrayLike,
    rig: ActiveRig,
    det: DotDetections,
    matches: DotMatches,
    irregular: npt.ArrayLike | None = None,
    index: int = 0,
    gap_scale_m: float | None = None,
) -> bool:
    """Log one scan to a Rerun stream or a new .rrd file (never raises: failures warn).

    Args:
        stream_or_path: an rr.RecordingStream, or an .rrd path (written and closed here).
        image, rig, det, matches, irregular, index, gap_scale_m: as DotScanRecorder.log.

    Returns:
        True when the scan was logged (and the file finished), False otherwise.
    """
    try:
        rec = DotScanRecorder(stream_or_path)
    except Exception:
        log.warning("could not open the rerun recording %s", stream_or_path, exc_info=True)
        return False
    done = rec.log(image, rig, det, matches, irregular, index, gap_scale_m)
    rec.close()
    return bool(done)
