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

from engine.active.fringe.decode import TWO_PI, decode, wrapped_phase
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


THREE_PHASE = [
    # folder, extension, measured continuity (x, y): share of neighbours with |d phi| < 0.5 rad
    ("structuredLight_FastThreePhase_zhang", "png", (0.992, 0.996)),
    ("earlyDemos_slDecode", "jpg", (0.966, 0.919)),
    ("structuredLight_FastThreePhase_kyle", "png", (0.999, 0.998)),
]


@pytest.mark.parametrize(("folder", "ext", "measured"), THREE_PHASE)
def test_three_phase_sets(folder, ext, measured):
    import cv2

    root = require_data("structured-light", "threephase-graycode", folder)
    imgs = np.stack(
        [cv2.imread(str(root / f"phase{i}.{ext}"), cv2.IMREAD_GRAYSCALE) / 255.0 for i in (1, 2, 3)]
    )
    # phase1..3 shift by -2 pi/3, 0, +2 pi/3 (Zhang's three-step): contract steps 1, 0, 2 of 3
    phi, mod, _ = wrapped_phase(imgs, [1, 0, 2], 3)
    # Zhang's closed form, an independent formula: atan2(sqrt 3 (I1 - I3), 2 I2 - I1 - I3)
    i1, i2, i3 = imgs
    ref = np.arctan2(np.sqrt(3) * (i1 - i3), 2 * i2 - i1 - i3)
    lit = mod > 0.05
    assert lit.mean() > 0.3
    np.testing.assert_allclose(np.angle(np.exp(1j * (phi - ref)))[lit], 0, atol=1e-4)
    # the wrapped phase is continuous over the lit subject (wraps excepted)
    for axis, m in ((1, measured[0]), (0, measured[1])):
        d = np.abs(np.angle(np.exp(1j * np.diff(phi, axis=axis))))
        pair = np.logical_and(
            *(np.moveaxis(lit, axis, 0)[s] for s in (slice(1, None), slice(None, -1)))
        )
        frac = (np.moveaxis(d, axis, 0)[pair] < 0.5).mean()
        assert frac > m - 0.02, (axis, frac)


def test_gray_code_sequence_is_monotone_on_the_screen():
    import cv2

    from engine.active.fringe.capture import CaptureSpec, FrameSpec
    from engine.active.fringe.decode import decode_gray

    root = require_data(
        "structured-light", "threephase-graycode", "Processing_GrayDecoderDemo_data"
    )
    imgs = np.stack(
        [cv2.imread(str(root / f"{i}.jpg"), cv2.IMREAD_GRAYSCALE) / 255.0 for i in range(1, 19)]
    )
    # 1.jpg..18.jpg: Gray bits from the most significant, alternately y and x, 9 bits each, no
    # white/black/inverse frames (the threshold: the mean of the axis' Gray frames). The source
    # size is not given: 512x512 makes the 9-bit stripe index the source pixel. The finest bits
    # are beyond the camera's resolution: decode the first 6 (64 stripes a side).
    frames = [FrameSpec("gray", axis=a, bit=b, bits=9) for b in range(9) for a in ("y", "x")]
    keep = [i for i, f in enumerate(frames) if f.bit < 6]
    spec = CaptureSpec("projector", 512, 512, tuple(frames[i] for i in keep))
    lit = imgs.max(0) - imgs.min(0) > 0.2
    assert lit.mean() > 0.2
    for axis, n, span, m_step, m_mono in (("x", 1, 60, 0.985, 0.988), ("y", 0, 50, 0.971, 0.977)):
        c, k = decode_gray(spec, imgs[keep], axis)
        assert k == 6 and c[lit].max() - c[lit].min() >= span  # measured: x 0..63, y 1..57
        d = np.diff(c, axis=n)
        pair = lit[:, 1:] & lit[:, :-1] if n == 1 else lit[1:] & lit[:-1]
        # measured: x 98.5 % of neighbours within one stripe, 98.8 % non-decreasing; y 97.1, 97.7
        assert (np.abs(d[pair]) <= 1).mean() > m_step - 0.01
        assert (d[pair] >= 0).mean() > m_mono - 0.01
