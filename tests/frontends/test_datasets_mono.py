"""Monocular dataset readers against the data sets' own documented values."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from engine.errors import InputError
from engine.eval.trajectory import path_length
from frontends.sources.datasets_mono import KittiMonoSource, SinusSource, TumMonoSource
from frontends.sources.registry import detect_folder
from tests.conftest import require_data


def test_sinus_reader_intrinsics_mask_and_reference_poses():
    d = require_data("mono-endo", "sinus-35")
    src = SinusSource(d)
    assert detect_folder(d) == "sinus"
    assert len(src) == 35
    # camera_intrinsics_per_view: fx fy cx cy of the 1920x1080 frames.
    np.testing.assert_allclose(
        src.calibration.K[[0, 1, 0, 1], [0, 1, 2, 2]], [677.171, 677.171, 872.127, 471.918]
    )
    assert src.calibration.size == (1920, 1080)
    assert src.mask.shape == (1080, 1920) and 0.2 < (src.mask > 0).mean() < 0.6
    t, P = src.ground_truth()
    assert P.shape == (35, 4, 4)
    # motion.yaml poses[0]: position (-0.00588372, -0.0245542, -0.0262863), the camera centre.
    np.testing.assert_allclose(P[0, :3, 3], [-0.00588372, -0.0245542, -0.0262863], atol=1e-9)
    f = next(iter(src))
    assert f.image.shape == (1080, 1920, 3)


def test_kitti_reader_matches_manifest():
    d = require_data("trajectories", "kitti07-mono-160")
    src = KittiMonoSource(d)
    assert detect_folder(d) == "kitti-mono"
    assert len(src) == 160 and src.calibration.size == (1226, 370)
    np.testing.assert_allclose(src.calibration.K[0, 0], 707.0912)
    np.testing.assert_allclose(src.calibration.K[:2, 2], [601.8873, 183.1104])
    t, P = src.ground_truth()
    assert P.shape == (160, 4, 4)
    np.testing.assert_allclose(P[0], np.eye(4), atol=1e-6)  # world = camera of frame 0
    np.testing.assert_allclose(path_length(P), 90.6, atol=0.1)  # MANIFEST: 90.6 m
    np.testing.assert_allclose(t[1], 1.038752e-01)


def test_tum_reader_on_a_small_folder(tmp_path):
    seq = tmp_path / "rgbd_dataset_freiburg1_xyz"
    (seq / "rgb").mkdir(parents=True)
    lines = []
    for i in range(3):
        name = f"rgb/{1305031102.175304 + i / 30:.6f}.png"
        cv2.imwrite(str(seq / name), np.full((480, 640, 3), 40 * i, np.uint8))
        lines.append(f"{1305031102.175304 + i / 30:.6f} {name}")
    (seq / "rgb.txt").write_text("# timestamp filename\n" + "\n".join(lines) + "\n")
    (seq / "groundtruth.txt").write_text("1305031102.1753 1 2 3 0 0 0 1\n")
    src = TumMonoSource(seq)
    assert detect_folder(seq) == "tum"
    frames = list(src)
    assert len(frames) == 3 and frames[2].image[0, 0, 0] == 80
    np.testing.assert_allclose(src.calibration.K[0, 0], 517.3)  # TUM freiburg1 colour camera
    _, P = src.ground_truth()
    np.testing.assert_allclose(P[0, :3, 3], [1, 2, 3])
    with pytest.raises(InputError, match="rgb.txt"):
        TumMonoSource(tmp_path)
