"""The one SLAM engine interface: what the Runner and the sinks may use of an engine.

An engine (stereo / RGB-D: engine.slam.pipeline.Engine; mono:
engine.slam.mono.engine.MonoEngine) is stepped frame by frame and finished once:

    result = engine.step(frame)     # StepResult: pose, keyframe, map points, depth, loop, timings
    rec = engine.snapshot()         # Reconstruction so far (checkpoints): no mesh, no final BA
    rec = engine.finish()           # Reconstruction with the final poses, cameras and mesh

Poses are T_world_cam (world = the first camera) in engine.length_unit; a keyframe's image has its
own camera, T_world_image (the rectified left camera for stereo), see engine.types.Keyframe.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from engine.run_dir import Cameras, KeyframeCamera, keyframe_file
from engine.types import F64, Frame, Reconstruction, StepResult


@runtime_checkable
class SlamEngine(Protocol):
    """A streaming SLAM engine.

    mode: "stereo", "rgbd" or "mono". length_unit: engine.units.METRES or ARBITRARY.
    deterministic: the workers' results are applied at fixed frames (a recording gives the same
    outputs whatever the machine's load).
    """

    mode: str
    length_unit: str
    deterministic: bool

    def step(self, frame: Frame) -> StepResult: ...
    def snapshot(self) -> Reconstruction: ...
    def finish(self) -> Reconstruction: ...


def keyframe_cameras(
    K: F64,
    size: tuple[int, int],
    unit: str,
    times: dict[int, float],
    image_poses: dict[int, F64],
    T_image_cam: F64 | None = None,
) -> Cameras:
    """The cameras of the keyframe images (keyframes/cameras.json, engine/run_dir.py).

    Args:
        K: 3x3 undistorted pinhole of the keyframe images. size: their (width, height).
        unit: the length unit of the translations. times: keyframe id -> timestamp (s).
        image_poses: keyframe id -> T_world_image (world-from-camera of the saved image).
        T_image_cam: the rectifying rotation, T_world_cam = T_world_image @ T_image_cam
            (None: identity, the image is the camera's own).

    Returns:
        The Cameras, keyframes in id order.
    """
    w, h = size
    kfs = [
        KeyframeCamera(k, float(times[k]), keyframe_file(k), np.asarray(image_poses[k]))
        for k in sorted(times)
    ]
    T = np.eye(4) if T_image_cam is None else np.asarray(T_image_cam, dtype=np.float64)
    return Cameras(np.asarray(K, dtype=np.float64), int(w), int(h), unit, kfs, T)
