"""Readers for public data set layouts: EuRoC mav0, 7-Scenes RGB-D, Hamlyn, SCARED.

Calibration files are parsed by `frontends.calib_io` (imported lazily). Ground truth is
returned as (timestamps s, N x 4 x 4 world-from-camera poses in metres).
"""

from __future__ import annotations

import logging
import re
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from engine.errors import FrameError, InputError
from engine.io.trajectory import poses_from_tq, read_tum
from engine.types import CameraModel, Frame, StereoRig
from frontends.sources.folder import PairedImageSource, list_images, natural_key, read_image

log = logging.getLogger(__name__)


def _load_calibration(path: Path) -> StereoRig | CameraModel:
    from frontends.calib_io import load_calibration

    return load_calibration(path)


def _read_T_BS(sensor_yaml: Path) -> np.ndarray:
    """The body-from-sensor 4x4 (T_BS) of an EuRoC sensor.yaml."""
    import cv2

    fs = cv2.FileStorage(str(sensor_yaml), cv2.FILE_STORAGE_READ)
    try:
        node = fs.getNode("T_BS").getNode("data")
        values = [node.at(i).real() for i in range(node.size())] if node.isSeq() else []
    finally:
        fs.release()
    if len(values) != 16:
        raise InputError("expected T_BS with 16 values", path=sensor_yaml)
    return np.array(values, dtype=np.float64).reshape(4, 4)


def _read_euroc_csv(path: Path) -> tuple[np.ndarray, list[str]]:
    """EuRoC camera data.csv: (timestamps ns int64, file names)."""
    stamps, names = [], []
    for n, line in enumerate(path.read_text().splitlines()):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = [p.strip() for p in line.split(",")]
        if len(parts) < 2 or not parts[0].isdigit():
            raise InputError(
                f"line {n + 1}: expected 'timestamp_ns,filename', got {line!r}", path=path
            )
        stamps.append(int(parts[0]))
        names.append(parts[1])
    if not stamps:
        raise InputError("no frames listed", path=path)
    return np.array(stamps, dtype=np.int64), names


def find_mav0(folder: str | Path) -> Path | None:
    """The mav0 folder of an EuRoC sequence given it or its parent, else None."""
    folder = Path(folder)
    for cand in (folder, folder / "mav0"):
        if (cand / "cam0" / "data.csv").is_file():
            return cand
    return None


class EurocSource:
    """EuRoC MAV stereo sequence (mode "stereo"): cam0 = left, cam1 = right.

    Ground truth comes from state_groundtruth_estimate0/data.csv when present, else from a
    `*_TUMformat*.txt` beside mav0 (or inside it). Both hold world-from-body (IMU) poses; they
    are turned into world-from-cam0 with cam0's T_BS: T_world_cam0 = T_world_body @ T_body_cam0.
    """

    mode = "stereo"

    def __init__(self, mav0_dir: str | Path, calibration: StereoRig | None = None):
        """Open an EuRoC sequence.

        Args:
            mav0_dir: the mav0 folder or the folder holding it.
            calibration: override the Kalibr/EuRoC sensor.yaml calibration.
        """
        mav0 = find_mav0(mav0_dir)
        if mav0 is None:
            raise InputError("not an EuRoC sequence (expected mav0/cam0/data.csv)", path=mav0_dir)
        self.root = mav0
        ts0, names0 = _read_euroc_csv(mav0 / "cam0" / "data.csv")
        ts1, names1 = _read_euroc_csv(mav0 / "cam1" / "data.csv")
        # Pair left and right images by identical timestamp (EuRoC triggers both together).
        right_by_ts = dict(zip(ts1.tolist(), names1, strict=True))
        keep = [i for i, t in enumerate(ts0.tolist()) if t in right_by_ts]
        if len(keep) < len(ts0):
            log.warning("%s: %d cam0 frames have no cam1 twin; skipped", mav0, len(ts0) - len(keep))
        if not keep:
            raise InputError("no cam0/cam1 pairs with equal timestamps", path=mav0)
        self.stamps_ns = ts0[keep]
        self.left_files = [mav0 / "cam0" / "data" / names0[i] for i in keep]
        self.right_files = [mav0 / "cam1" / "data" / right_by_ts[int(t)] for t in self.stamps_ns]
        self.calibration = calibration if calibration is not None else _load_calibration(mav0)
        self.dropped = 0

    def __len__(self) -> int:
        return len(self.left_files)

    def frame_size(self) -> tuple[int, int]:
        """(width, height) of the first left image."""
        image = read_image(self.left_files[0], 0, None)
        return image.shape[1], image.shape[0]

    def __iter__(self) -> Iterator[Frame]:
        size = None
        for i, (lp, rp, t) in enumerate(
            zip(self.left_files, self.right_files, self.stamps_ns, strict=True)
        ):
            left = read_image(lp, i, size)
            size = (left.shape[1], left.shape[0])
            right = read_image(rp, i, size)
            yield Frame(index=i, timestamp=int(t) * 1e-9, image=left, right=right)

    def ground_truth(self) -> tuple[np.ndarray, np.ndarray] | None:
        """World-from-cam0 poses (metres) and their timestamps (s), or None when absent."""
        csv = self.root / "state_groundtruth_estimate0" / "data.csv"
        if csv.is_file():
            data = np.loadtxt(csv, delimiter=",", comments="#", dtype=np.float64, ndmin=2)
            # EuRoC csv: t_ns, p xyz, q wxyz (then velocities and biases).
            t = data[:, 0] * 1e-9
            T_world_body = poses_from_tq(data[:, 1:4], data[:, [5, 6, 7, 4]])
        else:
            tum = sorted(self.root.parent.glob("*_TUMformat*.txt")) + sorted(
                self.root.glob("*_TUMformat*.txt")
            )
            if not tum:
                return None
            t, T_world_body = read_tum(tum[0])
        T_body_cam0 = _read_T_BS(self.root / "cam0" / "sensor.yaml")
        return t, T_world_body @ T_body_cam0


