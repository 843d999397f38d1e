"""Monocular dataset readers: KITTI odometry (image_0), the JHU sinus endoscopy folder (COLMAP
motion.yaml as reference trajectory), TUM RGB-D read as mono.

Ground truth is returned as (timestamps s, N x 4 x 4 world-from-camera poses).
"""

from __future__ import annotations

import logging
import re
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

from engine.errors import CalibrationError, FrameError, InputError
from engine.io.trajectory import poses_from_tq, read_kitti, read_tum
from engine.types import CameraModel, Frame
from frontends.sources.folder import list_images, read_image

log = logging.getLogger(__name__)

# TUM RGB-D colour camera intrinsics (fx, fy, cx, cy) and distortion by sequence family.
TUM_CAMERAS = {
    "freiburg1": ((517.3, 516.5, 318.6, 255.3), (0.2624, -0.9531, -0.0054, 0.0026, 1.1633)),
    "freiburg2": ((520.9, 521.0, 325.1, 249.7), (0.2312, -0.7849, -0.0033, -0.0001, 0.9172)),
    "freiburg3": ((535.4, 539.2, 320.1, 247.6), (0.0, 0.0, 0.0, 0.0, 0.0)),
}


def _image_size(path: Path) -> tuple[int, int]:
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise FrameError("cannot read image", path=path)
    return img.shape[1], img.shape[0]


class _ListSource:
    """A mono source over a list of image files with timestamps."""

    mode = "mono"

    def __init__(self, files: list[Path], times: np.ndarray, calibration: CameraModel):
        self.files = files
        self.timestamps = np.asarray(times, dtype=np.float64)
        self.calibration = calibration
        self.dropped = 0
        self.mask: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.files)

    def frame_size(self) -> tuple[int, int]:
        """(width, height) of the frames."""
        return _image_size(self.files[0])

    def __iter__(self) -> Iterator[Frame]:
        size = self.frame_size()
        for i, (p, t) in enumerate(zip(self.files, self.timestamps, strict=True)):
            img = read_image(p, i, size)
            if img.ndim == 2:
                img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
            yield Frame(index=i, timestamp=float(t), image=img)

    def ground_truth(self) -> tuple[np.ndarray, np.ndarray] | None:
        return None


def is_kitti_mono(folder: Path) -> bool:
    """A KITTI odometry sequence folder: image_0/ and calib.txt."""
    return (folder / "image_0").is_dir() and (folder / "calib.txt").is_file()


class KittiMonoSource(_ListSource):
    """KITTI odometry left greyscale camera (image_0/, calib.txt P0, times.txt, poses file).

    Args:
        folder: the sequence folder. poses: ground-truth file (default: the one poses*.txt
            beside, or ../poses/<seq>.txt).
    """

    def __init__(self, folder: str | Path, poses: str | Path | None = None):
        folder = Path(folder)
        if not is_kitti_mono(folder):
            raise InputError(
                "not a KITTI odometry folder (expected image_0/ and calib.txt)", folder
            )
        files = list_images(folder / "image_0")
        if not files:
            raise InputError("no images in image_0/", path=folder)
        P0 = None
        for line in (folder / "calib.txt").read_text().splitlines():
            if line.startswith("P0:"):
                P0 = np.array(line.split()[1:], dtype=np.float64)
        if P0 is None or P0.size != 12:
            raise CalibrationError("expected a line 'P0: <12 numbers>'", path=folder / "calib.txt")
        P0 = P0.reshape(3, 4)
        w, h = _image_size(files[0])
        cam = CameraModel(K=P0[:, :3].copy(), D=np.zeros(5), width=w, height=h)
        times_path = folder / "times.txt"
        if times_path.is_file():
            t = np.loadtxt(times_path, dtype=np.float64).reshape(-1)[: len(files)]
            if len(t) < len(files):
                raise InputError(f"{len(t)} times for {len(files)} images", path=times_path)
        else:
            t = np.arange(len(files)) / 10.0
        super().__init__(files, t, cam)
        self.folder = folder
        cands = [Path(poses)] if poses else sorted(folder.glob("poses*.txt"))
        self.poses_path = next((p for p in cands if p.is_file()), None)

    def ground_truth(self) -> tuple[np.ndarray, np.ndarray] | None:
        """KITTI poses (world = camera of frame 0, metres) at the frames' times."""
        if self.poses_path is None:
            return None
        _, P = read_kitti(self.poses_path)
        n = min(len(P), len(self.files))
        return self.timestamps[:n].copy(), P[:n]


def is_sinus(folder: Path) -> bool:
    """The JHU sinus endoscopy layout: motion.yaml and camera_intrinsics_per_view."""
    return (folder / "motion.yaml").is_file() and (folder / "camera_intrinsics_per_view").is_file()


