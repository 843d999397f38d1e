"""The driver: iterates a source through an engine's step, times the stages, reports to sinks,
writes checkpoints and the run directory. It uses only the engine interface of engine/slam/api.py
(step -> StepResult, snapshot / finish -> Reconstruction). (DESIGN puts Runner in
engine/slam/pipeline.py; it lives here because it does file I/O, which engine/ never does.)

The run directory's layout, units and pose convention are engine/run_dir.py's (RunDir writes
every file). While running: config.toml first, keyframe images as they come, trajectories and
run.json at checkpoints; at the end, after engine.finish(), every final file from its
Reconstruction.
"""

from __future__ import annotations

import logging
import os
import resource
import shutil
import signal
import threading
import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from engine import units
from engine.config import Config
from engine.errors import EndofuseError, InputError, TrackingError
from engine.run_dir import MARKERS, RunDir
from engine.slam.api import SlamEngine
from engine.slam.sinks import NullSink, Sink
from engine.types import Reconstruction
from frontends.sources.base import FrameSource

log = logging.getLogger(__name__)

PROJECT_ROOT = Path(__file__).resolve().parents[1]
DETERMINISTIC_NOTE = (
    "recorded source: the workers' results are applied at fixed frames, so the same recording "
    "and config give the same trajectories on this machine whatever its load"
)
NONDETERMINISTIC_NOTE = (
    "live source (or run.deterministic false): the workers' results are applied when ready and "
    "frames are dropped when behind, so the outputs depend on the machine's load"
)
RUN_MARKERS = MARKERS  # a folder holding one was written by a run


def check_run_dir(
    out: str | os.PathLike, overwrite: bool = False, inputs: tuple[object, ...] = ()
) -> bool:
    """Refuse to mix a run with an earlier one's files (stale keyframes/, textured/, .rrd).

    Args:
        out: the run directory. overwrite: the user asked to clear an earlier run there.
        inputs: the run's input paths (source, calibration, mask, config ...; None or names
            that are not paths are skipped): never cleared, nor a folder that holds one.

    Returns:
        Whether out must be cleared (clear_run_dir) before the run writes into it.

    Raises:
        InputError: out is a file; out is not empty and overwrite is false; or overwrite is
            true but out is not a run directory (no RUN_MARKERS file), a symbolic link, or is
            (or holds) the filesystem root, the home or working folder, the project or an input.
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise InputError("--out is a file; expected a run folder", path=out)
    if not out.is_dir() or not any(out.iterdir()):
        return False
    if not overwrite:
        raise InputError(
            "the run folder is not empty (an earlier run's files would mix with this run's): "
            "pass --overwrite to clear it, or choose another --out",
            path=out,
        )
    if out.is_symlink():
        raise InputError("--overwrite does not clear a symbolic link; name the folder", path=out)
    real = out.resolve()
    guarded = [
        ("the filesystem root", Path(real.anchor)),
        ("the home folder", Path.home()),
        ("the working folder", Path.cwd()),
        ("the project", PROJECT_ROOT),
    ]
    guarded += [("an input of this run", Path(str(p))) for p in inputs if p is not None]
    for what, p in guarded:
        if p.exists() and (real == p.resolve() or real in p.resolve().parents):
            raise InputError(
                f"--overwrite refuses to clear a folder that is or holds {what}", path=out
            )
    if not any((out / m).is_file() for m in RUN_MARKERS):
        raise InputError(
            f"not a run folder (no {' or '.join(RUN_MARKERS)}): --overwrite clears only an "
            "earlier run's folder; choose an empty or new --out",
            path=out,
        )
    return True


def clear_run_dir(out: str | os.PathLike) -> None:
    """Delete everything inside a run folder that check_run_dir accepted (links, not targets)."""
    for entry in Path(out).iterdir():
        if entry.is_dir() and not entry.is_symlink():
            shutil.rmtree(entry)
        else:
            entry.unlink()


def peak_rss_mb() -> float:
    """Peak resident set size of this process in MiB."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


