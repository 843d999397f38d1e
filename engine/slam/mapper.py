"""KeyframeMapper: the keyframes' dense depth and their TSDF fusion beside tracking, a part both
SLAM engines hold (engine.slam.pipeline.Engine for stereo / RGB-D,
engine.slam.mono.engine.MonoEngine).

A keyframe's depth job is queued when the engine makes it; once its pose has left the engine's
optimisation window it is fused into the volume (on the back-end worker, in order). Finished
depth is reported back one keyframe at a time (deterministic runs: at a fixed later keyframe).
After a loop closure every kept keyframe is fused again with its corrected pose at the end.

The engine tells the mapper, per keyframe id: its pose now (T_world_cam, the camera the depth's
R_cam_depth refers to), its map's scale now (a monocular map is rescaled by loop corrections and
merges; metric engines: 1) and whether it belongs in the volume (a mono keyframe of a map not
merged into the first one is only kept).
"""

from __future__ import annotations

import logging
import threading
import time
from collections import defaultdict
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field, replace

import numpy as np

from engine.config import FusionConfig
from engine.fusion.tsdf import TsdfVolume
from engine.types import DepthMap, Keyframe

log = logging.getLogger(__name__)

DEPTH_REPORT_KEYFRAMES = 2  # a deterministic run reports a keyframe's depth this many later


@dataclass
class PendingDepth:
    """A keyframe whose depth is being computed and whose pose has not settled for fusion yet."""

    keyframe: Keyframe
    depth: Future
    color: np.ndarray
    reported: bool = False
    fused: Future | None = None
    units: float = 1.0  # the keyframe's map scale when its depth was posed (see KeyframeMapper)
    report_at: int = 0  # keyframes made when a deterministic run reports its depth (waiting)


@dataclass
class Backend:
    """Dense depth and fusion, run in order on one worker thread beside tracking (OpenCV, numba
    and Open3D release the GIL, so on 2 cores they overlap with the next frames' tracking).
    With `threaded=False` every job runs at once in the caller (deterministic, for tests)."""

    threaded: bool
    max_in_flight: int = 3
    ms: dict[str, list[float]] = field(default_factory=lambda: defaultdict(list))
    _pool: ThreadPoolExecutor | None = None
    _jobs: list[Future] = field(default_factory=list)
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def submit(self, name: str, fn, *args) -> Future:
        def timed():
            t0 = time.perf_counter()
            out = fn(*args)
            with self._lock:
                self.ms[name].append(1e3 * (time.perf_counter() - t0))
            return out

        if not self.threaded:
            f: Future = Future()
            f.set_result(timed())
            return f
        if self._pool is None:
            self._pool = ThreadPoolExecutor(1, thread_name_prefix="endofuse-backend")
        # Back-pressure: never more than max_in_flight jobs queued (bounded memory and latency).
        self._jobs = [j for j in self._jobs if not j.done()]
        while len(self._jobs) >= self.max_in_flight:
            self._jobs.pop(0).result()
        f = self._pool.submit(timed)
        self._jobs.append(f)
        return f

    def drain(self) -> None:
        for j in self._jobs:
            j.result()
        self._jobs = []
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None


def resolve_fusion_scale(cfg: FusionConfig, depth: DepthMap) -> FusionConfig:
    """Fill an automatic voxel size / depth limit from a depth map: the voxel from its median
    depth, the limit 2.5 x that median, or farther to take in 99.9 % of the map (a keyframe's
    own surface is fused whole, even the far background of a single stereo pair), but at most
    4 x the median (beyond it lie the small disparities' long tail of far outliers)."""
    upd: dict[str, float] = {}
    z = depth.depth[np.isfinite(depth.depth)]
    med = float(np.median(z)) if len(z) else 0.05
    if cfg.voxel_size_m is None:
        upd["voxel_size_m"] = med / 70.0
    if cfg.max_depth_m is None:
        far = float(np.percentile(z, 99.9)) if len(z) else 0.0
        upd["max_depth_m"] = max(2.5 * med, min(far, 4.0 * med))
    if upd:
        log.info("fusion scale from the first keyframe (median depth %.4f m): %s", med, upd)
    return cfg.model_copy(update=upd)


def _one(kf: int) -> float:
    return 1.0


def _always(kf: int) -> bool:
    return True


