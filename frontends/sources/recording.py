"""Reader for the project's recording layout (the embedded default recording and renders).

folder/left.mp4, right.mp4       (or left/ and right/ image folders; no right = mono)
folder/calib.yaml                OpenCV YAML read by frontends.calib_io.load_calibration
folder/timestamps.txt            one time in seconds per frame
folder/groundtruth.tum           "timestamp tx ty tz qx qy qz qw", world-from-left-camera, m
folder/depth_gt.npz              frames (N,), depth (N, H, W) float32 metres, NaN invalid
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from engine.errors import FrameError, InputError
from engine.io.trajectory import read_tum
from engine.types import CameraModel, Frame, StereoRig
from frontends.sources.folder import ImageFolderSource, StereoFolderSource
from frontends.sources.video import MonoVideoSource, StereoVideoSource

log = logging.getLogger(__name__)

VIDEO_NAMES = ("left.mp4", "left.mkv", "left.avi")


def is_recording(folder: str | Path) -> bool:
    """Whether a folder looks like a project recording (left video, or left/ plus calib.yaml).

    Args:
        folder: the folder.

    Returns:
        True when RecordingSource can read it.
    """
    folder = Path(folder)
    if any((folder / n).is_file() for n in VIDEO_NAMES):
        return True
    return (folder / "left").is_dir() and (folder / "calib.yaml").is_file()


class RecordingSource:
    """A project recording: stereo (or mono) frames, calibration, timestamps, GT poses and depth."""

    def __init__(self, folder: str | Path, calibration: StereoRig | CameraModel | None = None):
        """Open a recording folder.

        Args:
            folder: the recording folder.
            calibration: override calib.yaml.
        """
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise InputError("recording folder not found", path=self.folder)
        if not is_recording(self.folder):
            raise InputError(
                "not a recording (expected left.mp4 or left/ with calib.yaml)", path=self.folder
            )
        # Frames: two videos, two image folders, or a single (mono) left stream.
        left_video = next(
            (self.folder / n for n in VIDEO_NAMES if (self.folder / n).is_file()), None
        )
        if left_video is not None:
            right_video = self.folder / left_video.name.replace("left", "right")
            self._inner = (
                StereoVideoSource(left_video, right_video)
                if right_video.is_file()
                else MonoVideoSource(left_video)
            )
        elif (self.folder / "right").is_dir():
            self._inner = StereoFolderSource(self.folder / "left", self.folder / "right", fps=25.0)
        else:
            self._inner = ImageFolderSource(self.folder / "left", fps=25.0)
        self.mode = self._inner.mode
        self.dropped = 0
        # Timestamps file overrides container / index times.
        ts_file = self.folder / "timestamps.txt"
        self.timestamps = None
        if ts_file.is_file():
            self.timestamps = np.loadtxt(ts_file, comments="#", dtype=np.float64, ndmin=1)
            n = len(self._inner)
            if n and len(self.timestamps) != n:
                raise InputError(
                    f"{len(self.timestamps)} timestamps for {n} frames (expected one per frame)",
                    path=ts_file,
                )
        if calibration is None and (self.folder / "calib.yaml").is_file():
            from frontends.calib_io import load_calibration

            calibration = load_calibration(self.folder / "calib.yaml")
        if calibration is None:
            log.warning("%s: no calib.yaml; pass a calibration", self.folder)
        self.calibration = calibration

    def __len__(self) -> int:
        return len(self._inner)

    def frame_size(self) -> tuple[int, int]:
        """(width, height) of the left frames."""
        return self._inner.frame_size()

    def __iter__(self) -> Iterator[Frame]:
        for frame in self._inner:
            if self.timestamps is None:
                yield frame
                continue
            if frame.index >= len(self.timestamps):
                raise FrameError(
                    f"no timestamp for this frame (timestamps.txt has {len(self.timestamps)})",
                    path=self.folder / "timestamps.txt",
                    frame=frame.index,
                )
            yield dataclasses.replace(frame, timestamp=float(self.timestamps[frame.index]))

    def ground_truth(self) -> tuple[np.ndarray, np.ndarray] | None:
        """World-from-left-camera poses (metres) from groundtruth.tum, or None."""
        path = self.folder / "groundtruth.tum"
        return read_tum(path) if path.is_file() else None

    def gt_depth(self) -> dict[int, np.ndarray]:
        """Ground-truth depth per frame index from depth_gt.npz (float32 metres, NaN invalid).

        Returns:
            {frame index: HxW float32}; empty when the recording has no depth_gt.npz.
        """
        path = self.folder / "depth_gt.npz"
        if not path.is_file():
            return {}
        with np.load(path) as npz:
            if "frames" not in npz or "depth" not in npz:
                raise InputError("expected arrays 'frames' and 'depth'", path=path)
            frames, depth = npz["frames"], npz["depth"]
        if depth.ndim != 3 or len(frames) != len(depth):
            raise InputError(
                f"expected depth (N,H,W) for N frames, got {depth.shape} for {len(frames)}",
                path=path,
            )
        return {int(f): depth[i].astype(np.float32) for i, f in enumerate(frames)}