class SevenScenesSource:
    """Microsoft 7-Scenes sequence (mode "rgbd"): frame-XXXXXX.color.jpg/.depth.png/.pose.txt.

    Depth is uint16 millimetres with 0 and 65535 invalid; frames carry it as float32 metres with
    invalid pixels set to 0. Poses are world-from-camera (metres). No timestamps: index / fps.
    """

    mode = "rgbd"

    def __init__(
        self, folder: str | Path, fps: float = 30.0, calibration: CameraModel | None = None
    ):
        """Open a 7-Scenes sequence folder.

        Args:
            folder: the seq-XX folder (holding frame-*.color.*).
            fps: frame rate for timestamps (7-Scenes: 30 Hz).
            calibration: override the intrinsics (default camera-intrinsics.txt, else the
                nominal fx = fy = 585, cx 320, cy 240).
        """
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise InputError("7-Scenes folder not found", path=self.folder)
        self.color_files = sorted(
            self.folder.glob("frame-*.color.*"), key=lambda p: natural_key(p.name)
        )
        if not self.color_files:
            raise InputError(
                "no frame-*.color.* images (expected a 7-Scenes sequence)", path=folder
            )
        self.fps = float(fps)
        self.dropped = 0
        first = read_image(self.color_files[0], 0, None)
        self._size = (first.shape[1], first.shape[0])
        self.calibration = calibration if calibration is not None else self._intrinsics()

    def _stem(self, p: Path) -> str:
        return p.name.split(".")[0]

    def _intrinsics(self) -> CameraModel:
        path = self.folder / "camera-intrinsics.txt"
        if path.is_file():
            K = np.loadtxt(path, dtype=np.float64)
            if K.shape != (3, 3):
                raise InputError(f"expected a 3x3 matrix, got shape {K.shape}", path=path)
        else:
            log.info("%s: no camera-intrinsics.txt; using the nominal 7-Scenes K", self.folder)
            K = np.array([[585.0, 0, 320.0], [0, 585.0, 240.0], [0, 0, 1]])
        return CameraModel(K=K, D=np.zeros(5), width=self._size[0], height=self._size[1])

    def __len__(self) -> int:
        return len(self.color_files)

    def frame_size(self) -> tuple[int, int]:
        """(width, height) of the colour images."""
        return self._size

    def read_depth(self, index: int) -> np.ndarray:
        """Depth of one frame in metres (float32, 0 where invalid).

        Args:
            index: frame index.

        Returns:
            HxW float32 metres.
        """
        import cv2

        path = self.folder / f"{self._stem(self.color_files[index])}.depth.png"
        raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if raw is None:
            raise FrameError("cannot read depth image", path=path, frame=index)
        if raw.dtype != np.uint16 or raw.ndim != 2:
            raise FrameError(f"expected 16-bit one-channel depth, got {raw.dtype}", path=path)
        depth = raw.astype(np.float32) / 1000.0
        depth[(raw == 0) | (raw == 65535)] = 0.0
        return depth

    def __iter__(self) -> Iterator[Frame]:
        for i, path in enumerate(self.color_files):
            image = read_image(path, i, self._size)
            yield Frame(index=i, timestamp=i / self.fps, image=image, depth=self.read_depth(i))

    def ground_truth(self) -> tuple[np.ndarray, np.ndarray] | None:
        """World-from-camera poses from the .pose.txt files (index / fps timestamps)."""
        poses = []
        for p in self.color_files:
            pose_file = self.folder / f"{self._stem(p)}.pose.txt"
            if not pose_file.is_file():
                return None
            poses.append(np.loadtxt(pose_file, dtype=np.float64).reshape(4, 4))
        return np.arange(len(poses)) / self.fps, np.stack(poses)


