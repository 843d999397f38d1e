"""The capture contract: capture.json validation and the pattern formulas, checked pointwise
against values computed by hand from the contract's text."""

from __future__ import annotations

import math

import numpy as np
import pytest

from engine.active.fringe.capture import CaptureSpec, FrameSpec, pattern_values, render_sequence
from engine.errors import InputError

EXAMPLE = {
    "format": "endofuse-capture/1",
    "source": {"kind": "projector", "width": 640, "height": 400},
    "frames": [
        {"kind": "white"},
        {"kind": "black"},
        {"kind": "gray", "axis": "x", "bit": 0, "bits": 5, "inverse": False},
        {"kind": "binary", "axis": "y", "period": 16, "inverse": True},
        {"kind": "phase", "axis": "x", "period": 20, "step": 1, "steps": 4},
    ],
}


def test_example_round_trips():
    spec = CaptureSpec.from_json(EXAMPLE, "capture.json")
    assert (spec.source_kind, spec.width, spec.height) == ("projector", 640, 400)
    assert spec.frames[4] == FrameSpec("phase", axis="x", period=20.0, step=1, steps=4)
    assert spec.frames[3].inverse is True
    assert spec.to_json() == EXAMPLE


def test_phase_values_by_hand():
    f = FrameSpec("phase", axis="x", period=20, step=1, steps=4)
    # s = 5: 0.5 + 0.5 cos(2 pi 5/20 - 2 pi/4) = 0.5 + 0.5 cos(0) = 1
    # s = 15: cos(3 pi/2 - pi/2) = cos(pi) = -1 -> 0 ; s = 0: cos(-pi/2) = 0 -> 0.5
    v = pattern_values(f, 640, 400, np.array([5.0, 15.0, 0.0, 10.0]), np.zeros(4))
    np.testing.assert_allclose(v, [1.0, 0.0, 0.5, 0.5], atol=1e-12)
    fy = FrameSpec("phase", axis="y", period=8, step=0, steps=3)
    # s = y = 2: 0.5 + 0.5 cos(pi/2) = 0.5 ; x is irrelevant
    np.testing.assert_allclose(pattern_values(fy, 640, 400, 300.0, 2.0), 0.5, atol=1e-12)
    np.testing.assert_allclose(pattern_values(fy, 640, 400, 7.0, 4.0), 0.0, atol=1e-12)


def test_gray_values_by_hand():
    # L = 640, bits 5: stripe c = floor(x * 32 / 640) = floor(x / 20)
    # x = 250: c = 12 = 0b01100, g = 12 ^ 6 = 10 = 0b01010; bit 0 (MSB) = 0, bit 1 = 1, bit 2 = 0,
    # bit 3 = 1, bit 4 = 0
    expected = [0, 1, 0, 1, 0]
    for bit, e in enumerate(expected):
        f = FrameSpec("gray", axis="x", bit=bit, bits=5)
        assert pattern_values(f, 640, 400, 250.0, 0.0) == e
        fi = FrameSpec("gray", axis="x", bit=bit, bits=5, inverse=True)
        assert pattern_values(fi, 640, 400, 250.0, 0.0) == 1 - e
    # x = 639: c = 31 = 0b11111, g = 31 ^ 15 = 16 = 0b10000
    assert [
        pattern_values(FrameSpec("gray", axis="x", bit=b, bits=5), 640, 400, 639, 0)
        for b in range(5)
    ] == [1, 0, 0, 0, 0]
    # L = 400 along y, bits 3: c = floor(y * 8 / 400) = floor(y / 50); y = 199: c = 3, g = 2 = 0b010
    got = [
        pattern_values(FrameSpec("gray", axis="y", bit=b, bits=3), 640, 400, 0, 199)
        for b in range(3)
    ]
    assert got == [0, 1, 0]


def test_binary_values_by_hand():
    f = FrameSpec("binary", axis="y", period=16)
    # (s mod 16) < 8 -> 1
    ys = np.array([0, 7, 8, 15, 16, 23, 24])
    np.testing.assert_array_equal(pattern_values(f, 640, 400, 0, ys), [1, 1, 0, 0, 1, 1, 0])
    fi = FrameSpec("binary", axis="y", period=16, inverse=True)
    np.testing.assert_array_equal(pattern_values(fi, 640, 400, 0, ys), [0, 0, 1, 1, 0, 0, 1])
    # a fractional period: 5 -> 1 where s mod 5 < 2.5: s = 0,1,2 light, 3,4 dark
    f5 = FrameSpec("binary", axis="x", period=5)
    np.testing.assert_array_equal(pattern_values(f5, 640, 400, np.arange(6), 0), [1, 1, 1, 0, 0, 1])


