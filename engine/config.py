"""One typed configuration: a nested model per stage. Load from TOML, dump resolved.

Each stage's factory takes only its own model (for example `make_stereo_matcher(cfg.depth)`).
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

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
    odometry: Literal["features", "kiss-icp"] = Field(
        "features",
        description="frame pose: KLT features + PnP, or kiss-icp on the depth (RGB-D only; "
        "engine/slam/odometry_kiss.py)",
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
    """Monocular SLAM (engine/slam/mono): working image, tracking, windowed BA, loop closure."""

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
    ba_join_max_s: float = Field(
        0.3,
        gt=0.0,
        description="and at most this long of the recording: 8 frames at 25-30 fps, 3 at 10 Hz "
        "(KITTI07: 8 frames, 0.8 s of driving, 6.8 % ATE; 3 frames 0.34 %)",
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


class _Frozen(_Stage):
    """A stage model whose values are fixed once made (was a frozen dataclass)."""

    model_config = ConfigDict(frozen=True)


class ViewScoreConfig(_Frozen):
    """Weights of the view-selection data term (texture/views.score_views).

    angle_power: exponent on cos(angle between view direction and normal), on top of the
        projected-area term (distance^-2 * cos).
    max_angle_deg: views more oblique than this do not see the sample (the data term already
        ranks oblique views low; this only keeps projections away from degenerate: the walls
        of a tube seen along its axis, as an endoscope does, are seen at 80-88 deg).
    normal_rings: the facing and angle tests use face normals smoothed over this many rings of
        vertex neighbours (smooth_face_normals).
    border_px: the border weight ramps from 0 at the valid region's edge to 1 at this distance.
    margin_px: samples closer than this to the edge are not seen (bilinear bake needs room).
    sharpness_floor: the sharpness weight is ((E + e0) / (E_max + e0)) ** sharpness_power,
        e0 = floor * median E;
        E is the contrast-normalised local Laplacian energy of a view at the pyramid level
        where its resolution on the surface matches the coarsest view of the sample (so a
        near view is not penalised for resolving more, and a far one not favoured for
        showing the texture compressed); E_max is the sharpest view's.
    sharpness_levels: pyramid levels (factor 2 each) for that scale matching.
    sharpness_power: < 1 as the matching is isotropic while an oblique view compresses the
        texture in one direction only (which raises its E).
    specular_penalty: factor on the score of a view whose projection is on a highlight.
    occlusion_tol: a ray hit occludes the sample when it lies more than this many median edge
        lengths of the mesh before the sample along the ray (a nearer hit is the sample's own
        rough surface: a TSDF mesh wrinkles by about a voxel, its edges are about a voxel long).
    """

    angle_power: float = 1.0
    max_angle_deg: float = 88.0
    normal_rings: int = 6
    border_px: float = 24.0
    margin_px: float = 2.0
    sharpness_floor: float = 0.1
    sharpness_levels: int = 4
    sharpness_power: float = 0.5
    specular_penalty: float = 1e-3
    occlusion_tol: float = 2.0


class TextureConfig(_Stage):
    """`endofuse texture`: surface, view selection, colour correction, atlas and bake."""

    surface: Literal["tsdf", "poisson"] = Field(
        "tsdf", description="tsdf (the run's mesh) or poisson (Poisson of the fused points)"
    )
    faces: int | None = Field(None, gt=0, description="decimate to at most N faces (None: keep)")
    texel_mm: float | None = Field(
        None, gt=0, description="texels per mm (None: the images' resolution on the surface)"
    )
    texels_per_unit: float | None = Field(
        None,
        gt=0,
        description="texels per unit of the run's length (a metre, or the arbitrary unit of a "
        "mono run), instead of texel_mm",
    )
    color_correction: bool = Field(True, description="colour correction and seam levelling")
    seam_blend: bool = Field(
        True, description="with albedo: Poisson-blend a strip along region borders"
    )
    albedo: bool = Field(
        False,
        description="for a light that moves with the camera (scope tip): flatten it, one view "
        "per face (false: blend the views, looks like the video)",
    )
    poisson_depth: int = Field(9, ge=1, description="octree depth of the Poisson surface")
    chart_method: Literal["projection", "xatlas"] = "projection"
    max_atlas: int = Field(8192, gt=0, description="largest atlas side (texels)")
    padding: int = Field(3, ge=0, description="texels between charts, grown around each")
    # Views blended per face with weights (score / best score) ** view_blend_power. Measured, MAE
    # after best gain at sinus-35 keyframe 5 / held-out frame 16 without colour correction (vertex
    # colours 7.90 / 8.02): power 1: 8.21 / 8.55, 0.5: 7.61 / 7.93, 0.25: 7.32 / 7.62; one view
    # per face: 15.3 / 16.1 (bench_texture_real).
    view_blend_power: float = Field(
        0.25, gt=0, description="blend weights (score / best score) ** this (without albedo)"
    )
    seam_strip_texels: float = Field(
        12.0, ge=0, description="width of the Poisson-blended strip along region borders"
    )
    smoothness: float = Field(0.5, ge=0, description="view-selection cost of a region border")
    min_region_faces: int = Field(20, ge=0, description="smaller regions join a neighbour")
    scoring: ViewScoreConfig = ViewScoreConfig()


class ProjectorConfig(_Stage):
    """`endofuse calibrate projector`: the dot matrix and the projector's virtual image."""

    dot_rows: int = Field(32, gt=0, description="rows of the dot matrix")
    dot_cols: int = Field(32, gt=0, description="columns of the dot matrix")
    size: str = Field("512x512", description="projector virtual image WIDTHxHEIGHT")
    unit: Literal["mm", "m"] = Field("mm", description="unit of stage_z and of the rig file")


