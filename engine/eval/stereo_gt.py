"""Ground-truth disparity of the public stereo sets the benches and tests score against:
Middlebury 2001/2003 (im2/im6 with disp2 scaled by datasets.xml) and the SCARED keyframe sample.

Disparities are float32 pixels of the left image, NaN where the truth is unknown.
"""

from __future__ import annotations

import re
from pathlib import Path

import cv2
import numpy as np

from engine.errors import InputError

SCARED_NAME = "dataset_1_keyframe_2_frame_data000000"
SCARED_MAX_DISP = 96


def _read(path: Path, flags: int) -> np.ndarray:
    img = cv2.imread(str(path), flags)
    if img is None:
        raise InputError("missing or unreadable image", path=path)
    return img


def middlebury_scales(datasets_dir: Path) -> dict[str, int]:
    """Scene name -> disparity scale factor, from the set's datasets.xml."""
    text = (Path(datasets_dir) / "datasets.xml").read_text()
    return {m[0]: int(m[1]) for m in re.findall(r'(\w+) "(\d+)" "\d+"', text)}


def load_middlebury_2001(scene_dir: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """One Middlebury 2001/2003 scene.

    Returns:
        (left BGR, right BGR, GT disparity float32 px with NaN unknown, max disparity px).
    """
    scene_dir = Path(scene_dir)
    scale = middlebury_scales(scene_dir.parent)[scene_dir.name]
    left = _read(scene_dir / "im2.png", cv2.IMREAD_COLOR)
    right = _read(scene_dir / "im6.png", cv2.IMREAD_COLOR)
    gt = _read(scene_dir / "disp2.png", cv2.IMREAD_GRAYSCALE).astype(np.float32) / scale
    gt[gt <= 0] = np.nan
    return left, right, gt, 256 // scale


def load_scared(
    train_dir: Path, name: str = SCARED_NAME
) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """A SCARED keyframe pair: (left, right, GT disparity px NaN unknown, max disparity)."""
    train_dir = Path(train_dir)
    left = _read(train_dir / "left" / f"{name}.png", cv2.IMREAD_COLOR)
    right = _read(train_dir / "right" / f"{name}.png", cv2.IMREAD_COLOR)
    gt = _read(train_dir / "disparity" / f"{name}.tiff", cv2.IMREAD_UNCHANGED).astype(np.float32)
    gt[~(gt > 0)] = np.nan
    return left, right, gt, SCARED_MAX_DISP
