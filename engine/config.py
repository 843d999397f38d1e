"""One typed configuration: a nested model per stage. Load from TOML, dump resolved.

Each stage's factory takes only its own model (for example `make_stereo_matcher(cfg.depth)`).
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from engine.errors import InputError


class _Stage(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)


class TrackingConfig(_Stage):
    """Feature tracking and PnP against the local map."""

    max_features: int = Field(600, description="features kept per frame")
    min_distance_px: int = Field(10, description="minimum spacing between features")
    quality_level: float = 0.005
    klt_window: int = Field(21, description="KLT window between frames (px)")
    stereo_klt_window: int = Field(21, description="KLT window between the left and right image")
    klt_levels: int = 3
    klt_fb_max_px: float = Field(1.0, description="forward-backward KLT check")
    stereo_max_dy_px: float = Field(1.5, description="max row offset of a rectified stereo match")
    min_disparity_px: float = 1.0
    pnp_reprojection_px: float = 2.0
    pnp_min_inliers: int = 12
    specular_threshold: int = Field(245, description="grey level above which pixels are highlights")
    auto_mask: bool = Field(True, description="detect the valid region from the dark border")
    max_depth_m: float | None = Field(None, description="ignore features beyond (None: no limit)")
    max_black_frames: int = Field(
        25, description="frames without trackable features before a first keyframe: refused"
    )


class KeyframeConfig(_Stage):
    """Keyframe decision by parallax and overlap."""

    min_tracked_ratio: float = Field(0.6, description="new keyframe when fewer landmarks remain")
    max_translation_m: float | None = Field(None, description="None: ratio x scene depth")
    max_translation_ratio: float = Field(0.08, description="of the median feature depth")
    max_rotation_deg: float = 5.0
    max_interval_frames: int = 15


class PoseGraphConfig(_Stage):
    """GTSAM sliding-window stereo bundle adjustment over the newest keyframes."""

    window_keyframes: int = 8
    max_iterations: int = 8
    pixel_sigma: float = 1.0
    huber_k: float = 1.345
    prior_rot_sigma: float = 1e-4
    prior_trans_sigma: float = 1e-5
    odom_rot_sigma: float = 0.05
    odom_trans_sigma: float = 0.005


class LoopConfig(_Stage):
    """Stereo/RGB-D loop closure: a bag-of-words keyframe index, rigid (SE(3)) verification on
    the keyframes' stereo landmarks, a global SE(3) pose graph over every keyframe."""

    enabled: bool = True
    vocabulary_words: int = Field(1024, description="binary words of the bag-of-words vocabulary")
    train_after_keyframes: int = Field(20, description="keyframes the vocabulary is trained on")
    train_join_keyframes: int = Field(
        5,
        ge=0,
        description="the vocabulary trained beside tracking is used from this many keyframes "
        "after its training started (waited for when late; run.deterministic only)",
    )
    min_score: float = Field(0.1, description="bag-of-words L1 score of a loop candidate")
    candidates: int = Field(12, description="best bag-of-words candidates matched")
    verify_candidates: int = Field(
        2, description="of those, the ones with the most descriptor matches verified"
    )
    min_gap_keyframes: int = Field(15, description="a loop joins keyframes this far apart")
    covisible_share: float = Field(
        0.02, description="keyframes sharing more of this keyframe's landmarks are not loops"
    )
    cooldown_keyframes: int = Field(2, description="keyframes between two loop closures")
    min_matches: int = Field(20, description="descriptor matches to try a rigid RANSAC")
    min_ransac_inliers: int = Field(15, description="rigid RANSAC inliers to go on")
    min_inliers: int = Field(30, description="guided-search inliers to accept a loop")
    min_inlier_ratio: float = Field(0.5, description="share of the guided matches that agree")
    gate_px: float = Field(3.0, description="reprojection inlier gate in both keyframes")
    search_radius_px: float = Field(8.0, description="projection-guided search radius")
    ransac_iterations: int = 200
    loop_neighbours: int = Field(
        2, description="an accepted loop is also measured against the candidate's +-N keyframes"
    )
    edge_neighbours: int = Field(3, description="pose-graph edges from a keyframe to the next N")
    edge_rot_sigma: float = Field(0.01, description="odometry edge rotation std (rad)")
    edge_trans_sigma_ratio: float = Field(
        0.01, description="odometry edge translation std as a share of the scene depth"
    )
    loop_sigma_factor: float = Field(1.0, description="loop edge std relative to an odometry edge")
    huber_k: float = Field(1.345, description="Huber threshold of every pose-graph edge (sigmas)")
    reintegrate: bool = Field(
        True, description="after a loop, re-fuse every keyframe with its corrected pose at finish"
    )
    reintegrate_max_mb: float = Field(
        512.0, description="memory for the kept keyframe depth maps (beyond it: no re-fusion)"
    )


