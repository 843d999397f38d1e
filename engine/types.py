"""Frozen value types that travel between stages (numpy inside).

Conventions: images are uint8 BGR (OpenCV order) HxWx3 or HxW grey; lengths in metres;
poses are 4x4 float64 named by their frames (T_world_cam maps camera coordinates to world).
OpenCV camera frame: x right, y down, z forward.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

if TYPE_CHECKING:
    from engine.run_dir import Cameras

F64 = npt.NDArray[np.float64]
F32 = npt.NDArray[np.float32]
U8 = npt.NDArray[np.uint8]


@dataclass(frozen=True)
class CameraModel:
    """A pinhole camera with OpenCV distortion (any OpenCV length, or 4 fisheye terms).

    K: 3x3 intrinsics in pixels. D: distortion coefficients. width/height: image size in pixels.
    """

    K: F64
    D: F64
    width: int
    height: int
    model: str = "pinhole"  # "pinhole" (OpenCV radial-tangential/rational) or "fisheye"

    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
        return float(self.K[1, 2])

    @property
    def size(self) -> tuple[int, int]:
        """(width, height), the order OpenCV wants."""
        return (self.width, self.height)


@dataclass(frozen=True)
class StereoRig:
    """Two cameras and the right-from-left transform: x_right = R @ x_left + T (T in metres)."""

    left: CameraModel
    right: CameraModel
    R: F64
    T: F64

    @property
    def baseline(self) -> float:
        """Baseline in metres."""
        return float(np.linalg.norm(self.T))

    @property
    def T_right_left(self) -> F64:
        M = np.eye(4)
        M[:3, :3] = self.R
        M[:3, 3] = np.ravel(self.T)
        return M


@dataclass(frozen=True)
class Frame:
    """One time step from a source.

    image: left (or only) image, uint8 BGR or grey. right: the right image for stereo, else None.
    depth: sensor depth in metres (float32, NaN or 0 invalid) for RGB-D, else None.
    timestamp: seconds. index: 0-based position in the source.
    """

    index: int
    timestamp: float
    image: U8
    right: U8 | None = None
    depth: F32 | None = None


@dataclass(frozen=True)
class DepthMap:
    """Dense depth of one keyframe.

    depth: HxW float32 metres along z of the depth frame, NaN where unknown.
    confidence: HxW float32 in [0, 1] (0 where depth is NaN).
    K: 3x3 intrinsics of the depth frame (the rectified left camera for stereo).
    R_cam_depth: rotation from the depth frame to the camera frame that poses refer to
    (inverse of the rectifying rotation for stereo; identity for RGB-D).
    disparity: HxW float32 pixels in the rectified frame (NaN where unknown), stereo only.
    """

    depth: F32
    confidence: F32
    K: F64
    R_cam_depth: F64 = field(default_factory=lambda: np.eye(3))
    disparity: F32 | None = None


@dataclass(frozen=True)
class Keyframe:
    """A keyframe: its frame index, time, the image it keeps and the poses of two cameras.

    T_world_cam: world-from-camera of the camera the trajectories refer to (the unrectified left
    camera for stereo). image: the keyframe's image (the rectified left image for stereo).
    T_world_image: world-from-camera of the camera that took `image` (stereo: the rectified left
    camera, T_world_cam @ T_cam_rect; RGB-D and mono: equal to T_world_cam).
    """

    id: int
    frame_index: int
    timestamp: float
    T_world_cam: F64
    image: U8
    T_world_image: F64


@dataclass(frozen=True)
class StepResult:
    """What Engine.step returns for one frame (the sinks observe it).

    T_world_cam: the current pose estimate (4x4, metres). tracked: False when tracking was lost.
    keyframe: the new keyframe if this frame became one. depth: a keyframe's dense depth that
    finished since the last step (computed beside tracking), with depth_keyframe its keyframe.
    features: Nx2 pixel positions of the tracked features in the (rectified) left image.
    track_ids: N landmark ids of those features. timings_ms: stage name -> milliseconds.
    rectified: the rectified left image (or the input image) the features refer to.
    T_world_image: world-from-camera of the camera that took `rectified` (stereo: the rectified
    left camera; else T_world_cam); None: T_world_cam.
    keyframe_poses: on a keyframe step, keyframe id -> optimised T_world_image of the keyframes
    the step changed (their images' cameras).
    map_points: on a keyframe step, the local map's landmarks (Nx3 world).
    loop: the loop closure accepted at this step (engine-specific keys), else None.
    """

    frame_index: int
    timestamp: float
    T_world_cam: F64
    tracked: bool
    keyframe: Keyframe | None = None
    depth: DepthMap | None = None
    depth_keyframe: Keyframe | None = None
    features: F32 | None = None
    track_ids: npt.NDArray[np.int64] | None = None
    timings_ms: dict[str, float] = field(default_factory=dict)
    rectified: U8 | None = None
    n_inliers: int = 0
    keyframe_poses: dict[int, F64] | None = None
    T_world_image: F64 | None = None
    map_points: F64 | None = None
    loop: dict | None = None


@dataclass(frozen=True)
class Trajectory:
    """Timestamped poses: timestamps (N,) seconds, poses (N,4,4) T_world_cam."""

    timestamps: F64
    poses: F64

    def __len__(self) -> int:
        return len(self.timestamps)


@dataclass(frozen=True)
class Reconstruction:
    """What a SLAM run made: from finish() (final) or snapshot() (while running).

    trajectory: every frame with a pose, latest keyframe estimates (mono: the first keyframe's map
    with the maps merged into it). keyframes: the keyframe poses (T_world_cam) of that map.
    other_maps: mono map id -> the frames of a map never merged into the first (its own world).
    cameras: the keyframe images' cameras (engine/run_dir.Cameras, keyframes/cameras.json: K,
    size, unit, T_image_cam and each keyframe's T_world_image). mesh: (V Nx3 world, F Mx3, RGB
    Nx3 uint8 or None), points: (P Nx3 world, RGB or None) of the fused surface, None in a
    snapshot. loops: the accepted loop closures. stage_ms: back-end stage -> ms per job (depth,
    fusion, ...). featureless: consecutive frames without trackable features at the end.
    length_unit: see engine/units.py.
    final: True from finish() (the last bundle adjustment and fusion applied).
    """

    trajectory: Trajectory
    keyframes: Trajectory
    cameras: Cameras
    length_unit: str
    other_maps: dict[int, Trajectory] = field(default_factory=dict)
    mesh: tuple[F64, npt.NDArray[np.int64], U8 | None] | None = None
    points: tuple[F64, U8 | None] | None = None
    loops: list[dict] = field(default_factory=list)
    stage_ms: dict[str, list[float]] = field(default_factory=dict)
    featureless: int = 0
    final: bool = False
