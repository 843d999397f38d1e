"""The real captures in ../shared/data/structured-light decoded by our decoder.

fringe-4step-multifreq: 4-step phase shifts at 4, 8, 16 and 32 periods across a 1920x1080
projector, no Gray code (frontends/fringe_io.py link_fringe4_capture). The frames cannot fix the
period index of the longest period (480 px, the camera sees about half of it), so decode gets
it as `coarse`. The author's proj_u / proj_v agree with our finest phase modulo its period
(the figures below were measured), but their period indices jump in bands, and the coarse sets
are not consistent with the finest one (their phase is not proportional to it along the rows),
so our temporal unwrapping rejects the object instead of reporting coordinates off by periods.
"""

from __future__ import annotations

import numpy as np
import pytest

from engine.active.fringe.decode import TWO_PI, decode
from engine.config import FringeDecodeConfig
from frontends.fringe_io import link_fringe4_capture, read_capture
from tests.conftest import require_data


@pytest.fixture(scope="module")
def fringe4(tmp_path_factory):
    root = require_data("structured-light", "fringe-4step-multifreq")
    cap = read_capture(link_fringe4_capture(root / "raw", tmp_path_factory.mktemp("f4") / "cap"))
    author = root / "decoded_by_author"
    return cap, {k: np.load(author / f"{k}.npy") for k in ("proj_u", "proj_v", "mask_final")}


def test_fringe4_capture_reads_as_the_contract(fringe4):
    cap, _ = fringe4
    assert (cap.spec.width, cap.spec.height, cap.bit_depth) == (1920, 1080, 8)
    assert len(cap.images) == 1 and cap.images[0].shape == (32, 720, 1280)
    assert sorted({f.period for f in cap.spec.frames if f.axis == "x"}) == [60, 120, 240, 480]
    assert sorted({f.period for f in cap.spec.frames if f.axis == "y"}) == [33.75, 67.5, 135, 270]


def test_fringe4_against_the_author(fringe4):
    cap, a = fringe4
    d = decode(
        cap.spec, cap.images[0], FringeDecodeConfig(), cap.saturated[0], coarse={"x": 720, "y": 405}
    )
    ok = ~(d.masks["low_modulation"] | d.masks["saturated"])
    both = ok & a["mask_final"]
    # our modulation mask holds nearly all of the author's mask (measured 118293 of 121462)
    assert both.sum() > 0.95 * a["mask_final"].sum()
    measured = {"x": (60.0, "proj_u"), "y": (33.75, "proj_v")}
    for axis, (p, key) in measured.items():
        s = d.wrapped[f"{axis}:{p:g}"] * p / TWO_PI
        diff = np.abs(np.mod(s - a[key] + p / 2, p) - p / 2)[both]
        # measured: x median 0.355, p95 1.97, 61 % within 0.5 px; y 0.242, 1.44, 72 %
        bounds = {"x": (0.40, 2.3, 0.55), "y": (0.28, 1.7, 0.65)}[axis]
        assert np.median(diff) < bounds[0], np.median(diff)
        assert np.percentile(diff, 95) < bounds[1]
        assert (diff < 0.5).mean() > bounds[2]
        # the author's period indices: many distinct bands over one faceted object
        k = np.round((a[key] - s) / p)[both]
        assert len(np.unique(k)) > 8
    # the coarse sets disagree with the finest by more than max_unwrap_error: rejected
    assert d.masks["unwrap"][both].mean() > 0.9
