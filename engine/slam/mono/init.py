"""Two-view monocular initialisation: model selection between an essential matrix and a homography
(ORB-SLAM's symmetric-transfer scores), relative pose, and triangulation with parallax checks.

Pixel coordinates are in an undistorted pinhole image with intrinsics K. Poses are 4x4 float64:
T_1_0 maps camera-0 coordinates to camera 1. The translation is scaled so that |t| = `scale` (the
first baseline fixes the monocular scale; pass the metric baseline when it is known).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from engine.errors import TrackingError
from engine.types import F64

log = logging.getLogger(__name__)

B = npt.NDArray[np.bool_]
CHI2_1DOF = 3.841  # 95 % of chi-square with 1 dof (distance to an epipolar line)
CHI2_2DOF = 5.991  # 95 % of chi-square with 2 dof (point transfer)
HOMOGRAPHY_RATIO = 0.45  # ORB-SLAM: homography when S_H / (S_H + S_E) exceeds this


@dataclass(frozen=True)
class TwoView:
    """The result of a two-view initialisation.

    model: "essential" or "homography". T_1_0: camera 1 from camera 0 (|t| = scale).
    points0: Nx3 triangulated points in camera-0 coordinates for the matches where `inliers`.
    inliers: bool over the input matches (model inlier, in front of both cameras, small
    reprojection error, enough parallax). parallax_deg: median parallax of the inliers.
    score_h, score_e: the two model scores.
    """

    model: str
    T_1_0: F64
    points0: F64
    inliers: B
    parallax_deg: float
    score_h: float
    score_e: float


def score_homography(H: F64, uv0: F64, uv1: F64, sigma: float = 1.0) -> tuple[float, B]:
    """ORB-SLAM homography score: symmetric transfer error under a chi-square(2) gate.

    Args:
        H: 3x3 homography mapping image 0 to image 1. uv0, uv1: Nx2 matched pixels.
        sigma: pixel noise.

    Returns:
        (score, inlier mask).
    """
    Hinv = np.linalg.inv(H)

    def transfer(M: F64, a: F64, b: F64) -> F64:
        p = np.c_[a, np.ones(len(a))] @ M.T
        with np.errstate(divide="ignore", invalid="ignore"):
            q = p[:, :2] / p[:, 2:3]
        e = np.sum((q - b) ** 2, axis=1) / sigma**2
        return np.where(np.isfinite(e), e, np.inf)

    e1 = transfer(H, uv0, uv1)
    e0 = transfer(Hinv, uv1, uv0)
    ok = (e1 < CHI2_2DOF) & (e0 < CHI2_2DOF)
    score = np.sum(np.where(e1 < CHI2_2DOF, CHI2_2DOF - e1, 0)) + np.sum(
        np.where(e0 < CHI2_2DOF, CHI2_2DOF - e0, 0)
    )
    return float(score), ok


def score_essential(E: F64, uv0: F64, uv1: F64, K: F64, sigma: float = 1.0) -> tuple[float, B]:
    """ORB-SLAM fundamental score for an essential matrix: squared distances to the epipolar lines
    in both images, gated by chi-square(1) and scored against the chi-square(2) level.

    Args:
        E: 3x3 essential matrix (x1^T E x0 = 0 in normalised coordinates). uv0, uv1: Nx2 pixels.
        K: 3x3 intrinsics. sigma: pixel noise.

    Returns:
        (score, inlier mask).
    """
    Kinv = np.linalg.inv(K)
    F = Kinv.T @ E @ Kinv
    p0 = np.c_[uv0, np.ones(len(uv0))]
    p1 = np.c_[uv1, np.ones(len(uv1))]
    l1 = p0 @ F.T  # epipolar lines in image 1
    l0 = p1 @ F  # epipolar lines in image 0
    num = np.sum(p1 * l1, axis=1) ** 2
    d1 = num / np.maximum(l1[:, 0] ** 2 + l1[:, 1] ** 2, 1e-12) / sigma**2
    d0 = num / np.maximum(l0[:, 0] ** 2 + l0[:, 1] ** 2, 1e-12) / sigma**2
    ok = (d1 < CHI2_1DOF) & (d0 < CHI2_1DOF)
    score = np.sum(np.where(d1 < CHI2_1DOF, CHI2_2DOF - d1, 0)) + np.sum(
        np.where(d0 < CHI2_1DOF, CHI2_2DOF - d0, 0)
    )
    return float(score), ok


def triangulate(
    T_cam0_world: F64,
    T_cam1_world: F64,
    uv0: npt.ArrayLike,
    uv1: npt.ArrayLike,
    K: F64,
    max_reproj_px: float = 2.0,
) -> tuple[F64, F64, B]:
    """Linear triangulation of matches between two posed views, with cheirality, reprojection and
    parallax measured per point.

    Args:
        T_cam0_world, T_cam1_world: camera-from-world poses of the two views.
        uv0, uv1: Nx2 pixels. K: 3x3 intrinsics. max_reproj_px: reprojection gate in both views.

    Returns:
        (Nx3 world points, N parallax angles in degrees, N bool ok: in front of both cameras and
        reprojecting within max_reproj_px).
    """
    uv0 = np.asarray(uv0, np.float64).reshape(-1, 2)
    uv1 = np.asarray(uv1, np.float64).reshape(-1, 2)
    if len(uv0) == 0:
        return np.zeros((0, 3)), np.zeros(0), np.zeros(0, bool)
    P0 = K @ T_cam0_world[:3]
    P1 = K @ T_cam1_world[:3]
    X = cv2.triangulatePoints(P0, P1, uv0.T, uv1.T)
    with np.errstate(divide="ignore", invalid="ignore"):
        Xw = (X[:3] / X[3]).T
    ok = np.isfinite(Xw).all(axis=1)
    Xw = np.where(ok[:, None], Xw, 0.0)
    c0 = Xw @ T_cam0_world[:3, :3].T + T_cam0_world[:3, 3]
    c1 = Xw @ T_cam1_world[:3, :3].T + T_cam1_world[:3, 3]
    ok &= (c0[:, 2] > 0) & (c1[:, 2] > 0)
    for c, uv in ((c0, uv0), (c1, uv1)):
        with np.errstate(divide="ignore", invalid="ignore"):
            q = (c @ K.T)[:, :2] / c[:, 2:3]
        ok &= np.linalg.norm(q - uv, axis=1) < max_reproj_px
    # Parallax: the angle between the two viewing rays at the point.
    o0 = -T_cam0_world[:3, :3].T @ T_cam0_world[:3, 3]
    o1 = -T_cam1_world[:3, :3].T @ T_cam1_world[:3, 3]
    r0, r1 = Xw - o0, Xw - o1
    cosang = np.sum(r0 * r1, axis=1) / np.maximum(
        np.linalg.norm(r0, axis=1) * np.linalg.norm(r1, axis=1), 1e-300
    )
    par = np.degrees(np.arccos(np.clip(cosang, -1.0, 1.0)))
    return Xw, par, ok


def _essential(uv0: F64, uv1: F64, K: F64, threshold: float) -> F64 | None:
    """RANSAC essential matrix (OpenCV's USAC; its 5-point solver can assert on degenerate
    samples, then the plain RANSAC path is tried)."""
    for method in (cv2.USAC_DEFAULT, cv2.RANSAC):
        try:
            E, _ = cv2.findEssentialMat(uv0, uv1, K, method=method, prob=0.999, threshold=threshold)
            return E
        except cv2.error as e:
            log.debug("findEssentialMat failed (%s)", str(e).splitlines()[0])
    return None


def _pose(R: F64, t: F64) -> F64:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.ravel(t)
    return T


def _best_of(
    candidates: list[tuple[F64, F64, F64 | None]],
    uv0: F64,
    uv1: F64,
    K: F64,
    mask: B,
    min_parallax: float,
) -> tuple[F64, F64, F64, B, float] | None:
    """Pick the (R, t, plane normal) hypothesis that triangulates most points; None when
    ambiguous.

    A planar scene leaves two hypotheses that both explain the matches; among those within 75 %
    of the best count, the one whose plane faces the camera most (|n_z| largest) is taken (the
    surface in front of a scope mostly faces it)."""
    results = []
    for R, t, n in candidates:
        t = np.ravel(t) / max(np.linalg.norm(t), 1e-12)
        X, par, ok = triangulate(np.eye(4), _pose(R, t), uv0, uv1, K)
        ok &= mask
        nz = 1.0 if n is None else abs(float(np.ravel(n)[2]))
        results.append((int(ok.sum()), nz, R, t, X, ok, par))
    if not results or max(r[0] for r in results) == 0:
        return None
    n_best = max(r[0] for r in results)
    close = [r for r in results if r[0] > 0.75 * n_best]
    planar = all(c[2] is not None for c in candidates)
    if len(close) > 1 and not planar:
        return None
    _, _, R, t, X, ok, par = max(close, key=lambda r: (r[1], r[0]))
    med_par = float(np.median(par[ok]))
    return R, t, X, ok & (par >= 0.25 * min_parallax), med_par


def initialise_two_view(
    uv0: npt.ArrayLike,
    uv1: npt.ArrayLike,
    K: F64,
    min_parallax_deg: float = 1.0,
    min_inliers: int = 50,
    scale: float = 1.0,
    sigma: float = 1.0,
) -> TwoView:
    """Relative pose and 3-D points from matches between two views of an unknown scene.

    Both an essential matrix and a homography are fitted (RANSAC); ORB-SLAM's ratio of their
    scores picks the model (planar or low-parallax scenes favour the homography). The chosen model
    is decomposed, every hypothesis triangulated, and the one with most points in front of both
    cameras kept if it clearly beats the others.

    Args:
        uv0, uv1: Nx2 matched pixels in images 0 and 1 (undistorted). K: 3x3 intrinsics.
        min_parallax_deg: median parallax the triangulated points must reach.
        min_inliers: triangulated points required.
        scale: length of the baseline |t| (1: the first baseline is the unit; metres if known).
        sigma: pixel noise used by the scores.

    Returns:
        The TwoView result.

    Raises:
        TrackingError: too few matches, no parallax, or an ambiguous reconstruction.
    """
    uv0 = np.asarray(uv0, np.float64).reshape(-1, 2)
    uv1 = np.asarray(uv1, np.float64).reshape(-1, 2)
    n = len(uv0)
    if n < max(8, min_inliers):
        raise TrackingError(f"too few matches to initialise ({n}, need {max(8, min_inliers)})")
    flow = np.median(np.linalg.norm(uv1 - uv0, axis=1))
    if flow < 0.5:
        raise TrackingError(f"not enough parallax to initialise (median flow {flow:.2f} px)")
    # 1. Fit both models by RANSAC and score them the ORB-SLAM way.
    thr = np.sqrt(CHI2_2DOF) * sigma
    H, _ = cv2.findHomography(
        uv0, uv1, method=cv2.RANSAC, ransacReprojThreshold=thr, maxIters=500, confidence=0.999
    )
    E = _essential(uv0, uv1, K, np.sqrt(CHI2_1DOF) * sigma)
    s_h, in_h = (0.0, np.zeros(n, bool)) if H is None else score_homography(H, uv0, uv1, sigma)
    s_e, in_e = 0.0, np.zeros(n, bool)
    if E is not None:
        E = E[:3] if E.shape[0] > 3 else E
        s_e, in_e = score_essential(E, uv0, uv1, K, sigma)
    if s_h + s_e <= 0:
        raise TrackingError("no geometric model fits the matches")
    ratio = s_h / (s_h + s_e)
    model = "homography" if ratio > HOMOGRAPHY_RATIO else "essential"
    # 2. Decompose the chosen model into pose hypotheses.
    if model == "homography":
        _, Rs, ts, ns = cv2.decomposeHomographyMat(H, K)
        cands = [(R, t, n) for R, t, n in zip(Rs, ts, ns, strict=True) if np.linalg.norm(t) > 1e-9]
        mask = in_h
    else:
        R1, R2, t = cv2.decomposeEssentialMat(E)
        cands = [(R1, t, None), (R1, -t, None), (R2, t, None), (R2, -t, None)]
        mask = in_e
    # 3. Triangulate every hypothesis; keep the clear winner.
    best = _best_of(cands, uv0, uv1, K, mask, min_parallax_deg)
    if best is None:
        raise TrackingError(f"ambiguous two-view reconstruction ({model}); need more motion")
    R, t, X, ok, med_par = best
    if med_par < min_parallax_deg:
        raise TrackingError(
            f"not enough parallax to initialise (median {med_par:.2f} deg, need "
            f"{min_parallax_deg:.2f})"
        )
    if ok.sum() < min_inliers:
        raise TrackingError(f"too few triangulated points ({int(ok.sum())}, need {min_inliers})")
    log.info(
        "initialised by %s (R_H %.2f): %d points, median parallax %.2f deg",
        model,
        ratio,
        int(ok.sum()),
        med_par,
    )
    return TwoView(model, _pose(R, t * scale), X[ok] * scale, ok, med_par, s_h, s_e)
