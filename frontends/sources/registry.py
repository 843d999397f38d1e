"""The explicit registry of readers and `open_source`, which picks one from what a path is.

    None                          the embedded default recording (recordings/default)
    folder                        by its contents: recording, EuRoC (mav0 or its parent),
                                  7-Scenes, Hamlyn, SCARED, left/ + right/ image folders,
                                  one image folder (mono)
    video file                    mono; stereo with right=<video> or layout=side-by-side|top-bottom
    "0", "1" ... or a URL         LiveSource (http, https, rtsp, udp, rtp, tcp, srt)

Readers are imported lazily, so opening a folder never loads the live or video machinery.
"""

from __future__ import annotations

import dataclasses
import importlib
import logging
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from engine.errors import CalibrationError, InputError
from engine.types import CameraModel, Frame, StereoRig

log = logging.getLogger(__name__)

DEFAULT_RECORDING = Path(__file__).resolve().parents[2] / "recordings" / "default"

# Reader name -> "module:class"; imported when used.
READERS: dict[str, str] = {
    "recording": "frontends.sources.recording:RecordingSource",
    "euroc": "frontends.sources.datasets:EurocSource",
    "7scenes": "frontends.sources.datasets:SevenScenesSource",
    "hamlyn": "frontends.sources.datasets:HamlynSource",
    "scared": "frontends.sources.datasets:ScaredSource",
    "stereo-folder": "frontends.sources.folder:StereoFolderSource",
    "folder": "frontends.sources.folder:ImageFolderSource",
    "kitti-mono": "frontends.sources.datasets_mono:KittiMonoSource",
    "sinus": "frontends.sources.datasets_mono:SinusSource",
    "tum": "frontends.sources.datasets_mono:TumMonoSource",
    "video": "frontends.sources.video:MonoVideoSource",
    "stereo-video": "frontends.sources.video:StereoVideoSource",
    "live": "frontends.sources.live:LiveSource",
}

VIDEO_EXTS = {
    ".mp4", ".m4v", ".mov", ".avi", ".mkv", ".webm", ".mpg", ".mpeg", ".ts", ".mts",
    ".wmv", ".flv", ".ogv", ".mjpg", ".mjpeg", ".h264", ".264",
}  # fmt: skip
MODES = ("stereo", "mono", "rgbd")


def reader(name: str) -> type:
    """The reader class registered under a name.

    Args:
        name: a key of READERS.

    Returns:
        The class.
    """
    if name not in READERS:
        raise InputError(f"unknown reader {name!r}; expected one of {', '.join(READERS)}")
    module, cls = READERS[name].split(":")
    return getattr(importlib.import_module(module), cls)


def detect_folder(folder: Path) -> str:
    """Name of the reader for a folder, from its contents.

    Args:
        folder: an existing folder.

    Returns:
        A key of READERS.

    Raises:
        InputError: when no reader recognises it.
    """
    from frontends.sources.datasets import find_mav0, find_scared
    from frontends.sources.folder import IMAGE_EXTS
    from frontends.sources.recording import is_recording

    if is_recording(folder):
        return "recording"
    if find_mav0(folder) is not None:
        return "euroc"
    from frontends.sources.datasets_mono import is_kitti_mono, is_sinus, is_tum

    if is_kitti_mono(folder):
        return "kitti-mono"
    if is_sinus(folder):
        return "sinus"
    if is_tum(folder):
        return "tum"
    if any(folder.glob("frame-*.color.*")):
        return "7scenes"
    if any(folder.glob("calib.left.intrinsic*.txt")) and any(folder.glob("*_L_*.png")):
        return "hamlyn"
    if find_scared(folder) is not None:
        return "scared"
    if (folder / "left").is_dir() and (folder / "right").is_dir():
        return "stereo-folder"
    if any(p.suffix.lower() in IMAGE_EXTS for p in folder.iterdir() if p.is_file()):
        return "folder"
    raise InputError(
        "folder not recognised (expected a recording, EuRoC mav0, 7-Scenes, Hamlyn, SCARED, "
        "left/ and right/ image folders, or a folder of images)",
        path=folder,
    )


def is_live(source: str) -> bool:
    """Whether a source string names a device index or a stream URL."""
    from frontends.sources.live import URL_SCHEMES

    s = source.strip()
    return s.isdigit() or s.lower().startswith(URL_SCHEMES)