class HamlynSource(PairedImageSource):
    """Hamlyn stereo endoscopy frames (mode "stereo"): *_L_*.png / *_R_*.png pairs.

    Calibration comes from the calib.*.txt / calib.l2r.4x4 files through calib_io.
    A `*_mask_*.png` beside the images is exposed as `mask` (uint8, nonzero = valid).
    """

    mode = "stereo"

    def __init__(self, folder: str | Path, fps: float = 25.0, calibration: StereoRig | None = None):
        """Open a Hamlyn folder.

        Args:
            folder: folder with the left/right PNGs and the calibration text files.
            fps: frame rate for timestamps (Hamlyn videos: 25 Hz).
            calibration: override the folder's calibration.
        """
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise InputError("Hamlyn folder not found", path=self.folder)
        pattern = re.compile(r"_([LR])_(\d+)\.png$", re.IGNORECASE)
        left, right = {}, {}
        for p in self.folder.glob("*.png"):
            m = pattern.search(p.name)
            if m:
                (left if m.group(1).upper() == "L" else right)[int(m.group(2))] = p
        numbers = sorted(set(left) & set(right))
        if not numbers:
            raise InputError("no *_L_<n>.png / *_R_<n>.png pairs (expected Hamlyn)", path=folder)
        self.numbers = numbers
        self.left_files = [left[n] for n in numbers]
        self.right_files = [right[n] for n in numbers]
        self.fps = float(fps)
        self.timestamps = np.arange(len(numbers)) / self.fps
        self.dropped = 0
        masks = sorted(self.folder.glob("*_mask_*.png"), key=lambda p: natural_key(p.name))
        self.mask = None
        if masks:
            import cv2

            self.mask = cv2.imread(str(masks[0]), cv2.IMREAD_GRAYSCALE)
        self.calibration = calibration if calibration is not None else _load_calibration(folder)


def find_scared(folder: str | Path) -> Path | None:
    """The SCARED split folder (holding left/, right/, disparity/) in or below `folder`."""
    folder = Path(folder)
    for cand in (folder, folder / "train", folder / "SCARED" / "train", folder / "SCARED"):
        if all((cand / d).is_dir() for d in ("left", "right", "disparity")):
            return cand
    return None


class ScaredSource(PairedImageSource):
    """SCARED rectified stereo pairs (mode "stereo") with ground-truth disparity.

    The sample ships no intrinsics or baseline: `calibration` is None and the pairs are taken
    as already rectified (`rectified = True`); evaluate in disparity (pixels) via
    `gt_disparity()`, or pass a calibration to get metric depth.
    """

    mode = "stereo"
    rectified = True
    note = "SCARED sample: no calibration; pairs are taken as rectified (evaluate in disparity)"

    def __init__(self, folder: str | Path, fps: float = 25.0, calibration: StereoRig | None = None):
        """Open a SCARED folder.

        Args:
            folder: the split folder holding left/, right/, disparity/ (or a parent of it).
            fps: frame rate for timestamps.
            calibration: the rig, when known (default None: rectified pairs, disparity only).
        """
        root = find_scared(folder)
        if root is None:
            raise InputError("expected SCARED left/, right/ and disparity/ folders", path=folder)
        self.root = root
        self.left_files = list_images(root / "left")
        self.right_files = list_images(root / "right")
        if [p.name for p in self.left_files] != [p.name for p in self.right_files]:
            raise InputError("left/ and right/ hold different file names", path=root)
        self.fps = float(fps)
        self.timestamps = np.arange(len(self.left_files)) / self.fps
        self.calibration = calibration
        self.dropped = 0
        if calibration is None:
            log.info("%s: %s", root, self.note)

    def gt_disparity(self) -> dict[int, np.ndarray]:
        """Ground-truth disparity per frame index (float32 pixels, NaN where invalid).

        Returns:
            {frame index: HxW float32} for the frames with a disparity/<stem>.tiff.
        """
        import cv2

        out = {}
        for i, p in enumerate(self.left_files):
            tiff = self.root / "disparity" / f"{p.stem}.tiff"
            if not tiff.is_file():
                continue
            d = cv2.imread(str(tiff), cv2.IMREAD_UNCHANGED)
            if d is None:
                raise FrameError("cannot read disparity", path=tiff, frame=i)
            d = d.astype(np.float32)
            d[~np.isfinite(d) | (d <= 0)] = np.nan
            out[i] = d
        return out
