"""Binary descriptor matching (ORB, 256 bits) under Hamming distance with Lowe's ratio test."""

from __future__ import annotations

import cv2
import numpy as np
import numpy.typing as npt

U8 = npt.NDArray[np.uint8]
I64 = npt.NDArray[np.int64]


def ratio_matches(a: U8, b: U8, max_dist: float = 64.0, ratio: float = 0.8) -> I64:
    """Nearest neighbours in b of a's descriptors that pass the distance and ratio tests.

    A descriptor of a is matched to its nearest one in b when that distance is at most max_dist
    and below ratio times the second nearest (OpenCV's brute-force Hamming matcher).

    Args:
        a, b: (N, 32) and (M, 32) uint8 descriptors. max_dist: Hamming bits. ratio: Lowe's ratio.

    Returns:
        (K, 2) int64 (index in a, index in b), a's indices increasing; empty when b has fewer
        than two descriptors (no ratio test is possible).
    """
    if len(a) == 0 or len(b) < 2:
        return np.zeros((0, 2), np.int64)
    knn = cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(a, b, k=2)
    m = [
        (p[0].queryIdx, p[0].trainIdx)
        for p in knn
        if len(p) == 2 and p[0].distance <= max_dist and p[0].distance < ratio * p[1].distance
    ]
    return np.array(m, np.int64).reshape(-1, 2)


def mutual_matches(
    a: U8, b: U8, max_dist: float = 64.0, ratio: float = 0.8, ratio_both_ways: bool = True
) -> I64:
    """Mutual nearest neighbours: a's descriptor i and b's j, each the other's nearest.

    Args:
        a, b: (N, 32) and (M, 32) uint8 descriptors. max_dist, ratio: as `ratio_matches`.
        ratio_both_ways: the distance and ratio tests in both directions (the stereo loop);
            False: only from a to b, the way back only has to be the plain nearest neighbour
            (the monocular loop and relocalisation).

    Returns:
        (K, 2) int64 (index in a, index in b), a's indices increasing.
    """
    ab = ratio_matches(a, b, max_dist, ratio)
    if len(ab) == 0:
        return ab
    if ratio_both_ways:
        ba = ratio_matches(b, a, max_dist, ratio)
    else:
        nn = cv2.BFMatcher(cv2.NORM_HAMMING).match(b, a)
        ba = np.array([(m.queryIdx, m.trainIdx) for m in nn], np.int64).reshape(-1, 2)
    back = np.full(len(b), -1, np.int64)
    back[ba[:, 0]] = ba[:, 1]
    return ab[back[ab[:, 1]] == ab[:, 0]]
