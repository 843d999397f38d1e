"""The run directory as a typed contract: the one place that knows its layout, writes and reads it.

Layout of RUN_DIR (written by `endofuse run`, read by `endofuse texture` and every later stage):

    config.toml                the resolved config (engine/config.py)
    run.json                   counts, timings, fps, peak RSS, units (frontends/runner.RunSummary)
    calibration.yaml           the rig the run used (written by frontends/calib_io.py)
    trajectory.tum             every frame's pose, T_world_cam
    keyframes.tum              the keyframes' poses, T_world_cam
    trajectory_map<m>.tum      mono: the frames of map m, never merged into the first (own world)
    keyframes/kf_<id>.png      keyframe images, id zero-padded to 6 digits (stereo: rectified left)
    keyframes/cameras.json     the keyframe images' cameras: K, size, unit, T_image_cam, and per
                               keyframe id, timestamp, file, T_world_image
    mesh.ply                   fused TSDF mesh (world), points.ply: fused surface points (world)
    run.rrd                    the Rerun recording, when asked (--rerun)
    textured/                  `endofuse texture`: texture.json, model.obj/.mtl/.glb, atlases
                               (built in .textured.partial/, swapped in whole)

Pose convention (4x4 float64, OpenCV camera axes: x right, y down, z forward; world = the first
frame's camera; lengths in the unit every file states: metres, or the arbitrary unit of a mono
run without a known scale, engine/units.py):

    T_world_cam    world-from-camera of the camera the trajectories refer to (stereo: the
                   unrectified left camera; RGB-D and mono: the camera itself). TUM files.
    T_world_image  world-from-camera of the camera that took a keyframe image (stereo: the
                   rectified left camera). keyframes/cameras.json.
    T_image_cam    the rectifying rotation between the two (identity for RGB-D and mono):
                   T_world_cam = T_world_image @ T_image_cam for every keyframe.

A keyframe's pose is the same in keyframes.tum and cameras.json (up to T_image_cam) and the mesh
was fused with it: the run writes these files once, from the engine's final Reconstruction, after
finish() (checkpoints during the run rewrite the trajectories and run.json only).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from engine import units
from engine.errors import InputError
from engine.io.atomic import atomic_open, write_text
from engine.io.ply import write_ply
from engine.io.trajectory import read_tum, write_tum
from engine.types import F64

CONFIG = "config.toml"
SUMMARY = "run.json"
CALIBRATION = "calibration.yaml"
TRAJECTORY = "trajectory.tum"
KEYFRAME_TRAJECTORY = "keyframes.tum"
KEYFRAMES = "keyframes"
CAMERAS = "cameras.json"
MESH = "mesh.ply"
POINTS = "points.ply"
RERUN = "run.rrd"
TEXTURED = "textured"
TEXTURE_FIGURES = "texture.json"  # in textured/
MARKERS = (SUMMARY, CONFIG)  # a folder holding one was written by a run

CAMERAS_CONVENTION = "T_world_image: world-from-camera of the saved image, OpenCV axes"
# cameras.json "unit" -> metres per unit (an arbitrary-scale run stays in its own unit).
UNIT_SCALE = {units.METRES: 1.0, "mm": 1e-3, units.ARBITRARY: 1.0}


def keyframe_file(kf_id: int) -> str:
    """The name of keyframe kf_id's image inside keyframes/."""
    return f"kf_{kf_id:06d}.png"


def _pose(value: object, what: str, path: Path, frame: int | None = None) -> F64:
    """A 4x4 pose from JSON, or an InputError naming the file, the keyframe and the field."""
    try:
        T = np.asarray(value, dtype=np.float64).reshape(4, 4)
    except (TypeError, ValueError):
        raise InputError(f"{what}: expected a 4x4 matrix", path=path, frame=frame) from None
    if not np.all(np.isfinite(T)) or not np.allclose(T[3], [0, 0, 0, 1]):
        raise InputError(f"{what}: expected a finite 4x4 pose, last row 0 0 0 1", path=path,
                         frame=frame)  # fmt: skip
    return T


@dataclass(frozen=True)
class KeyframeCamera:
    """One keyframe image's camera: id, timestamp (s), file (in keyframes/), T_world_image."""

    id: int
    timestamp: float
    file: str
    T_world_image: F64