class CalibrationConfig(_Stage):
    """`endofuse calibrate camera|stereo`: the board and the calibration model."""

    board: str | None = Field(
        None, description="COLSxROWS: inner corners (chessboard), circles or squares (ChArUco)"
    )
    square: float | None = Field(
        None, gt=0, description="square side (grids: circle spacing), in unit"
    )
    unit: Literal["mm", "m"] = Field("mm", description="unit of square, stage_z and the output")
    model: Literal["pinhole", "rational", "fisheye"] = "pinhole"
    board_type: Literal["chessboard", "circles", "acircles", "charuco"] = "chessboard"
    marker: float | None = Field(
        None, gt=0, description="ChArUco marker side in unit (None: 0.75 x square)"
    )
    dictionary: str = Field("DICT_5X5_100", description="ChArUco dictionary")
    reject_k: float = Field(
        3.0, description="reject views whose RMS exceeds max(median + K x MAD, 2 x median)"
    )
    max_view_rms: float | None = Field(None, description="also reject views above this RMS (px)")
    max_side: int = Field(
        1280, gt=0, description="search boards on a copy downscaled to this longer side"
    )
    fix_k3: bool = Field(False, description="pinhole with k1 k2 p1 p2 only (k3 = 0)")
    fix_intrinsics: bool = Field(
        True, description="stereo: keep each camera's mono calibration and fit only R, T"
    )
    projector: ProjectorConfig = ProjectorConfig()


class ExtractConfig(_Frozen):
    """Dot extraction parameters.

    rel_threshold: binarise at this fraction of the local peak above background. snr: and at
    least this many noise sigmas of the smoothed image. detect_sigma: Gaussian smoothing (px)
    before binarisation (a light matched filter). window: size (px) of the local-peak window
    (below the dot spacing). min_area/max_area: accepted blob sizes (px); blobs touching the
    image border are dropped. background_px: size of the grey opening that estimates the
    background (above the dot size). window_sigma: Gaussian window (px) of the centre
    refinement (0: plain CoG).
    """

    rel_threshold: float = 0.3
    snr: float = 4.5
    detect_sigma: float = 1.0
    window: int = 9
    min_area: int = 3
    max_area: int = 400
    background_px: int = 17
    window_sigma: float = 2.0


