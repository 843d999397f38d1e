"""Place recognition: rotation-aware ORB descriptors at tracked features, a flat bag of binary words
(k-majority vocabulary trained on the run's own keyframes), a tf-idf keyframe index with DBoW2's
L1 score. Descriptor matching and the Sim(3) between two keyframes' landmark sets are in
engine.geometry.
"""

from __future__ import annotations

import logging

import cv2
import numpy as np
import numpy.typing as npt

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
