"""The one SLAM engine interface: what the Runner and the sinks may use of an engine.

An engine (stereo / RGB-D: engine.pipeline.Engine; mono: engine.mono.engine.MonoEngine) is stepped
frame by frame and finished once:

    result = engine.step(frame)     # StepResult: pose, keyframe, map points, depth, loop, timings
    rec = engine.snapshot()         # Reconstruction so far (checkpoints): no mesh, no final BA
    rec = engine.finish()           # Reconstruction with the final poses, cameras and mesh

Poses are T_world_cam (world = the first camera) in engine.length_unit; a keyframe's image has its
own camera, T_world_image (the rectified left camera for stereo), see engine.types.Keyframe.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from engine.types import F64, Frame, Reconstruction, StepResult

CAMERAS_CONVENTION = "T_world_image: world-from-camera of the saved image, OpenCV axes"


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
) -> dict:
    """The cameras of the keyframe images, JSON-ready (keyframes/cameras.json).

    Args:
        K: 3x3 undistorted pinhole of the keyframe images. size: their (width, height).
        unit: the length unit of the translations. times: keyframe id -> timestamp (s).
        image_poses: keyframe id -> T_world_image (world-from-camera of the saved image).

    Returns:
        {"K", "width", "height", "unit", "convention", "keyframes": [{"id", "timestamp",
        "file", "T_world_image"}, ...]} in keyframe id order.
    """
    w, h = size
    return {
        "K": np.asarray(K).tolist(),
        "width": w,
        "height": h,
        "unit": unit,
        "convention": CAMERAS_CONVENTION,
        "keyframes": [
            {
                "id": k,
                "timestamp": times[k],
                "file": f"kf_{k:06d}.png",
                "T_world_image": np.asarray(image_poses[k]).tolist(),
            }
            for k in sorted(times)
        ],
    }