class MatchConfig(_Frozen):
    """Correspondence parameters.

    z_min/z_max: working depths (metres along the camera z axis) bounding the epipolar segment.
    z_max reaches well beyond the targets (0.2 m): a surface farther than z_max has no true
    candidate, and a patch of it takes an alias inside the range (at 60 mm, 90 mm surfaces behind
    a 30 mm plane did), while the segment grows only from 7.4 to 8.6 dot pitches at this rig's
    2 mm baseline.
    epipolar_tol_px: largest distance (projector pixels) of a candidate from the segment.
    max_candidates: candidates kept per camera dot. min_consistent: consistent neighbours needed
    (and at least as many as inconsistent ones). neighbours: nearest camera dots checked.
    neighbour_reach: neighbours farther than this times the dot's nearest-neighbour distance are
    ignored. grid_tol: largest deviation (grid steps) of a neighbour from its predicted offset.
    iterations: most relabelling rounds. min_island: matches are linked where one finds the
    other a consistent neighbour; a group of fewer linked matches than this is rejected (a
    small patch that agrees only with itself: a few dots shifted together to an alias along
    the epipolar line, e.g. a surface beyond z_max); 0 or 1 keeps every group. line_k: a match
    whose centre lies farther from its epipolar segment than the matched dots' median distance
    plus line_k robust sigmas of it is rejected: its centre is biased across the line (a glint
    on the dot, a merged or cut blob), and so along it, which is its depth; 0 keeps all.
    group_k: a group of linked matches is kept only if, shifted by any grid step (shift_cols,
    shift_rows at most) that keeps at least half of it on the matrix, its squared distances
    from its epipolar segments grow by more than group_k^2 in units of the residual scale
    (the rig's calibrated scale combined with the scan's own robust spread across the lines);
    otherwise it is ambiguous and rejected; 0 keeps all.
    """

    z_min: float = 0.012
    z_max: float = 0.200
    epipolar_tol_px: float = 1.0
    max_candidates: int = 6
    min_consistent: int = 2
    neighbours: int = 4
    neighbour_reach: float = 2.5
    grid_tol: float = 0.5
    iterations: int = 20
    min_island: int = 6
    line_k: float = 15.0
    group_k: float = 5.0
    shift_cols: int = 9
    shift_rows: int = 2


class RefineConfig(_Frozen):
    """Second-pass parameters.

    reach: neighbourhood radius in dot-matrix steps of the surface checks. correct_reach: the
    same for the quadrics of the shape correction (wider: less noise in their slope and
    curvature, hence in the correction). min_quadric: fewest neighbours of a local
    quadric. clean_rms: largest rms (metres) of a clean local surface. surface_tol: a dot
    farther (metres) from its own local quadric and from every clean face around it (a crease
    dot: from every clean face) is rejected as off-surface (0: no check). strict_smooth: a dot
    on a smooth neighbourhood must lie within surface_tol of its own quadric (a clean face
    beside it does not do: at a face's outer edge a whole column of spots is cut, and the
    half-neighbourhood along that column agrees with its own biased dots). crease_tol: if > 0,
    a crease dot is tested against this tolerance (metres), and its own quadric counts too (a
    face too narrow for a clean half-neighbourhood of its own, e.g. a riser seen edge-on).
    correct: apply the expected-dot-shape correction. samples: spot samples per axis.
    spot_extent: spot half-width sampled (sigmas). max_offset_px: larger predicted offsets (a
    spot running off its local surface) are not applied. rounds: correction rounds.
    crease_k: a neighbourhood whose quadric rms exceeds crease_k times the scan's typical rms
    (scaled with depth^2) holds a crease: its dot is not corrected (the quadric spans two
    faces), and with surface_tol > 0 it is rejected unless it lies within surface_tol of a
    clean half-neighbourhood plane (rms below crease_k typical). one_sided: a crease dot that
    lies on the clean quadric of one side of its neighbourhood (`one_sided_surfaces`) is
    corrected on that surface and no longer counts as creased. side_min: fewest neighbours of
    such a one-sided quadric.
    """

    reach: int = 2
    correct_reach: int = 3
    min_quadric: int = 6
    clean_rms: float = 1e-3
    surface_tol: float = 0.0
    crease_tol: float = 0.0
    strict_smooth: bool = False
    correct: bool = True
    samples: int = 11
    spot_extent: float = 3.0
    max_offset_px: float = 0.8
    rounds: int = 2
    crease_k: float = 3.0
    trim_rounds: int = 3
    trim_k: float = 4.0
    one_sided: bool = True
    side_min: int = 12