def test_pixel_squares_and_outside_is_dark():
    f = FrameSpec("phase", axis="x", period=20, step=0, steps=4)
    # 4.6 and 5.4 lie in pixel 5's square, 5.5 in pixel 6's (the square is [x-0.5, x+0.5))
    v = pattern_values(f, 640, 400, np.array([4.6, 5.4, 5.5]), np.zeros(3))
    np.testing.assert_allclose(
        v, [0.5 + 0.5 * math.cos(math.pi / 2)] * 2 + [0.5 + 0.5 * math.cos(2 * math.pi * 6 / 20)]
    )
    w = FrameSpec("white")
    xs = np.array([-0.51, -0.5, 639.49, 639.5, 10.0, 10.0, np.nan])
    ys = np.array([0.0, 0.0, 0.0, 0.0, -0.6, 399.6, 0.0])
    np.testing.assert_array_equal(pattern_values(w, 640, 400, xs, ys), [0, 1, 1, 0, 0, 0, 0])


def test_render_sequence_matches_pattern_values():
    spec = CaptureSpec.from_json(EXAMPLE)
    seq = render_sequence(spec)
    assert seq.shape == (5, 400, 640)
    assert seq[0].min() == 1 and seq[1].max() == 0
    np.testing.assert_allclose(seq[4, 7, 5], 1.0)
    assert seq[2, 0, 250] == 0 and seq[3, 8, 0] == 1 and seq[3, 0, 0] == 0


def _with_frame(frame):
    d = {**EXAMPLE, "frames": [{"kind": "white"}, frame]}
    return d


@pytest.mark.parametrize(
    ("frame", "words"),
    [
        ({"kind": "sine", "axis": "x"}, "unknown frame kind 'sine'"),
        (
            {"kind": "phase", "axis": "x", "period": 20, "step": 0, "steps": 2},
            "steps must be at least 3",
        ),
        (
            {"kind": "phase", "axis": "x", "period": 20, "step": 4, "steps": 4},
            "step must be in 0..3",
        ),
        (
            {"kind": "phase", "axis": "x", "period": 20, "step": -1, "steps": 4},
            "step must be in 0..3",
        ),
        ({"kind": "phase", "axis": "x", "period": 20, "steps": 4}, "missing field(s) step"),
        ({"kind": "phase", "axis": "z", "period": 20, "step": 0, "steps": 4}, "axis must be"),
        (
            {"kind": "phase", "axis": "x", "period": 0, "step": 0, "steps": 4},
            "period must be a positive",
        ),
        ({"kind": "phase", "axis": "x", "period": "20", "step": 0, "steps": 4}, "period must be"),
        ({"kind": "gray", "axis": "x", "bit": 5, "bits": 5}, "bit must be in 0..4"),
        ({"kind": "gray", "axis": "x", "bit": 1.5, "bits": 5}, "bit must be an integer"),
        ({"kind": "gray", "axis": "x", "bit": 0, "bits": 5, "inverse": "no"}, "inverse must be"),
        ({"kind": "binary", "axis": "y", "period": 16, "step": 1}, "unexpected field(s) step"),
        ({"kind": "white", "axis": "x"}, "unexpected field(s) axis"),
        ("white", "must be a JSON object"),
    ],
)
def test_bad_frames_name_file_and_frame(frame, words):
    with pytest.raises(InputError) as e:
        CaptureSpec.from_json(_with_frame(frame), "cap/capture.json")
    msg = str(e.value)
    assert msg.startswith("cap/capture.json: frame 1: "), msg
    assert words in msg and "\n" not in msg


@pytest.mark.parametrize(
    ("patch", "words"),
    [
        ({"format": "endofuse-capture/2"}, "format must be 'endofuse-capture/1'"),
        ({"source": {"kind": "lamp", "width": 4, "height": 4}}, "source kind must be"),
        ({"source": {"kind": "display", "width": 0, "height": 4}}, "source width must be"),
        ({"source": {"kind": "display", "width": 4, "height": 4.5}}, "source height must be"),
        ({"source": None}, "missing 'source'"),
        ({"frames": []}, "'frames' must be a non-empty list"),
    ],
)
def test_bad_documents(patch, words):
    with pytest.raises(InputError) as e:
        CaptureSpec.from_json({**EXAMPLE, **patch}, "c.json")
    assert str(e.value).startswith("c.json: ") and words in str(e.value)
