"""MonoEngine: monocular SLAM behind the SlamEngine interface of engine/slam/api.py (step ->
StepResult, finish -> Reconstruction; the Runner drives it).

Per frame: prepare (undistort + resize to the working image, normalise the light) -> KLT tracks ->
(until initialised: two-view initialisation against a reference frame) -> PnP against the map ->
relocalisation when lost -> keyframe? -> the keyframe's tracks aligned with their landmarks' first
views (engine.slam.mono.refine) -> triangulate candidate tracks -> windowed BA (gtsam) ->
place recognition, Sim(3) loop closure -> dense depth of the previous keyframe and TSDF fusion on
the back-end worker of its mapper (engine.slam.mapper.KeyframeMapper, the part the stereo engine
holds too); the windowed BA is solved by engine.slam.mono.ba_worker.BAWorker beside tracking.

Frames: tracking runs in the working image (undistorted pinhole K = self.K, size self.size);
undistortion does not rotate, so the working image's camera is the camera: T_world_rect and
kf_rect_poses are T_world_cam, and a keyframe's T_world_image equals its T_world_cam.
World = the first keyframe's camera; lengths are in the first baseline's unit (|t| = 1) unless a
known scale (the first baseline in metres) is given.

Maps: when relocalisation fails for new_map_after_frames frames, a new map starts (two-view
initialisation again; its first keyframe is its world, an unknown Sim(3) from the old one). The
old keyframes, landmarks and place index stay; the windowed BA and relocalisation use the active
map only, loop detection searches every map, and a loop into another map merges the active map
into it (Sim(3) transform, landmark merge, global BA). kf_map holds each keyframe's map id.
"""

from __future__ import annotations

import logging
import time
from collections import deque
from concurrent.futures import Future
from dataclasses import dataclass

import cv2
import numpy as np

from engine import units
from engine.camera import pose_inverse
from engine.config import Config, MonoConfig
from engine.errors import CalibrationError, FrameError, InputError, TrackingError
from engine.geometry import align
from engine.geometry.matching import mutual_matches
from engine.masks import specular_mask, valid_region_mask
from engine.run_dir import Cameras
from engine.slam import tracking as trk
from engine.slam.api import StepReport, keyframe_cameras
from engine.slam.mapper import KeyframeMapper
from engine.slam.mono import place
from engine.slam.mono.ba import optimise_sim3_graph, windowed_ba
from engine.slam.mono.ba_worker import BAWorker
from engine.slam.mono.init import initialise_two_view, triangulate
from engine.slam.mono.refine import align_to_first_view
from engine.slam.pose_graph import relative_pose
from engine.types import (
    CameraModel,
    DepthMap,
    Frame,
    Keyframe,
    Reconstruction,
    StepResult,
    StereoRig,
    Trajectory,
)

log = logging.getLogger(__name__)


@dataclass
class _KfData:
    """What place recognition and relocalisation keep of a keyframe."""

    uv: np.ndarray  # (N,2) landmark pixels with a descriptor
    ids: np.ndarray  # (N,) landmark ids
    desc: np.ndarray  # (N,32) uint8
    grey: np.ndarray  # the tracking image (loop verification tracks into and out of it)


@dataclass
class _BAJob:
    """A windowed BA being solved beside tracking."""

    future: Future
    kf: int  # the newest keyframe of the window
    window: list[int]
    obs: list
    lms: set[int]
    T_kf_before: np.ndarray  # that keyframe's pose when the problem was posed
    n_loops: int  # loops closed by then (a later loop makes the result stale)
    next_id: int = -1  # the map's next landmark id then (later ones were made since)
    join_at: int = 0  # the step (Engine.steps) a deterministic run applies it at, waiting