class CreaseConfig(_Frozen):
    """Parameters of the crease-spot refit.

    samples: spot samples per axis (over +-extent sigmas). sigma_crease_px: the crease dots'
    centre uncertainty (camera px: image noise and the model's own error), where Huber's loss
    turns linear at twice it. min_dots: fewest crease dots touching a plane for it to be
    refitted; min_fraction: nor unless they number at least this fraction of its own kept dots
    (a face with many dots of its own learns little from its creases). max_change_deg: a refit
    turning a plane further than this is not taken (a model that does not hold). starts:
    Nelder-Mead starts (mrad of tilt along each in-plane axis).
    """

    samples: int = 17
    extent: float = 3.0
    sigma_crease_px: float = 0.2
    min_dots: int = 3
    min_fraction: float = 0.1
    max_change_deg: float = 3.0
    starts: tuple[tuple[float, float], ...] = ((0, 0), (6, 0), (-6, 0), (0, 6), (0, -6))


class DotsConfig(_Stage):
    """Active stereo with a projected dot matrix (engine/active): dot extraction, matching, the
    second pass over the matched points, the crease-spot refit of `fit planes --rig`."""

    extract: ExtractConfig = ExtractConfig()
    match: MatchConfig = MatchConfig()
    refine: RefineConfig = RefineConfig()
    crease: CreaseConfig = CreaseConfig()


class FringeDecodeConfig(_Stage):
    """Fringe decoding (engine/active/fringe/decode.py): phase, Gray code, unwrapping, validity."""

    min_modulation: float = Field(
        0.03, ge=0, description="smallest fringe modulation B kept, as a fraction of full scale"
    )
    min_contrast: float = Field(
        0.05, ge=0, description="smallest white - black difference kept, fraction of full scale"
    )
    max_unwrap_error: float = Field(
        0.25,
        gt=0,
        le=0.5,
        description="largest disagreement between a coarse (Gray code or longer period) and a "
        "fine phase before a pixel is invalid, in fine periods",
    )
    edge_margin: float = Field(
        0.3,
        ge=0,
        le=1,
        description="a Gray bit read with less margin than this (fraction of white - black) "
        "marks a pixel near a stripe edge: its phase is unwrapped against that edge",
    )


class FringeCalibConfig(_Stage):
    """`endofuse calibrate fringe`: display-target benchmarks, pose recovery, per-pixel ray
    fields."""

    knots: tuple[int, int] = Field(
        (8, 6), description="B-spline intervals of a ray field across the pixel grid (x, y)"
    )
    smoothing: float = Field(1e-6, ge=0, description="ray-field curvature penalty weight")
    outlier_sigma: float = Field(
        4.0, gt=0, description="crossings farther than this many robust sigmas off their ray drop"
    )
    iterations: int = Field(10, ge=1, description="pose / ray-field alternations at most")


class FringeScanConfig(_Stage):
    """`endofuse scan fringe`: homologous points, weighted multi-ray intersection, merging."""

    max_rays: int | None = Field(
        None, ge=2, le=16, description="projector ray + the K-1 best cameras (None: all)"
    )
    grid_step: int = Field(1, ge=1, description="projector pixels between reconstructed points")
    max_residual_um: float = Field(
        20.0, gt=0, description="a ray farther than this from its point is dropped, then re-solved"
    )
    min_rays: int = Field(2, ge=2, description="points need at least this many rays")
    max_noise_ratio: float = Field(
        3.0,
        ge=0,
        description="a point is kept where its predicted noise is at most this many times an "
        "in-focus camera's: 1 / sqrt(sum over its cameras of (m / m_focus)^2) <= ratio, m the "
        "camera's modulation there, m_focus its 95th percentile over the capture (0: keep all)",
    )
    projector_weight: float = Field(
        100.0,
        gt=0,
        description="the projector ray's weight as a multiple of the strongest camera ray's at "
        "that point (its pixel is exact, not measured; its ray is as wrong as its calibration)",
    )


