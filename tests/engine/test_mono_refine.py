"""Affine patch alignment (engine.slam.mono.refine) against a known warp of a textured image."""

import cv2
import numpy as np

from engine.config import TrackingConfig
from engine.slam.mono.refine import align_to_first_view, neighbour_affine
from engine.slam.tracking import track_klt


def _texture(seed: int = 0, shape: tuple[int, int] = (240, 320)) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.uniform(0, 255, shape).astype(np.float32), (0, 0), 1.6)
    return cv2.normalize(img, None, 20, 235, cv2.NORM_MINMAX).astype(np.uint8)


def test_alignment_recovers_a_sheared_scaled_view_where_translation_klt_is_biased():
    ref = _texture()
    # The second view: 6 % scale, shear and rotation about a point off the image centre, a gain
    # and an offset (the light changes); truth = the same map applied to the points.
    M = np.array([[1.06, 0.05, -6.0], [-0.04, 1.03, 4.0]])
    cur = cv2.warpAffine(ref, M, (320, 240), flags=cv2.INTER_CUBIC)
    cur = np.clip(0.9 * cur.astype(np.float32) + 12.0, 0, 255).astype(np.uint8)
    rng = np.random.default_rng(1)
    uv = np.c_[rng.uniform(40, 280, 120), rng.uniform(40, 200, 120)]
    true = uv @ M[:, :2].T + M[:, 2]
    klt, ok = track_klt(
        ref, cur, uv.astype(np.float32), TrackingConfig(), guess=true.astype(np.float32)
    )
    got, conv, rms = align_to_first_view(ref, cur, uv, klt)
    assert conv.mean() > 0.95
    err = np.linalg.norm(got[conv] - true[conv], axis=1)
    err_klt = np.linalg.norm(klt[ok] - true[ok], axis=1)
    np.testing.assert_array_less(np.median(err), 0.02)
    np.testing.assert_array_less(np.percentile(err, 95), 0.06)
    np.testing.assert_array_less(np.median(err), 0.25 * np.median(err_klt))
    np.testing.assert_array_less(np.median(rms[conv]), 0.2)


def test_neighbour_affine_is_the_local_jacobian():
    rng = np.random.default_rng(2)
    uv = np.c_[rng.uniform(0, 640, 300), rng.uniform(0, 480, 300)]
    A = np.array([[0.97, 0.08], [-0.05, 1.04]])
    got = neighbour_affine(uv, uv @ A.T + [3.0, -2.0], k=8, radius_px=60.0)
    # Points with at least 5 of their 9 nearest (themselves included) within 60 px get the
    # Jacobian, the others the identity.
    d = np.sort(np.linalg.norm(uv[:, None] - uv[None], axis=2), axis=1)[:, :9]
    fit = (d < 60.0).sum(1) >= 5
    assert fit.mean() > 0.8
    np.testing.assert_allclose(got[fit], np.tile(A, (fit.sum(), 1, 1)), atol=1e-9)
    np.testing.assert_allclose(got[~fit], np.tile(np.eye(2), ((~fit).sum(), 1, 1)), atol=0)
