"""RerunSink: logs every stage of a run to Rerun (an .rrd file, a spawned viewer, a web viewer).

All entity paths and the viewer blueprint live in this module. Conventions: poses are
world-from-camera (metres, OpenCV camera frame x right / y down / z forward, hence ViewCoordinates
RDF); each image is logged under the pose of the camera that took it (T_world_image: the rectified
left camera for stereo, whose K the Pinhole shows); images arrive as uint8 BGR and are JPEG-encoded
by OpenCV (which writes RGB JPEGs from BGR).

Entity tree:
    world                          ViewCoordinates RDF (static)
    world/camera                   Transform3D T_world_image per frame (the shown image's camera)
    world/camera/image             Pinhole (static) + JPEG image every `image_stride` frames
    world/camera/image/features    Points2D (colour and class id from the track id)
    world/trajectory/<block>       LineStrips3D of tracked positions, one strip per block of frames
    world/keyframes                Points3D of the optimised keyframe positions (ids as labels)
    world/keyframes/frusta         LineStrips3D image frusta of the newest FRUSTA_WINDOW keyframes
    world/keyframe_graph           LineStrips3D through consecutive keyframes (optimised poses)
    world/depth_keyframe           Transform3D T_world_cam of the keyframe the depth belongs to
    world/depth_keyframe/depth     Transform3D R_cam_depth + Pinhole(depth.K) + PNG depth image
    world/map                      Points3D of the local map's landmarks
    world/mesh                     Mesh3D of the extracted surface
    world/textured_mesh            Mesh3D with texture coordinates / albedo, or an Asset3D file
    world/texture/<name>           named texture meshes (regions, before/after correction)
    texture/<name>                 texture images (e.g. gain fields, colour-mapped)
    depth/confidence               colour-mapped confidence image (2D)
    timings/<stage>                Scalars, milliseconds
    stats/inliers, stats/features  Scalars
    log                            TextLog (run start, tracking lost / recovered)
"""

from __future__ import annotations

import atexit
import functools
import ipaddress
import logging
import os
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import cv2
import numpy as np
import numpy.typing as npt
import rerun as rr
import rerun.blueprint as rrb

from engine.camera import Rectification, rectify_rig
from engine.slam.sinks import NullSink, Sink
from engine.types import CameraModel, DepthMap, Frame, Keyframe, StepResult, StereoRig

log = logging.getLogger(__name__)

# Entity paths (the only place they are spelled out).
WORLD = "world"
CAM = "world/camera"
IMAGE = "world/camera/image"
FEATURES = "world/camera/image/features"
TRAJ = "world/trajectory"
KEYFRAMES = "world/keyframes"
FRUSTA = "world/keyframes/frusta"
GRAPH = "world/keyframe_graph"
DEPTH_KF = "world/depth_keyframe"
DEPTH = "world/depth_keyframe/depth"
MAP = "world/map"
MESH = "world/mesh"
TEXTURED = "world/textured_mesh"
TEXTURE_MESHES = "world/texture"
TEXTURE_IMAGES = "texture"
CONF = "depth/confidence"
TIMINGS = "timings"
STATS = "stats"
LOG = "log"

# Timelines.
FRAME_TIMELINE = "frame"
TIME_TIMELINE = "time"

SPAWN_PORT = 9876  # the native viewer's gRPC port (rerun's default); --serve's is the next one
FRUSTA_WINDOW = 50  # frusta are drawn for the newest keyframes only (bounded cost)
TRAJ_BLOCK = 64  # frames per trajectory strip: each frame re-logs at most this many points
DEPTH_UNIT_M = 1e-4  # depth is stored as uint16 PNG in units of 0.1 mm (max 6.55 m)

_F = TypeVar("_F", bound=Callable[..., Any])


def sink_guarded(method: _F) -> _F:
    """Catch any exception of a sink method: warn once per method, then only at debug level."""

    @functools.wraps(method)
    def wrapper(self: RerunSink, *args: Any, **kwargs: Any) -> Any:
        try:
            return method(self, *args, **kwargs)
        except Exception:
            name = method.__name__
            if name not in self._warned:
                self._warned.add(name)
                log.warning(
                    "rerun logging failed in %s (further failures hidden)", name, exc_info=True
                )
            else:
                log.debug("rerun logging failed in %s", name, exc_info=True)
            return None

    return wrapper  # type: ignore[return-value]