def read_motion_yaml(path: Path) -> np.ndarray:
    """COLMAP poses of a motion.yaml (ROS-style pose list) as N x 4 x 4 world-from-camera.

    Each entry is the camera's position and orientation (quaternion x y z w) in the SfM world, i.e.
    world-from-camera (checked: the direction of travel in the first camera's frame agrees with a
    monocular estimate only under this reading; the inverse reverses it).
    """
    text = path.read_text()
    num = r"([-+0-9.eE]+)"
    pat = re.compile(
        r"position:\s*x:\s*" + num + r"\s*y:\s*" + num + r"\s*z:\s*" + num + r"\s*orientation:\s*"
        r"x:\s*" + num + r"\s*y:\s*" + num + r"\s*z:\s*" + num + r"\s*w:\s*" + num
    )
    rows = np.array([[float(v) for v in m.groups()] for m in pat.finditer(text)])
    if len(rows) == 0:
        raise InputError("no poses (position/orientation blocks) found", path=path)
    return poses_from_tq(rows[:, :3], rows[:, 3:7])


class SinusSource(_ListSource):
    """The JHU sinus endoscopy folder: frames NNNNNNNN.jpg, intrinsics (fx fy cx cy, one per line,
    of the undistorted frames), motion.yaml (COLMAP poses, the reference trajectory, unit of the
    SfM), undistorted_mask.* (valid region, attached as `mask`). 30 Hz assumed.

    Args:
        folder: the sinus folder. fps: frame rate for timestamps.
    """

    def __init__(self, folder: str | Path, fps: float = 30.0):
        folder = Path(folder)
        if not is_sinus(folder):
            raise InputError("not a sinus folder (motion.yaml, camera_intrinsics_per_view)", folder)
        files = [p for p in list_images(folder) if re.fullmatch(r"\d+", p.stem)]
        if not files:
            raise InputError("no numbered frames", path=folder)
        vals = np.array((folder / "camera_intrinsics_per_view").read_text().split(), float)
        if vals.size < 4:
            raise CalibrationError(
                "expected fx fy cx cy", path=folder / "camera_intrinsics_per_view"
            )
        fx, fy, cx, cy = vals[:4]
        w, h = _image_size(files[0])
        cam = CameraModel(
            K=np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]]), D=np.zeros(5), width=w, height=h
        )
        super().__init__(files, np.arange(len(files)) / fps, cam)
        self.folder = folder
        masks = sorted(folder.glob("undistorted_mask.*"))
        if masks:
            m = cv2.imread(str(masks[0]), cv2.IMREAD_GRAYSCALE)
            if m is not None and m.shape == (h, w):
                self.mask = np.where(m > 127, 255, 0).astype(np.uint8)

    def ground_truth(self) -> tuple[np.ndarray, np.ndarray] | None:
        """COLMAP world-from-camera poses of the frames (a peer's SfM, not true ground truth)."""
        P = read_motion_yaml(self.folder / "motion.yaml")
        n = min(len(P), len(self.files))
        return self.timestamps[:n].copy(), P[:n]


def is_tum(folder: Path) -> bool:
    """A TUM RGB-D sequence folder: rgb.txt and rgb/."""
    return (folder / "rgb.txt").is_file() and (folder / "rgb").is_dir()


class TumMonoSource(_ListSource):
    """A TUM RGB-D sequence read as mono (rgb.txt, rgb/, groundtruth.txt); intrinsics from the
    sequence family in the folder name (freiburg1/2/3) unless a calibration is passed later.

    Args:
        folder: the sequence folder.
    """

    def __init__(self, folder: str | Path):
        folder = Path(folder)
        if not is_tum(folder):
            raise InputError("not a TUM RGB-D folder (rgb.txt and rgb/)", path=folder)
        times, files = [], []
        for line in (folder / "rgb.txt").read_text().splitlines():
            if line.strip() and not line.startswith("#"):
                t, name = line.split()[:2]
                times.append(float(t))
                files.append(folder / name)
        if not files:
            raise InputError("no frames listed", path=folder / "rgb.txt")
        w, h = _image_size(files[0])
        fam = next((k for k in TUM_CAMERAS if k in folder.name.lower()), "freiburg3")
        (fx, fy, cx, cy), D = TUM_CAMERAS[fam]
        cam = CameraModel(
            K=np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]]), D=np.array(D), width=w, height=h
        )
        super().__init__(files, np.array(times), cam)
        self.folder = folder

    def ground_truth(self) -> tuple[np.ndarray, np.ndarray] | None:
        """groundtruth.txt (TUM: t tx ty tz qx qy qz qw, world-from-camera, metres)."""
        p = self.folder / "groundtruth.txt"
        return read_tum(p) if p.is_file() else None
