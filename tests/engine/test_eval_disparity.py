"""disparity_metrics on hand-built arrays whose answers are worked out by hand below."""

from __future__ import annotations

import numpy as np
import pytest

from engine.eval.disparity import disparity_metrics


def test_metrics_by_hand():
    gt = np.array([[10.0, 10.0, 10.0, 10.0], [20.0, 20.0, 0.0, np.nan]])
    est = np.array([[10.5, 11.5, 13.0, np.nan], [20.0, -1.0, 5.0, 7.0]])
    m = disparity_metrics(est, gt)
    # GT-valid pixels: 6 (the 0 and NaN GT are unknown). Estimate holes among them: NaN, -1 -> 2.
    # errors on both-valid pixels: 0.5, 1.5, 3.0, 0.0 -> EPE = 5.0 / 4
    assert m["n_valid"] == 6
    np.testing.assert_allclose(m["epe"], 5.0 / 4, rtol=0, atol=1e-12)
    # dense EPE: holes count |gt| = 10 and 20 -> (5 + 30) / 6
    np.testing.assert_allclose(m["epe_dense"], 35.0 / 6, rtol=0, atol=1e-12)
    np.testing.assert_allclose(m["density"], 100.0 * 4 / 6, rtol=0, atol=1e-12)
    # bad-1: errors > 1 are 1.5 and 3.0, plus 2 holes -> 4 / 6
    np.testing.assert_allclose(m["bad1.0"], 100.0 * 4 / 6, rtol=0, atol=1e-12)
    # bad-2: 3.0 plus 2 holes -> 3 / 6; bad-4: holes only -> 2 / 6
    np.testing.assert_allclose(m["bad2.0"], 100.0 * 3 / 6, rtol=0, atol=1e-12)
    np.testing.assert_allclose(m["bad4.0"], 100.0 * 2 / 6, rtol=0, atol=1e-12)


def test_valid_mask_and_inf():
    gt = np.array([[5.0, 5.0, np.inf, 5.0]])
    est = np.array([[5.0, np.inf, 5.0, 9.0]])
    mask = np.array([[True, True, True, False]])
    m = disparity_metrics(est, gt, valid_mask=mask, thresholds=(0.5,))
    # evaluated: pixels 0 and 1 (pixel 2 has inf GT, pixel 3 is masked); pixel 1 is a hole
    assert m["n_valid"] == 2
    np.testing.assert_allclose(m["bad0.5"], 50.0, rtol=0, atol=1e-12)
    np.testing.assert_allclose(m["epe"], 0.0, rtol=0, atol=1e-12)
    np.testing.assert_allclose(m["density"], 50.0, rtol=0, atol=1e-12)


def test_shape_mismatch_raises():
    with pytest.raises(ValueError):
        disparity_metrics(np.zeros((2, 2)), np.zeros((2, 3)))
