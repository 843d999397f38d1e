"""Frozen value types that travel between stages (numpy inside).

Conventions: images are uint8 BGR (OpenCV order) HxWx3 or HxW grey; lengths in metres;
poses are 4x4 float64 named by their frames (T_world_cam maps camera coordinates to world).
OpenCV camera frame: x right, y down, z forward.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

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
    """A keyframe: its frame index, time, world-from-camera pose and the image it was taken from."""

    id: int
    frame_index: int
    timestamp: float
    T_world_cam: F64
    image: U8


@dataclass(frozen=True)
class StepResult:
    """What Engine.step returns for one frame (the sinks observe it).

    T_world_cam: the current pose estimate (4x4, metres). tracked: False when tracking was lost.
    keyframe: the new keyframe if this frame became one. depth: a keyframe's dense depth that
    finished since the last step (computed beside tracking), with depth_keyframe its keyframe.
    features: Nx2 pixel positions of the tracked features in the (rectified) left image.
    track_ids: N landmark ids of those features. timings_ms: stage name -> milliseconds.
    rectified: the rectified left image (or the input image) the features refer to.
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
    keyframe_poses: dict[int, F64] | None = None  # keyframe id -> optimised T_world_cam