class MonoEngine:
    """Monocular SLAM engine (see the module docstring).

    Args:
        cfg: the whole config (uses tracking, keyframes, mono_depth, fusion, run).
        calibration: the camera (a StereoRig's left camera is used).
        mask: optional uint8 valid-region mask of the raw image (255 valid).
        mono: monocular settings (default: cfg.mono).
        known_scale: length of the first baseline in metres (None: the baseline is the unit).
    """

    def __init__(
        self,
        cfg: Config,
        calibration: CameraModel | StereoRig,
        mask: np.ndarray | None = None,
        mono: MonoConfig | None = None,
        known_scale: float | None = None,
    ):
        cam = calibration.left if isinstance(calibration, StereoRig) else calibration
        if not isinstance(cam, CameraModel):
            raise InputError("mono mode needs a camera calibration (K, D, image size)")
        self.cfg = cfg
        self.mode = "mono"
        self.mcfg = mono or cfg.mono
        self.cam = cam
        self.known_scale = known_scale if known_scale is not None else self.mcfg.known_scale_m
        # Without a known scale nothing in a monocular run is metric (engine/units.py).
        self.length_unit = units.METRES if self.known_scale is not None else units.ARBITRARY
        # Working image: undistorted pinhole, longest side <= max_width.
        s = min(1.0, self.mcfg.max_width / max(cam.width, cam.height))
        w, h = int(round(cam.width * s)), int(round(cam.height * s))
        self.K = cam.K.copy()
        self.K[:2] *= s
        self.K[0, 1] = 0.0
        self.size = (w, h)
        self.work_scale = s
        if cam.model == "fisheye":
            self._maps = cv2.fisheye.initUndistortRectifyMap(
                cam.K, cam.D, np.eye(3), self.K, self.size, cv2.CV_16SC2
            )
        else:
            self._maps = cv2.initUndistortRectifyMap(
                cam.K, cam.D, None, self.K, self.size, cv2.CV_16SC2
            )
        self.mask = None if mask is None else self._warp(mask, nearest=True)
        # Tracking state: the local map, the current pose, keyframe poses and frame records.
        self.scene_depth = 1.0  # median depth of the tracked landmarks, map units
        self.map = trk.LocalMap.empty()
        self.prev_grey: np.ndarray | None = None
        self.T_world_rect = np.eye(4)  # the working camera's pose (world = first keyframe)
        self.velocity = np.eye(4)  # T_prev_curr of the last step (constant-velocity guess)
        self.kf_times: dict[int, float] = {}  # keyframe id -> timestamp
        self.kf_rect_poses: dict[int, np.ndarray] = {}  # keyframe id -> T_world_cam
        self.frame_refs: list[tuple[float, int, np.ndarray]] = []  # (t, kf id, T_kf_frame)
        # Deterministic: the workers' results are taken at fixed frames (waiting when late), so
        # a recording gives the same outputs whatever the load; else when ready (live sources).
        self.deterministic = cfg.run.deterministic
        self.steps = 0  # frames stepped so far (the clock of those fixed frames)
        self.last_kf: int | None = None
        self.n_at_kf = 0
        self.frames_since_kf = 0
        self.tracking_losses = 0
        self.report = StepReport(self)  # builds the StepResults and Reconstructions
        # Monocular state.
        self.initialised = False
        self._black = 0
        self._init: dict | None = None  # reference frame of the initialisation
        self._pre_init: list[tuple[float, np.ndarray, np.ndarray]] = []
        self._emit: Keyframe | None = None  # a keyframe to report at the next step
        self.cand_uv = np.zeros((0, 2), np.float32)  # candidate tracks (no 3-D yet)
        self.cand_kf = np.zeros(0, np.int64)
        self.cand_uv0 = np.zeros((0, 2), np.float32)
        self.obs: dict[int, dict[int, tuple[float, float]]] = {}  # landmark -> kf -> (u, v)
        self.kf_obs: dict[int, set[int]] = {}  # kf -> landmarks it observes
        self.kf_data: dict[int, _KfData] = {}
        self.kf_images: deque[tuple[int, np.ndarray]] = deque(maxlen=self.mcfg.depth_neighbours + 2)
        self.kf_frames: dict[int, Frame] = {}
        self.orb = cv2.ORB_create(nfeatures=1)
        self.places = place.PlaceIndex(place.Vocabulary(self.mcfg.vocabulary_words))
        self.loops: list[dict] = []
        self.relocalisations = 0
        self.lost = False
        self._lost_frames = 0
        self.kf_map: dict[int, int] = {}  # keyframe -> map id
        self.active_map = 0
        self.merges: list[dict] = []
        self._last_loop_kf = -(10**9)
        # Per recorded frame (parallel to frame_refs): a neighbouring keyframe of its keyframe and
        # their distance then. The windowed BA and loops rescale the map after frames are
        # recorded; a frame's translation from its keyframe follows that keyframe's baseline.
        self._frame_base: list[tuple[int, float]] = []
        self._kf_scale: dict[int, float] = {}  # keyframe -> product of the Sim(3) scales applied
        # Dense depth and fusion beside tracking. Compact keyframe depth is kept for re-fusion
        # with the corrected poses after a loop, and for the keyframes of a new map, fused once
        # it merges into the first one.
        mc = self.mcfg
        self.mapper = KeyframeMapper(
            cfg.fusion,
            threaded=cfg.run.async_backend,
            deterministic=self.deterministic,
            pose=self._keyframe_pose,
            units=self._units,
            fusable=self._fusable,
            keep=mc.loop_closure and mc.dense_depth and cfg.loop.reintegrate,
            keep_max_mb=cfg.loop.reintegrate_max_mb,
        )
        # Windowed BA beside tracking (a child process: gtsam holds the GIL while it solves).
        in_process = not (self.mcfg.ba_process and cfg.run.async_backend)
        self.ba_worker = BAWorker(in_process=in_process)
        self.ba_worker.start()  # the child imports gtsam while the map initialises
        self._ba_job: _BAJob | None = None
        self._ba_due = False
        self.ba_solves = 0

    # ------------------------------------------------------------------ preparation

    def _warp(self, image: np.ndarray, nearest: bool = False) -> np.ndarray:
        interp = cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR
        return cv2.remap(image, self._maps[0], self._maps[1], interp)

    def _track_image(self, grey: np.ndarray) -> np.ndarray:
        """The image KLT runs on: grey, or with its local mean removed (a light moving with the
        scope changes the local brightness, not the texture)."""
        if not self.mcfg.normalise:
            return grey
        # The local mean, a wide Gaussian, is taken at a quarter of the size (16x fewer pixels;
        # it differs from the full-size blur by ~0.3 grey levels).
        h, w = grey.shape
        f = 4 if self.mcfg.normalise_sigma_px >= 8 else 1
        small = cv2.resize(grey, (w // f, h // f), interpolation=cv2.INTER_AREA)
        blur = cv2.GaussianBlur(small, (0, 0), self.mcfg.normalise_sigma_px / f)
        blur = cv2.resize(blur, (w, h), interpolation=cv2.INTER_LINEAR)
        return cv2.addWeighted(grey, 2.0, blur, -2.0, 128.0)

    def _feature_mask(self, image: np.ndarray) -> np.ndarray:
        m = 255 - specular_mask(image, threshold=self.cfg.tracking.specular_threshold)
        if self.mask is not None:
            m = cv2.bitwise_and(m, self.mask)
        return m

    def _detect(self, grey: np.ndarray, image: np.ndarray, existing: np.ndarray, n: int):
        tc = self.cfg.tracking.model_copy(update={"min_distance_px": self.mcfg.min_distance_px})
        return trk.detect_features(grey, self._feature_mask(image), existing, n, tc)

    # ------------------------------------------------------------------ the step

    def step(self, frame: Frame) -> StepResult:
        """Process one frame. Returns the pose and what this step produced."""
        timings: dict[str, float] = {}
        t0 = time.perf_counter()
        # 1. Prepare: check the size, undistort and resize, grey and normalised images.
        if frame.image.shape[1] != self.cam.width or frame.image.shape[0] != self.cam.height:
            raise FrameError(
                f"image is {frame.image.shape[1]}x{frame.image.shape[0]}, the calibration "
                f"expects {self.cam.width}x{self.cam.height}",
                frame=frame.index,
            )
        image = self._warp(frame.image)
        if self.mask is None and self.cfg.tracking.auto_mask:
            lit = valid_region_mask(image)
            self.mask = lit if lit.any() else None  # a black frame: the next lit one is asked
        grey = self._track_image(trk.to_grey(image))
        t1 = time.perf_counter()
        timings["prepare"] = 1e3 * (t1 - t0)
        keyframe = kf_poses = None
        tracked = False
        n_inl = 0
        if not self.initialised:
            # 2a. Initialisation: track from a reference frame until two views triangulate.
            keyframe, kf_poses = self._initialise(frame, image, grey)
            tracked = self.initialised
        else:
            # 2b. A BA solved beside tracking is applied (deterministic: at its join frame,
            # waiting for it; else when ready); track landmarks and candidates (KLT), pose by
            # PnP, relocalise when lost.
            self._ba_collect(wait=False, timings=timings)
            tracked, n_inl = self._track(frame, image, grey)
            if self._emit is not None:
                keyframe, self._emit = self._emit, None
                kf_poses = {k: self.kf_rect_poses[k] for k in self.kf_times}
            elif tracked:
                # 3. Keyframe decision by overlap, parallax and interval.
                self.frames_since_kf += 1
                if self._keyframe_due():
                    keyframe, kf_poses = self._make_keyframe(frame, image, grey, timings)
        t2 = time.perf_counter()
        timings["track"] = 1e3 * (t2 - t1) - sum(
            timings.get(k, 0.0) for k in ("ba", "ba_wait", "loop", "backend_submit")
        )
        # 4. Frame bookkeeping (lost frames have no pose), finished depth, the StepResult.
        self.steps += 1
        if self.initialised and tracked:
            self._frame_base.append(self._baseline(self.last_kf))
            T_kf_frame = relative_pose(self.kf_rect_poses[self.last_kf], self.T_world_rect)
            self.frame_refs.append((frame.timestamp, self.last_kf, T_kf_frame))
        self.prev_grey = grey
        T = self.T_world_rect.copy()  # the working image's camera is the camera
        return self.report.step_result(
            frame,
            T_world_cam=T,
            T_world_image=T,
            tracked=tracked,
            keyframe=keyframe,
            image=image,
            n_inliers=n_inl,
            keyframe_poses=kf_poses,
            timings=timings,
            t0=t0,
        )

    def _keyframe_due(self) -> bool:
        """Whether the current frame becomes a keyframe (overlap, parallax relative to the scene
        depth, interval)."""
        T_kf_curr = relative_pose(self.kf_rect_poses[self.last_kf], self.T_world_rect)
        return trk.need_keyframe(
            T_kf_curr,
            len(self.map.track_ids),
            self.n_at_kf,
            self.frames_since_kf,
            self.cfg.keyframes,
            self.scene_depth,
        )

    # ------------------------------------------------------------------ initialisation

    def _initialise(self, frame: Frame, image: np.ndarray, grey: np.ndarray):
        mc = self.mcfg
        st = self._init
        if st is not None:
            uv, ok = trk.track_klt(self.prev_grey, grey, st["uv"], self.cfg.tracking)
            st["uv"], st["uv0"] = uv[ok], st["uv0"][ok]
            st["frames"] = [(t, u[ok]) for t, u in st["frames"]]
            st["frames"].append((frame.timestamp, st["uv"].copy()))
        if st is None or len(st["uv"]) < 1.5 * mc.init_min_inliers:
            # A new reference frame (the first, or the old one lost too many tracks).
            uv0 = self._detect(grey, image, np.zeros((0, 2), np.float32), mc.max_features)
            if len(uv0) < 8:
                self._black += 1
                if self._black >= self.cfg.tracking.max_black_frames and not self.kf_times:
                    raise trk.no_features_error(self._black, frame.index)
                self._init = None
                return None, None
            self._black = 0
            self._init = {
                "frame": frame,
                "image": image,
                "grey": grey,
                "uv0": uv0,
                "uv": uv0.copy(),
                "frames": [(frame.timestamp, uv0.copy())],
            }
            return None, None
        flow = float(np.median(np.linalg.norm(st["uv"] - st["uv0"], axis=1)))
        if flow < mc.init_min_flow_px:
            return None, None

        def two_view(uv: np.ndarray):
            try:
                return initialise_two_view(
                    st["uv0"],
                    uv,
                    self.K,
                    mc.init_min_parallax_deg,
                    mc.init_min_inliers,
                    scale=self.known_scale or 1.0,
                )
            except TrackingError as e:
                log.debug("frame %d: %s", frame.index, e)
                return None

        uv = st["uv"]
        tv = two_view(uv)
        if tv is not None and mc.align_first_view:
            # The two views measured against the reference patches (the tracks restart there),
            # once the tracked pixels pass (most attempts fail on parallax: no alignment spent).
            first = [(-1, q) for q in st["uv0"]]
            uv, good = self._align(first, uv, grey, {-1: st["grey"]})
            if self._drop_unaligned(good, first):
                st["uv"], st["uv0"], uv = st["uv"][good], st["uv0"][good], uv[good]
                st["frames"] = [(t, u[good]) for t, u in st["frames"]]
            tv = two_view(uv)
        if tv is None:
            return None, None
        st["uv"] = uv
        st["frames"][-1] = (frame.timestamp, uv.copy())
        return self._start_map(frame, image, grey, tv)

    def _start_map(self, frame: Frame, image: np.ndarray, grey: np.ndarray, tv):
        st = self._init
        # 1. Two keyframes (the reference with the identity pose: the map's world) and the
        # triangulated landmarks.
        k0 = len(self.kf_times)
        k1 = k0 + 1
        T0, T1 = np.eye(4), pose_inverse(tv.T_1_0)
        ids = self.map.add(tv.points0, st["uv"][tv.inliers])
        for k, T, f, uvk in ((k0, T0, st["frame"], st["uv0"]), (k1, T1, frame, st["uv"])):
            self.kf_map[k] = self.active_map
            self.kf_rect_poses[k] = T
            self.kf_times[k] = f.timestamp
            self.kf_obs[k] = set()
            for j, (u, v) in zip(ids, uvk[tv.inliers], strict=True):
                self._observe(k, int(j), float(u), float(v))
        # 2. Bundle-adjust the points (both poses held: they fix the gauge and the scale).
        self._ba(k1, window=[k0, k1])
        self.T_world_rect = self.kf_rect_poses[k1].copy()
        # 3. Poses of the frames between the two keyframes by PnP on the new landmarks.
        self.frame_refs.append((st["frame"].timestamp, k0, np.eye(4)))
        P = self.map.world_points(ids)
        for t, uv in st["frames"][1:-1]:
            T, _ = trk.solve_pnp(P, uv[tv.inliers], self.K, self.T_world_rect, self.cfg.tracking)
            self.frame_refs.append((t, k0, T0 if T is None else T))
        self._frame_base += [self._baseline(k0)] * (len(st["frames"]) - 1)
        self.initialised = True
        self.last_kf = k1
        self._init = None
        # 4. Keyframe records: images, descriptors, dense depth; report KF 0 now and KF 1 next.
        self._keyframe_record(k0, st["grey"], st["image"], st["frame"], st["uv0"][tv.inliers], ids)
        self._keyframe_record(k1, grey, image, frame)
        self.places.add(k0, self.kf_data[k0].desc)
        self.places.add(k1, self.kf_data[k1].desc)
        self.n_at_kf = len(self.map.track_ids)
        self.frames_since_kf = 0
        self._add_candidates(grey, image, k1)
        self._emit = _keyframe(k1, frame, self.kf_rect_poses[k1], image)
        kf0 = _keyframe(k0, st["frame"], self.kf_rect_poses[k0], st["image"])
        log.info(
            "map %d initialised at frame %d with %d landmarks",
            self.active_map, frame.index, len(ids),
        )  # fmt: skip
        return kf0, {k0: self.kf_rect_poses[k0], k1: self.kf_rect_poses[k1]}

    def _new_map(self, frame: Frame) -> None:
        """Start a new map after a loss relocalisation could not recover: the BA in flight is
        applied to the old map, the next frames initialise a new map (two-view), the old
        keyframes, landmarks and place index are kept."""
        while self._ba_job is not None:
            self._ba_collect(wait=True)
        self.active_map = max(self.kf_map.values(), default=0) + 1
        self.initialised = False
        self.lost = False
        self._lost_frames = 0
        self._black = 0
        self._init = None
        self.velocity = np.eye(4)
        log.warning("frame %d: lost for good, map %d starts", frame.index, self.active_map)

    def _map_keyframes(self, map_id: int) -> list[int]:
        """The keyframes of a map, oldest first."""
        return sorted(k for k, m in self.kf_map.items() if m == map_id)

    # ------------------------------------------------------------------ tracking

    def _track(self, frame: Frame, image: np.ndarray, grey: np.ndarray) -> tuple[bool, int]:
        tc = self.cfg.tracking
        guess = self.T_world_rect @ self.velocity
        n_lm = len(self.map.track_ids)
        uv_all = np.vstack([self.map.track_uv, self.cand_uv]).astype(np.float32)
        uv, ok = trk.track_klt(self.prev_grey, grey, uv_all, tc)
        self.map.keep_tracks(uv[:n_lm], ok[:n_lm])
        keep_c = ok[n_lm:]
        self.cand_uv, self.cand_kf = uv[n_lm:][keep_c], self.cand_kf[keep_c]
        self.cand_uv0 = self.cand_uv0[keep_c]
        T = None
        inl = np.zeros(0, bool)
        if not self.lost:
            T, inl = trk.solve_pnp(
                self.map.world_points(self.map.track_ids), self.map.track_uv, self.K, guess, tc
            )
        if T is None:
            # Lost: relocalise against the keyframe database.
            if not self.lost:
                self.tracking_losses += 1
                log.warning("tracking lost at frame %d", frame.index)
            self.lost = True
            T = self._relocalise(frame, grey)
            if T is None:
                self.map.keep_tracks(self.map.track_uv, np.zeros(len(self.map.track_ids), bool))
                self.cand_uv = np.zeros((0, 2), np.float32)
                self.cand_kf = np.zeros(0, np.int64)
                self.cand_uv0 = np.zeros((0, 2), np.float32)
                self.velocity = np.eye(4)
                self._lost_frames += 1
                if 0 < self.mcfg.new_map_after_frames <= self._lost_frames:
                    self._new_map(frame)
                return False, 0
            self.lost = False
            self._lost_frames = 0
            self.velocity = np.eye(4)
            self.T_world_rect = T
            return True, len(self.map.track_ids)
        self.map.keep_tracks(self.map.track_uv, inl)
        self.velocity = pose_inverse(self.T_world_rect) @ T
        self.T_world_rect = T
        z = (self.map.world_points(self.map.track_ids) - T[:3, 3]) @ T[:3, :3]
        if len(z):
            self.scene_depth = float(np.median(z[:, 2]))
        return True, int(inl.sum())

    def _relocalise(self, frame: Frame, grey: np.ndarray) -> np.ndarray | None:
        """Pose from the best-matching keyframes' landmarks (bag of words, then PnP)."""
        mc = self.mcfg
        uv = self._detect(grey, grey, np.zeros((0, 2), np.float32), 800)
        desc, got = place.orb_at(grey, uv, self.orb)
        uv = uv[got]
        if len(desc) < mc.reloc_min_inliers:
            return None
        mine = set(self._map_keyframes(self.active_map))
        cands = [c for c in self.places.query(desc) if c[0] in mine][:3]
        if not cands:
            cands = [(k, 0.0) for k in sorted(mine & set(self.kf_data))[-3:]]
        for k, _ in cands:
            d = self.kf_data[k]
            m = mutual_matches(desc, d.desc, ratio_both_ways=False)
            live = np.array([int(d.ids[j]) in self.map.positions for j in m[:, 1]], bool)
            m = m[live] if len(m) else m
            if len(m) < mc.reloc_min_inliers:
                continue
            P = self.map.world_points(d.ids[m[:, 1]])
            T, inl = trk.solve_pnp(P, uv[m[:, 0]], self.K, self.kf_rect_poses[k], self.cfg.tracking)
            if T is None or inl.sum() < mc.reloc_min_inliers:
                continue
            # Re-seed the tracks with the inlier matches.
            self.map.track_uv = uv[m[inl, 0]].astype(np.float32)
            self.map.track_ids = d.ids[m[inl, 1]].astype(np.int64)
            self.relocalisations += 1
            log.info("relocalised at frame %d against keyframe %d", frame.index, k)
            return T
        return None

    # ------------------------------------------------------------------ keyframes

    def _observe(self, kf: int, lm: int, u: float, v: float) -> None:
        self.obs.setdefault(lm, {})[kf] = (u, v)
        self.kf_obs.setdefault(kf, set()).add(lm)

    def _add_candidates(self, grey: np.ndarray, image: np.ndarray, kf: int) -> None:
        existing = np.vstack([self.map.track_uv, self.cand_uv]).astype(np.float32)
        n = self.mcfg.max_features - len(existing)
        new = self._detect(grey, image, existing, n)
        self.cand_uv = np.vstack([self.cand_uv, new]).astype(np.float32)
        self.cand_uv0 = np.vstack([self.cand_uv0, new]).astype(np.float32)
        self.cand_kf = np.concatenate([self.cand_kf, np.full(len(new), kf, np.int64)])

    def _keyframe_record(
        self,
        kf: int,
        grey: np.ndarray,
        image: np.ndarray,
        frame: Frame,
        uv: np.ndarray | None = None,
        ids: np.ndarray | None = None,
    ):
        """Descriptors for place recognition, the image for dense depth and loop verification.
        uv, ids: the keyframe's landmark pixels and ids (default: the current tracks)."""
        if uv is None or ids is None:
            uv, ids = self.map.track_uv, self.map.track_ids
        desc, got = place.orb_at(grey, uv, self.orb)
        self.kf_data[kf] = _KfData(uv[got].astype(np.float64), ids[got].copy(), desc, grey)
        self.kf_images.append((kf, image))
        self.kf_frames[kf] = frame

    def _make_keyframe(
        self, frame: Frame, image: np.ndarray, grey: np.ndarray, timings: dict[str, float]
    ):
        mc = self.mcfg
        t0 = time.perf_counter()
        kf = len(self.kf_times)
        self.kf_map[kf] = self.active_map
        self.kf_rect_poses[kf] = self.T_world_rect.copy()
        self.kf_times[kf] = frame.timestamp
        # 1. Observations of the tracked landmarks, aligned with their first view (the tracks
        # restart there).
        if mc.align_first_view:
            first = [self._first_view(int(j), kf) for j in self.map.track_ids]
            self.map.track_uv, good = self._align(first, self.map.track_uv, grey)
            if self._drop_unaligned(good, first):
                self.map.keep_tracks(self.map.track_uv, good | np.array([f is None for f in first]))
        for j, (u, v) in zip(self.map.track_ids, self.map.track_uv, strict=True):
            self._observe(kf, int(j), float(u), float(v))
        # 2. Candidates with enough parallax become landmarks (aligned with their first view).
        if mc.align_first_view and len(self.cand_uv):
            first = list(zip(self.cand_kf.tolist(), self.cand_uv0, strict=True))
            self.cand_uv, good = self._align(first, self.cand_uv, grey)
            if self._drop_unaligned(good, first):
                self.cand_uv, self.cand_uv0 = self.cand_uv[good], self.cand_uv0[good]
                self.cand_kf = self.cand_kf[good]
        self._triangulate_candidates(kf)
        # 3. Windowed bundle adjustment, solved beside tracking (or now when in process).
        t1 = time.perf_counter()
        self._ba_start(kf)
        timings["ba"] = 1e3 * (time.perf_counter() - t1)
        # 4. New candidates, descriptors, the place index; loop closure.
        self._add_candidates(grey, image, kf)
        self._keyframe_record(kf, grey, image, frame)
        t2 = time.perf_counter()
        if mc.loop_closure:
            self._close_loop(kf)
        self.places.add(kf, self.kf_data[kf].desc)
        timings["loop"] = 1e3 * (time.perf_counter() - t2)
        self.last_kf = kf
        self.n_at_kf = len(self.map.track_ids)
        self.frames_since_kf = 0
        # 5. Dense depth of the previous keyframe (its neighbours on both sides now exist).
        t3 = time.perf_counter()
        self._submit_depth(kf - 1)
        window = set(sorted(self.kf_times)[-mc.window_keyframes :])
        self.mapper.fuse_settled(window)
        timings["backend_submit"] = 1e3 * (time.perf_counter() - t3)
        log.debug("keyframe %d: %.1f ms", kf, 1e3 * (time.perf_counter() - t0))
        keyframe = _keyframe(kf, frame, self.T_world_rect, image)
        return keyframe, {k: self.kf_rect_poses[k] for k in sorted(window)}

    def _first_view(self, j: int, kf: int) -> tuple[int, tuple[float, float]] | None:
        """Landmark j's first observation before keyframe kf: (keyframe, pixel), or None."""
        ks = [k for k in self.obs.get(j, {}) if k < kf and k in self.kf_data]
        if not ks:
            return None
        k = min(ks)
        return k, self.obs[j][k]

    def _align(
        self, first: list, uv: np.ndarray, grey: np.ndarray, images: dict | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Tracked pixels aligned with their first views (affine patch alignment, see
        engine.slam.mono.refine); a point that does not converge, moves too far or matches badly
        keeps its tracked pixel and is flagged (see _drop_unaligned).

        Args:
            first: per point (first keyframe, its pixel there) or None. uv: Nx2 tracked pixels.
            grey: the current tracking image. images: the first views' tracking images by key
                (default: the keyframes').

        Returns:
            (Nx2 float32 pixels, N bool: aligned).
        """
        mc = self.mcfg
        out = np.asarray(uv, np.float32).copy()
        aligned = np.zeros(len(out), bool)
        groups: dict[int, list[int]] = {}
        for i, f in enumerate(first):
            if f is not None:
                groups.setdefault(f[0], []).append(i)
        for k, idx in groups.items():
            src = np.array([first[i][1] for i in idx], np.float64)
            ref = images[k] if images is not None else self.kf_data[k].grey
            got, ok, rms = align_to_first_view(ref, grey, src, out[idx], half=mc.align_half_px)
            move = np.linalg.norm(got - out[idx], axis=1)
            good = ok & (move < mc.align_max_move_px) & (rms < mc.align_max_rms)
            out[np.asarray(idx)[good]] = got[good]
            aligned[np.asarray(idx)[good]] = True
        return out, aligned

    def _drop_unaligned(self, aligned: np.ndarray, first: list) -> bool:
        """Whether the points that did not align are dropped: when most of those with a first
        view did (the images follow the patch model, so a failure marks a bad track; on images
        that mostly do not, e.g. moving highlights, every track stays)."""
        n = sum(f is not None for f in first)
        return n > 0 and aligned.sum() >= self.mcfg.align_drop_share * n

    def _triangulate_candidates(self, kf: int) -> None:
        mc = self.mcfg
        if not len(self.cand_uv):
            return
        T_ck = pose_inverse(self.kf_rect_poses[kf])
        accept = np.zeros(len(self.cand_uv), bool)
        pts = np.zeros((len(self.cand_uv), 3))
        for k0 in np.unique(self.cand_kf):
            sel = np.flatnonzero(self.cand_kf == k0)
            T_c0 = pose_inverse(self.kf_rect_poses[int(k0)])
            X, par, ok = triangulate(T_c0, T_ck, self.cand_uv0[sel], self.cand_uv[sel], self.K)
            good = ok & (par >= mc.tri_min_parallax_deg)
            accept[sel] = good
            pts[sel] = X
        idx = np.flatnonzero(accept)
        ids = self.map.add(pts[idx], self.cand_uv[idx])
        for j, i in zip(ids, idx, strict=True):
            self._observe(int(self.cand_kf[i]), int(j), *map(float, self.cand_uv0[i]))
            self._observe(kf, int(j), *map(float, self.cand_uv[i]))
        # Candidates too old to triangulate are dropped; the rest keep waiting.
        stay = ~accept & (self.cand_kf > kf - 4)
        self.cand_uv, self.cand_uv0 = self.cand_uv[stay], self.cand_uv0[stay]
        self.cand_kf = self.cand_kf[stay]

    def _ba(self, kf: int, window: list[int] | None = None, iterations: int | None = None) -> None:
        """Windowed BA over the newest keyframes (or the given window), solved now; older
        observers and the oldest of the window are held. Outlier observations are removed,
        landmarks left with one view forgotten."""
        problem, window, obs, lms = self._ba_problem(window, iterations)
        self._ba_apply(kf, window, obs, lms, windowed_ba(**problem))

    def _ba_problem(self, window: list[int] | None, iterations: int | None):
        """The windowed BA problem (windowed_ba's arguments) and what applying it needs."""
        mc = self.mcfg
        window = window or self._map_keyframes(self.active_map)[-mc.window_keyframes :]
        lms = set().union(*(self.kf_obs.get(k, set()) for k in window))
        lms &= set(self.map.positions)
        obs = [(k, j, u, v) for j in lms for k, (u, v) in self.obs[j].items()]
        kfs = {k for k, _, _, _ in obs} | set(window)
        problem = {
            "poses": {k: self.kf_rect_poses[k] for k in kfs},
            "points": {j: self.map.positions[j] for j in lms},
            "obs": obs,
            "K": self.K,
            "fixed": (kfs - set(window)) | set(window[: mc.fixed_keyframes]),
            "iterations": iterations or mc.ba_iterations,
            "pixel_sigma": mc.pixel_sigma,
            "huber_k": mc.huber_k,
            "outlier_px": mc.outlier_px,
        }
        return problem, window, obs, lms

    def _ba_apply(self, kf: int, window: list[int], obs: list, lms: set[int], result) -> None:
        poses, points, inl = result
        for k in window:
            self.kf_rect_poses[k] = poses[k]
        self.map.positions.update({j: p for j, p in points.items() if j in self.map.positions})
        # Remove outliers; forget landmarks with fewer than two views left; tracks whose
        # observation in the newest keyframe was an outlier stop.
        bad_now = set()
        for (k, j, _, _), good in zip(obs, inl, strict=True):
            if not good and k in self.obs.get(j, {}):
                del self.obs[j][k]
                self.kf_obs[k].discard(j)
                if k == kf and kf in window:
                    bad_now.add(j)
        dead = {j for j in lms if len(self.obs.get(j, {})) < 2}
        stop = dead | bad_now
        self.map.keep_tracks(
            self.map.track_uv, np.array([int(j) not in stop for j in self.map.track_ids], bool)
        )
        for j in dead:
            self.map.positions.pop(j, None)
            for k in self.obs.pop(j, {}):
                self.kf_obs[k].discard(j)

    def _ba_start(self, kf: int) -> None:
        """Pose the windowed BA of a new keyframe to the worker; if one is still being solved,
        the next one is posed as soon as it is in (tracking never waits for a BA)."""
        if self._ba_job is not None:
            self._ba_collect(wait=False)
            if self._ba_job is not None:
                self._ba_due = True
                return
        problem, window, obs, lms = self._ba_problem(None, None)
        fut = self.ba_worker.submit(problem)
        T = self.kf_rect_poses[kf].copy()
        self._ba_job = _BAJob(
            fut, kf, window, obs, lms, T, len(self.loops), self.map.next_id, self._join_at(problem)
        )
        self._ba_collect(wait=False)  # solved already when in process

    def _join_at(self, problem: dict) -> int:
        """The step a deterministic run applies a BA posed now at: ba_join_frames later, at most
        ba_join_max_s of the recording (0 in process: solved already), more for a bigger problem
        (the BA after a loop) in proportion to its keyframes x iterations over a windowed BA's."""
        if self.ba_worker.in_process:
            return self.steps
        mc = self.mcfg
        work = len(problem["poses"]) * problem["iterations"]
        scale = max(1.0, work / (2 * mc.window_keyframes * mc.ba_iterations))
        frames = mc.ba_join_frames
        # The recording's frame interval (recorded timestamps: the same in every run).
        dt = np.diff([t for t, _, _ in self.frame_refs[-5:]])
        if len(dt) and np.median(dt) > 0:
            frames = min(frames, int(np.ceil(mc.ba_join_max_s / np.median(dt) - 1e-6)))
        return self.steps + int(np.ceil(frames * scale))

    def _ba_discard(self) -> None:
        """Drop the BA being solved (posed before a loop correction moved the map)."""
        job, self._ba_job = self._ba_job, None
        self._ba_due = False
        if job is not None:
            try:
                job.future.result()
            except RuntimeError:
                pass

    def _ba_collect(self, wait: bool, timings: dict[str, float] | None = None) -> None:
        """Apply a BA that is due (wait: now, waiting for it; else deterministic: at its join
        step, waiting; live: when finished): the window's keyframes and landmarks take the
        solution, the keyframes made since and the current pose follow the newest keyframe's
        correction. timings: gets "ba_wait", the ms tracking waited for it."""
        job = self._ba_job
        if job is None:
            return
        due = self.steps >= job.join_at if self.deterministic else job.future.done()
        if not (wait or due):
            return
        self._ba_job = None
        t0 = time.perf_counter()
        try:
            result = job.future.result()
        except RuntimeError as e:
            log.warning("windowed BA at keyframe %d failed (%s): estimates kept", job.kf, e)
            result = None
        if timings is not None:
            timings["ba_wait"] = 1e3 * (time.perf_counter() - t0)
        if result is not None and len(self.loops) == job.n_loops:
            D = result[0][job.kf] @ pose_inverse(job.T_kf_before)
            m = self.kf_map[job.kf]
            for k in self.kf_times:
                if k > job.kf and self.kf_map[k] == m:
                    self.kf_rect_poses[k] = D @ self.kf_rect_poses[k]
            if self.active_map == m:
                self.T_world_rect = D @ self.T_world_rect
            # Landmarks triangulated since (from those keyframes) move with them: left behind,
            # the next frames' PnP would mix the two worlds and their poses relative to the
            # newest keyframe would be off by the correction (mm when an early map rescales).
            for j in range(job.next_id, self.map.next_id):
                X, ks = self.map.positions.get(j), self.obs.get(j)
                if X is not None and self.kf_map.get(min(ks) if ks else self.last_kf) == m:
                    self.map.positions[j] = D[:3, :3] @ X + D[:3, 3]
            self._ba_apply(job.kf, job.window, job.obs, job.lms, result)
            self.ba_solves += 1
        if self._ba_due and self.last_kf is not None:
            self._ba_due = False
            self._ba_start(self.last_kf)

    # ------------------------------------------------------------------ loop closure

    def _close_loop(self, kf: int) -> None:
        """Detect a loop with an old keyframe (bag of words), verify it geometrically (Sim(3)
        from descriptor matches, then a projection-guided search and a refit), correct it."""
        mc = self.mcfg
        if kf - self._last_loop_kf < mc.loop_cooldown_keyframes:
            return
        cur = self.kf_data[kf]
        # Keyframes sharing many landmarks with this one are already joined by the BA.
        mine = self.kf_obs.get(kf, set())
        covisible = {
            k for k, lms in self.kf_obs.items() if len(lms & mine) > mc.loop_covisible * len(mine)
        }
        # Recent keyframes of the same map are too; those of other maps are all candidates.
        recent = range(kf - mc.loop_min_gap_keyframes, kf + 1)
        exclude = covisible | {k for k in recent if self.kf_map.get(k) == self.active_map}
        words = [
            (c, s) for c, s in self.places.query(cur.desc, exclude)[: mc.loop_candidates]
            if s >= mc.loop_min_score
        ]  # fmt: skip
        # Every candidate's Sim(3) from descriptor matches (cheap), then the guided search (the
        # expensive part) on the best of them by RANSAC inliers until one is accepted.
        fits = []
        for cand, score in words + self._nearby_keyframes(kf, exclude - {c for c, _ in words}):
            fit = self._loop_sim3(kf, cand)
            if fit is not None:
                fits.append((fit[1], cand, score, fit[0]))
        best = None
        for n_ransac, cand, score, S in sorted(fits, key=lambda f: -f[0])[: mc.loop_guided_tries]:
            found = self._verify_loop(kf, cand, S, n_ransac)
            if found is not None:
                best = dict(found, candidate=cand, score=score)
                break
        if best is None:
            return
        other = self.kf_map[best["candidate"]]
        merge = other != self.active_map
        if merge:
            self._merge_map(kf, best["candidate"], best["S"], best["old"], best["new"])
        else:
            self._apply_loop(kf, best["candidate"], best["S"], best["old"], best["new"])
        self.loops.append(
            {k: best[k] for k in ("candidate", "score", "inliers", "ransac_inliers", "S")}
            | {"keyframe": kf, "merge": merge}
        )
        self._last_loop_kf = kf
        log.info(
            "loop closed: keyframe %d -> %d (score %.2f, %d RANSAC, %d guided inliers)",
            kf, best["candidate"], best["score"], best["ransac_inliers"], best["inliers"],
        )  # fmt: skip

    def _nearby_keyframes(self, kf: int, exclude: set[int]) -> list[tuple[int, float]]:
        """Old keyframes close to this one by the current estimates (drift is small against the
        scene depth): the centre within loop_near_depth scene depths, the optical axes within
        loop_near_deg. They complement the bag of words on repetitive texture.

        Returns:
            [(keyframe id, score 0)], nearest first, at most loop_near_candidates.
        """
        mc = self.mcfg
        T = self.kf_rect_poses[kf]
        near = []
        for k, Tk in self.kf_rect_poses.items():
            if k in exclude or self.kf_map[k] != self.kf_map[kf]:  # other maps: other worlds
                continue
            d = float(np.linalg.norm(Tk[:3, 3] - T[:3, 3]))
            cos = float(Tk[:3, 2] @ T[:3, 2])
            if d < mc.loop_near_depth * self.scene_depth and cos > np.cos(
                np.radians(mc.loop_near_deg)
            ):
                near.append((d, k))
        return [(k, 0.0) for _, k in sorted(near)[: mc.loop_near_candidates]]

    def _local_keyframes(self, kf: int, n: int) -> list[int]:
        """The keyframe and the n keyframes sharing the most landmarks with it."""
        mine = self.kf_obs.get(kf, set())
        shared = [(len(mine & lms), k) for k, lms in self.kf_obs.items() if k != kf]
        return [kf] + [k for c, k in sorted(shared, reverse=True)[:n] if c > 0]

    def _guided(self, src: int, dst: int, S_dst_src: np.ndarray, skip: set[int]):
        """Track keyframe src's landmarks into keyframe dst through a Sim(3) guess: the src image
        is rotated into dst's orientation (homography K R K^-1), KLT starts at the predicted
        pixels, then a forward-backward check, the search radius and an ORB descriptor check.

        Returns:
            (landmark ids, their Nx2 pixels in dst, their Nx3 world points).
        """
        mc = self.mcfg
        d, g = self.kf_data[src], self.kf_data[dst].grey
        keep = np.array([int(j) in self.map.positions and int(j) not in skip for j in d.ids], bool)
        ids, uv, desc = d.ids[keep], d.uv[keep], d.desc[keep]
        T = pose_inverse(self.kf_rect_poses[src])
        P = self.map.world_points(ids) @ T[:3, :3].T + T[:3, 3]
        pred, front = align.project_points(S_dst_src, P, self.K)
        w, h = self.size
        m = 20
        vis = (
            front
            & (pred[:, 0] > m)
            & (pred[:, 1] > m)
            & (pred[:, 0] < w - m)
            & (pred[:, 1] < h - m)
        )
        ids, uv, desc, P, pred = ids[vis], uv[vis], desc[vis], P[vis], pred[vis]
        empty = (np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros((0, 3)))
        if len(ids) == 0:
            return empty
        s = float(np.cbrt(np.linalg.det(S_dst_src[:3, :3])))
        H = self.K @ (S_dst_src[:3, :3] / s) @ np.linalg.inv(self.K)
        warped = cv2.warpPerspective(d.grey, H, self.size, flags=cv2.INTER_LINEAR)
        start = cv2.perspectiveTransform(uv.reshape(-1, 1, 2), H).reshape(-1, 2)
        got, ok = trk.track_klt(
            warped, g, start.astype(np.float32), self.cfg.tracking, guess=pred.astype(np.float32)
        )
        ok &= np.linalg.norm(got - pred, axis=1) < mc.loop_search_radius_px
        dd, has = place.orb_at(g, got[ok].astype(np.float32), self.orb)
        idx = np.flatnonzero(ok)[has]
        ham = np.unpackbits(dd ^ desc[idx], axis=1).sum(1)
        idx = idx[ham <= mc.loop_max_hamming]
        ids, got = ids[idx], got[idx]
        if mc.align_first_view:
            # The matches measured against the landmarks' first views, like keyframe tracks.
            first = [self._first_view(int(j), 10**9) for j in ids]
            got, good = self._align(first, got, g)
            if self._drop_unaligned(good, first):
                ids, got = ids[good], got[good]
        return ids, got.astype(np.float64), self.map.world_points(ids)

    def _loop_sim3(self, kf: int, cand: int) -> tuple[np.ndarray, int] | None:
        """First step of a loop's verification (after ORB-SLAM's scheme): descriptor matches
        between the two keyframes' landmarks, RANSAC Sim(3) S_cand_kf scored by reprojection in
        both images.

        Returns:
            None, or (S_cand_kf, RANSAC inliers).
        """
        mc = self.mcfg
        a, b = self.kf_data[kf], self.kf_data[cand]
        m = mutual_matches(a.desc, b.desc, ratio_both_ways=False)
        live = [int(a.ids[i]) in self.map.positions and int(b.ids[j]) in self.map.positions
                for i, j in m]  # fmt: skip
        m = m[np.array(live, bool)] if len(m) else m
        if len(m) < mc.loop_min_ransac_inliers:
            log.debug("loop %d-%d: %d descriptor matches", kf, cand, len(m))
            return None
        T_kw, T_cw = pose_inverse(self.kf_rect_poses[kf]), pose_inverse(self.kf_rect_poses[cand])
        Pa = self.map.world_points(a.ids[m[:, 0]]) @ T_kw[:3, :3].T + T_kw[:3, 3]
        Pb = self.map.world_points(b.ids[m[:, 1]]) @ T_cw[:3, :3].T + T_cw[:3, 3]
        uva, uvb = a.uv[m[:, 0]], b.uv[m[:, 1]]
        S, inl = align.ransac_alignment(
            Pa, Pb, uva, uvb, self.K, mc.loop_gate_px, iterations=300, with_scale=True
        )
        n_ransac = int(inl.sum())
        if S is None or n_ransac < mc.loop_min_ransac_inliers:
            log.debug("loop %d-%d: %d of %d RANSAC inliers", kf, cand, n_ransac, len(m))
            return None
        return S, n_ransac

    def _verify_loop(self, kf: int, cand: int, S: np.ndarray, n_ransac: int) -> dict | None:
        """The rest of a loop's verification, from the Sim(3) S_cand_kf of _loop_sim3.

        2. Guided search through the Sim(3): the landmarks of the candidate and its most
        covisible keyframes are tracked into this keyframe, this keyframe's into the candidate
        (see _guided). 3. Robust refit on the reprojection errors in both images. Accept with
        enough inliers.

        Returns:
            None, or {"S": S_cand_kf, "inliers", "ransac_inliers", "old": (old landmark ids,
            their pixels here), "new": (this keyframe's landmark ids, their pixels in cand)}.
        """
        mc = self.mcfg
        gate = mc.loop_gate_px
        T_kw, T_cw = pose_inverse(self.kf_rect_poses[kf]), pose_inverse(self.kf_rect_poses[cand])
        # 2. Guided search both ways; the old side from the candidate's covisible keyframes too.
        seen = set(self.kf_obs.get(kf, set()))
        old_ids, old_uv, old_X = [], [], []
        for k in self._local_keyframes(cand, mc.loop_local_keyframes):
            S_kf_k = np.linalg.inv(S) @ T_cw @ self.kf_rect_poses[k]
            j, q, X = self._guided(k, kf, S_kf_k, seen)
            seen |= set(j.tolist())
            old_ids.append(j), old_uv.append(q), old_X.append(X)
        old_ids, old_uv = np.concatenate(old_ids), np.vstack(old_uv)
        Pb = np.vstack(old_X) @ T_cw[:3, :3].T + T_cw[:3, 3]
        new_ids, new_uv, new_X = self._guided(kf, cand, S, set())
        Pa = new_X @ T_kw[:3, :3].T + T_kw[:3, 3]
        if len(old_ids) + len(new_ids) < mc.loop_min_inliers:
            log.debug("loop %d-%d: %d+%d guided", kf, cand, len(old_ids), len(new_ids))
            return None
        # 3. Refit on the reprojection errors of both directions; inliers by the gate.
        S = align.refine_alignment(S, Pa, new_uv, Pb, old_uv, self.K, with_scale=True)
        e_new, e_old = align.reprojection_errors(S, Pa, new_uv, Pb, old_uv, self.K)
        good_old, good_new = e_old < gate, e_new < gate
        n_inl = int(good_old.sum() + good_new.sum())
        if n_inl < mc.loop_min_inliers or n_inl < mc.loop_min_inlier_ratio * (len(Pa) + len(Pb)):
            log.debug("loop %d-%d: %d of %d refit inliers", kf, cand, n_inl, len(Pa) + len(Pb))
            return None
        return {
            "S": S,
            "inliers": n_inl,
            "ransac_inliers": n_ransac,
            "old": (old_ids[good_old], old_uv[good_old]),
            "new": (new_ids[good_new], new_uv[good_new]),
        }

    def _apply_loop(
        self,
        kf: int,
        cand: int,
        S_cand_kf: np.ndarray,
        old: tuple[np.ndarray, np.ndarray],
        new: tuple[np.ndarray, np.ndarray],
    ) -> None:
        """Sim(3) pose graph over all keyframes (odometry, covisibility and loop edges), the
        landmarks follow their first keyframe, the guided matches are merged (this keyframe's
        landmarks become the old ones, its candidate features become tracks of old landmarks,
        so tracking continues on the old map), then a bundle adjustment over all keyframes."""
        mc = self.mcfg
        ids = self._map_keyframes(self.active_map)
        # 1. Essential graph: consecutive keyframes, covisible pairs, earlier loops, this loop.
        edges = [
            (a, b, relative_pose(self.kf_rect_poses[a], self.kf_rect_poses[b]))
            for a, b in zip(ids[:-1], ids[1:], strict=True)
        ]
        for k in ids:
            for k2 in ids:
                if k2 > k + 1 and len(self.kf_obs.get(k, set()) & self.kf_obs.get(k2, set())) > 40:
                    edges.append(
                        (k, k2, relative_pose(self.kf_rect_poses[k], self.kf_rect_poses[k2]))
                    )
        old_poses = {k: self.kf_rect_poses[k].copy() for k in ids}
        S_world = optimise_sim3_graph(
            old_poses, edges, [(cand, kf, S_cand_kf)], fixed=ids[0], loop_sigma=mc.loop_sigma
        )
        # 2. Landmarks move with the keyframe that first saw them; poses drop their scale; the
        # frames between keyframes keep their pose relative to their keyframe, scaled.
        for j in list(self.map.positions):
            ks = self.obs.get(j)
            k0 = min(ks) if ks else self.last_kf
            if k0 not in old_poses:
                continue  # a landmark of another map
            p_cam = pose_inverse(old_poses[k0]) @ np.r_[self.map.positions[j], 1.0]
            self.map.positions[j] = (S_world[k0] @ p_cam)[:3]
        scale = {}
        for k in ids:
            S = S_world[k]
            scale[k] = float(np.cbrt(np.linalg.det(S[:3, :3])))
            self._rescale(k, scale[k])
            T = np.eye(4)
            T[:3, :3] = S[:3, :3] / scale[k]
            T[:3, 3] = S[:3, 3]
            self.kf_rect_poses[k] = T
        # (frames follow their keyframe's baseline, see _frame_base)
        self._merge_landmarks(kf, cand, old, new)
        log.info("loop corrected at keyframe %d", kf)

    def _merge_landmarks(
        self,
        kf: int,
        cand: int,
        old: tuple[np.ndarray, np.ndarray],
        new: tuple[np.ndarray, np.ndarray],
    ) -> None:
        """Merge the guided matches of a loop (both keyframes in one world by now), then a
        bundle adjustment over all keyframes of the map."""
        # 3. Merge: a landmark tracked here at an old landmark's pixel takes the old id; an old
        # landmark with no track here becomes one (tracking continues on the old map).
        remap: dict[int, int] = {}
        add_uv, add_ids = [], []
        tracked = set(self.map.track_ids.tolist())
        for j_old, q in zip(*old, strict=True):
            dist = np.linalg.norm(self.map.track_uv - q, axis=1)
            i = int(np.argmin(dist)) if len(dist) else -1
            if i >= 0 and dist[i] < 1.5:
                j_new = int(self.map.track_ids[i])
                if j_new != j_old and j_new not in remap and j_new not in set(remap.values()):
                    remap[j_new] = int(j_old)
            elif int(j_old) not in tracked:
                self._observe(kf, int(j_old), float(q[0]), float(q[1]))
                add_uv.append(q)
                add_ids.append(int(j_old))
                tracked.add(int(j_old))
        # This keyframe's landmarks found in the candidate: one more (old) observation each.
        for j_new, q in zip(*new, strict=True):
            if int(j_new) not in remap and int(j_new) in self.map.positions:
                self._observe(cand, int(j_new), float(q[0]), float(q[1]))
        olds = set(remap.values())
        for src, dst in remap.items():
            if dst not in self.map.positions or src in olds:
                continue
            for k, uv in self.obs.pop(src, {}).items():
                self.kf_obs[k].discard(src)
                if k not in self.obs.get(dst, {}):
                    self._observe(k, dst, *uv)
            self.map.positions.pop(src, None)
        ids_now = np.array([remap.get(int(j), int(j)) for j in self.map.track_ids], np.int64)
        if add_uv:
            self.map.track_uv = np.vstack([self.map.track_uv, add_uv]).astype(np.float32)
            ids_now = np.r_[ids_now, add_ids].astype(np.int64)
        self.map.track_ids = ids_now
        _, first = np.unique(self.map.track_ids, return_index=True)
        keep = np.zeros(len(self.map.track_ids), bool)
        keep[first] = True
        self.map.keep_tracks(self.map.track_uv, keep)
        a = self.kf_data[kf]
        a.ids = np.array([remap.get(int(j), int(j)) for j in a.ids], np.int64)
        n_ties = self._loop_ties(kf, cand)
        # 5. Bundle adjustment over all keyframes, only the first one held.
        self._global_ba()
        self.T_world_rect = self.kf_rect_poses[kf].copy()
        log.info(
            "loop merge: %d landmarks fused, %d new tracks, %d cross observations",
            len(remap),
            len(add_uv),
            n_ties,
        )

    def _loop_ties(self, kf: int, cand: int) -> int:
        """Tie the two sides of a closed loop for the BA (ORB-SLAM's loop fusion, by guided KLT):
        the landmarks of the candidate's covisible keyframes are searched in this keyframe's
        covisible keyframes and the other way round, through the corrected poses (one world by
        now), and each one found becomes an observation there. kf and cand themselves were
        searched by the loop verification.

        Returns:
            The observations added.
        """
        n = self.mcfg.loop_tie_keyframes
        if n <= 0:
            return 0
        old_side = self._local_keyframes(cand, n)
        new_side = [k for k in self._local_keyframes(kf, n) if k not in old_side]
        added = 0
        for src_side, dst_side in ((old_side, new_side), (new_side, old_side)):
            for dst in dst_side:
                seen = set(self.kf_obs.get(dst, set()))
                for src in src_side:
                    if {src, dst} == {kf, cand}:
                        continue
                    S = pose_inverse(self.kf_rect_poses[dst]) @ self.kf_rect_poses[src]
                    ids, uv, _ = self._guided(src, dst, S, seen)
                    for j, q in zip(ids.tolist(), uv, strict=True):
                        self._observe(dst, j, float(q[0]), float(q[1]))
                    seen |= set(ids.tolist())
                    added += len(ids)
        return added

    def _merge_map(
        self,
        kf: int,
        cand: int,
        S_cand_kf: np.ndarray,
        old: tuple[np.ndarray, np.ndarray],
        new: tuple[np.ndarray, np.ndarray],
    ) -> None:
        """A loop from the active map's keyframe kf into another map's keyframe cand: the whole
        active map (keyframe poses with their scale, landmarks, frames, the current pose) moves
        into the other map's world by A = T_cand S_cand_kf T_kf^-1, takes its map id, then the
        guided matches are merged and a bundle adjustment runs over the joined map."""
        self._ba_discard()
        m_new, m_old = self.active_map, self.kf_map[cand]
        kfs = self._map_keyframes(m_new)
        # 1. The Sim(3) from the active map's world into the other map's world.
        A = self.kf_rect_poses[cand] @ S_cand_kf @ pose_inverse(self.kf_rect_poses[kf])
        s = float(np.cbrt(np.linalg.det(A[:3, :3])))

        def move(T: np.ndarray) -> np.ndarray:
            M = A @ T
            M[:3, :3] /= s
            return M

        # 2. Landmarks seen by the active map's keyframes or tracked now, then the poses.
        lms = set().union(*(self.kf_obs.get(k, set()) for k in kfs)) | set(
            self.map.track_ids.tolist()
        )
        for j in lms & set(self.map.positions):
            self.map.positions[j] = A[:3, :3] @ self.map.positions[j] + A[:3, 3]
        for k in kfs:
            self.kf_rect_poses[k] = move(self.kf_rect_poses[k])
            self.kf_map[k] = m_old
            self._rescale(k, s)
        self.T_world_rect = move(self.T_world_rect)
        self.velocity[:3, 3] *= s
        self.scene_depth *= s
        # 3. Frames keep their pose relative to their keyframe, scaled (see _frame_base).
        self.active_map = m_old
        self.merges.append(
            {"keyframe": kf, "candidate": cand, "maps": (m_new, m_old), "keyframes": kfs, "S": A}
        )
        log.info(
            "map %d merged into map %d (keyframe %d -> %d, scale %.3f)", m_new, m_old, kf, cand, s
        )
        # 4. Landmark merge and the BA over the joined map.
        self._merge_landmarks(kf, cand, old, new)

    def _global_ba(self) -> None:
        """Bundle adjustment over the newest loop_ba_keyframes keyframes (all, on small maps) and
        their landmarks after a loop. Only the first keyframe and those older than the span are
        held: the windowed BA holds the two oldest of its window, so the relative pose of the two
        initial keyframes (a small-parallax two-view fit) is corrected only here. The scale is
        left to the damping of Levenberg-Marquardt; outliers are culled by the next windowed BA."""
        mc = self.mcfg
        ids = self._map_keyframes(self.active_map)
        fixed = {ids[0]} | set(ids[: -mc.loop_ba_keyframes])
        mine = set(ids)
        obs = [
            (k, j, u, v)
            for j in self.map.positions
            for k, (u, v) in self.obs.get(j, {}).items()
            if k in mine
        ]
        problem = {
            "poses": {k: self.kf_rect_poses[k] for k in ids},
            "points": {j: self.map.positions[j] for j in {j for _, j, _, _ in obs}},
            "obs": obs,
            "K": self.K,
            "fixed": fixed,
            "iterations": mc.loop_ba_iterations,
            "pixel_sigma": mc.pixel_sigma,
            "huber_k": mc.huber_k,
            "outlier_px": mc.outlier_px,
        }
        if not self.ba_worker.in_process:
            # Beside tracking, like the windowed BA (seconds on a long map): a BA posed before
            # the loop is stale; this one counts the loop being closed (appended after this).
            self._ba_discard()
            window = [k for k in ids if k not in fixed]
            kf = ids[-1]
            fut = self.ba_worker.submit(problem)
            T = self.kf_rect_poses[kf].copy()
            lms = {j for _, j, _, _ in obs}
            self._ba_job = _BAJob(
                fut, kf, window, obs, lms, T, len(self.loops) + 1, self.map.next_id,
                self._join_at(problem),
            )  # fmt: skip
            return
        poses, points, _ = windowed_ba(**problem)
        self.kf_rect_poses.update(poses)
        self.map.positions.update(points)

    # ------------------------------------------------------------------ dense depth and fusion

    def _submit_depth(self, kf: int) -> None:
        if not self.mcfg.dense_depth:
            return
        imgs = dict(self.kf_images)
        if kf not in imgs or self.mapper.is_pending(kf):
            return
        m = self.kf_map.get(kf)
        nbrs = [k for k in imgs if k != kf and self.kf_map.get(k) == m]
        nbrs = sorted(nbrs, key=lambda k: abs(k - kf))
        nbrs = nbrs[: self.mcfg.depth_neighbours]
        views = [(imgs[k], self.kf_rect_poses[k].copy()) for k in nbrs]
        T = self.kf_rect_poses[kf].copy()
        f = self.kf_frames.pop(kf, None)
        keyframe = Keyframe(kf, f.index if f else -1, self.kf_times[kf], T, imgs[kf], T)
        depth = self.mapper.submit("depth", self._mono_depth, imgs[kf], T, views)
        self.mapper.add(keyframe, depth, imgs[kf], len(self.kf_times), units=self._units(kf))

    def _mono_depth(self, image: np.ndarray, T: np.ndarray, views: list) -> DepthMap | None:
        if not views:
            return None
        try:
            from engine.depth.mono import depth_from_views
        except ImportError:
            log.warning("engine.depth.mono is not available: keyframes get no dense depth")
            return None
        mask = self._feature_mask(image)
        try:
            cfg = getattr(self.cfg, "mono_depth", None)
            return depth_from_views(image, T, views, self.K, cfg, mask)
        except Exception as e:  # a failed keyframe depth must not stop tracking
            log.warning("mono dense depth failed: %s", e)
            return None

    def _keyframe_pose(self, kf: int) -> np.ndarray:
        """Keyframe kf's T_world_cam now (for the mapper)."""
        return self.kf_rect_poses[kf].copy()

    def _fusable(self, kf: int) -> bool:
        """Whether keyframe kf belongs in the volume now: a keyframe of a map not merged (yet)
        into the first one is only kept, fused at the end if its map merges."""
        return self.kf_map.get(kf) == self.base_map()

    def _units(self, kf: int) -> float:
        """The scale of keyframe kf's map now relative to when it was made (loop corrections
        and map merges rescale a monocular map)."""
        return self._kf_scale.get(kf, 1.0)

    def _rescale(self, kf: int, s: float) -> None:
        """A Sim(3) correction scaled keyframe kf's neighbourhood by s (its depth follows)."""
        self._kf_scale[kf] = self._kf_scale.get(kf, 1.0) * s

    def finish(self) -> Reconstruction:
        """The last BA, dense depth of the last keyframe, fuse everything waiting, wait for the
        workers.

        Returns:
            The final Reconstruction (poses after the last BA, cameras, mesh and points).
        """
        while self._ba_job is not None:  # a BA posed late is collected too
            self._ba_collect(wait=True)
        self.ba_worker.close()
        if self.kf_times:
            self._submit_depth(max(self.kf_times))
        elif self._black or self._init is not None:
            # The Runner refuses a run without any pose (one clear error); no second line here.
            log.info("monocular map never initialised (no parallax or no features)")
        self.mapper.finish(refuse=bool(self.loops))
        return self._reconstruction(final=True)

    def snapshot(self) -> Reconstruction:
        """The Reconstruction so far (latest estimates; no mesh, no final BA): for checkpoints."""
        return self._reconstruction(final=False)

    def _reconstruction(self, final: bool) -> Reconstruction:
        other = {m: Trajectory(*self.trajectory(map_id=m)) for m in self.map_ids()[1:]}
        return self.report.reconstruction(final, other_maps=other)

    def keyframe_cameras(self) -> Cameras:
        """The cameras of the keyframe images (the working image; T_image_cam identity), see
        engine.slam.api.keyframe_cameras; every keyframe, latest estimates, in length_unit."""
        return keyframe_cameras(self.K, self.size, self.length_unit, self.kf_times,
                                self.kf_rect_poses)  # fmt: skip

    # ------------------------------------------------------------------ maps

    def base_map(self) -> int:
        """The map id of the first keyframe (maps merged into it share it)."""
        return self.kf_map.get(0, 0)

    def frame_maps(self) -> tuple[np.ndarray, np.ndarray]:
        """Which map each recorded frame belongs to.

        Returns:
            (timestamps (N,) s, map ids (N,) int) of every recorded frame, in recording order.
        """
        ts = np.array([t for t, _, _ in self.frame_refs], dtype=np.float64)
        ms = np.array([self.kf_map[k] for _, k, _ in self.frame_refs], dtype=np.int64)
        return ts, ms

    def map_ids(self) -> list[int]:
        """The map ids with frames, the first keyframe's map first."""
        other = sorted({self.kf_map[k] for _, k, _ in self.frame_refs} - {self.base_map()})
        return [self.base_map()] + other if self.frame_refs else []

    def trajectory(self, map_id: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The frames of one map with the latest keyframe estimates, in that map's world.

        Args:
            map_id: the map (default: the first keyframe's map, with the maps merged into it).

        Returns:
            (timestamps (N,) s, poses (N,4,4) T_world_cam).
        """
        m = self.base_map() if map_id is None else map_id
        refs = [
            (t, k, T, b)
            for (t, k, T), b in zip(self.frame_refs, self._frame_base, strict=True)
            if self.kf_map[k] == m
        ]
        ts = np.array([t for t, _, _, _ in refs], dtype=np.float64)
        kp = self.kf_rect_poses
        poses = np.array([kp[k] @ self._rescaled(k, T, b) for _, k, T, b in refs])
        return ts, poses.reshape(-1, 4, 4)

    def _baseline(self, k: int) -> tuple[int, float]:
        """Keyframe k's reference baseline: its previous keyframe in the same map (the next one
        for a map's first keyframe) and their distance now; (-1, 0) when it has neither."""
        m = self.kf_map[k]
        if self.kf_map.get(k - 1) == m:
            nb = k - 1
        else:
            same = [i for i in self.kf_times if i != k and self.kf_map[i] == m]
            before = [i for i in same if i < k]
            nb = max(before) if before else min(same, default=-1)
        return (nb, self._distance(k, nb)) if nb >= 0 else (-1, 0.0)

    def _distance(self, a: int, b: int) -> float:
        return float(np.linalg.norm(self.kf_rect_poses[a][:3, 3] - self.kf_rect_poses[b][:3, 3]))

    def _rescaled(self, k: int, T: np.ndarray, base: tuple[int, float]) -> np.ndarray:
        """A frame's pose relative to keyframe k, its translation scaled by how much k's
        reference baseline grew since the frame was recorded (a BA or a loop rescaling the map)."""
        nb, d0 = base
        if nb < 0 or d0 <= 1e-12 or self.kf_map[nb] != self.kf_map[k]:
            return T
        out = T.copy()
        out[:3, 3] *= float(np.clip(self._distance(k, nb) / d0, 1 / 3, 3))
        return out

    def keyframe_trajectory(self, map_id: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Keyframe timestamps (s) and T_world_cam poses of one map (default: the first
        keyframe's map), latest estimates."""
        m = self.base_map() if map_id is None else map_id
        ids = self._map_keyframes(m)
        ts = np.array([self.kf_times[k] for k in ids], dtype=np.float64)
        poses = np.array([self.kf_rect_poses[k] for k in ids]).reshape(-1, 4, 4)
        return ts, poses


def _keyframe(kf: int, frame: Frame, T_world_cam: np.ndarray, image: np.ndarray) -> Keyframe:
    """A keyframe of the working image (undistorted, not rotated: its camera is the camera)."""
    T = T_world_cam.copy()
    return Keyframe(kf, frame.index, frame.timestamp, T, image, T)


def check_calibration(cam: CameraModel, width: int, height: int) -> None:
    """Raise CalibrationError when a camera does not fit frames of the given size."""
    if (cam.width, cam.height) != (width, height):
        raise CalibrationError(
            f"calibration is for {cam.width}x{cam.height} images, the frames are {width}x{height}"
        )


def run_offline(src, frames, **mono) -> MonoEngine:
    """MonoEngine over in-memory frames, deterministic (synchronous back end, BA in process).

    Args:
        src: the source (its calibration). frames: its frames. mono: MonoConfig fields.

    Returns:
        The finished MonoEngine.
    """
    cfg = Config.load(None, "mono")
    cfg.run.async_backend = False
    eng = MonoEngine(cfg, src.calibration, mono=MonoConfig(**mono))
    for f in frames:
        eng.step(f)
    eng.finish()
    return eng