@dataclass(frozen=True)
class Cameras:
    """keyframes/cameras.json: the keyframe images' pinhole K (undistorted), their size, the
    length unit of the poses, T_image_cam (see the module docstring) and the keyframes."""

    K: F64
    width: int
    height: int
    unit: str
    keyframes: list[KeyframeCamera]
    T_image_cam: F64 = field(default_factory=lambda: np.eye(4))

    @property
    def metres_per_unit(self) -> float:
        """Metres per unit of the poses (1 for an arbitrary-scale run: it stays in its unit)."""
        return UNIT_SCALE[self.unit]

    def T_world_cam(self, kf: KeyframeCamera) -> F64:
        """A keyframe's T_world_cam (the pose keyframes.tum holds for it)."""
        return kf.T_world_image @ self.T_image_cam

    def to_json(self) -> dict:
        """The JSON object written as keyframes/cameras.json."""
        return {
            "K": np.asarray(self.K).tolist(),
            "width": int(self.width),
            "height": int(self.height),
            "unit": self.unit,
            "convention": CAMERAS_CONVENTION,
            "T_image_cam": np.asarray(self.T_image_cam).tolist(),
            "keyframes": [
                {
                    "id": int(k.id),
                    "timestamp": float(k.timestamp),
                    "file": k.file,
                    "T_world_image": np.asarray(k.T_world_image).tolist(),
                }
                for k in self.keyframes
            ],
        }

    @classmethod
    def from_json(cls, meta: object, path: str | os.PathLike = CAMERAS) -> Cameras:
        """Parse and check a cameras.json object (T_image_cam defaults to identity).

        Args:
            meta: the parsed JSON. path: the file it came from (named in errors).

        Returns:
            The Cameras.

        Raises:
            InputError: a field is missing or malformed, or the unit is unknown.
        """
        path = Path(path)
        try:
            K = np.asarray(meta["K"], dtype=np.float64).reshape(3, 3)
            entries = list(meta["keyframes"])
            unit = meta.get("unit", units.METRES)
            width, height = int(meta["width"]), int(meta["height"])
        except (KeyError, TypeError, ValueError, AttributeError) as e:
            raise InputError(
                f"malformed cameras file ({e!r}); expected K, width, height, unit, keyframes",
                path=path,
            ) from None
        if unit not in UNIT_SCALE:
            raise InputError(
                f"unknown unit {unit!r}; expected one of {', '.join(UNIT_SCALE)}", path=path
            )
        T_image_cam = _pose(meta.get("T_image_cam", np.eye(4).tolist()), "T_image_cam", path)
        kfs = []
        for i, e in enumerate(entries):
            try:
                kf_id = int(e["id"])
                stamp, name = float(e["timestamp"]), str(e["file"])
                pose = e["T_world_image"]
            except (KeyError, TypeError, ValueError) as err:
                raise InputError(
                    f"keyframe entry {i} malformed ({err!r}); expected id, timestamp, file, "
                    "T_world_image",
                    path=path,
                ) from None
            kfs.append(
                KeyframeCamera(kf_id, stamp, name, _pose(pose, "T_world_image", path, kf_id))
            )
        return cls(K, width, height, unit, kfs, T_image_cam)