class FringeConfig(_Stage):
    """Multi-view fringe projection (engine/active/fringe): decoding, calibration, scans."""

    decode: FringeDecodeConfig = FringeDecodeConfig()
    calib: FringeCalibConfig = FringeCalibConfig()
    scan: FringeScanConfig = FringeScanConfig()


class FitConfig(_Stage):
    """`endofuse fit plane|planes|cylinder|distance`: shapes fitted to a scan's points."""

    threshold_mm: float = Field(0.3, description="inlier distance (mm)")
    count: int = Field(3, description="planes: planes to find")
    min_points: int = Field(15, description="planes: smallest plane kept (points)")
    spot_test: bool = Field(
        True,
        description="planes: leave out the points whose projector spot reaches across the line "
        "where two found planes meet, then refit (a PLY from `scan dots`)",
    )
    exclude_creased: bool | None = Field(
        None,
        description="leave out points flagged `creased` by `scan dots` (None: the command's "
        "own default, planes no, cylinder yes)",
    )
    along_rays: bool = Field(
        True,
        description="cylinder: residuals along the viewing rays from the origin, weighted by "
        "range^2 (a scan in its camera frame); false: radial distances",
    )
    max_incidence_deg: float = Field(
        60.0, description="cylinder, along rays: points seen more obliquely are left out (90: kept)"
    )
    radius_mm: float = Field(
        0.0, description="distance: a pick is the centroid within this radius (0: nearest)"
    )


class EvalConfig(_Stage):
    """`endofuse eval traj|disparity`: how an estimate is compared with its reference."""

    align: Literal["se3", "sim3", "none"] = Field(
        "se3", description="traj: alignment before the ATE (sim3 for a mono run's scale)"
    )
    max_diff: float = Field(0.02, description="traj: max timestamp difference (s)")
    scale: float = Field(1.0, description="disparity: GT image value per pixel of disparity")


class SyntheticConfig(_Stage):
    """The synthetic stereo endoscope recording (`python -m frontends.sources.sim.synthetic`)."""

    seed: int = Field(0, description="scene, trajectory and noise seed")
    frames: int = Field(250, gt=0, description="sequence length")
    fps: float = Field(25.0, gt=0, description="frame rate")
    depth_every: int = Field(25, ge=0, description="GT depth of every n-th frame (0: none)")
    crf: int = Field(16, ge=0, le=51, description="libx264 quality (lower: better, bigger)")
    scene: Literal["tube", "plane"] = "tube"