@dataclass
class RunSummary:
    """What a run did; written as run.json."""

    frames: int = 0
    keyframes: int = 0
    dropped_frames: int = 0
    tracking_losses: int = 0
    wall_s: float = 0.0  # the whole run: frames, draining depth and fusion, outputs written
    stream_s: float = 0.0  # until the last frame was stepped (back-end work may be pending)
    length_unit: str = units.METRES
    deterministic: bool = True  # the same recording gives the same outputs whatever the load
    stage_ms: dict[str, list[float]] = field(default_factory=lambda: defaultdict(list))
    status: str = "running"
    error: str | None = None
    rss_mb_at: dict[str, float] = field(default_factory=dict)
    mesh_vertices: int = 0
    mesh_triangles: int = 0
    loops: int = 0
    end_reason: str | None = None  # why the source ended (a live stream: ended, went quiet)
    latency_ms: list[float] = field(default_factory=list)  # live: capture to pose, per frame

    def latency(self) -> dict[str, float] | None:
        """Capture-to-pose latency of a live run (p50, p95, max in ms), else None."""
        if not self.latency_ms:
            return None
        a = np.asarray(self.latency_ms, dtype=np.float64)
        p50, p95 = np.percentile(a, [50, 95])
        return {
            "p50_ms": round(float(p50), 1),
            "p95_ms": round(float(p95), 1),
            "max_ms": round(float(a.max()), 1),
            "count": len(a),
        }

    @property
    def fps(self) -> float:
        """Frames per second over the whole run (wall_s)."""
        return self.frames / self.wall_s if self.wall_s > 0 else 0.0

    def stage_fps(self) -> dict[str, float]:
        """Per stage: frames / the stage's total time, the frame rate it alone would allow."""
        return {
            name: self.frames / (sum(v) / 1e3) if sum(v) > 0 else 0.0
            for name, v in self.stage_ms.items()
        }

    def to_json(self, mode: str, source: str) -> dict:
        stages = {}
        rates = self.stage_fps()
        for name, v in self.stage_ms.items():
            a = np.asarray(v, dtype=np.float64)
            stages[name] = {
                "mean_ms": round(float(a.mean()), 3),
                "p95_ms": round(float(np.percentile(a, 95)), 3),
                "count": len(a),
                "total_ms": round(float(a.sum()), 3),
                "fps": round(rates[name], 2),
            }
        return {
            "source": source,
            "mode": mode,
            "status": self.status,
            "error": self.error,
            "frames": self.frames,
            "keyframes": self.keyframes,
            "dropped_frames": self.dropped_frames,
            "end_reason": self.end_reason,
            "latency": self.latency(),
            "tracking_losses": self.tracking_losses,
            "loops": self.loops,
            "deterministic": self.deterministic,
            "determinism": DETERMINISTIC_NOTE if self.deterministic else NONDETERMINISTIC_NOTE,
            "wall_s": round(self.wall_s, 3),
            "fps": round(self.fps, 2),
            "stream_s": round(self.stream_s, 3),
            "stream_fps": round(self.frames / self.stream_s, 2) if self.stream_s > 0 else 0.0,
            "stages": stages,
            "peak_rss_mb": round(peak_rss_mb(), 1),
            "rss_mb_at_frame": self.rss_mb_at,
            "mesh": {"vertices": self.mesh_vertices, "triangles": self.mesh_triangles},
            "units": {
                "length": self.length_unit,
                "scale": "metric" if self.length_unit == units.METRES else units.ARBITRARY_NOTE,
                "time": "s",
                "poses": "T_world_cam (world = first camera)",
                "timings": "ms",
                "latency": "live sources: from the reader thread's capture of a frame to its "
                "pose (Engine.step returned), queue wait included; dropped frames have none",
                "fps": "fps = frames / wall_s (the whole run: depth, fusion and outputs "
                "included); stream_fps = frames / stream_s (until the last frame was stepped); "
                "a stage's fps = frames / its total_ms (the rate that stage alone allows)",
            },
        }


