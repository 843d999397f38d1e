"""Alignment core against independent references: OpenCV's Umeyama (estimateAffine3D), scipy's
Kabsch (Rotation.align_vectors), OpenCV's projection (projectPoints), and known similarities
seen by two cameras with noise and 40 % outliers."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from engine.geometry.align import (
    project_points,
    ransac_alignment,
    refine_alignment,
    reprojection_errors,
    similarity,
    umeyama,
    umeyama_batch,
)

K = np.array([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])


def _truth(with_scale: bool) -> np.ndarray:
    R = cv2.Rodrigues(np.array([0.05, -0.2, 0.1]))[0]
    return similarity(R, np.array([0.3, -0.05, 0.2]), 1.7 if with_scale else 1.0)


def _two_views(S_b_a: np.ndarray, n: int, outliers: float, seed: int, noise_px: float = 0.3):
    """Points in front of camera a, mapped into b by S_b_a; pixels by cv2.projectPoints with
    noise; the first `outliers` share of the pairs get b-points of other, random places."""
    rng = np.random.default_rng(seed)
    Pa = np.column_stack([rng.uniform(-1, 1, (n, 2)) * 2.0, rng.uniform(3.0, 6.0, n)])
    Pb = Pa @ S_b_a[:3, :3].T + S_b_a[:3, 3]
    bad = np.arange(n) < int(round(outliers * n))
    Pb[bad] = np.column_stack(
        [rng.uniform(-1, 1, (bad.sum(), 2)) * 2.0, rng.uniform(3.0, 6.0, bad.sum())]
    )
    zero = np.zeros(3)

    def pix(P):
        uv = cv2.projectPoints(P, zero, zero, K, None)[0].reshape(-1, 2)
        return uv + rng.normal(0, noise_px, uv.shape)

    return Pa, Pb, pix(Pa), pix(Pb), ~bad


def _angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    return float(np.degrees(np.linalg.norm(cv2.Rodrigues(Ra.T @ Rb)[0])))


@pytest.mark.parametrize("with_scale", [False, True])
def test_umeyama_matches_opencv_on_noisy_points(with_scale):
    rng = np.random.default_rng(1)
    src = rng.normal(size=(60, 3))
    T = _truth(with_scale)
    dst = src @ T[:3, :3].T + T[:3, 3] + rng.normal(0, 0.02, src.shape)
    R, t, s = umeyama(src, dst, with_scale=with_scale)
    Rt, cv_scale = cv2.estimateAffine3D(src, dst, force_rotation=True)
    if with_scale:
        np.testing.assert_allclose(s, cv_scale, rtol=1e-9)
        np.testing.assert_allclose(R, Rt[:, :3], atol=1e-9)
        np.testing.assert_allclose(t, Rt[:, 3], atol=1e-9)
    else:
        # scipy's Kabsch on the centred sets: the rotation of the rigid least-squares fit.
        Rk, _ = Rotation.align_vectors(dst - dst.mean(0), src - src.mean(0))
        np.testing.assert_allclose(R, Rk.as_matrix(), atol=1e-9)
        np.testing.assert_allclose(t, dst.mean(0) - R @ src.mean(0), atol=1e-12)
        assert s == 1.0
    # Noise of 2 cm on unit-spread points leaves the known transform within a degree.
    assert _angle_deg(R, T[:3, :3] / np.cbrt(np.linalg.det(T[:3, :3]))) < 1.0


def test_umeyama_batch_equals_one_by_one_and_flags_degenerate_sets():
    rng = np.random.default_rng(2)
    src = rng.normal(size=(5, 4, 3))
    dst = src @ _truth(True)[:3, :3].T + rng.normal(0, 0.05, src.shape)
    src[3] = np.outer(np.arange(4.0), [1.0, 2.0, 3.0])  # collinear: rotation undetermined
    R, t, s, valid = umeyama_batch(src, dst, with_scale=True)
    np.testing.assert_array_equal(valid, [True, True, True, False, True])
    for b in (0, 1, 2, 4):
        Rb, tb, sb = umeyama(src[b], dst[b], with_scale=True)
        np.testing.assert_allclose(R[b], Rb, atol=1e-12)
        np.testing.assert_allclose(t[b], tb, atol=1e-12)
        np.testing.assert_allclose(s[b], sb, rtol=1e-12)


def test_project_points_matches_opencv():
    rng = np.random.default_rng(3)
    P = np.column_stack([rng.normal(size=(30, 2)), rng.uniform(2, 5, 30)])
    S = _truth(True)
    uv, front = project_points(S, P, K)
    s = np.cbrt(np.linalg.det(S[:3, :3]))
    # A similarity projects like the rigid motion of the scaled-down translation.
    rvec = cv2.Rodrigues(S[:3, :3] / s)[0]
    ref = cv2.projectPoints(P, rvec, S[:3, 3] / s, K, None)[0].reshape(-1, 2)
    np.testing.assert_allclose(uv, ref, atol=1e-9)
    assert front.all()


@pytest.mark.parametrize("with_scale", [False, True])
def test_ransac_finds_the_inliers_among_40_percent_outliers(with_scale):
    S_true = _truth(with_scale)
    Pa, Pb, uva, uvb, truth = _two_views(S_true, 200, 0.4, seed=4)
    S, inl = ransac_alignment(Pa, Pb, uva, uvb, K, 3.0, 300, with_scale)
    assert S is not None
    # Every true pair within the gate is kept, none of the random ones.
    np.testing.assert_array_equal(inl, truth)
    ea, eb = reprojection_errors(S, Pa[truth], uvb[truth], Pb[truth], uva[truth], K)
    assert np.sqrt(np.mean(ea**2)) < 0.6 and np.sqrt(np.mean(eb**2)) < 0.6
    s = np.cbrt(np.linalg.det(S[:3, :3]))
    s_true = np.cbrt(np.linalg.det(S_true[:3, :3]))
    assert abs(s / s_true - 1) < 0.01
    assert _angle_deg(S[:3, :3] / s, S_true[:3, :3] / s_true) < 0.2
    np.testing.assert_allclose(S[:3, 3], S_true[:3, 3], atol=0.02)
    if not with_scale:
        np.testing.assert_allclose(S[:3, :3] @ S[:3, :3].T, np.eye(3), atol=1e-12)


def test_ransac_gives_up_without_three_consistent_pairs():
    rng = np.random.default_rng(5)
    Pa = np.column_stack([rng.normal(size=(12, 2)), rng.uniform(2, 5, 12)])
    Pb = np.column_stack([rng.normal(size=(12, 2)), rng.uniform(2, 5, 12)])
    uva, uvb = project_points(np.eye(4), Pb, K)[0], project_points(np.eye(4), Pa, K)[0]
    uva = uva + 100.0  # no pair agrees
    S, inl = ransac_alignment(Pa, Pb, uva, uvb, K, 1.0, 100, True)
    assert S is None and not inl.any()
    S, inl = ransac_alignment(Pa[:2], Pb[:2], uva[:2], uvb[:2], K, 1.0, 100, True)
    assert S is None and inl.shape == (2,)


@pytest.mark.parametrize("with_scale", [False, True])
def test_refine_recovers_the_truth_from_a_perturbed_start(with_scale):
    S_true = _truth(with_scale)
    # The refit runs on RANSAC's inliers: no outliers here, 0.5 px of noise.
    Pa, Pb, uva, uvb, _ = _two_views(S_true, 150, 0.0, seed=6, noise_px=0.5)
    # The sets need not correspond: drop a few of each side.
    Pa, uvb = Pa[5:], uvb[5:]
    Pb, uva = Pb[:-5], uva[:-5]
    d = similarity(cv2.Rodrigues(np.array([0.02, 0.01, -0.015]))[0], [0.05, -0.03, 0.04])
    S0 = d @ S_true
    if with_scale:
        S0[:3, :3] *= 1.05
    S = refine_alignment(S0, Pa, uvb, Pb, uva, K, with_scale, huber_px=2.0)
    s, s_true = np.cbrt(np.linalg.det(S[:3, :3])), np.cbrt(np.linalg.det(S_true[:3, :3]))
    # From 1.7 deg, 7 cm and 5 % off to within a few hundredths and a few millimetres.
    assert _angle_deg(S[:3, :3] / s, S_true[:3, :3] / s_true) < 0.05
    np.testing.assert_allclose(S[:3, 3], S_true[:3, 3], atol=5e-3)
    np.testing.assert_allclose(s, s_true if with_scale else 1.0, rtol=2e-3)
    ea, eb = reprojection_errors(S, Pa, uvb, Pb, uva, K)
    assert np.sqrt(np.mean(ea**2)) < 0.8 and np.sqrt(np.mean(eb**2)) < 0.8


def test_umeyama_rejects_bad_shapes():
    with pytest.raises(ValueError, match="expected two"):
        umeyama(np.zeros((4, 3)), np.zeros((5, 3)))
