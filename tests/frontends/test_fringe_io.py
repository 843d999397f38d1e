"""Capture folders: written, read back by OpenCV, and every bad input with its one-line error;
`endofuse patterns` read back by OpenCV against the contract's formulas and re-decoded to the
exact source coordinates; nothing written half."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from engine.active.fringe.capture import CaptureSpec, FrameSpec
from engine.active.fringe.decode import decode
from engine.config import FringeDecodeConfig
from engine.errors import InputError
from frontends import fringe_io
from frontends.cli import app
from frontends.fringe_io import read_capture, write_capture

SPEC = CaptureSpec(
    "projector",
    64,
    40,
    (
        FrameSpec("white"),
        FrameSpec("black"),
        FrameSpec("phase", axis="x", period=64, step=0, steps=3),
        FrameSpec("phase", axis="x", period=64, step=1, steps=3),
        FrameSpec("phase", axis="x", period=64, step=2, steps=3),
    ),
)


def _images(n_cams=2, shape=(30, 50), seed=0):
    rng = np.random.default_rng(seed)
    return [rng.uniform(0.1, 0.9, (len(SPEC.frames), *shape)) for _ in range(n_cams)]


@pytest.mark.parametrize("bit_depth", [8, 16])
def test_write_read_round_trip(tmp_path, bit_depth):
    imgs = _images()
    imgs[1][3, 5, 7] = 1.0  # one saturated pixel in cam1
    out = write_capture(tmp_path / "cap", SPEC, imgs, bit_depth=bit_depth)
    top = 2**bit_depth - 1
    # an independent reader: OpenCV sees grey PNGs of the given depth with the rounded codes
    raw = cv2.imread(str(out / "cam1" / "003.png"), cv2.IMREAD_UNCHANGED)
    assert raw.ndim == 2 and raw.dtype == (np.uint8 if bit_depth == 8 else np.uint16)
    np.testing.assert_array_equal(raw, np.round(imgs[1][3] * top))
    assert json.loads((out / "capture.json").read_text()) == SPEC.to_json()
    cap = read_capture(out)
    assert cap.spec == SPEC and cap.bit_depth == bit_depth and len(cap.images) == 2
    np.testing.assert_allclose(cap.images[0], imgs[0], atol=0.5 / top + 1e-6)
    assert cap.saturated[1][5, 7] and cap.saturated[1].sum() == 1 and not cap.saturated[0].any()
    assert not list(tmp_path.glob(".cap.*"))  # no temporary sibling left


def test_rewrite_replaces_a_capture_but_not_other_folders(tmp_path):
    write_capture(tmp_path / "cap", SPEC, _images(3))
    write_capture(tmp_path / "cap", SPEC, _images(1))
    assert sorted(p.name for p in (tmp_path / "cap").iterdir()) == ["cam0", "capture.json"]
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep")
    with pytest.raises(InputError, match="not empty and holds no capture.json"):
        write_capture(tmp_path / "mine", SPEC, _images(1))
    assert (tmp_path / "mine" / "notes.txt").read_text() == "keep"


def test_failure_midway_leaves_nothing(tmp_path, monkeypatch):
    calls = []
    real = cv2.imwrite

    def flaky(path, img):
        calls.append(path)
        if len(calls) == 4:
            raise OSError("disk full")
        return real(path, img)

    monkeypatch.setattr(fringe_io.cv2, "imwrite", flaky)
    with pytest.raises(OSError):
        write_capture(tmp_path / "cap", SPEC, _images())
    assert list(tmp_path.iterdir()) == []
    # an existing capture stays as it was
    monkeypatch.setattr(fringe_io.cv2, "imwrite", real)
    write_capture(tmp_path / "cap", SPEC, _images(1))
    calls.clear()
    monkeypatch.setattr(fringe_io.cv2, "imwrite", flaky)
    with pytest.raises(OSError):
        write_capture(tmp_path / "cap", SPEC, _images(2))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cap"]
    assert read_capture(tmp_path / "cap").images.__len__() == 1


def _bad(tmp_path, how):
    cap = write_capture(tmp_path / "cap", SPEC, _images())
    how(cap)
    with pytest.raises(InputError) as e:
        read_capture(cap)
    msg = str(e.value)
    assert "\n" not in msg
    return msg


def test_missing_capture_json(tmp_path):
    msg = _bad(tmp_path, lambda c: (c / "capture.json").unlink())
    assert "capture.json not found" in msg and msg.startswith(
        str(tmp_path / "cap" / "capture.json")
    )


def test_missing_frame(tmp_path):
    def drop(c):
        (c / "cam1" / "002.png").unlink()
        cv2.imwrite(str(c / "cam1" / "0007.png"), np.zeros((30, 50), np.uint8))

    msg = _bad(tmp_path, drop)
    assert msg == f"{tmp_path / 'cap' / 'cam1'}: frame 2: frame file missing (expected 002.png)"


def test_frame_count_differs(tmp_path):
    msg = _bad(tmp_path, lambda c: (c / "cam0" / "004.png").unlink())
    assert msg == f"{tmp_path / 'cap' / 'cam0'}: 4 frame PNGs but capture.json has 5 frames"


def test_colour_unreadable_and_size(tmp_path):
    colour = lambda c: cv2.imwrite(str(c / "cam0" / "001.png"), np.zeros((30, 50, 3), np.uint8))  # noqa: E731
    assert "frame 1: not a grey PNG (3 channels" in _bad(tmp_path, colour)
    junk = lambda c: (c / "cam1" / "000.png").write_bytes(b"not a png")  # noqa: E731
    assert _bad(tmp_path, junk).endswith("cam1/000.png: frame 0: unreadable PNG")
    size = lambda c: cv2.imwrite(str(c / "cam1" / "004.png"), np.zeros((31, 50), np.uint8))  # noqa: E731
    assert "frame 4: image size 50x31 differs from the capture's 50x30" in _bad(tmp_path, size)
    depth = lambda c: cv2.imwrite(str(c / "cam0" / "004.png"), np.zeros((30, 50), np.uint16))  # noqa: E731
    assert "bit depth uint16 differs from uint8" in _bad(tmp_path, depth)


def test_unknown_kind_and_no_cameras(tmp_path):
    def kind(c):
        d = json.loads((c / "capture.json").read_text())
        d["frames"][3]["kind"] = "checker"
        (c / "capture.json").write_text(json.dumps(d))

    assert "capture.json: frame 3: unknown frame kind 'checker'" in _bad(tmp_path, kind)
    cap = tmp_path / "empty"
    cap.mkdir()
    (cap / "capture.json").write_text(json.dumps(SPEC.to_json()))
    with pytest.raises(InputError, match="no camera folders"):
        read_capture(cap)
    (cap / "cam1").mkdir()
    with pytest.raises(InputError, match="cam0 missing"):
        read_capture(cap)


def test_saturated_capture(tmp_path):
    imgs = _images(1)
    imgs[0][0] = 1.0  # the white frame at the top code everywhere
    cap = write_capture(tmp_path / "cap", SPEC, imgs)
    with pytest.raises(InputError, match="every lit pixel is saturated in some frame"):
        read_capture(cap)
    imgs[0][0, :5] = 0.95  # a few unsaturated pixels: readable, and those are not flagged
    c = read_capture(write_capture(tmp_path / "cap", SPEC, imgs))
    assert not c.saturated[0][:5].any() and c.saturated[0][5:].all()


def test_patterns_cli_read_back_and_decoded(tmp_path):
    out = tmp_path / "pat"
    r = CliRunner().invoke(
        app,
        [
            "patterns",
            "--size",
            "96x40",
            "--periods",
            "12,48",
            "--steps",
            "5",
            "--gray",
            "--binary",
            "8",
            "--out",
            str(out),
        ],
    )
    assert r.exit_code == 0, r.output
    spec = CaptureSpec.from_json(json.loads((out / "capture.json").read_text()))
    assert spec.source_kind == "projector" and (spec.width, spec.height) == (96, 40)
    files = sorted((out / "source").iterdir())
    assert [f.name for f in files] == [f"{i:03d}.png" for i in range(len(spec.frames))]
    imgs = np.stack([cv2.imread(str(f), cv2.IMREAD_UNCHANGED) for f in files])
    assert imgs.dtype == np.uint8 and imgs.shape == (len(spec.frames), 40, 96)

    # pointwise against the contract text, computed here by hand
    def idx(**kw):
        return next(
            i for i, f in enumerate(spec.frames) if all(getattr(f, k) == v for k, v in kw.items())
        )

    i = idx(kind="phase", axis="x", period=12.0, step=2)
    assert imgs[i, 0, 7] == round(
        255 * (0.5 + 0.5 * math.cos(2 * math.pi * 7 / 12 - 2 * math.pi * 2 / 5))
    )
    i = idx(kind="phase", axis="y", period=48.0, step=0)
    assert imgs[i, 30, 3] == round(255 * (0.5 + 0.5 * math.cos(2 * math.pi * 30 / 48)))
    i = idx(kind="binary", axis="x", inverse=True)
    assert (imgs[i, 5, 3], imgs[i, 5, 4], imgs[i, 5, 11], imgs[i, 5, 12]) == (0, 255, 0, 255)
    # Gray x: stripes of at most 48 / 2 px: bits = ceil(log2(96 / 24)) = 2; x = 50: c = 2, g = 3
    i0, i1 = (
        idx(kind="gray", axis="x", bit=0, inverse=False),
        idx(kind="gray", axis="x", bit=1, inverse=False),
    )
    assert spec.frames[i0].bits == 2 and imgs[i0, 0, 50] == 255 and imgs[i1, 0, 50] == 255
    assert imgs[i0, 0, 10] == 0 and imgs[i1, 0, 30] == 255  # c = 0: g = 0; c = 1: g = 1
    assert imgs[idx(kind="white")].min() == 255 and imgs[idx(kind="black")].max() == 0
    # a camera that sees the source pixel for pixel decodes to the exact source coordinates
    d = decode(spec, imgs / 255.0, FringeDecodeConfig())
    yy, xx = np.mgrid[0:40, 0:96]
    assert d.valid.all()
    np.testing.assert_allclose(d.x, xx, atol=0.02)
    np.testing.assert_allclose(d.y, yy, atol=0.02)


def test_patterns_cli_display_and_errors(tmp_path):
    out = tmp_path / "d"
    r = CliRunner().invoke(
        app,
        [
            "patterns",
            "--size",
            "32x16",
            "--gray",
            "--binary",
            "4",
            "--axes",
            "y",
            "--display",
            "--out",
            str(out),
        ],
    )
    assert r.exit_code == 0, r.output
    spec = CaptureSpec.from_json(json.loads((out / "capture.json").read_text()))
    assert spec.source_kind == "display" and {f.axis for f in spec.frames} == {None, "y"}
    for args, words in [
        (["--size", "32x", "--periods", "8", "--gray"], "--size must be WIDTHxHEIGHT"),
        (["--size", "32x16", "--periods", "8"], "axis x: the longest period 8 px is shorter"),
        (["--size", "32x16", "--periods", "8,-2", "--gray"], "--periods must be positive"),
        (
            ["--size", "32x16", "--periods", "8", "--gray", "--steps", "2"],
            "--steps must be at least 3",
        ),
        (["--size", "32x16", "--periods", "8", "--gray", "--axes", "z"], "--axes must be"),
        (["--size", "32x16"], "nothing to show"),
    ]:
        r = CliRunner().invoke(app, ["patterns", *args, "--out", str(tmp_path / "bad")])
        assert r.exit_code == 2, (args, r.output)
        assert r.output.strip().startswith("endofuse: error: ") and words in r.output, r.output
        assert len(r.output.strip().splitlines()) == 1
    assert not (tmp_path / "bad").exists()


def test_patterns_cli_failure_midway_leaves_no_folder(tmp_path, monkeypatch):
    n = []
    real = cv2.imwrite

    def flaky(path, img):
        n.append(1)
        return False if len(n) == 5 else real(path, img)

    monkeypatch.setattr(fringe_io.cv2, "imwrite", flaky)
    r = CliRunner().invoke(
        app, ["patterns", "--size", "32x16", "--periods", "32", "--out", str(tmp_path / "p")]
    )
    assert r.exit_code == 2 and "could not write PNG" in r.output
    assert list(tmp_path.iterdir()) == []