class RunDir:
    """A run directory: its files' paths, the writers of a run and the readers of later stages.

    Args:
        root: the folder (it need not exist yet for writing).
    """

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)

    # ------------------------------------------------------------------ paths

    @property
    def config(self) -> Path:
        return self.root / CONFIG

    @property
    def summary(self) -> Path:
        return self.root / SUMMARY

    @property
    def calibration(self) -> Path:
        return self.root / CALIBRATION

    @property
    def trajectory(self) -> Path:
        return self.root / TRAJECTORY

    @property
    def keyframe_trajectory(self) -> Path:
        return self.root / KEYFRAME_TRAJECTORY

    def map_trajectory(self, map_id: int) -> Path:
        """trajectory_map<m>.tum: the frames of mono map m (never merged into the first)."""
        return self.root / f"trajectory_map{map_id}.tum"

    @property
    def keyframes(self) -> Path:
        return self.root / KEYFRAMES

    def keyframe_image(self, kf_id: int) -> Path:
        return self.keyframes / keyframe_file(kf_id)

    @property
    def cameras(self) -> Path:
        return self.keyframes / CAMERAS

    @property
    def mesh(self) -> Path:
        return self.root / MESH

    @property
    def points(self) -> Path:
        return self.root / POINTS

    @property
    def rerun(self) -> Path:
        return self.root / RERUN

    @property
    def textured(self) -> Path:
        return self.root / TEXTURED

    @property
    def texture_figures(self) -> Path:
        """textured/texture.json: the figures of the last `endofuse texture`."""
        return self.textured / TEXTURE_FIGURES

    # ------------------------------------------------------------------ writers (a run)

    def write_config(self, toml_text: str) -> Path:
        """config.toml: the resolved config as TOML text."""
        return write_text(self.config, toml_text)

    def write_summary(self, summary: dict) -> Path:
        """run.json (the Runner's summary dict)."""
        return write_text(self.summary, json.dumps(summary, indent=2))

    def write_trajectories(
        self,
        timestamps: F64,
        poses: F64,
        kf_timestamps: F64,
        kf_poses: F64,
        unit: str,
        other_maps: dict[int, tuple[F64, F64]] | None = None,
    ) -> None:
        """trajectory.tum, keyframes.tum and trajectory_map<m>.tum (T_world_cam, in unit).

        Args:
            timestamps, poses: every frame with a pose. kf_timestamps, kf_poses: the keyframes.
            unit: units.METRES or units.ARBITRARY (stated in each file).
            other_maps: mono map id -> (timestamps, poses) of a map never merged (its own world).
        """
        words = units.unit_words(unit, note=True)
        write_tum(self.trajectory, timestamps, poses, header=f"every frame; {words}", unit=unit)
        write_tum(self.keyframe_trajectory, kf_timestamps, kf_poses, header=f"keyframes; {words}",
                  unit=unit)  # fmt: skip
        for m, (t, P) in sorted((other_maps or {}).items()):
            header = f"every frame of map {m} (its own world, not merged); {words}"
            write_tum(self.map_trajectory(m), t, P, header=header, unit=unit)

    def write_keyframe_image(self, kf_id: int, image: np.ndarray) -> Path:
        """keyframes/kf_<id>.png (the image as given: BGR or grey uint8), atomically."""
        path = self.keyframe_image(kf_id)
        ok, buf = cv2.imencode(".png", image)
        if not ok:
            raise InputError("PNG encoding of the keyframe image failed", path=path, frame=kf_id)
        with atomic_open(path, "wb") as f:
            f.write(buf.tobytes())
        return path

    def write_cameras(self, cameras: Cameras) -> Path:
        """keyframes/cameras.json."""
        return write_text(self.cameras, json.dumps(cameras.to_json(), indent=1))

    def write_mesh(self, V: F64, F: np.ndarray, C: np.ndarray | None, unit: str) -> Path:
        """mesh.ply: the fused TSDF mesh (world), its unit in a header comment."""
        comments = (units.unit_comment(unit), "endofuse TSDF mesh, world = first camera")
        return write_ply(self.mesh, V, F, C, comments=comments)

    def write_points(self, P: F64, C: np.ndarray | None, unit: str) -> Path:
        """points.ply: the fused TSDF surface points (world), its unit in a header comment."""
        comments = (units.unit_comment(unit), "endofuse fused TSDF surface points, world")
        return write_ply(self.points, P, colors=C, comments=comments)

    # ------------------------------------------------------------------ readers (later stages)

    def require(self) -> RunDir:
        """This run directory, checked to exist (else an InputError naming it)."""
        if not self.root.is_dir():
            raise InputError("run directory not found", path=self.root)
        return self

    def read_cameras(self) -> Cameras:
        """keyframes/cameras.json, checked."""
        path = self.cameras
        if not path.is_file():
            raise InputError(
                "no keyframes/cameras.json: expected a run directory written by `endofuse run` "
                "with keyframe images",
                path=path,
            )
        try:
            meta = json.loads(path.read_text())
        except (OSError, ValueError) as e:
            raise InputError(f"unreadable cameras file ({e!r})", path=path) from None
        return Cameras.from_json(meta, path)

    def read_keyframe_images(self, cameras: Cameras) -> list[np.ndarray]:
        """The keyframe images (BGR uint8) in the cameras' order, checked against their size."""
        images = []
        for kf in cameras.keyframes:
            f = self.keyframes / kf.file
            img = cv2.imread(str(f), cv2.IMREAD_COLOR)
            if img is None:
                raise InputError("keyframe image missing or unreadable", path=f, frame=kf.id)
            if img.shape[:2] != (cameras.height, cameras.width):
                raise InputError(
                    f"keyframe image is {img.shape[1]}x{img.shape[0]}, cameras.json says "
                    f"{cameras.width}x{cameras.height}",
                    path=f,
                    frame=kf.id,
                )
            images.append(img)
        return images

    def read_trajectory(self) -> tuple[F64, F64]:
        """trajectory.tum: (timestamps (N,) s, T_world_cam (N, 4, 4))."""
        return read_tum(self.trajectory)

    def read_keyframe_trajectory(self) -> tuple[F64, F64]:
        """keyframes.tum: (timestamps (N,) s, T_world_cam (N, 4, 4))."""
        return read_tum(self.keyframe_trajectory)

    def length_unit(self) -> str:
        """The length unit of the run's geometry (from cameras.json): units.METRES (also for a
        run in mm: its lengths are converted to metres by metres_per_unit) or units.ARBITRARY."""
        unit = self.read_cameras().unit
        return units.ARBITRARY if unit == units.ARBITRARY else units.METRES