def is_loopback(host: str) -> bool:
    """Whether a bind address keeps a server on this machine (127.0.0.0/8, ::1, localhost)."""
    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # a host name: it may resolve to any interface


def _url_host(host: str) -> str:
    return f"[{host}]" if ":" in host else host


def _local(host: str) -> str:
    """Where a client on this machine reaches a server bound to host (all interfaces: loopback)."""
    return "127.0.0.1" if host in ("0.0.0.0", "::", "") else host


def _proxy_url(host: str, port: int) -> str:
    return f"rerun+http://{_url_host(_local(host))}:{port}/proxy"


def spawn_viewer(host: str, port: int, extra_args: tuple[str, ...] = ()) -> str:
    """A native Rerun viewer whose gRPC server binds host:port (rr.spawn's binds 0.0.0.0); an
    open viewer already listening there is reused. It is detached: the window outlives the run.

    Args:
        host: bind address. port: its gRPC port. extra_args: more rerun CLI arguments.

    Returns:
        The URL to stream to (rr.GrpcSink).
    """
    url = _proxy_url(host, port)
    if not _accepts(_local(host), port):
        args = ["--bind", host, "--port", str(port), "--expect-data-soon", *extra_args]
        _start_rerun(args, host, port, detach=True)
    return url


def _accepts(host: str, port: int) -> bool:
    try:
        with socket.create_connection((host, port), timeout=0.5):
            return True
    except OSError:
        return False


def _start_rerun(args: list[str], host: str, port: int, detach: bool = False) -> subprocess.Popen:
    """The rerun CLI (the one of the installed rerun-sdk) with args, once it listens on
    host:port. Not detached, it dies with this process (atexit; PR_SET_PDEATHSIG on Linux).

    Raises:
        RuntimeError: it exited or did not listen within 20 s.
    """
    import rerun_cli

    exe = Path(rerun_cli.__file__).with_name("rerun")
    proc = subprocess.Popen(
        [str(exe), *args],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env={**os.environ, "RERUN_APP_ONLY": "true"},  # as rr.spawn: no analytics opt-in
        start_new_session=detach,
        preexec_fn=None if detach or not sys.platform.startswith("linux") else _die_with_parent,
    )
    if not detach:
        atexit.register(_stop, proc)
    deadline = time.monotonic() + 20.0
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"rerun {args[0]} exited with code {proc.returncode}")
        if _accepts(_local(host), port):
            return proc
        time.sleep(0.1)
    _stop(proc)
    raise RuntimeError(f"rerun {args[0]} did not listen on {host}:{port}")


def _die_with_parent() -> None:  # pragma: no cover (runs in the child)
    import ctypes
    import signal

    ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()


def make_blueprint() -> rrb.Blueprint:
    """The viewer layout: 3D world | camera image, depth, confidence, timings, stats, log.

    Returns:
        The blueprint sent once to every sink of the recording.
    """
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(origin=WORLD, name="world"),
            rrb.Vertical(
                rrb.Spatial2DView(origin=IMAGE, name="camera"),
                rrb.Horizontal(
                    rrb.Spatial2DView(origin=DEPTH, name="depth"),
                    rrb.Spatial2DView(origin=CONF, name="confidence"),
                ),
                rrb.Tabs(
                    rrb.TimeSeriesView(origin=TIMINGS, name="timings (ms)"),
                    rrb.TimeSeriesView(origin=STATS, name="tracking"),
                    rrb.TextLogView(origin=LOG, name="log"),
                ),
                row_shares=[2, 1, 1],
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )


