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

import time
from typing import Any, Protocol, runtime_checkable

import numpy as np

from engine.errors import InputError
from engine.run_dir import Cameras, KeyframeCamera, keyframe_file
from engine.types import F64, Frame, Keyframe, Reconstruction, StepResult, Trajectory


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


def make_engine(cfg: Any, calibration: Any, mask: np.ndarray | None = None) -> SlamEngine:
    """The engine for cfg.run.mode: the monocular engine for "mono", else the stereo / RGB-D one.

    Args:
        cfg: the whole engine.config.Config (the engines read their own sections).
        calibration: the source's calibration (StereoRig, or CameraModel; mono takes a rig's
            left camera).
        mask: the scope's valid-region mask, or None.

    Raises:
        InputError: a mode and option that do not go together (kiss-icp odometry without depth).
    """
    if cfg.run.mode == "mono":
        from engine.slam.mono.engine import MonoEngine

        if cfg.tracking.odometry != "features":
            raise InputError("--odometry kiss-icp needs depth: use it with --mode rgbd")
        return MonoEngine(cfg, getattr(calibration, "left", calibration), mask=mask)
    from engine.slam.pipeline import Engine

    return Engine(cfg, calibration, mask=mask)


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


class StepReport:
    """The part of an engine that turns one step's outcome into its StepResult and the run's
    state into a Reconstruction; both engines hold one (composition, not a base class).

    It reads the engine's shared parts: `mapper` (engine.slam.mapper.KeyframeMapper), `map` (the
    local map: track_uv, track_ids, positions, world_points), `loops`, `kf_times`, and the
    engine's trajectory(), keyframe_trajectory(), keyframe_cameras() and length_unit.
    """

    def __init__(self, engine: Any):
        self.engine = engine
        self.loops_reported = 0  # loops already reported in a StepResult

    def step_result(
        self,
        frame: Frame,
        *,
        T_world_cam: F64,
        T_world_image: F64,
        tracked: bool,
        keyframe: Keyframe | None,
        image: np.ndarray,
        n_inliers: int,
        keyframe_poses: dict | None,
        timings: dict[str, float],
        t0: float,
    ) -> StepResult:
        """The StepResult of a finished step: the oldest keyframe whose dense depth has finished,
        the loop accepted since the last report, the map's landmarks on a keyframe step, and the
        step's total time (from t0, time.perf_counter())."""
        e = self.engine
        depth_kf, depth = e.mapper.finished_depth(len(e.kf_times))
        loop = e.loops[-1] if len(e.loops) > self.loops_reported else None
        self.loops_reported = len(e.loops)
        map_points = None
        if keyframe is not None:
            map_points = e.map.world_points(np.array(sorted(e.map.positions)))
        timings["total"] = 1e3 * (time.perf_counter() - t0)
        return StepResult(
            frame_index=frame.index,
            timestamp=frame.timestamp,
            T_world_cam=T_world_cam,
            T_world_image=T_world_image,
            tracked=tracked,
            keyframe=keyframe,
            depth=depth,
            depth_keyframe=depth_kf,
            features=e.map.track_uv.copy(),
            track_ids=e.map.track_ids.copy(),
            timings_ms=timings,
            rectified=image,
            n_inliers=n_inliers,
            keyframe_poses=keyframe_poses,
            map_points=map_points,
            loop=loop,
        )

    def reconstruction(self, final: bool, **extra: Any) -> Reconstruction:
        """The Reconstruction of the latest estimates; final: with the mapper's mesh and points.
        extra: engine-specific fields (other_maps, featureless)."""
        e = self.engine
        return Reconstruction(
            trajectory=Trajectory(*e.trajectory()),
            keyframes=Trajectory(*e.keyframe_trajectory()),
            cameras=e.keyframe_cameras(),
            length_unit=e.length_unit,
            mesh=e.mapper.extract_mesh() if final else None,
            points=e.mapper.extract_points() if final else None,
            loops=list(e.loops),
            stage_ms={k: list(v) for k, v in e.mapper.stage_ms.items()},
            final=final,
            **extra,
        )
