"""The Sink protocol: observers of a run. Sinks never feed back into the engine."""

from __future__ import annotations

from typing import Protocol

import numpy as np

from engine.types import DepthMap, Frame, Keyframe, StepResult


class Sink(Protocol):
    """What a run reports to. Every method is optional to act on; static things are logged once.

    Images come with the pose of the camera that took them (StepResult.T_world_image,
    Keyframe.T_world_image, keyframe_poses: id -> T_world_image); a depth map with its keyframe's
    T_world_cam and its own R_cam_depth.
    """

    def on_start(self, calibration: object, mode: str) -> None: ...
    def on_frame(self, frame: Frame, result: StepResult) -> None: ...
    def on_keyframe(self, keyframe: Keyframe, keyframe_poses: dict[int, np.ndarray]) -> None: ...
    def on_depth(self, keyframe: Keyframe, depth: DepthMap) -> None: ...
    def on_map(self, points_world: np.ndarray, colors: np.ndarray | None) -> None: ...
    def on_mesh(
        self, vertices: np.ndarray, triangles: np.ndarray, colors: np.ndarray | None
    ) -> None: ...
    def on_texture(self, **kwargs: object) -> None: ...
    def close(self) -> None: ...


class NullSink:
    """A sink that drops everything (the default)."""

    def on_start(self, calibration: object, mode: str) -> None:
        pass

    def on_frame(self, frame: Frame, result: StepResult) -> None:
        pass

    def on_keyframe(self, keyframe: Keyframe, keyframe_poses: dict[int, np.ndarray]) -> None:
        pass

    def on_depth(self, keyframe: Keyframe, depth: DepthMap) -> None:
        pass

    def on_map(self, points_world: np.ndarray, colors: np.ndarray | None) -> None:
        pass

    def on_mesh(
        self, vertices: np.ndarray, triangles: np.ndarray, colors: np.ndarray | None
    ) -> None:
        pass

    def on_texture(self, **kwargs: object) -> None:
        pass

    def close(self) -> None:
        pass
