"""The FrameSource protocol and the explicit registry of readers.

A source yields `engine.types.Frame` in order, exposes its `calibration` (a StereoRig for stereo,
a CameraModel for mono/RGB-D, or None when the user must pass one) and optionally `ground_truth()`
(timestamps s, Nx4x4 world-from-camera poses in metres). `dropped` counts frames a live source
discarded because the engine fell behind.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Protocol, runtime_checkable

import numpy as np

from engine.types import CameraModel, Frame, StereoRig


@runtime_checkable
class FrameSource(Protocol):
    """What every reader implements."""

    calibration: StereoRig | CameraModel | None
    mode: str  # "stereo", "mono" or "rgbd"
    dropped: int

    def __iter__(self) -> Iterator[Frame]: ...

    def __len__(self) -> int: ...  # frames when known, else 0

    def ground_truth(self) -> tuple[np.ndarray, np.ndarray] | None: ...
