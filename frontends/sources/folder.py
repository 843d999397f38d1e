"""Image folder readers: one folder (mono) or two folders (stereo), in natural name order.

Timestamps come from a file when one is present in the folder or its parent (`timestamps.txt`
or `times.txt`: one time in seconds per line, in frame order; EuRoC-style `data.csv`:
`timestamp_ns,filename`), else index / fps (default 25). Images are read as uint8 BGR.
"""

from __future__ import annotations

import logging
import re
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np

from engine.errors import FrameError, InputError
from engine.types import CameraModel, Frame, StereoRig

log = logging.getLogger(__name__)

IMAGE_EXTS = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".ppm", ".pgm", ".webp"}
TIMESTAMP_FILES = ("timestamps.txt", "times.txt", "data.csv")
DEFAULT_FPS = 25.0


def natural_key(name: str) -> list[object]:
    """Sort key that orders embedded numbers by value ("frame2" before "frame10").

    Args:
        name: a file name.

    Returns:
        A list alternating text and integers, comparable between names.
    """
    return [int(tok) if tok.isdigit() else tok.lower() for tok in re.split(r"(\d+)", name)]


def list_images(folder: str | Path) -> list[Path]:
    """The image files of a folder in natural order.

    Args:
        folder: the folder.

    Returns:
        Paths of the files with an image extension, naturally sorted.

    Raises:
        InputError: when the folder is missing or holds no image.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError("image folder not found", path=folder)
    files = [p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_EXTS]
    if not files:
        raise InputError(
            f"no images in folder (expected files ending in {', '.join(sorted(IMAGE_EXTS))})",
            path=folder,
        )
    return sorted(files, key=lambda p: natural_key(p.name))


def find_timestamps_file(folder: str | Path) -> Path | None:
    """The timestamps file of an image folder: in the folder itself, else in its parent.

    Args:
        folder: the image folder.

    Returns:
        The first of timestamps.txt, times.txt, data.csv found, or None.
    """
    folder = Path(folder)
    for where in (folder, folder.parent):
        for name in TIMESTAMP_FILES:
            if (where / name).is_file():
                return where / name
    return None


def read_timestamps(path: str | Path, files: Sequence[Path]) -> np.ndarray:
    """Per-image timestamps in seconds from a timestamps file.

    Args:
        path: timestamps.txt / times.txt (one time in s per line, frame order, '#' comments;
            a longer file for images named by number gives image n the n-th time)
            or an EuRoC-style data.csv (`timestamp_ns,filename`, matched by file name).
        files: the images the times are for.

    Returns:
        (N,) float64 seconds, one per file.

    Raises:
        InputError: when the file is malformed or does not cover every image.
    """
    path = Path(path)
    lines = [ln.strip() for ln in path.read_text().splitlines()]
    lines = [ln for ln in lines if ln and not ln.startswith("#")]
    if path.suffix.lower() == ".csv":
        by_name: dict[str, float] = {}
        for n, ln in enumerate(lines):
            parts = [p.strip() for p in ln.split(",")]
            try:
                by_name[parts[1]] = int(parts[0]) * 1e-9
            except (ValueError, IndexError) as e:
                raise InputError(
                    f"line {n + 1}: expected 'timestamp_ns,filename', got {ln!r}", path=path
                ) from e
        missing = [f.name for f in files if f.name not in by_name]
        if missing:
            raise InputError(
                f"{len(missing)} images have no timestamp here (first: {missing[0]})", path=path
            )
        return np.array([by_name[f.name] for f in files], dtype=np.float64)
    try:
        times = np.array([float(ln.split()[0]) for ln in lines], dtype=np.float64)
    except ValueError as e:
        raise InputError(f"expected one time in seconds per line: {e}", path=path) from e
    stems = [f.stem for f in files]
    if len(times) > len(files) and all(st.isdigit() and int(st) < len(times) for st in stems):
        # A longer file for numbered images (KITTI, a subset of a sequence): time of image n.
        return times[[int(st) for st in stems]]
    if len(times) != len(files):
        raise InputError(
            f"{len(times)} timestamps for {len(files)} images (expected one per image)", path=path
        )
    return times


def read_image(path: Path, index: int, expected_size: tuple[int, int] | None) -> np.ndarray:
    """Read one image as uint8 BGR and check its size.

    Args:
        path: the image file.
        index: its frame index, for error messages.
        expected_size: (width, height) it must have, or None.

    Returns:
        The HxWx3 uint8 image.

    Raises:
        FrameError: when the file cannot be decoded or has another size.
    """
    import cv2

    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise FrameError("cannot decode image (corrupt or not an image)", path=path, frame=index)
    if expected_size is not None and (image.shape[1], image.shape[0]) != tuple(expected_size):
        raise FrameError(
            f"image is {image.shape[1]}x{image.shape[0]}, expected "
            f"{expected_size[0]}x{expected_size[1]} like the first frame",
            path=path,
            frame=index,
        )
    return image


def _times(
    folder: Path, files: Sequence[Path], fps: float | None, timestamps: str | Path | None
) -> np.ndarray:
    """Timestamps from an explicit file, a file found beside the images, or index / fps."""
    if fps is None:
        ts_file = Path(timestamps) if timestamps is not None else find_timestamps_file(folder)
        if ts_file is not None:
            return read_timestamps(ts_file, files)
    return np.arange(len(files), dtype=np.float64) / (fps or DEFAULT_FPS)


class ImageFolderSource:
    """Frames of one image folder (mode "mono")."""

    mode = "mono"

    def __init__(
        self,
        folder: str | Path,
        fps: float | None = None,
        calibration: CameraModel | None = None,
        timestamps: str | Path | None = None,
    ):
        """Open an image folder.

        Args:
            folder: the folder of images.
            fps: force timestamps to index / fps (default: a timestamps file, else 25 fps).
            calibration: the camera model, if known.
            timestamps: an explicit timestamps file (default: looked up beside the images).
        """
        self.folder = Path(folder)
        self.files = list_images(self.folder)
        self.timestamps = _times(self.folder, self.files, fps, timestamps)
        self.calibration = calibration
        self.dropped = 0

    def __len__(self) -> int:
        return len(self.files)

    def frame_size(self) -> tuple[int, int]:
        """(width, height) of the first image."""
        image = read_image(self.files[0], 0, None)
        return image.shape[1], image.shape[0]

    def ground_truth(self) -> None:
        return None

    def __iter__(self) -> Iterator[Frame]:
        size = None
        for i, (path, t) in enumerate(zip(self.files, self.timestamps, strict=True)):
            # Decode, then hold every later image to the first one's size.
            image = read_image(path, i, size)
            size = (image.shape[1], image.shape[0])
            yield Frame(index=i, timestamp=float(t), image=image)


class PairedImageSource:
    """Stereo frames from two lists of image files (mode "stereo"); subclasses fill
    `left_files`, `right_files`, `timestamps` (s), `calibration` and `dropped`."""

    mode = "stereo"
    left_files: list[Path]
    right_files: list[Path]
    timestamps: np.ndarray

    def __len__(self) -> int:
        return len(self.left_files)

    def frame_size(self) -> tuple[int, int]:
        """(width, height) of the first left image."""
        image = read_image(self.left_files[0], 0, None)
        return image.shape[1], image.shape[0]

    def ground_truth(self) -> None:
        return None

    def __iter__(self) -> Iterator[Frame]:
        size = None
        pairs = zip(self.left_files, self.right_files, self.timestamps, strict=True)
        for i, (lp, rp, t) in enumerate(pairs):
            # Decode both views; both must keep the first left image's size.
            left = read_image(lp, i, size)
            size = (left.shape[1], left.shape[0])
            right = read_image(rp, i, size)
            yield Frame(index=i, timestamp=float(t), image=left, right=right)


class StereoFolderSource(PairedImageSource):
    """Stereo frames from two image folders paired by natural name order (mode "stereo")."""

    def __init__(
        self,
        left: str | Path,
        right: str | Path | None = None,
        fps: float | None = None,
        calibration: StereoRig | None = None,
        timestamps: str | Path | None = None,
    ):
        """Open a stereo pair of image folders.

        Args:
            left: the left folder, or a folder holding `left/` and `right/` when right is None.
            right: the right folder.
            fps: force timestamps to index / fps (default: a timestamps file, else 25 fps).
            calibration: the stereo rig, if known.
            timestamps: an explicit timestamps file (default: looked up beside the left images).
        """
        left = Path(left)
        if right is None:
            if not ((left / "left").is_dir() and (left / "right").is_dir()):
                raise InputError("expected left/ and right/ image subfolders", path=left)
            left, right = left / "left", left / "right"
        self.left_folder, self.right_folder = left, Path(right)
        self.left_files = list_images(self.left_folder)
        self.right_files = list_images(self.right_folder)
        if len(self.left_files) != len(self.right_files):
            raise InputError(
                f"{len(self.left_files)} left images but {len(self.right_files)} right images "
                f"in {self.right_folder} (expected one right image per left image)",
                path=self.left_folder,
            )
        self.timestamps = _times(self.left_folder, self.left_files, fps, timestamps)
        self.calibration = calibration
        self.dropped = 0