class StereoDepthConfig(_Stage):
    """Dense stereo matching for keyframes."""

    max_disparity: int = Field(128, description="disparity search range in pixels (multiple of 16)")
    block_size: int = 5
    min_confidence: float = Field(0.3, description="depth is NaN below (filled pixels score < 0.3)")
    filter: Literal["wls", "none"] = "wls"
    wls_lambda: float = 8000.0
    wls_sigma: float = 1.5
    lr_max_diff: float = 1.0
    method: Literal["lrfill", "sgbm_wls"] = Field(
        "lrfill",
        description="lrfill: SGBM both ways, LR check, background fill, weighted median; "
        "sgbm_wls: the OpenCV SGBM + WLS baseline (filter/block_size/wls_* apply)",
    )
    lrfill_block_size: int = Field(3, description="SGBM block size of the lrfill matcher")
    p1_per_px: int = Field(8, description="SGM small-jump penalty per pixel of the block")
    p2_per_px: int = Field(16, description="SGM large-jump penalty per pixel of the block")
    uniqueness_ratio: int = Field(5, description="SGBM uniqueness margin in percent")
    median_radius: int = Field(12, description="weighted-median window radius in pixels")
    median_step: int = Field(2, description="weighted-median window sampling step in pixels")
    median_sigma: float = Field(10.0, description="weighted-median colour sigma (grey levels)")
    range_preview: bool = Field(
        True, description="lrfill: narrow the search range to what a quarter-size match finds"
    )


class MonoDepthConfig(_Stage):
    """Monocular dense depth per keyframe: dense flow to neighbours, triangulation, consistency."""

    flow: Literal["dis_medium", "dis_fast", "deepflow"] = Field(
        "dis_medium", description="dense optical flow: OpenCV DIS preset, or DeepFlow (slow)"
    )
    flow_scale: float = Field(
        1.0, gt=0.0, le=1.0, description="images are scaled by this for the flow (upsampled after)"
    )
    normalise: bool = Field(
        True, description="flow on locally normalised grey images (the light moves with the scope)"
    )
    normalise_sigma_px: float = Field(12.0, description="Gaussian window of the normalisation")
    max_neighbours: int = Field(6, ge=1, description="neighbour views used (nearest first)")
    fb_max_px: float = Field(0.75, description="forward-backward flow disagreement allowed (px)")
    flow_sigma_px: float = Field(0.4, description="assumed flow noise (px) for the depth variance")
    min_parallax_deg: float = Field(
        0.5, description="triangulation angle below which a view is unused"
    )
    max_rel_sigma: float = Field(
        0.1, description="a view's relative depth std (flow_sigma / sensitivity) must be below"
    )
    consistency_rel: float = Field(
        0.03, description="views agree when their depths differ by less (relative)"
    )
    min_consistent: int = Field(
        2, ge=1, description="agreeing views a pixel needs (capped by the views available)"
    )
    min_confidence: float = Field(0.3, description="depth is NaN below this confidence")
    fill_max_px: float = Field(
        0.0,
        ge=0.0,
        description="holes (textureless walls, highlights) up to this far from measured depth "
        "are filled by confidence-weighted multi-scale interpolation of log depth (0: off)",
    )
    fill_confidence: float = Field(
        0.5, ge=0.0, le=1.0, description="confidence given to filled pixels (TSDF weight)"
    )