class Runner:
    """Drives a FrameSource through an Engine and writes the run directory.

    Args:
        engine: the streaming core. source: where frames come from. out_dir: the run directory.
        sink: observer (RerunSink or NullSink). cfg: the resolved config (written as config.toml).
        max_frames: stop after this many frames. progress: show a progress bar.
        save_keyframes: write keyframe images (for `endofuse texture`).
    """

    def __init__(
        self,
        engine: SlamEngine,
        source: FrameSource,
        out_dir: Path,
        cfg: Config,
        sink: Sink | None = None,
        max_frames: int | None = None,
        progress: bool = True,
        save_keyframes: bool = True,
        source_name: str = "",
    ):
        self.engine = engine
        self.source = source
        self.out = Path(out_dir)
        self.rd = RunDir(self.out)
        self.cfg = cfg
        self.sink = sink or NullSink()
        self.max_frames = max_frames
        self.progress = progress
        self.save_keyframes = save_keyframes
        self.source_name = source_name
        live = getattr(source, "live", False)
        self.summary = RunSummary(
            length_unit=engine.length_unit, deterministic=engine.deterministic and not live
        )
        self._t_start = 0.0
        self._ctrl_c = False

    def run(self) -> RunSummary:
        """Run to the end of the source (or max_frames, Ctrl-C, or an input error).

        Outputs computed so far are always written; an input error is re-raised after writing.
        """
        self.out.mkdir(parents=True, exist_ok=True)
        if self.save_keyframes:
            self.rd.keyframes.mkdir(exist_ok=True)
        self.rd.write_config(self.cfg.to_toml())
        self.sink.on_start(self.source.calibration, self.engine.mode)
        total = len(self.source) or None
        if self.max_frames is not None:
            total = min(total or self.max_frames, self.max_frames)
        bar = tqdm(total=total, unit="frame", disable=not self.progress, dynamic_ncols=True)
        t_start = self._t_start = time.perf_counter()
        s = self.summary
        error: EndofuseError | None = None
        restore = self._catch_ctrl_c()
        try:
            for frame in self.source:
                if self.max_frames is not None and s.frames >= self.max_frames:
                    break
                self._one(frame)
                if self._ctrl_c:
                    raise KeyboardInterrupt
                bar.update(1)
                if s.frames % 25 == 0:
                    bar.set_postfix(
                        kf=s.keyframes,
                        lost=s.tracking_losses,
                        fps=f"{s.frames / (time.perf_counter() - t_start):.1f}",
                    )
            if s.frames and not len(self.engine.snapshot().trajectory):
                raise TrackingError(self._no_pose_message(), path=self.source_name or None)
            s.status = "complete"
            s.end_reason = getattr(self.source, "end_reason", None)
        except KeyboardInterrupt:
            s.status = "interrupted"
            log.warning("interrupted: writing the outputs computed so far")
        except EndofuseError as e:
            if e.path is None and self.source_name:  # an engine error: name the source
                e = type(e)(e.message, path=self.source_name, frame=e.frame)
            s.status = "error"
            s.error = str(e)
            error = e
        finally:
            restore()
            bar.close()
            s.stream_s = s.wall_s = time.perf_counter() - t_start
            s.dropped_frames = int(getattr(self.source, "dropped", 0))
            self._finish()
            self.sink.close()
        if error is not None:
            raise error
        return s

    def _catch_ctrl_c(self):
        """The first Ctrl-C stops the run after the frame in hand (a flag, so no exception lands
        inside a library call or a finaliser, where Python would swallow it); a second one
        interrupts at once. Returns the function that puts the previous handler back."""
        if threading.current_thread() is not threading.main_thread():
            return lambda: None
        previous = signal.getsignal(signal.SIGINT)
        if previous in (signal.SIG_IGN, None):  # ignored (nohup, a background job) or not ours
            return lambda: None

        def first(signum, frame):
            self._ctrl_c = True
            signal.signal(signal.SIGINT, signal.default_int_handler)

        signal.signal(signal.SIGINT, first)
        return lambda: signal.signal(signal.SIGINT, previous)

    def _no_pose_message(self) -> str:
        n = self.summary.frames
        msg = "the one frame got no pose" if n == 1 else f"none of the {n} frames got a pose"
        if self.engine.snapshot().featureless >= n:
            return msg + ": no trackable features in any (black, blank or textureless images?)"
        if self.engine.mode == "mono":
            msg += (
                ": the monocular map never initialised (it needs two or more frames of a moving "
                "camera with enough parallax and features)"
            )
        return msg

    def _one(self, frame) -> None:
        s = self.summary
        r = self.engine.step(frame)
        origin = getattr(self.source, "clock_origin", None)  # live: capture time = origin + t
        if origin is not None:
            s.latency_ms.append(1e3 * (time.monotonic() - origin - frame.timestamp))
        s.frames += 1
        for k, v in r.timings_ms.items():
            s.stage_ms[k].append(v)
        if not r.tracked:
            s.tracking_losses += 1
        self.sink.on_frame(frame, r)
        if r.keyframe is not None:
            s.keyframes += 1
            if self.save_keyframes:
                self.rd.write_keyframe_image(r.keyframe.id, r.keyframe.image)
            self.sink.on_keyframe(r.keyframe, r.keyframe_poses or {})
            if r.map_points is not None:
                self.sink.on_map(r.map_points, None)
            if s.keyframes % self.cfg.run.checkpoint_every_keyframes == 0:
                s.stream_s = s.wall_s = time.perf_counter() - self._t_start
                self._write_trajectories(self.engine.snapshot())
                self.rd.write_summary(s.to_json(self.engine.mode, self.source_name))
        if r.depth is not None and r.depth_keyframe is not None:
            self.sink.on_depth(r.depth_keyframe, r.depth)
        if s.frames % 1500 == 0:
            s.rss_mb_at[str(s.frames)] = round(peak_rss_mb(), 1)

    def _write_trajectories(self, rec: Reconstruction) -> None:
        if not len(rec.trajectory):
            return
        self.rd.write_trajectories(
            rec.trajectory.timestamps,
            rec.trajectory.poses,
            rec.keyframes.timestamps,
            rec.keyframes.poses,
            rec.length_unit,
            # Mono maps never merged into the first one: their frames in their own world each.
            other_maps={m: (tr.timestamps, tr.poses) for m, tr in rec.other_maps.items()},
        )

    def _finish(self) -> None:
        """Finish the engine first (mono: its last bundle adjustment moves the poses), then write
        every final output from its Reconstruction; when finishing fails, the trajectories so far
        are written (from a snapshot) and the error is kept in run.json."""
        s = self.summary
        try:
            rec = self.engine.finish()
        except Exception as e:  # a failed finish must not lose the trajectories computed so far
            log.error("finishing the run failed: %s", e)
            s.error = (s.error or "") + f" finishing the run failed: {e}"
            rec = self.engine.snapshot()
        s.loops = len(rec.loops)
        self._write_trajectories(rec)
        if self.save_keyframes and rec.cameras.keyframes:
            self.rd.write_cameras(rec.cameras)
        try:
            for k, v in rec.stage_ms.items():
                s.stage_ms[k].extend(v)
            V, F, C = rec.mesh if rec.mesh is not None else (np.zeros((0, 3)), (), None)
            s.mesh_vertices, s.mesh_triangles = len(V), len(F)
            if len(V):
                self.rd.write_mesh(V, F, C, rec.length_unit)
                self.sink.on_mesh(V, F, C)
            P, PC = rec.points if rec.points is not None else (np.zeros((0, 3)), None)
            if len(P):
                self.rd.write_points(P, PC, rec.length_unit)
        except Exception as e:  # a failed mesh must not lose the trajectories already written
            log.error("mesh extraction failed: %s", e)
            s.error = (s.error or "") + f" mesh extraction failed: {e}"
        s.wall_s = time.perf_counter() - self._t_start
        self.rd.write_summary(s.to_json(self.engine.mode, self.source_name))