class Config(_Stage):
    """The whole configuration, one model per stage: the SLAM stages, dense depth and fusion
    (`endofuse run`, `stereo`), texturing (`texture`), calibration (`calibrate`) and active
    light (`scan`, `fit`; the dot matrix in [dots], a later structured light in its own section).

    Every command takes the same TOML with --config and writes the resolved one (config.toml)
    beside its outputs; command-line options override it only when given.
    """

    tracking: TrackingConfig = TrackingConfig()
    keyframes: KeyframeConfig = KeyframeConfig()
    pose_graph: PoseGraphConfig = PoseGraphConfig()
    depth: StereoDepthConfig = StereoDepthConfig()
    mono_depth: MonoDepthConfig = MonoDepthConfig()
    fusion: FusionConfig = FusionConfig()
    run: RunConfig = RunConfig()
    loop: LoopConfig = LoopConfig()
    mono: MonoConfig = MonoConfig()
    texture: TextureConfig = TextureConfig()
    calibration: CalibrationConfig = CalibrationConfig()
    dots: DotsConfig = DotsConfig()
    fringe: FringeConfig = FringeConfig()
    fit: FitConfig = FitConfig()
    eval: EvalConfig = EvalConfig()
    synthetic: SyntheticConfig = SyntheticConfig()

    @classmethod
    def load(
        cls,
        path: str | Path | None,
        mode: str | None = None,
        overrides: dict[str, dict] | None = None,
    ) -> Config:
        """Load a TOML file over the defaults of a mode (missing keys take those defaults).

        Args:
            path: TOML file, or None for the defaults.
            mode: "stereo" (endoscope scale, the default), "rgbd" (room scale) or "mono".
            overrides: nested {section: {key: value}} over the file, e.g. the command-line
                options; None values are not given and leave the file's (or default) value.

        Raises:
            InputError: a missing or malformed file, an unknown section or key (named, with the
                file), a value of the wrong type or range.
        """
        data: dict = {}
        p = None if path is None else Path(path)
        if p is not None:
            if not p.is_file():
                raise InputError("config file not found", path=p)
            try:
                data = tomllib.loads(p.read_text())
            except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
                raise InputError(f"not valid TOML: {e}", path=p) from e
        merged = _merge(MODE_DEFAULTS.get(mode or "stereo", {}), data)
        if mode is not None:
            merged.setdefault("run", {})["mode"] = mode
        return _validate(cls, merged, overrides, p)

    def with_overrides(self, overrides: dict[str, dict]) -> Config:
        """A copy with the given values over this one's.

        Args:
            overrides: nested {section: {key: value}}; None values are not given.
        """
        return _validate(type(self), self.model_dump(exclude_unset=True), overrides, None)

    def to_toml(self) -> str:
        """The resolved configuration as TOML (every key, every section; a nested stage model
        as its own [section.sub] table). Config.load reads it back to an equal Config."""
        lines: list[str] = []
        _toml_table(self, "", lines)
        return "\n".join(lines).lstrip("\n") + "\n"


def _validate(cls: type[Config], data: dict, overrides: dict | None, path: Path | None) -> Config:
    """The Config of data with the given overrides over it; errors as one line naming the key
    (and the file when the key came from it)."""
    given = _given(overrides or {})
    try:
        return cls.model_validate(_merge(data, given))
    except ValidationError as e:
        err = e.errors()[0]
        key = ".".join(str(k) for k in err["loc"])
        where = "option" if _lookup(given, err["loc"]) else "key"
        if err["type"] == "extra_forbidden":
            msg = f"unknown {where} {key!r} in the config"
        else:
            msg = f"invalid config {where} {key!r}: {err['msg']} (got {err['input']!r})"
        raise InputError(msg, path=path if where == "key" else None) from None


def _toml_table(model: BaseModel, name: str, lines: list[str]) -> None:
    subs, own = [], []
    for key, value in model:
        if isinstance(value, BaseModel):
            subs.append((key, value))
        elif value is not None:
            own.append(f"{key} = {_toml_value(value)}")
    if own:
        lines += ([f"[{name}]"] if name else []) + own + [""]
    for key, value in subs:
        _toml_table(value, f"{name}.{key}" if name else key, lines)


def _merge(base: dict, extra: dict) -> dict:
    """base with extra's values over it, tables merged key by key (neither is changed)."""
    out = {k: _merge(v, {}) if isinstance(v, dict) else v for k, v in base.items()}
    for k, v in extra.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _given(overrides: dict) -> dict:
    """The overrides without the None (not given) values, at any depth."""
    out = {}
    for k, v in overrides.items():
        if isinstance(v, dict):
            if sub := _given(v):
                out[k] = sub
        elif v is not None:
            out[k] = v
    return out


def _lookup(tree: dict, loc: tuple) -> bool:
    """Whether the nested dict holds the key path loc."""
    for k in loc:
        if not isinstance(tree, dict) or k not in tree:
            return False
        tree = tree[k]
    return True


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
    if isinstance(v, tuple | list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return '"' + str(v).replace("\\", "\\\\").replace('"', '\\"') + '"'