class MonoConfig(_Stage):
    """Monocular SLAM (engine/mono): working image, tracking, windowed BA, loop closure."""

    max_width: int = Field(960, description="working image: longest side at most this (px)")
    known_scale_m: float | None = Field(
        None, description="length of the first baseline in metres (None: it is the unit)"
    )
    normalise: bool = Field(True, description="track on a locally normalised (DC-free) image")
    normalise_sigma_px: float = 10.0
    max_features: int = Field(500, description="landmark tracks + candidates per frame")
    min_distance_px: int = 12
    init_min_flow_px: float = Field(6.0, description="median flow before trying to initialise")
    init_min_parallax_deg: float = 1.0
    init_min_inliers: int = 60
    tri_min_parallax_deg: float = Field(1.0, description="candidate becomes a landmark above")
    align_first_view: bool = Field(
        True,
        description="keyframe observations: affine patch alignment with the first view (false: "
        "the translation-only KLT tracks as they are, faster, more drift; see README)",
    )
    align_half_px: int = Field(10, description="aligned patch: (2 half + 1)^2 pixels")
    align_max_move_px: float = Field(1.5, description="alignment moves a track at most this")
    align_max_rms: float = Field(0.5, description="aligned residual rms / template std at most")
    align_drop_share: float = Field(
        0.6, description="tracks that do not align stop when at least this share did (>1: never)"
    )
    window_keyframes: int = 10
    fixed_keyframes: int = Field(2, description="oldest keyframes of the window held (gauge)")
    ba_iterations: int = 8
    ba_process: bool = Field(
        True,
        description="windowed BA in a child process beside tracking (when the back-end is async)",
    )
    ba_join_frames: int = Field(
        8,
        ge=0,
        description="a BA solved beside tracking is applied this many frames after it was posed "
        "(tracking waits when it is late; run.deterministic only, else when ready). 8 frames at "
        "30 fps, 267 ms, are over a windowed BA's p95 at 640x480 (~220 ms)",
    )
    pixel_sigma: float = 1.0
    huber_k: float = 1.345
    outlier_px: float = Field(4.0, description="BA: observations reprojecting farther are removed")
    loop_closure: bool = True
    loop_min_score: float = Field(0.12, description="bag-of-words L1 score of a loop candidate")
    loop_candidates: int = Field(8, description="best bag-of-words candidates verified")
    loop_near_depth: float = Field(0.5, description="nearby-keyframe candidates: scene depths")
    loop_near_deg: float = Field(30.0, description="nearby-keyframe candidates: axis angle")
    loop_near_candidates: int = Field(3, description="nearest keyframes verified besides BoW")
    loop_min_ransac_inliers: int = Field(12, description="Sim(3) RANSAC inliers to go on")
    loop_min_inliers: int = Field(60, description="guided-search Sim(3) inliers to accept")
    loop_gate_px: float = Field(4.0, description="reprojection inlier gate of the loop Sim(3)")
    loop_search_radius_px: float = Field(12.0, description="projection-guided search radius")
    loop_local_keyframes: int = Field(3, description="candidate's covisible keyframes searched")
    loop_guided_tries: int = Field(
        3, description="candidates (most RANSAC inliers first) given the guided search"
    )
    loop_tie_keyframes: int = Field(
        3,
        description="after a loop, both sides' covisible keyframes searched for each other's"
        " landmarks (0: off)",
    )
    loop_max_hamming: int = Field(80, description="ORB distance of a guided match at most")
    loop_min_inlier_ratio: float = Field(0.6, description="share of guided matches that fit")
    loop_sigma: float = Field(1e-3, description="loop edge std in the pose graph (odometry 1e-2)")
    loop_ba_keyframes: int = Field(300, description="keyframes the BA after a loop spans")
    loop_ba_iterations: int = Field(30, description="LM iterations of the BA after a loop")
    loop_min_gap_keyframes: int = Field(15, description="a loop joins keyframes this far apart")
    loop_cooldown_keyframes: int = Field(6, description="keyframes between two loop closures")
    loop_covisible: float = Field(0.3, description="share of landmarks making a keyframe local")
    reloc_min_inliers: int = 20
    new_map_after_frames: int = Field(
        10,
        description="lost frames relocalisation cannot recover before a new map starts (0: never)",
    )
    vocabulary_words: int = 256
    depth_neighbours: int = Field(3, description="keyframes a keyframe's dense depth uses")
    dense_depth: bool = Field(True, description="dense depth and TSDF fusion (off: poses only)")


class FusionConfig(_Stage):
    """TSDF fusion (Open3D VoxelBlockGrid on CPU)."""

    voxel_size_m: float | None = Field(None, description="None: first keyframe's median depth / 70")
    sdf_trunc_voxels: float = 4.0
    block_resolution: int = 8
    block_count: int = Field(4000, description="initial hash-map capacity (it grows)")
    max_depth_m: float | None = Field(
        None, description="None: 2.5 x first keyframe's median depth, or its 99.9th percentile"
    )
    min_confidence: float = 0.2
    depth_stride: int = 1
    min_weight: float = Field(
        1.0,
        description="accumulated confidence a voxel needs to be meshed, when enough views saw it",
    )
    min_view_weight: float = Field(
        0.5,
        ge=0.0,
        description="per view that could see a voxel: a voxel seen by few views needs only "
        "min(min_weight, min_view_weight x views), so one keyframe's confident depth gives its "
        "surface; min_view_weight >= min_weight: min_weight alone (Open3D's fixed threshold)",
    )
    footprint_fill: float = Field(
        1.0,
        ge=0.0,
        description="a voxel whose pixel has no depth reads the nearest valid pixel within this "
        "share of its footprint (voxel size in pixels at its depth); 0: its pixel only (Open3D)",
    )
    fill_weight: float = Field(
        0.1,
        gt=0.0,
        le=1.0,
        description="weight of such a neighbour's reading, and the share of a view it counts "
        "as, against the voxel's own pixel's",
    )
    integrate_color: bool = Field(
        True, description="keep an RGB average per voxel (vertex colours)"
    )
    backend: Literal["numba", "tensor"] = Field(
        "numba",
        description="weighted update: numba kernel over block buffers, or Open3D tensor ops",
    )


