"""Valid-region and specular masks on synthetic images with known truth, plus real frames."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from engine.errors import InputError
from engine.masks import check_mask, specular_mask, valid_region_mask
from frontends.calib_io import load_mask
from tests.conftest import require_data

W, H = 640, 480


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    a, b = a > 0, b > 0
    return float((a & b).sum() / (a | b).sum())


def _circle(cx: float, cy: float, r: float, w: int = W, h: int = H) -> np.ndarray:
    v, u = np.mgrid[0:h, 0:w]
    return (((u - cx) ** 2 + (v - cy) ** 2) <= r * r).astype(np.uint8) * 255


def _tissue(seed: int, w: int = W, h: int = H) -> np.ndarray:
    """Textured reddish 'tissue' (brightness 35..240)."""
    rng = np.random.default_rng(seed)
    base = cv2.GaussianBlur(rng.uniform(0, 1, (h, w)).astype(np.float32), (0, 0), 12)
    base = (base - base.min()) / (base.max() - base.min())
    img = np.stack([60 * base, 90 * base, 40 + 200 * base], axis=2)
    img += rng.normal(0, 4, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


def _vignetted(seed: int, cx: float, cy: float, r: float) -> np.ndarray:
    """Tissue inside a circle with a 2 px soft rim; sensor noise (0..6) in the dark border."""
    rng = np.random.default_rng(seed + 100)
    v, u = np.mgrid[0:H, 0:W]
    dist = np.sqrt((u - cx) ** 2 + (v - cy) ** 2)
    gain = np.clip((r - dist) / 2.0 + 0.5, 0, 1)[..., None]
    img = _tissue(seed).astype(np.float32) * gain
    img = np.maximum(img, 0) + rng.uniform(0, 6, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


def test_circular_vignette_matches_true_circle():
    cx, cy, r = 330.0, 236.0, 205.0
    truth = _circle(cx, cy, r)
    img = _vignetted(0, cx, cy, r)
    # Dark tissue fold touching the rim: must stay valid (convex hull / hole filling).
    img[200:260, int(cx + r) - 40 : int(cx + r) - 2] = 3
    mask = valid_region_mask(img, erode_px=0)
    assert mask.dtype == np.uint8 and set(np.unique(mask)) <= {0, 255}
    assert _iou(mask, truth) > 0.97
    # With erosion the mask lies inside the aperture and matches the shrunk circle.
    eroded = valid_region_mask(img, erode_px=3)
    assert not np.any((eroded > 0) & (truth == 0))
    assert _iou(eroded, _circle(cx, cy, r - 3)) > 0.97


def test_several_frames_and_overlay_text_in_border():
    cx, cy, r = 300.0, 250.0, 190.0
    frames = [_vignetted(s, cx, cy, r) for s in range(4)]
    # A bright overlay (timestamp) in the dark corner is not part of the valid region.
    for f in frames:
        cv2.putText(f, "12:34:56", (5, 25), cv2.FONT_HERSHEY_SIMPLEX, 0.8, (255, 255, 255), 2)
    mask = valid_region_mask(frames, erode_px=0)
    assert _iou(mask, _circle(cx, cy, r)) > 0.97
    assert mask[:30, :130].max() == 0
    stacked = valid_region_mask(np.stack(frames), erode_px=0)
    np.testing.assert_array_equal(stacked, mask)


def test_rectangular_valid_region():
    img = np.zeros((H, W, 3), np.uint8)
    img[40:440, 80:560] = _tissue(3)[40:440, 80:560]
    truth = np.zeros((H, W), np.uint8)
    truth[40:440, 80:560] = 255
    assert _iou(valid_region_mask(img, erode_px=0), truth) > 0.98


def test_no_dark_border_is_all_valid():
    img = _tissue(5)
    # Dark folds inside the image (not at its border) do not make pixels invalid.
    img[100:140, 200:260] = 2
    for erode in (0, 3):
        mask = valid_region_mask(img, erode_px=erode)
        assert (mask == 255).all()
    assert (valid_region_mask(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)) == 255).all()


def test_black_image_is_all_invalid():
    assert (valid_region_mask(np.zeros((H, W, 3), np.uint8)) == 0).all()


def test_valid_region_on_real_sinus_frames():
    """Real sinus endoscopy: the lit region is a circle-like aperture on black (MANIFEST)."""
    d = require_data("mono-endo", "sinus-35")
    files = sorted(d.glob("*.jpg"))[:3]
    frames = [cv2.imread(str(f))[::2, ::2] for f in files]
    mask = valid_region_mask(frames)
    grey = np.max(frames[0], axis=2)
    # Outside the mask the frame is black; inside it is lit.
    assert np.mean(grey[mask == 0]) < 10
    assert np.mean(grey[mask > 0]) > 80
    # The boundary sits on the dark/lit edge: a ring just inside is lit, just outside is dark.
    inside = cv2.erode(mask, np.ones((7, 7), np.uint8)) - cv2.erode(mask, np.ones((13, 13)))
    outside = cv2.dilate(mask, np.ones((13, 13), np.uint8)) - cv2.dilate(mask, np.ones((7, 7)))
    assert np.median(grey[inside > 0]) > 40
    assert np.median(grey[outside > 0]) < 15
    # Without the convex-hull step the detected region is already (nearly) convex: one
    # component whose area is within 2 % of its hull (no tissue was cut out).
    raw = valid_region_mask(frames, convex=False)
    contours, _ = cv2.findContours(raw, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    assert len(contours) == 1
    hull_area = cv2.contourArea(cv2.convexHull(contours[0]))
    np.testing.assert_allclose(cv2.contourArea(contours[0]), hull_area, rtol=0.02)


def test_specular_blobs_detected():
    img = _tissue(7)
    rng = np.random.default_rng(8)
    centres = rng.uniform([40, 40], [W - 40, H - 40], size=(12, 2))
    truth = np.zeros((H, W), np.uint8)
    for x, y in centres:
        cv2.circle(img, (int(x), int(y)), 4, (252, 253, 255), -1)
        cv2.circle(truth, (int(x), int(y)), 4, 255, -1)
    # A bright saturated-red patch is tissue, not a highlight.
    img[10:30, 10:30] = (40, 40, 255)
    mask = specular_mask(img, dilate_px=0)
    assert _iou(mask, truth) > 0.95
    assert mask[10:30, 10:30].max() == 0
    grown = specular_mask(img, dilate_px=3)
    assert np.all(grown[truth > 0] == 255)
    # Each blob grew by about 3 px in radius.
    n, _ = cv2.connectedComponents(grown)
    assert n - 1 == 12
    np.testing.assert_allclose((grown > 0).sum() / (truth > 0).sum(), (7.5 / 4.5) ** 2, rtol=0.25)


def test_specular_on_grey_and_none_on_dull_image():
    grey = np.full((H, W), 120, np.uint8)
    assert specular_mask(grey).max() == 0
    grey[50:55, 60:65] = 250
    m = specular_mask(grey, dilate_px=0)
    assert (m > 0).sum() == 25 and m[52, 62] == 255


def test_check_and_load_mask(tmp_path):
    m = np.zeros((H, W), np.uint8)
    m[100:200, 100:300] = 200
    out = check_mask(m, W, H)
    assert set(np.unique(out)) == {0, 255} and (out > 0).sum() == 100 * 200
    p = tmp_path / "mask.png"
    cv2.imwrite(str(p), m)
    np.testing.assert_array_equal(load_mask(p, W, H), out)
    with pytest.raises(InputError) as e:
        load_mask(p, 320, 240)
    msg = str(e.value)
    assert str(p) in msg and "640x480" in msg and "320x240" in msg
    with pytest.raises(InputError, match="not found"):
        load_mask(tmp_path / "missing.png", W, H)
    junk = tmp_path / "junk.png"
    junk.write_bytes(b"not an image")
    with pytest.raises(InputError, match="readable"):
        load_mask(junk, W, H)


def test_load_real_masks():
    d = require_data("stereo-endo", "hamlyn-f7-heart")
    m = load_mask(d / "f7_dynamic_deint_mask_0100.png", 360, 288)
    ref = cv2.imread(str(d / "f7_dynamic_deint_mask_0100.png"), cv2.IMREAD_GRAYSCALE)
    np.testing.assert_array_equal(m > 0, ref > 127)
    s = require_data("mono-endo", "sinus-35", "undistorted_mask.bmp")
    assert load_mask(s, 1920, 1080).shape == (1080, 1920)