class KeyframeMapper:
    """Keyframe depth jobs, fusion of settled keyframes, re-fusion after loops, the mesh.

    Args:
        fusion: the fusion section of the config (voxel size / depth limit may be automatic).
        threaded: run the jobs on a worker thread (else at once in the caller).
        deterministic: report finished depth at a fixed later keyframe (waiting for it), else
            when it is ready.
        pose: keyframe id -> its T_world_cam now (read on the tracking thread).
        units: keyframe id -> the scale of its map now relative to when it was made.
        fusable: keyframe id -> whether it belongs in the volume now.
        keep: keep a compact copy of every fused keyframe's depth for re-fusion.
        keep_max_mb: the memory budget of those copies (beyond it re-fusion is given up).
    """

    def __init__(
        self,
        fusion: FusionConfig,
        threaded: bool,
        deterministic: bool,
        pose: Callable[[int], np.ndarray],
        units: Callable[[int], float] = _one,
        fusable: Callable[[int], bool] = _always,
        keep: bool = False,
        keep_max_mb: float = 0.0,
    ):
        self.fusion = fusion
        self.deterministic = deterministic
        self.pose, self.units, self.fusable = pose, units, fusable
        self.keep_max_mb = keep_max_mb
        self.backend = Backend(threaded=threaded)
        self.tsdf: TsdfVolume | None = None  # made at the first fusion (its scale from the depth)
        self.pending: list[PendingDepth] = []
        self._fused_unreported: list[PendingDepth] = []
        self.fused_keyframes = 0
        self.kept: dict[int, tuple] | None = {} if keep else None  # id -> compact depth
        self.kept_bytes = 0

    @property
    def stage_ms(self) -> dict[str, list[float]]:
        """Back-end stage name -> milliseconds per job."""
        return self.backend.ms

    def submit(self, name: str, fn, *args) -> Future:
        """Run fn(*args) on the back-end worker, timed as stage `name`."""
        return self.backend.submit(name, fn, *args)

    def add(
        self,
        keyframe: Keyframe,
        depth: Future,
        color: np.ndarray,
        n_keyframes: int,
        units: float = 1.0,
    ) -> None:
        """Queue a keyframe whose depth job was submitted (n_keyframes: keyframes made so far,
        the clock of the deterministic report; units: its map's scale now)."""
        report_at = n_keyframes + DEPTH_REPORT_KEYFRAMES
        self.pending.append(PendingDepth(keyframe, depth, color, units=units, report_at=report_at))

    def is_pending(self, kf: int) -> bool:
        return kf in {p.keyframe.id for p in self.pending}

    def fuse_settled(self, window: set[int], everything: bool = False) -> None:
        """Fuse the queued keyframes not in the optimisation window (every one: everything)."""
        keep = []
        self._fused_unreported = [p for p in self._fused_unreported if not p.reported]
        for p in self.pending:
            if everything or p.keyframe.id not in window:
                k = p.keyframe.id
                args = (p, self.pose(k), self.fusable(k), self.units(k))
                p.fused = self.backend.submit("fusion", self._integrate, *args)
                if not p.reported:
                    self._fused_unreported.append(p)
            else:
                keep.append(p)
        self.pending = keep

    def finished_depth(self, n_keyframes: int) -> tuple[Keyframe | None, DepthMap | None]:
        """The oldest keyframe depth not reported yet that is due: finished (live), or whose
        report keyframe has come (deterministic, waiting for it; n_keyframes: made so far). A
        failed (None) depth is passed over."""
        waiting = sorted(
            (p for p in self.pending + self._fused_unreported if not p.reported),
            key=lambda p: p.keyframe.id,
        )
        for p in waiting:
            due = n_keyframes >= p.report_at if self.deterministic else p.depth.done()
            if due:
                p.reported = True
                if p.depth.result() is not None:
                    return p.keyframe, p.depth.result()
        return None, None

    def finish(self, refuse: bool) -> None:
        """Fuse every keyframe still queued and wait for the worker (once, at the end of a run);
        refuse: fuse every kept keyframe again with its corrected pose (after a loop)."""
        # 1. The keyframes still in the window.
        self.fuse_settled(set(), everything=True)
        self.backend.drain()
        # 2. After a loop closure the keyframes fused earlier are stale: fuse all again.
        if refuse and self.kept:
            self._refuse()

    def _in_units(
        self, depth: DepthMap, units: float, kf: int, now: float | None = None
    ) -> DepthMap:
        """A depth map of keyframe kf computed when its map's scale was `units`, in the scale
        `now` (default: today's, self.units(kf))."""
        f = (self.units(kf) if now is None else now) / units
        return depth if f == 1.0 else replace(depth, depth=depth.depth * np.float32(f))

    def _integrate(
        self, p: PendingDepth, T_world_cam: np.ndarray, fusable: bool, units: float
    ) -> None:
        """Fuse a settled keyframe (if fusable: it belongs in the volume) and keep its depth for
        re-fusion. Its pose, fusable and units (its map's scale) are read on the tracking thread
        when the job is posed, not when the worker gets to it (a loop may have moved the map
        since: the volume would depend on the worker's timing)."""
        if p.depth.result() is None:
            return
        k = p.keyframe.id
        depth = self._in_units(p.depth.result(), p.units, k, now=units)
        if fusable:
            self._fuse(depth, T_world_cam, p.color)
        if self.kept is not None:
            self._keep(k, depth, p.color, units)

    def _fuse(self, depth: DepthMap, T_world_cam: np.ndarray, color: np.ndarray) -> None:
        if self.tsdf is None:
            self.tsdf = TsdfVolume(resolve_fusion_scale(self.fusion, depth))
        self.tsdf.integrate(depth, T_world_cam, color)
        self.fused_keyframes += 1

    def _keep(self, kf_id: int, depth: DepthMap, color: np.ndarray, units: float) -> None:
        """Keep a compact copy of a keyframe's depth (float16 depth, uint8 confidence, colour;
        depth in the map scale `units`) within the memory budget; beyond it re-fusion is given
        up (warned once)."""
        item = (
            depth.depth.astype(np.float16),
            np.round(255 * np.clip(depth.confidence, 0, 1)).astype(np.uint8),
            color,
            depth.K,
            depth.R_cam_depth,
            units,
        )
        self.kept_bytes += sum(a.nbytes for a in item[:3])
        if self.kept_bytes > 2**20 * self.keep_max_mb:
            log.warning(
                "kept keyframe depth exceeds %.0f MB: no re-fusion after loop closures",
                self.keep_max_mb,
            )
            self.kept = None
            return
        self.kept[kf_id] = item

    def kept_depth(self, kf: int) -> DepthMap:
        """A kept keyframe's depth (see _keep), in its map's scale now."""
        d, c, _, K, R, units = self.kept[kf]
        dm = DepthMap(depth=d.astype(np.float32), confidence=c / np.float32(255), K=K,
                      R_cam_depth=R)  # fmt: skip
        return self._in_units(dm, units, kf)

    def _refuse(self) -> None:
        """Fuse every kept keyframe again, from an empty volume, with its corrected pose."""
        t0 = time.perf_counter()
        if self.tsdf is not None:
            self.tsdf.reset()
        self.fused_keyframes = 0
        for k in sorted(self.kept):
            if self.fusable(k):
                self._fuse(self.kept_depth(k), self.pose(k), self.kept[k][2])
        self.backend.ms["refusion"].append(1e3 * (time.perf_counter() - t0))
        log.info(
            "re-fused %d keyframes with loop-corrected poses (%.1f MB kept)",
            self.fused_keyframes, self.kept_bytes / 2**20,
        )  # fmt: skip

    def extract_mesh(self) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """The fused mesh so far: (vertices Nx3 world, triangles Mx3, RGB colours or None)."""
        if self.tsdf is None:
            return np.zeros((0, 3)), np.zeros((0, 3), np.int64), None
        return canonical_mesh(*self.tsdf.extract_mesh())

    def extract_points(self) -> tuple[np.ndarray, np.ndarray | None]:
        """Fused surface points so far: (Nx3 world, Nx3 RGB uint8 or None)."""
        if self.tsdf is None:
            return np.zeros((0, 3)), None
        P, C = self.tsdf.extract_points()
        order = _canonical_order(P, C)
        return P[order], None if C is None else C[order]


def _canonical_order(P: np.ndarray, C: np.ndarray | None) -> np.ndarray:
    """The order sorting points by x, then y, then z (then colour)."""
    keys = [P[:, 2], P[:, 1], P[:, 0]]
    return np.lexsort(keys if C is None else [*C.T[::-1], *keys])


def canonical_mesh(
    V: np.ndarray, F: np.ndarray, C: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """The same mesh in an order that depends only on its geometry: vertices sorted by position
    (see _canonical_order), each triangle started at its lowest vertex (orientation kept), the
    triangles sorted. Open3D's hash map numbers the TSDF blocks in an order that depends on its
    threads' timing, so the same volume is meshed in another order each run.

    Args:
        V: Nx3 vertices. F: Mx3 triangles (indices into V). C: Nx3 vertex colours or None.

    Returns:
        (V, F, C) reordered.
    """
    order = _canonical_order(V, C)
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    G = rank[np.asarray(F, np.int64)].reshape(-1, 3)
    G = np.take_along_axis(G, (np.argmin(G, axis=1)[:, None] + np.arange(3)) % 3, axis=1)
    G = G[np.lexsort(G.T[::-1])]
    return V[order], G, None if C is None else C[order]
