"""Descriptor matching against a brute-force reference written here (Hamming distances by
np.unpackbits) and against constructed cases with a known answer."""

from __future__ import annotations

import numpy as np

from engine.geometry.matching import mutual_matches, ratio_matches


def _hamming(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.unpackbits(a[:, None, :] ^ b[None, :, :], axis=2).sum(2)


def _reference(a, b, max_dist, ratio, both_ways):
    """Brute force: nearest and second nearest of every descriptor, lowest index on ties."""
    D = _hamming(a, b)

    def one_way(D):
        j = np.argmin(D, 1)
        part = np.sort(D, 1)
        ok = (part[:, 0] <= max_dist) & (part[:, 0] < ratio * part[:, 1])
        return j, ok

    j, ok_ab = one_way(D)
    i_back, ok_ba = one_way(D.T)
    i = np.arange(len(a))
    keep = ok_ab & (i_back[j] == i)
    if both_ways:
        keep &= ok_ba[j]
    return np.stack([i[keep], j[keep]], 1)


def _descriptors(seed: int):
    """Near-duplicate descriptors (a few flipped bits): many close and tied distances."""
    rng = np.random.default_rng(seed)
    base = rng.integers(0, 256, (40, 32), dtype=np.uint8)
    a = base[rng.integers(0, 40, rng.integers(10, 80))]
    b = base[rng.integers(0, 40, rng.integers(10, 80))]
    flips = [np.packbits(rng.random((len(x), 256)) < 0.02, axis=1) for x in (a, b)]
    return a ^ flips[0], b ^ flips[1]


def test_matches_equal_the_brute_force_reference():
    total = 0
    for seed in range(60):
        a, b = _descriptors(seed)
        for both in (True, False):
            got = mutual_matches(a, b, 64, 0.8, ratio_both_ways=both)
            np.testing.assert_array_equal(got, _reference(a, b, 64, 0.8, both))
            total += len(got)
        one = ratio_matches(a, b, 64, 0.8)
        j = np.argmin(_hamming(a, b), 1)
        D = np.sort(_hamming(a, b), 1)
        ok = (D[:, 0] <= 64) & (D[:, 0] < 0.8 * D[:, 1])
        np.testing.assert_array_equal(one, np.stack([np.flatnonzero(ok), j[ok]], 1))
    assert total > 500  # the cases hold matches, not only rejections


def test_known_permutation_is_recovered_and_ambiguous_ones_rejected():
    rng = np.random.default_rng(7)
    a = rng.integers(0, 256, (50, 32), dtype=np.uint8)
    perm = rng.permutation(50)
    b = a[perm] ^ np.packbits(rng.random((50, 256)) < 0.03, axis=1)  # ~8 bits flipped
    m = mutual_matches(a, b)
    np.testing.assert_array_equal(m[:, 0], np.arange(50))
    np.testing.assert_array_equal(perm[m[:, 1]], np.arange(50))
    # A twin of b's match for a[0]: equally near, so the ratio test drops a[0].
    twin = np.vstack([b, b[m[0, 1]]])
    m2 = mutual_matches(a, twin)
    assert 0 not in m2[:, 0] and len(m2) == 49
    # max_dist keeps exactly the pairs whose flipped bits are at most that many.
    flipped = _hamming(a, b)[np.arange(50), np.argsort(perm)]
    near = ratio_matches(a, b, max_dist=6)
    np.testing.assert_array_equal(near[:, 0], np.flatnonzero(flipped <= 6))
    assert 0 < len(near) < 50
    assert len(mutual_matches(a, b[:1])) == 0 and len(ratio_matches(a[:0], b)) == 0