class RunConfig(_Stage):
    """The driver: what runs, outputs."""

    mode: Literal["stereo", "rgbd", "mono"] = "stereo"
    async_backend: bool = Field(True, description="dense depth and fusion on a worker thread")
    deterministic: bool = Field(
        True,
        description="apply the workers' results (windowed BA, vocabulary, depth reports) at fixed "
        "frames, waiting for them when late: a recording gives the same outputs whatever the "
        "machine's load; live sources run with false (applied when ready: less latency, "
        "load-dependent results, said in run.json)",
    )
    checkpoint_every_keyframes: int = 20
    max_frames: int | None = None


class Config(_Stage):
    """The whole configuration, one model per stage."""

    tracking: TrackingConfig = TrackingConfig()
    keyframes: KeyframeConfig = KeyframeConfig()
    pose_graph: PoseGraphConfig = PoseGraphConfig()
    depth: StereoDepthConfig = StereoDepthConfig()
    mono_depth: MonoDepthConfig = MonoDepthConfig()
    fusion: FusionConfig = FusionConfig()
    run: RunConfig = RunConfig()
    loop: LoopConfig = LoopConfig()
    mono: MonoConfig = MonoConfig()

    @classmethod
    def load(cls, path: str | Path | None, mode: str | None = None) -> Config:
        """Load a TOML file over the defaults of a mode (missing keys take those defaults).

        Args:
            path: TOML file, or None for the defaults.
            mode: "stereo" (endoscope scale, the default), "rgbd" (room scale) or "mono".
        """
        data: dict = {}
        p = None if path is None else Path(path)
        if p is not None:
            if not p.is_file():
                raise InputError("config file not found", path=p)
            try:
                data = tomllib.loads(p.read_text())
            except tomllib.TOMLDecodeError as e:
                raise InputError(f"not valid TOML: {e}", path=p) from e
        merged = {k: dict(v) for k, v in MODE_DEFAULTS.get(mode or "stereo", {}).items()}
        for section, values in data.items():
            if isinstance(values, dict):
                merged.setdefault(section, {}).update(values)
            else:
                merged[section] = values
        if mode is not None:
            merged.setdefault("run", {})["mode"] = mode
        try:
            return cls.model_validate(merged)
        except Exception as e:  # pydantic.ValidationError, one line for the CLI
            raise InputError(f"invalid config: {str(e).splitlines()[0]}", path=p) from e

    def to_toml(self) -> str:
        """The resolved configuration as TOML (every key, every section)."""
        lines: list[str] = []
        for section, model in self:
            lines.append(f"[{section}]")
            for key, value in model:
                if value is None:
                    continue
                lines.append(f"{key} = {_toml_value(value)}")
            lines.append("")
        return "\n".join(lines)


# Defaults that differ by mode: stereo is endoscope scale (mm), RGB-D is room scale (Kinect).
MODE_DEFAULTS: dict[str, dict[str, dict[str, object]]] = {
    "rgbd": {
        "tracking": {"max_depth_m": 4.0},
        "keyframes": {"max_rotation_deg": 8.0},
        "fusion": {"voxel_size_m": 0.01, "max_depth_m": 4.0},
    },
    # Real monocular tissue: flow finds no match on textureless walls; fill those holes so the
    # fused surface covers the view (measured depth only: fill_max_px = 0). Filled pixels weigh 1
    # so a wall seen by one keyframe reaches the fusion's min_weight (1.0) and is meshed.
    "mono": {"mono_depth": {"fill_max_px": 48.0, "fill_confidence": 1.0}},
}


def _toml_value(v: object) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(v)
    return '"' + str(v).replace("\\", "\\\\").replace('"', '\\"') + '"'
