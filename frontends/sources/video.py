"""Video file readers: mono, stereo from two files, stereo from one side-by-side/top-bottom file.

Decoding goes through cv2.VideoCapture with the FFmpeg backend. Timestamps come from the
container (CAP_PROP_POS_MSEC) unless `fps` is given, in which case they are index / fps.
A video that stops decoding before the frame count its container declares (truncated file,
undecodable frame) raises FrameError at that point, after every good frame was yielded.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from engine.errors import FrameError, InputError
from engine.types import CameraModel, Frame, StereoRig

log = logging.getLogger(__name__)

LAYOUTS = ("side-by-side", "top-bottom")


def split_stereo(image: np.ndarray, layout: str) -> tuple[np.ndarray, np.ndarray]:
    """Split one packed stereo image into its left and right halves.

    Args:
        image: HxW(x3) image holding both views.
        layout: "side-by-side" (left | right) or "top-bottom" (left above right).

    Returns:
        (left, right) as contiguous arrays.
    """
    if layout == "side-by-side":
        half = image.shape[1] // 2
        return np.ascontiguousarray(image[:, :half]), np.ascontiguousarray(
            image[:, half : 2 * half]
        )
    if layout == "top-bottom":
        half = image.shape[0] // 2
        return np.ascontiguousarray(image[:half]), np.ascontiguousarray(image[half : 2 * half])
    raise InputError(f"unknown stereo layout {layout!r}; expected one of {', '.join(LAYOUTS)}")


def check_layout_size(width: int, height: int, layout: str, path: object) -> tuple[int, int]:
    """Size (width, height) of one view of a packed stereo image; odd splits are an error.

    Args:
        width, height: size of the packed image in pixels.
        layout: "side-by-side" or "top-bottom".
        path: the file or URL, for the error message.

    Returns:
        (width, height) of each half.
    """
    if layout not in LAYOUTS:
        raise InputError(f"unknown stereo layout {layout!r}; expected one of {', '.join(LAYOUTS)}")
    n = width if layout == "side-by-side" else height
    if n % 2:
        what = "width" if layout == "side-by-side" else "height"
        raise InputError(f"{layout} stereo needs an even {what}, got {n} px", path=path)
    return (width // 2, height) if layout == "side-by-side" else (width, height // 2)


class _Video:
    """One opened video file: its declared frame count, fps, size and a frame generator."""

    def __init__(self, path: str | Path, fps: float | None):
        import cv2

        self.path = Path(path)
        if not self.path.is_file():
            raise InputError("video file not found", path=self.path)
        cap = cv2.VideoCapture(str(self.path), cv2.CAP_FFMPEG)
        try:
            if not cap.isOpened():
                raise InputError(
                    "cannot open as a video (not a video, or truncated before its index)",
                    path=self.path,
                )
            count = cap.get(cv2.CAP_PROP_FRAME_COUNT)
            self.count = int(count) if 0 < count < 1e9 else 0
            container_fps = cap.get(cv2.CAP_PROP_FPS)
            # The size of a decoded frame (props can disagree, e.g. with rotation metadata).
            ok, first = cap.read()
        finally:
            cap.release()
        if not ok or first is None:
            raise InputError("video opens but its first frame cannot be decoded", path=self.path)
        self.height, self.width = first.shape[:2]
        self.fixed_fps = fps
        self.fps = float(fps) if fps else (container_fps if 0 < container_fps < 1000 else 25.0)

    def frames(self) -> Iterator[tuple[float, np.ndarray]]:
        """Yield (timestamp s, BGR image) for each frame; FrameError when decoding stops early."""
        import cv2

        cap = cv2.VideoCapture(str(self.path), cv2.CAP_FFMPEG)
        if not cap.isOpened():
            raise InputError("cannot open as a video", path=self.path)
        try:
            index, prev_t = 0, -np.inf
            while True:
                # Decode the next frame; a False return is the end of what FFmpeg can decode.
                ok, image = cap.read()
                if not ok or image is None:
                    break
                if image.shape[0] != self.height or image.shape[1] != self.width:
                    raise FrameError(
                        f"frame size {image.shape[1]}x{image.shape[0]} differs from the "
                        f"video's {self.width}x{self.height}",
                        path=self.path,
                        frame=index,
                    )
                # Container time when it is usable and increasing, else index / fps.
                t = index / self.fps
                if self.fixed_fps is None:
                    pos = cap.get(cv2.CAP_PROP_POS_MSEC) / 1000.0
                    t = pos if pos > prev_t and (pos > 0 or index == 0) else prev_t + 1 / self.fps
                prev_t = t
                yield t, image
                index += 1
        finally:
            cap.release()
        # Stopping before the declared count means a truncated file or an undecodable frame.
        if self.count and index < self.count:
            raise FrameError(
                f"video stopped decoding after {index} good frames; its container declares "
                f"{self.count} (truncated file or undecodable frame)",
                path=self.path,
                frame=index,
            )


class MonoVideoSource:
    """Frames of one video file (mode "mono")."""

    mode = "mono"

    def __init__(
        self, path: str | Path, fps: float | None = None, calibration: CameraModel | None = None
    ):
        """Open a video file.

        Args:
            path: the video file.
            fps: force timestamps to index / fps (default: container timestamps).
            calibration: the camera model, if known.
        """
        self._video = _Video(path, fps)
        self.path = self._video.path
        self.calibration = calibration
        self.dropped = 0

    def __len__(self) -> int:
        return self._video.count

    def frame_size(self) -> tuple[int, int]:
        """(width, height) of the frames in pixels."""
        return self._video.width, self._video.height

    def ground_truth(self) -> None:
        return None

    def __iter__(self) -> Iterator[Frame]:
        for i, (t, image) in enumerate(self._video.frames()):
            yield Frame(index=i, timestamp=t, image=image)


class StereoVideoSource:
    """Stereo frames from two video files, or from one packed side-by-side/top-bottom video."""

    mode = "stereo"

    def __init__(
        self,
        left: str | Path,
        right: str | Path | None = None,
        *,
        layout: str | None = None,
        fps: float | None = None,
        calibration: StereoRig | None = None,
    ):
        """Open a stereo video.

        Args:
            left: the left video, or the packed video when `layout` is given.
            right: the right video (two-file stereo).
            layout: "side-by-side" or "top-bottom" for one packed video (exclusive with right).
            fps: force timestamps to index / fps (default: the left container's timestamps).
            calibration: the stereo rig, if known.
        """
        if (right is None) == (layout is None):
            raise InputError(
                "stereo video needs either a right video or a layout "
                f"({', '.join(LAYOUTS)}), not both or neither",
                path=left,
            )
        self._left = _Video(left, fps)
        self._right = _Video(right, fps) if right is not None else None
        self.layout = layout
        self.path = self._left.path
        self.calibration = calibration
        self.dropped = 0
        if layout is not None:
            self._size = check_layout_size(self._left.width, self._left.height, layout, self.path)
        else:
            self._size = (self._left.width, self._left.height)
            if (self._right.width, self._right.height) != self._size:
                raise InputError(
                    f"right video is {self._right.width}x{self._right.height}, "
                    f"expected the left video's {self._size[0]}x{self._size[1]}",
                    path=self._right.path,
                )
            if self._left.count and self._right.count and self._left.count != self._right.count:
                log.warning(
                    "%s has %d frames, %s has %d: reading stops with an error where one ends",
                    self._left.path,
                    self._left.count,
                    self._right.path,
                    self._right.count,
                )

    def __len__(self) -> int:
        if self._right is None:
            return self._left.count
        return min(self._left.count, self._right.count)

    def frame_size(self) -> tuple[int, int]:
        """(width, height) of each view in pixels."""
        return self._size

    def ground_truth(self) -> None:
        return None

    def __iter__(self) -> Iterator[Frame]:
        if self._right is None:
            for i, (t, image) in enumerate(self._left.frames()):
                left, right = split_stereo(image, self.layout)
                yield Frame(index=i, timestamp=t, image=left, right=right)
            return
        left_it, right_it = self._left.frames(), self._right.frames()
        i = 0
        while True:
            # Take one frame from each side; the two must end together.
            lf = next(left_it, None)
            rf = next(right_it, None)
            if lf is None and rf is None:
                return
            if lf is None or rf is None:
                ended, other = (
                    (self._left, self._right) if lf is None else (self._right, self._left)
                )
                raise FrameError(
                    f"{'left' if lf is None else 'right'} video ended after {i} frames while "
                    f"{other.path.name} continues (expected equal lengths)",
                    path=ended.path,
                    frame=i,
                )
            yield Frame(index=i, timestamp=lf[0], image=lf[1], right=rf[1])
            i += 1