def _display_camera(calibration: object) -> tuple[npt.NDArray[np.float64], tuple[int, int]] | None:
    """The intrinsics and (width, height) of the image the sink shows (the rectified left image).

    Args:
        calibration: a Rectification, CameraModel, StereoRig, an object with a `rectification`
            attribute, or a tuple/list holding one of those; anything else gives None.

    Returns:
        (K, (width, height)) or None when the calibration is not understood.
    """
    if isinstance(calibration, (tuple, list)):
        found = [_display_camera(c) for c in calibration]
        rects = [c for c, f in zip(calibration, found, strict=True) if isinstance(c, Rectification)]
        if rects:
            return _display_camera(rects[0])
        return next((f for f in found if f is not None), None)
    rect = getattr(calibration, "rectification", None)
    if isinstance(rect, Rectification):
        calibration = rect
    if isinstance(calibration, Rectification):
        return np.asarray(calibration.K, dtype=np.float64), tuple(calibration.size)
    if isinstance(calibration, CameraModel):
        return np.asarray(calibration.K, dtype=np.float64), calibration.size
    if isinstance(calibration, StereoRig):
        try:
            r = rectify_rig(calibration)
            return np.asarray(r.K, dtype=np.float64), tuple(r.size)
        except Exception:
            log.debug("rectify_rig failed; showing the left camera's K", exc_info=True)
            return np.asarray(calibration.left.K, dtype=np.float64), calibration.left.size
    return None