def _build(
    source: str | None,
    right: str | None,
    layout: str | None,
    fps: float | None,
    live_queue: int = 4,
) -> tuple[Any, str]:
    """Construct the reader for a source; returns (source object, reader name)."""
    if source is None:
        if not DEFAULT_RECORDING.is_dir():
            raise InputError("the embedded default recording is missing", path=DEFAULT_RECORDING)
        return reader("recording")(DEFAULT_RECORDING), "recording"
    if is_live(str(source)):
        if right is not None:
            raise InputError("a live source takes layout=, not right=", path=source)
        return reader("live")(source, layout=layout, queue_size=live_queue), "live"
    path = Path(source)
    if not path.exists():
        raise InputError("source not found (expected a folder, a video file or a URL)", path=path)
    if path.is_dir():
        if right is not None:
            return reader("stereo-folder")(path, right, fps=fps), "stereo-folder"
        name = detect_folder(path)
        if layout is not None:
            raise InputError(f"layout= applies to videos, not to a {name} folder", path=path)
        takes_fps = name in ("stereo-folder", "folder", "7scenes", "hamlyn", "scared", "sinus")
        kwargs = {"fps": fps} if fps is not None and takes_fps else {}
        return reader(name)(path, **kwargs), name
    if path.suffix.lower() not in VIDEO_EXTS:
        log.info("%s: unknown extension, trying it as a video", path)
    if right is not None or layout is not None:
        return reader("stereo-video")(path, right, layout=layout, fps=fps), "stereo-video"
    return reader("video")(path, fps=fps), "video"


class _LeftOnly:
    """A stereo (or RGB-D) source seen as mono: drops the right image and the depth."""

    mode = "mono"

    def __init__(self, inner: Any):
        self._inner = inner
        cal = inner.calibration
        self.calibration = cal.left if isinstance(cal, StereoRig) else cal

    @property
    def dropped(self) -> int:
        return self._inner.dropped

    def __len__(self) -> int:
        return len(self._inner)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)

    def __iter__(self) -> Iterator[Frame]:
        for f in self._inner:
            yield dataclasses.replace(f, right=None, depth=None)

    def ground_truth(self) -> tuple[np.ndarray, np.ndarray] | None:
        return self._inner.ground_truth()


def _first_frame_size(src: Any) -> tuple[int, int] | None:
    """(width, height) of the source's (left) frames without consuming a live stream."""
    size_fn = getattr(src, "frame_size", None)
    if size_fn is not None:
        return size_fn()
    frame = next(iter(src), None)
    return None if frame is None else (frame.image.shape[1], frame.image.shape[0])


def open_source(
    source: str | Path | None,
    *,
    right: str | Path | None = None,
    layout: str | None = None,
    mode: str | None = None,
    calib: str | Path | StereoRig | CameraModel | None = None,
    fps: float | None = None,
    mask: str | Path | None = None,
    live_queue: int = 4,
) -> Any:
    """Open a FrameSource from what the user named.

    Args:
        source: None (default recording), a folder, a video file, a device index or a URL.
        right: the right video or image folder for two-file stereo.
        layout: "side-by-side" or "top-bottom" for one packed stereo video or stream.
        mode: required mode ("stereo", "mono", "rgbd"); a stereo or RGB-D source asked for
            "mono" is read left-only; anything else that differs is an InputError.
        calib: a calibration file (or loaded model) overriding the source's own.
        fps: frame rate for timestamps of videos and image folders (overrides their clocks).
        mask: a valid-region mask image (nonzero = valid), attached as `source.mask`.
        live_queue: frames a live source buffers before it drops the oldest.

    Returns:
        The source (FrameSource protocol), with `calibration` checked against the frame size.

    Raises:
        InputError: unknown or unreadable source, or a mode mismatch.
        CalibrationError: the calibration does not fit the frames or the mode.
        StreamError: a live source could not be opened.
    """
    if mode is not None and mode not in MODES:
        raise InputError(f"unknown mode {mode!r}; expected one of {', '.join(MODES)}")
    src, name = _build(
        None if source is None else str(source),
        None if right is None else str(right),
        layout,
        fps,
        live_queue,
    )
    # Mode: the source's own, or a left-only view of it; anything else is a mismatch.
    if mode is not None and mode != src.mode:
        if mode == "mono":
            src = _LeftOnly(src)
        else:
            wants_pair = mode == "stereo" and name in ("video", "folder")
            hint = " (pass right= or layout= for stereo)" if wants_pair else ""
            raise InputError(
                f"expected a {mode} source but {source} is read as {src.mode} ({name}){hint}",
                path=source,
            )
    # Calibration: an explicit one overrides the source's, then it must fit the frames.
    calib_path: object = source
    if calib is not None:
        if isinstance(calib, StereoRig | CameraModel):
            cal = calib
        else:
            from frontends.calib_io import load_calibration

            cal = load_calibration(calib)
            calib_path = calib
        if src.mode == "stereo" and not isinstance(cal, StereoRig):
            raise CalibrationError(
                "stereo source needs a stereo calibration (K1/D1/K2/D2/R/T), got one camera",
                path=calib_path,
            )
        if src.mode != "stereo" and isinstance(cal, StereoRig):
            cal = cal.left
        src.calibration = cal
    if src.calibration is not None:
        size = _first_frame_size(src)
        if size is not None:
            from frontends.calib_io import check_image_size

            check_image_size(src.calibration, size[0], size[1], path=calib_path)
    # Mask: one grey image of the frame size.
    if mask is not None:
        from frontends.calib_io import load_mask

        w, h = _first_frame_size(src)
        src.mask = load_mask(mask, w, h)
    log.info(
        "opened %s as %s (%s, %d frames)", source or DEFAULT_RECORDING, name, src.mode, len(src)
    )
    return src
