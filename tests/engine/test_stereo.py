"""Dense stereo: synthetic pairs with known disparity, real data against OpenCV SGBM + WLS,
Middlebury 2014 metric depth."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from engine.camera import Rectification
from engine.config import StereoDepthConfig
from engine.depth.stereo import (
    _search_range,
    depth_from_stereo,
    make_stereo_matcher,
    peer_sgbm_wls,
)
from engine.eval.disparity import disparity_metrics
from engine.eval.stereo_gt import load_middlebury_2001, load_scared, middlebury_scales
from engine.io.pfm import read_pfm
from tests.conftest import require_data

# bad-2 ratio ours / peer: at most 0.39 achieved on the 8 other scenes and 0.55 on Tsukuba
# (0.6 asked everywhere)
RATIO = 0.45
TSUKUBA_RATIO = 0.6


def _synthetic_pair(disp: np.ndarray, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A random-texture right image and the left image that sees it through `disp`
    (left(x) = right(x - d(x)), bilinear), both uint8 grey."""
    rng = np.random.default_rng(seed)
    h, w = disp.shape
    tex = rng.integers(0, 256, size=(h // 2 + 1, w // 2 + 1)).astype(np.float32)
    right = cv2.resize(tex, (w, h), interpolation=cv2.INTER_CUBIC)
    right = cv2.GaussianBlur(right, (0, 0), 0.7)
    xs, ys = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    left = cv2.remap(right, xs - disp.astype(np.float32), ys, cv2.INTER_LINEAR, cv2.BORDER_REFLECT)
    return np.clip(left, 0, 255).astype(np.uint8), np.clip(right, 0, 255).astype(np.uint8)


@pytest.mark.parametrize("kind", ["slant", "step"])
def test_synthetic_disparity_recovered(kind):
    h, w = 240, 320
    xs, ys = np.meshgrid(np.arange(w), np.arange(h))
    if kind == "slant":
        truth = 8.0 + 0.03 * xs + 0.02 * ys  # a slanted plane, 8..22 px
    else:
        truth = np.where(xs < w // 2, 10.0, 24.0)  # a fronto-parallel step
    left, right = _synthetic_pair(truth)
    disp, conf = make_stereo_matcher(StereoDepthConfig(max_disparity=32)).compute(left, right)
    assert disp.shape == (h, w) and disp.dtype == np.float32
    assert np.all((conf >= 0) & (conf <= 1))
    # ignore the columns whose match falls outside the right image
    inner = xs >= 32
    err = np.abs(disp - truth)[inner]
    within = np.isfinite(err) & (err <= 0.5)
    assert within.mean() >= 0.95, f"only {within.mean():.3f} of pixels within 0.5 px"
    np.testing.assert_allclose(np.median(disp[inner] - truth[inner]), 0.0, atol=0.1)


def test_range_preview_narrows_to_the_scene():
    # a slanted plane at 30..44 px searched with a range of 128: the preview keeps the truth
    # inside a much narrower range, and the result is as accurate as with the full range
    h, w = 240, 320
    xs, ys = np.meshgrid(np.arange(w), np.arange(h))
    truth = 30.0 + 0.03 * xs + 0.02 * ys
    left, right = _synthetic_pair(truth, seed=3)
    cfg = StereoDepthConfig(max_disparity=128)
    lo, n = _search_range(left, right, 128, cfg)
    assert lo <= truth.min() and truth.max() < lo + n, (lo, n)
    assert n <= 48, n
    disp, _ = make_stereo_matcher(cfg).compute(left, right)
    inner = xs >= 64
    err = np.abs(disp - truth)[inner]
    assert np.mean(np.isfinite(err) & (err <= 0.5)) >= 0.95
    np.testing.assert_allclose(np.median(disp[inner] - truth[inner]), 0.0, atol=0.1)


def _scene(name: str):
    if name == "scared":
        return load_scared(require_data("stereo-endo", "scared-sample", "SCARED", "train"))
    base = require_data("stereo-gt", "middlebury-2001-2003", "datasets")
    return load_middlebury_2001(base / name)


MB_SCENES = ["barn2", "bull", "cones", "poster", "sawtooth", "teddy", "tsukuba", "venus"]


@pytest.mark.realdata
@pytest.mark.parametrize("name", [*MB_SCENES, "scared"])
def test_beats_sgbm_wls_on_real_gt(name):
    left, right, gt, max_disp = _scene(name)
    ours, _ = make_stereo_matcher(StereoDepthConfig(max_disparity=max_disp)).compute(left, right)
    m_ours = disparity_metrics(ours, gt)
    m_peer = disparity_metrics(peer_sgbm_wls(left, right, max_disp), gt)
    bound = TSUKUBA_RATIO if name == "tsukuba" else RATIO
    assert m_ours["bad2.0"] <= bound * m_peer["bad2.0"], (m_ours, m_peer)
    # dense EPE (holes count |gt|) no worse than the peer's
    assert m_ours["epe_dense"] <= m_peer["epe_dense"], (m_ours, m_peer)


@pytest.mark.realdata
def test_middlebury_scale_table():
    base = require_data("stereo-gt", "middlebury-2001-2003", "datasets")
    scales = middlebury_scales(base)
    assert set(scales) == set(MB_SCENES)
    assert scales["tsukuba"] == 16 and scales["cones"] == 4


def _read_calib(path):
    vals = {}
    for line in path.read_text().splitlines():
        k, v = line.split("=")
        vals[k.strip()] = v.strip()
    cam0 = np.array([[float(x) for x in r.split()] for r in vals["cam0"].strip("[]").split(";")])
    return cam0, float(vals["baseline"]) / 1000.0, float(vals["doffs"]), vals


@pytest.mark.realdata
def test_middlebury2014_motorcycle_depth():
    base = require_data("stereo-gt", "middlebury-2014-motorcycle-quarter")
    K, baseline_m, doffs, vals = _read_calib(base / "calib.txt")
    gt = read_pfm(base / "disp0GT.pfm")
    left = cv2.imread(str(base / "im0.png"))
    right = cv2.imread(str(base / "im1.png"))
    assert gt.shape == left.shape[:2] == (int(vals["height"]), int(vals["width"]))
    known = np.isfinite(gt)
    # the GT lies in the calib's stated range [vmin, vmax] (a wrongly ordered or scaled read fails)
    assert 0.5 < known.mean() < 1.0
    assert float(vals["vmin"]) - 1 <= np.percentile(gt[known], 1)
    assert np.percentile(gt[known], 99) <= float(vals["vmax"]) + 1
    # the images shifted by the GT agree (a flipped read would not)
    h, w = gt.shape
    xs, ys = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    warped = cv2.remap(right, xs - np.nan_to_num(gt), ys, cv2.INTER_LINEAR)
    diff = np.abs(warped.astype(float) - left.astype(float)).mean(axis=2)[known & (xs > 80)]
    assert np.median(diff) < 10
    # our matcher on the pair: disparity close to GT for most pixels
    matcher = make_stereo_matcher(StereoDepthConfig(max_disparity=int(vals["ndisp"])))
    rect = _rectification(K, baseline_m, (w, h))
    dm = depth_from_stereo(left, right, rect, matcher)
    m = disparity_metrics(dm.disparity, gt)
    assert m["bad4.0"] < 20.0, m
    # depth_from_stereo is f * b / d of its own disparity (this rig's principal points differ by
    # doffs, which a single rectified K cannot express, so compare metric depth with doffs added)
    ok = np.isfinite(dm.depth)
    assert ok.mean() > 0.9
    np.testing.assert_allclose(dm.depth[ok], K[0, 0] * baseline_m / dm.disparity[ok], rtol=1e-5)
    both = ok & known
    z_ours = K[0, 0] * baseline_m / (dm.disparity[both] + doffs)
    z_gt = K[0, 0] * baseline_m / (gt[both] + doffs)
    assert 1.0 < np.median(z_gt) < 6.0  # the motorcycle is a few metres from the rig
    rel = np.abs(z_ours - z_gt) / z_gt
    assert np.median(rel) < 0.01 and np.mean(rel < 0.05) > 0.85, (
        np.median(rel),
        np.mean(rel < 0.05),
    )
    np.testing.assert_allclose(dm.R_cam_depth, np.eye(3))
    assert np.all(dm.confidence[~ok] == 0)


def _rectification(K, baseline_m, size) -> Rectification:
    w, h = size
    eye = np.eye(3)
    empty = np.zeros((h, w), np.float32)
    P1 = np.hstack([K, np.zeros((3, 1))])
    P2 = P1.copy()
    P2[0, 3] = -K[0, 0] * baseline_m
    return Rectification(
        K=K,
        baseline=baseline_m,
        R1=eye,
        R2=eye,
        P1=P1,
        P2=P2,
        Q=np.eye(4),
        map1x=empty,
        map1y=empty,
        map2x=empty,
        map2y=empty,
        size=(w, h),
    )
