"""Place recognition: rotation-aware ORB descriptors at tracked features, a flat bag of binary words
(k-majority vocabulary trained on the run's own keyframes), a tf-idf keyframe index with DBoW2's
L1 score, descriptor matching and a RANSAC Sim(3) between two keyframes' landmark sets.
"""

from __future__ import annotations

import logging

import cv2
import numpy as np
import numpy.typing as npt

from engine.types import F64

log = logging.getLogger(__name__)

U8 = npt.NDArray[np.uint8]
PATCH_RADIUS = 15  # ORB's 31x31 patch


def _orientation(grey: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Intensity-centroid angle (degrees) of a disc patch around each point (ORB's rule)."""
    r = PATCH_RADIUS
    yy, xx = np.mgrid[-r : r + 1, -r : r + 1]
    disc = (xx**2 + yy**2) <= r * r
    dx, dy = xx[disc], yy[disc]
    ij = np.round(uv).astype(int)
    vals = grey[ij[:, 1, None] + dy[None], ij[:, 0, None] + dx[None]].astype(np.float32)
    m10 = vals @ dx.astype(np.float32)
    m01 = vals @ dy.astype(np.float32)
    return np.degrees(np.arctan2(m01, m10)) % 360.0


def orb_at(grey: np.ndarray, uv: np.ndarray, orb: cv2.ORB) -> tuple[U8, npt.NDArray[np.bool_]]:
    """Rotation-invariant ORB descriptors at given pixel positions.

    Args:
        grey: uint8 image. uv: Nx2 positions. orb: a cv2.ORB (only its descriptor is used).

    Returns:
        (Mx32 uint8 descriptors for the kept points, N bool: which points got one; points too
        close to the border get none).
    """
    h, w = grey.shape[:2]
    m = PATCH_RADIUS + 8
    keep = (uv[:, 0] >= m) & (uv[:, 1] >= m) & (uv[:, 0] < w - m) & (uv[:, 1] < h - m)
    idx = np.flatnonzero(keep)
    if len(idx) == 0:
        return np.zeros((0, 32), np.uint8), keep
    ang = _orientation(grey, uv[idx])
    kps = [
        cv2.KeyPoint(float(uv[i, 0]), float(uv[i, 1]), 31.0, float(a), 0, 0, int(n))
        for n, (i, a) in enumerate(zip(idx, ang, strict=True))
    ]
    kps, desc = orb.compute(grey, kps)
    got = np.zeros(len(uv), bool)
    if desc is None or not kps:
        return np.zeros((0, 32), np.uint8), got
    order = np.array([k.class_id for k in kps])
    got[idx[order]] = True
    # Restore the input order of the kept points.
    desc = desc[np.argsort(order)]
    return desc, got


def _bits(desc: U8) -> np.ndarray:
    return np.unpackbits(desc, axis=1).astype(np.float32)


def hamming_matrix(a: U8, b: U8) -> np.ndarray:
    """All pairwise Hamming distances between two sets of 256-bit descriptors (float32 NxM)."""
    A, Bm = _bits(a), _bits(b)
    return A.sum(1)[:, None] + Bm.sum(1)[None, :] - 2.0 * (A @ Bm.T)


class Vocabulary:
    """A flat vocabulary of binary words trained by k-majority (k-means under Hamming distance).

    Args:
        words: number of words. iterations: k-majority rounds. seed: initialisation.
    """

    def __init__(self, words: int = 256, iterations: int = 6, seed: int = 0):
        self.n_words = words
        self.iterations = iterations
        self.seed = seed
        self.centres: np.ndarray | None = None  # (K, 256) float32 bits
        self.idf: np.ndarray | None = None

    @property
    def trained(self) -> bool:
        return self.centres is not None

    def train(self, descriptors: U8, n_docs: list[int] | None = None) -> None:
        """Train the words on descriptors (Nx32 uint8) and their idf.

        Args:
            descriptors: training descriptors (all keyframes' stacked).
            n_docs: descriptors per keyframe (their order in `descriptors`), for the idf.
        """
        rng = np.random.default_rng(self.seed)
        X = _bits(descriptors)
        k = min(self.n_words, len(X))
        C = X[rng.choice(len(X), k, replace=False)]
        for _ in range(self.iterations):
            lab = self._assign(X, C)
            for w in range(k):
                sel = X[lab == w]
                if len(sel):
                    C[w] = (sel.mean(0) > 0.5).astype(np.float32)
        self.centres = C
        lab = self._assign(X, C)
        # Inverse document frequency over the training keyframes.
        sizes = n_docs or [len(X)]
        df = np.zeros(k)
        start = 0
        for n in sizes:
            df[np.unique(lab[start : start + n])] += 1
            start += n
        self.idf = np.log(len(sizes) / np.maximum(df, 1)) + 1e-3

    @staticmethod
    def _assign(X: np.ndarray, C: np.ndarray) -> np.ndarray:
        d = X.sum(1)[:, None] + C.sum(1)[None, :] - 2.0 * (X @ C.T)
        return np.argmin(d, axis=1)

    def transform(self, descriptors: U8) -> np.ndarray:
        """L1-normalised tf-idf bag-of-words vector of one keyframe's descriptors."""
        assert self.centres is not None and self.idf is not None
        v = np.zeros(len(self.centres))
        if len(descriptors):
            lab = self._assign(_bits(descriptors), self.centres)
            np.add.at(v, lab, 1.0)
        v *= self.idf
        return v / max(v.sum(), 1e-12)


class PlaceIndex:
    """Keyframe bag-of-words index; trains its vocabulary on the first `train_after` keyframes.

    Args:
        vocabulary: an untrained or trained Vocabulary. train_after: keyframes to collect first.
    """

    def __init__(self, vocabulary: Vocabulary | None = None, train_after: int = 8):
        self.voc = vocabulary or Vocabulary()
        self.train_after = train_after
        self._raw: dict[int, U8] = {}
        self.vectors: dict[int, np.ndarray] = {}

    def add(self, kf_id: int, descriptors: U8) -> None:
        """Index one keyframe's descriptors."""
        if self.voc.trained:
            self.vectors[kf_id] = self.voc.transform(descriptors)
            return
        self._raw[kf_id] = descriptors
        if len(self._raw) >= self.train_after:
            ids = sorted(self._raw)
            self.voc.train(np.vstack([self._raw[k] for k in ids]), [len(self._raw[k]) for k in ids])
            for k in ids:
                self.vectors[k] = self.voc.transform(self._raw[k])
            self._raw = {}
            log.info("place vocabulary trained on %d keyframes", len(ids))

    def query(self, descriptors: U8, exclude: set[int] | None = None) -> list[tuple[int, float]]:
        """Indexed keyframes by decreasing similarity (DBoW2 L1 score in [0, 1]).

        Args:
            descriptors: the query's descriptors. exclude: keyframe ids to skip.

        Returns:
            [(keyframe id, score)], best first (empty until the vocabulary is trained).
        """
        if not self.voc.trained or not self.vectors:
            return []
        q = self.voc.transform(descriptors)
        ids = [k for k in self.vectors if not exclude or k not in exclude]
        if not ids:
            return []
        M = np.stack([self.vectors[k] for k in ids])
        s = 1.0 - 0.5 * np.abs(M - q[None]).sum(1)
        order = np.argsort(-s)
        return [(ids[i], float(s[i])) for i in order]


def match_descriptors(a: U8, b: U8, max_dist: float = 64.0, ratio: float = 0.8) -> np.ndarray:
    """Mutual nearest-neighbour matches under Hamming distance with a ratio test.

    Returns:
        Mx2 int array of (index in a, index in b).
    """
    if len(a) == 0 or len(b) < 2:
        return np.zeros((0, 2), int)
    D = hamming_matrix(a, b)
    j = np.argmin(D, 1)
    i_back = np.argmin(D, 0)
    part = np.partition(D, 1, axis=1)
    best, second = part[:, 0], part[:, 1]
    i = np.arange(len(a))
    ok = (i_back[j] == i) & (best <= max_dist) & (best < ratio * second)
    return np.stack([i[ok], j[ok]], axis=1)


def umeyama(P: F64, Q: F64, with_scale: bool = True) -> tuple[float, F64, F64]:
    """Least-squares similarity with Q ~ s R P + t (Umeyama 1991).

    Returns:
        (s, R 3x3, t 3).
    """
    mp, mq = P.mean(0), Q.mean(0)
    Pc, Qc = P - mp, Q - mq
    U, S, Vt = np.linalg.svd(Qc.T @ Pc / len(P))
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1
    R = U @ D @ Vt
    s = float(np.trace(np.diag(S) @ D) / max((Pc**2).sum() / len(P), 1e-300)) if with_scale else 1.0
    return s, R, mq - s * R @ mp


def estimate_sim3(
    P: F64, Q: F64, rel_tol: float = 0.05, iterations: int = 200, seed: int = 0
) -> tuple[F64 | None, npt.NDArray[np.bool_]]:
    """RANSAC Sim(3) mapping points P onto Q (each in its own camera frame).

    A pair is an inlier when |s R p + t - q| < rel_tol |q| (a depth-relative gate).

    Args:
        P, Q: Nx3 corresponding points. rel_tol: relative gate. iterations: RANSAC samples.

    Returns:
        (4x4 [sR t; 0 1] or None when fewer than 3 inliers, N bool inliers).
    """
    n = len(P)
    best = np.zeros(n, bool)
    if n < 3:
        return None, best
    rng = np.random.default_rng(seed)
    gate = rel_tol * np.linalg.norm(Q, axis=1)
    for _ in range(iterations):
        idx = rng.choice(n, 3, replace=False)
        s, R, t = umeyama(P[idx], Q[idx])
        if not np.isfinite(s) or s <= 0:
            continue
        inl = np.linalg.norm(P @ (s * R).T + t - Q, axis=1) < gate
        if inl.sum() > best.sum():
            best = inl
    if best.sum() < 3:
        return None, best
    # Refine on the inliers, then re-score.
    s, R, t = umeyama(P[best], Q[best])
    best = np.linalg.norm(P @ (s * R).T + t - Q, axis=1) < gate
    S = np.eye(4)
    S[:3, :3] = s * R
    S[:3, 3] = t
    return S, best


def project_points(S: F64, P: F64, K: F64) -> tuple[F64, npt.NDArray[np.bool_]]:
    """Pixels of points P mapped by the similarity S ([sR t; 0 1]) into a pinhole camera K.

    Returns:
        (Nx2 pixels, N bool: in front of the camera).
    """
    Q = P @ S[:3, :3].T + S[:3, 3]
    front = Q[:, 2] > 1e-9
    q = (Q @ K.T)[:, :2] / np.where(front, Q[:, 2], 1.0)[:, None]
    return q, front


def sim3_reprojection_errors(
    S: F64, Pa: F64, uvb: F64, Pb: F64, uva: F64, K: F64
) -> tuple[F64, F64]:
    """Reprojection errors of a similarity S_b_a between two cameras of the same intrinsics.

    Args:
        S: 4x4 [sR t; 0 1] mapping camera-a points to camera b. Pa, uvb: points of camera a and
            their observed pixels in image b. Pb, uva: points of camera b and their pixels in a.
        K: 3x3 intrinsics.

    Returns:
        (errors (px) of Pa projected into b, errors of Pb projected into a; inf behind a camera).
    """
    qa, fa = project_points(S, Pa, K)
    qb, fb = project_points(np.linalg.inv(S), Pb, K)
    ea = np.where(fa, np.linalg.norm(qa - uvb, axis=1), np.inf)
    eb = np.where(fb, np.linalg.norm(qb - uva, axis=1), np.inf)
    return ea, eb


def _umeyama_batch(
    P: np.ndarray, Q: np.ndarray, with_scale: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """Umeyama similarities (rigid motions without scale) of a batch of point samples (B,n,3)
    -> (B,4,4) [sR t], valid (B,)."""
    mp, mq = P.mean(1, keepdims=True), Q.mean(1, keepdims=True)
    Pc, Qc = P - mp, Q - mq
    U, S, Vt = np.linalg.svd(np.einsum("bni,bnj->bij", Qc, Pc) / P.shape[1])
    d = np.sign(np.linalg.det(U) * np.linalg.det(Vt))
    D = np.ones((len(P), 3))
    D[:, 2] = d
    R = np.einsum("bij,bj,bjk->bik", U, D, Vt)
    var = (Pc**2).sum((1, 2)) / P.shape[1]
    s = (S * D).sum(1) / np.maximum(var, 1e-300) if with_scale else np.ones(len(P))
    M = np.tile(np.eye(4), (len(P), 1, 1))
    M[:, :3, :3] = s[:, None, None] * R
    M[:, :3, 3] = mq[:, 0] - np.einsum("bij,bj->bi", M[:, :3, :3], mp[:, 0])
    return M, np.isfinite(s) & (s > 0) & (var > 1e-18)


def ransac_sim3(
    Pa: F64,
    Pb: F64,
    uva: F64,
    uvb: F64,
    K: F64,
    gate_px: float = 4.0,
    iterations: int = 300,
    seed: int = 0,
    with_scale: bool = True,
) -> tuple[F64 | None, npt.NDArray[np.bool_]]:
    """RANSAC Sim(3) S_b_a from 3-D/3-D pairs scored by reprojection in both images (ORB-SLAM);
    with_scale=False: a rigid SE(3) motion (stereo, metric).

    A pair is an inlier when a's point reprojects within gate_px of its pixel in b and b's point
    within gate_px of its pixel in a.

    Args:
        Pa, Pb: Nx3 corresponding points in cameras a and b. uva, uvb: their Nx2 pixels.
        K: 3x3 intrinsics. gate_px: inlier gate. iterations: samples. seed: sampling.

    Returns:
        (4x4 [sR t; 0 1] refit on the inliers, or None below 3 inliers; N bool inliers).
    """
    n = len(Pa)
    if n < 3:
        return None, np.zeros(n, bool)
    rng = np.random.default_rng(seed)
    # All minimal samples at once: three distinct pairs each.
    idx = np.argsort(rng.random((iterations, n)), axis=1)[:, :3]
    M, valid = _umeyama_batch(Pa[idx], Pb[idx], with_scale)
    M, Mi = M[valid], np.linalg.inv(M[valid])

    def errors(M: np.ndarray, P: np.ndarray, uv: np.ndarray) -> np.ndarray:
        Q = np.einsum("bij,nj->bni", M[:, :3, :3], P) + M[:, None, :3, 3]
        z = Q[..., 2]
        q = np.einsum("ij,bnj->bni", K, Q)[..., :2] / np.where(z > 1e-9, z, 1.0)[..., None]
        return np.where(z > 1e-9, np.linalg.norm(q - uv[None], axis=2), np.inf)

    inl = (errors(M, Pa, uvb) < gate_px) & (errors(Mi, Pb, uva) < gate_px)
    if not len(inl) or inl.sum(1).max() < 3:
        return None, np.zeros(n, bool)
    best = inl[np.argmax(inl.sum(1))]
    s, R, t = umeyama(Pa[best], Pb[best], with_scale)
    S = np.eye(4)
    S[:3, :3], S[:3, 3] = s * R, t
    ea, eb = sim3_reprojection_errors(S, Pa, uvb, Pb, uva, K)
    return S, (ea < gate_px) & (eb < gate_px)


def refine_sim3(S: F64, Pa: F64, uvb: F64, Pb: F64, uva: F64, K: F64, huber_px: float = 2.0) -> F64:
    """Similarity S_b_a minimising the robust reprojection errors in both images.

    Args:
        S: initial 4x4 [sR t; 0 1]. Pa, uvb: camera-a points and their pixels in image b.
        Pb, uva: camera-b points and their pixels in image a. K: intrinsics.
        huber_px: Huber threshold (px).

    Returns:
        The refined 4x4 similarity.
    """
    from scipy.optimize import least_squares
    from scipy.spatial.transform import Rotation

    s0 = float(np.cbrt(np.linalg.det(S[:3, :3])))

    def matrix(x: np.ndarray) -> F64:
        M = np.eye(4)
        M[:3, :3] = np.exp(x[6]) * Rotation.from_rotvec(x[:3]).as_matrix()
        M[:3, 3] = x[3:6]
        return M

    def residuals(x: np.ndarray) -> np.ndarray:
        M = matrix(x)
        qa, _ = project_points(M, Pa, K)
        qb, _ = project_points(np.linalg.inv(M), Pb, K)
        return np.concatenate([(qa - uvb).ravel(), (qb - uva).ravel()])

    x0 = np.r_[Rotation.from_matrix(S[:3, :3] / s0).as_rotvec(), S[:3, 3], np.log(s0)]
    sol = least_squares(residuals, x0, loss="huber", f_scale=huber_px, max_nfev=50)
    return matrix(sol.x)