def _track_colors(track_ids: npt.NDArray[np.int64]) -> npt.NDArray[np.uint8]:
    """A stable pseudo-random RGB colour per track id (Knuth multiplicative hash)."""
    h = (track_ids.astype(np.uint64) * np.uint64(2654435761)) & np.uint64(0xFFFFFF)
    rgb = np.stack([(h >> np.uint64(s)) & np.uint64(0xFF) for s in (16, 8, 0)], axis=1)
    return (rgb.astype(np.uint8) // 2 + 127).astype(np.uint8)


def _frustum_segments(
    Ts_world_cam: npt.NDArray[np.float64],
    K: npt.NDArray[np.float64],
    size: tuple[int, int],
    scale: float,
) -> npt.NDArray[np.float32]:
    """Wireframes of camera frusta in world coordinates, as line segments (vectorised).

    Args:
        Ts_world_cam: Mx4x4 world-from-camera poses.
        K: 3x3 intrinsics. size: (width, height) pixels. scale: depth of the far plane in metres.

    Returns:
        (M*8)x2x3 segments: 4 from the apex to the image corners, 4 around the far rectangle.
    """
    w, h = size
    uv = np.array([[0, 0], [w, 0], [w, h], [0, h]], dtype=np.float64)
    rays = np.column_stack(
        [(uv[:, 0] - K[0, 2]) / K[0, 0], (uv[:, 1] - K[1, 2]) / K[1, 1], np.ones(4)]
    )
    apex = Ts_world_cam[:, None, :3, 3]  # Mx1x3
    corners = np.einsum("mij,cj->mci", Ts_world_cam[:, :3, :3], rays * scale) + apex  # Mx4x3
    spokes = np.stack([np.broadcast_to(apex, corners.shape), corners], axis=2)  # Mx4x2x3
    rim = np.stack([corners, np.roll(corners, -1, axis=1)], axis=2)  # Mx4x2x3
    return np.concatenate([spokes, rim], axis=1).reshape(-1, 2, 3).astype(np.float32)


class RerunSink:
    """A Sink that logs a run to Rerun (see the module docstring for the entity tree).

    Args:
        path: save the recording to this .rrd file (parent directories are created).
        spawn: start a native viewer (its server bound to `host`, port 9876) and stream to it.
        serve: host a gRPC server and a web viewer (the URL is logged at INFO level), bound to
            `host` (loopback by default: live patient video must not reach the network unasked;
            a warning when it is not loopback).
        application_id: the Rerun application id.
        image_stride: log the camera image and features every N frames (poses every frame).
        jpeg_quality: JPEG quality for images, or None to log raw images (large files).
        web_port: port of the web viewer when serving.
        grpc_port: port of the gRPC server when serving (default 9876, 9877 when also spawning).
        host: the address every server of the run binds to (the spawned viewer's, the served
            gRPC server and web viewer).
    """

    def __init__(
        self,
        path: Path | None = None,
        spawn: bool = False,
        serve: bool = False,
        application_id: str = "endofuse",
        image_stride: int = 1,
        jpeg_quality: int | None = 85,
        web_port: int = 9090,
        grpc_port: int | None = None,
        host: str = "127.0.0.1",
    ) -> None:
        self._warned: set[str] = set()
        self.path = Path(path) if path is not None else None
        self.image_stride = max(1, int(image_stride))
        self.jpeg_quality = jpeg_quality
        self.serving = serve
        self.stream = rr.RecordingStream(application_id)
        self.web_url: str | None = None
        self.web_viewer: subprocess.Popen | None = None
        self._K: npt.NDArray[np.float64] | None = None
        self._size: tuple[int, int] | None = None
        self._time: tuple[int, float] | None = None
        self._traj: list[npt.NDArray[np.float64]] = []
        self._traj_block = 0
        self._lost = False
        self._closed = False
        sinks: list[Any] = []
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            sinks.append(rr.FileSink(str(self.path)))
        server = None
        try:
            # A viewer that cannot start must not stop the run: warn and keep the other sinks.
            if (spawn or serve) and not is_loopback(host):
                log.warning(
                    "serving the Rerun viewer on %s: anyone who can reach this machine can "
                    "watch the video (bind 127.0.0.1, the default, to keep it local)",
                    host,
                )
            if spawn:
                sinks.append(rr.GrpcSink(spawn_viewer(host, SPAWN_PORT)))
            if serve:
                grpc_port = grpc_port or (SPAWN_PORT + 1 if spawn else SPAWN_PORT)
                server = rr.GrpcServerSink(bind_ip=host, port=grpc_port)
                sinks.append(server)
        except Exception as e:  # one line; the traceback at DEBUG
            log.warning("could not start the rerun viewer (spawn=%s serve=%s): %s", spawn, serve, e)
            log.debug("rerun viewer start", exc_info=True)
        if sinks:
            self.stream.set_sinks(*sinks)
        if server is not None:
            uri = _proxy_url(host, grpc_port)
            try:
                # rerun 0.41's in-process serve_web_viewer always binds 0.0.0.0; the CLI's --bind
                # does not. The child dies with this process.
                args = ["--serve-web", "--bind", host, "--web-viewer-port", str(web_port), uri]
                self.web_viewer = _start_rerun(args, host, web_port)
                self.web_url = f"http://{_url_host(_local(host))}:{web_port}/?url={uri}"
                log.info("rerun web viewer at %s", self.web_url)
            except Exception as e:
                log.warning("could not start the rerun web viewer on port %d: %s", web_port, e)
                log.debug("rerun web viewer start", exc_info=True)

    # -- helpers ---------------------------------------------------------------------------

    def _set_time(self, frame_index: int, timestamp: float) -> None:
        """Set both timelines, once per step (repeated calls with the same time are free)."""
        key = (int(frame_index), float(timestamp))
        if key != self._time:
            self.stream.set_time(FRAME_TIMELINE, sequence=key[0])
            self.stream.set_time(TIME_TIMELINE, duration=key[1])
            self._time = key

    def _encode_image(self, image: np.ndarray) -> rr.EncodedImage | rr.Image:
        """JPEG-encode a BGR or grey uint8 image (raw Image when jpeg_quality is None)."""
        if self.jpeg_quality is None:
            if image.ndim == 3:
                return rr.Image(image, color_model="BGR")
            return rr.Image(image, color_model="L")
        ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(self.jpeg_quality)])
        if not ok:
            raise ValueError("JPEG encoding failed")
        # Pass the blob as a numpy array: Python bytes cost ~10 ms more per image in rerun 0.41.
        return rr.EncodedImage(contents=buf.reshape(-1), media_type=rr.components.MediaType.JPEG)

    def _log_pinhole(self, K: npt.NDArray[np.float64], size: tuple[int, int]) -> None:
        """Log the display camera's Pinhole (static) and remember it for the keyframe frusta."""
        self._K, self._size = K, (int(size[0]), int(size[1]))
        self.stream.log(
            IMAGE,
            rr.Pinhole(
                image_from_camera=K, resolution=list(self._size), camera_xyz=rr.ViewCoordinates.RDF
            ),
            static=True,
        )

    # -- Sink protocol ---------------------------------------------------------------------

    @sink_guarded
    def on_start(self, calibration: object, mode: str) -> None:
        """Log the static things: view coordinates, the camera's Pinhole, the blueprint.

        Args:
            calibration: CameraModel, StereoRig or Rectification (the rectified K is shown).
            mode: the run mode ("stereo", "rgbd", "mono").
        """
        self._set_time(0, 0.0)
        self.stream.send_blueprint(make_blueprint())
        self.stream.log(WORLD, rr.ViewCoordinates.RDF, static=True)
        self.stream.log(CAM, rr.ViewCoordinates.RDF, static=True)
        cam = _display_camera(calibration)
        if cam is not None:
            self._log_pinhole(*cam)
        self.stream.log(LOG, rr.TextLog(f"run started: mode={mode}", level=rr.TextLogLevel.INFO))

    @sink_guarded
    def on_frame(self, frame: Frame, result: StepResult) -> None:
        """Log one step: pose, trajectory, image + features (every image_stride frames), timings.

        Args:
            frame: the input frame (its image is shown when result.rectified is None).
            result: what Engine.step returned for it.
        """
        self._set_time(result.frame_index, result.timestamp)
        T_image = result.T_world_cam if result.T_world_image is None else result.T_world_image
        T = np.asarray(T_image, dtype=np.float64)
        # Pose of the camera that took the image shown (world-from-camera).
        self.stream.log(CAM, rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))
        # Trajectory: the current block's strip, started from the previous block's last point.
        if result.tracked:
            if len(self._traj) >= TRAJ_BLOCK:
                self._traj = self._traj[-1:]
                self._traj_block += 1
            self._traj.append(T[:3, 3].copy())
            if len(self._traj) >= 2:
                self.stream.log(
                    f"{TRAJ}/{self._traj_block:05d}",
                    rr.LineStrips3D([np.asarray(self._traj)], colors=[[255, 170, 0]]),
                )
        # Tracking lost / recovered, on transitions only.
        if result.tracked == self._lost:
            self._lost = not result.tracked
            text = "tracking lost" if self._lost else "tracking recovered"
            level = rr.TextLogLevel.WARN if self._lost else rr.TextLogLevel.INFO
            self.stream.log(LOG, rr.TextLog(f"frame {result.frame_index}: {text}", level=level))
        # Image and features.
        if result.frame_index % self.image_stride == 0:
            image = result.rectified if result.rectified is not None else frame.image
            if self._K is None:
                h, w = image.shape[:2]
                log.warning("no calibration given to the rerun sink: showing a nominal pinhole")
                self._log_pinhole(np.array([[w, 0, w / 2], [0, w, h / 2], [0, 0, 1.0]]), (w, h))
            self.stream.log(IMAGE, self._encode_image(image))
            if result.features is not None and len(result.features) > 0:
                pts = np.asarray(result.features, dtype=np.float32).reshape(-1, 2)
                if result.track_ids is not None and len(result.track_ids) == len(pts):
                    ids = np.asarray(result.track_ids, dtype=np.int64)
                    points = rr.Points2D(
                        pts,
                        colors=_track_colors(ids),
                        class_ids=(ids % 65536).astype(np.uint16),
                        radii=2.0,
                    )
                else:
                    points = rr.Points2D(pts, colors=[[0, 255, 0]], radii=2.0)
                self.stream.log(FEATURES, points)
            else:
                self.stream.log(FEATURES, rr.Clear(recursive=False))
        # Timings and tracking statistics.
        for stage, ms in result.timings_ms.items():
            self.stream.log(f"{TIMINGS}/{stage}", rr.Scalars(float(ms)))
        self.stream.log(f"{STATS}/inliers", rr.Scalars(float(result.n_inliers)))
        n_feat = 0 if result.features is None else len(result.features)
        self.stream.log(f"{STATS}/features", rr.Scalars(float(n_feat)))

    @sink_guarded
    def on_keyframe(self, keyframe: Keyframe, keyframe_poses: dict[int, np.ndarray]) -> None:
        """Log all keyframes (points, frusta) and the keyframe graph from the optimised poses.

        Args:
            keyframe: the new keyframe.
            keyframe_poses: keyframe id -> optimised 4x4 T_world_image (the pose of the camera
                of each keyframe's image, whose K the frusta are drawn with).
        """
        self._set_time(keyframe.frame_index, keyframe.timestamp)
        poses = dict(keyframe_poses) if keyframe_poses else {}
        poses.setdefault(keyframe.id, np.asarray(keyframe.T_world_image))
        ids = sorted(poses)
        Ts = np.stack([np.asarray(poses[i], dtype=np.float64) for i in ids])
        centres = Ts[:, :3, 3]
        # Keyframe centres (instance index = position in id order).
        self.stream.log(KEYFRAMES, rr.Points3D(centres, colors=[[80, 160, 255]]))
        # Graph edges between consecutive keyframes.
        if len(ids) >= 2:
            self.stream.log(GRAPH, rr.LineStrips3D([centres], colors=[[80, 160, 255]]))
        # Frusta of the newest keyframes, sized from the spacing of the keyframes.
        steps = np.linalg.norm(np.diff(centres, axis=0), axis=1)
        scale = float(0.5 * np.median(steps)) if len(steps) and np.median(steps) > 0 else 0.005
        K = (
            self._K
            if self._K is not None
            else np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
        )
        size = self._size if self._size is not None else (640, 480)
        segments = _frustum_segments(Ts[-FRUSTA_WINDOW:], K, size, scale)
        self.stream.log(FRUSTA, rr.LineStrips3D(segments, colors=[[80, 160, 255]]))

    @sink_guarded
    def on_depth(self, keyframe: Keyframe, depth: DepthMap) -> None:
        """Log a keyframe's dense depth under its own pose and pinhole, and its confidence.

        Args:
            keyframe: the keyframe the depth belongs to (its pose places the depth in the world).
            depth: the depth map (metres, NaN unknown), its K and R_cam_depth.
        """
        self._set_time(keyframe.frame_index, keyframe.timestamp)
        T = np.asarray(keyframe.T_world_cam, dtype=np.float64)
        z = np.asarray(depth.depth, dtype=np.float32)
        h, w = z.shape
        # The keyframe's camera, then the depth frame inside it.
        self.stream.log(DEPTH_KF, rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))
        self.stream.log(
            DEPTH,
            rr.Transform3D(mat3x3=np.asarray(depth.R_cam_depth, dtype=np.float64)),
            rr.Pinhole(
                image_from_camera=np.asarray(depth.K),
                resolution=[w, h],
                camera_xyz=rr.ViewCoordinates.RDF,
            ),
        )
        # Depth as a 16-bit PNG in DEPTH_UNIT_M units (0 = unknown).
        q = np.where(np.isfinite(z) & (z > 0), np.round(z / DEPTH_UNIT_M), 0.0)
        q = np.where(q <= 65535, q, 0.0).astype(np.uint16)
        ok, png = cv2.imencode(".png", q, [cv2.IMWRITE_PNG_COMPRESSION, 1])
        if not ok:
            raise ValueError("PNG encoding of the depth failed")
        self.stream.log(
            DEPTH,
            rr.EncodedDepthImage(
                png.reshape(-1), media_type=rr.components.MediaType.PNG, meter=1.0 / DEPTH_UNIT_M
            ),
        )
        # Confidence, colour-mapped (viridis) in [0, 1].
        c = np.nan_to_num(np.asarray(depth.confidence, dtype=np.float32), nan=0.0)
        c8 = (np.clip(c, 0.0, 1.0) * 255.0).astype(np.uint8)
        self.stream.log(CONF, self._encode_image(cv2.applyColorMap(c8, cv2.COLORMAP_VIRIDIS)))

    @sink_guarded
    def on_map(self, points_world: np.ndarray, colors: np.ndarray | None) -> None:
        """Log the local map's landmarks.

        Args:
            points_world: Nx3 metres in the world frame.
            colors: Nx3 uint8 RGB or None.
        """
        pts = np.asarray(points_world, dtype=np.float32).reshape(-1, 3)
        cols = None if colors is None else np.asarray(colors, dtype=np.uint8).reshape(-1, 3)
        self.stream.log(
            MAP,
            rr.Points3D(pts, colors=cols if cols is not None else [[200, 200, 200]], radii=-1.5),
        )

    @sink_guarded
    def on_mesh(
        self, vertices: np.ndarray, triangles: np.ndarray, colors: np.ndarray | None
    ) -> None:
        """Log an extracted surface mesh.

        Args:
            vertices: Vx3 metres (world). triangles: Tx3 vertex indices.
            colors: Vx3 uint8 RGB vertex colours or None.
        """
        self.stream.log(
            MESH,
            rr.Mesh3D(
                vertex_positions=np.asarray(vertices, dtype=np.float32).reshape(-1, 3),
                triangle_indices=np.asarray(triangles, dtype=np.uint32).reshape(-1, 3),
                vertex_colors=None
                if colors is None
                else np.asarray(colors, dtype=np.uint8).reshape(-1, 3),
            ),
        )

    @sink_guarded
    def on_texture(self, **kwargs: object) -> None:
        """Log a textured mesh and/or texture images.

        Args:
            kwargs: either `path` (a .glb/.gltf/.obj/.stl file, logged as an Asset3D), or
                `vertices` (Vx3), `triangles` (Tx3), `texcoords` (Vx2 in [0, 1], v down) and
                `texture` (HxWx3 uint8 BGR atlas); optional `vertex_colors` (Vx3 RGB uint8);
                optional `name` (log the mesh under world/texture/<name> instead of
                world/textured_mesh); optional `images` (dict name -> HxWx3 uint8 BGR image,
                each logged under texture/<name>). Only `images` may be given alone.
        """
        images = kwargs.get("images") or {}
        for key, img in dict(images).items():  # type: ignore[call-overload]
            self.stream.log(
                f"{TEXTURE_IMAGES}/{key}", self._encode_image(np.asarray(img, np.uint8))
            )
        name = kwargs.get("name")
        entity = TEXTURED if name is None else f"{TEXTURE_MESHES}/{name}"
        path = kwargs.get("path")
        if path is not None:
            self.stream.log(entity, rr.Asset3D(path=Path(str(path))))
            return
        if kwargs.get("vertices") is None:
            return
        texture = kwargs.get("texture")
        self.stream.log(
            entity,
            rr.Mesh3D(
                vertex_positions=np.asarray(kwargs["vertices"], dtype=np.float32).reshape(-1, 3),
                triangle_indices=np.asarray(kwargs["triangles"], dtype=np.uint32).reshape(-1, 3),
                vertex_texcoords=None
                if kwargs.get("texcoords") is None
                else np.asarray(kwargs["texcoords"], dtype=np.float32).reshape(-1, 2),
                albedo_texture=None
                if texture is None
                else cv2.cvtColor(np.asarray(texture, dtype=np.uint8), cv2.COLOR_BGR2RGB),
                vertex_colors=None
                if kwargs.get("vertex_colors") is None
                else np.asarray(kwargs["vertex_colors"], dtype=np.uint8).reshape(-1, 3),
            ),
        )

    @sink_guarded
    def close(self) -> None:
        """Flush everything; finish the .rrd file (a served recording stays up until exit)."""
        if self._closed:
            return
        self._closed = True
        self.stream.flush()
        if not self.serving:
            self.stream.disconnect()


def open_sink(
    rerun_path: Path | str | None = None, spawn: bool = False, serve: bool = False, **kwargs: Any
) -> Sink:
    """The run's sink: a RerunSink when a file, viewer or web viewer is asked for, else NullSink.

    Args:
        rerun_path: .rrd file to save to, or None.
        spawn: open a native viewer. serve: host the web viewer.
        kwargs: passed on to RerunSink (image_stride, jpeg_quality, application_id, ...).

    Returns:
        A Sink.
    """
    if rerun_path is None and not spawn and not serve:
        return NullSink()
    return RerunSink(
        path=Path(rerun_path) if rerun_path is not None else None,
        spawn=spawn,
        serve=serve,
        **kwargs,
    )
