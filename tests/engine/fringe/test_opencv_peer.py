"""OpenCV's structured_light sequences decoded by our decoder, and by OpenCV's own (the bench
peer in bench/fringe_peer.py)."""

from __future__ import annotations

import numpy as np

from bench.fringe_peer import (
    main,
    opencv_graycode_sequence,
    opencv_peer_decode,
    opencv_sinusoidal_patterns,
)
from engine.active.fringe.capture import render_sequence
from engine.active.fringe.decode import decode, wrapped_phase
from engine.config import FringeDecodeConfig


def test_opencv_graycode_is_a_contract_sequence_we_decode():
    spec, pats = opencv_graycode_sequence(160, 96)
    assert (spec.width, spec.height, len(pats)) == (256, 128, 2 * (8 + 7) + 2)
    # the contract's formulas over a 256 x 128 source reproduce OpenCV's patterns exactly
    rendered = render_sequence(spec)[:, :96, :160]
    np.testing.assert_array_equal(rendered * 255, np.stack(pats))
    # a camera that sees the projector pixel for pixel: our decoder and OpenCV's agree, exactly
    d = decode(spec, np.stack(pats) / 255.0, FringeDecodeConfig())
    yy, xx = np.mgrid[0:96, 0:160]
    np.testing.assert_array_equal(d.x, xx)
    np.testing.assert_array_equal(d.y, yy)
    pix = np.array([(0, 0), (159, 95), (37, 64), (100, 3)])
    r = opencv_peer_decode("graycode", pats, 160, 96, pixels=pix)
    np.testing.assert_array_equal(r["x"][pix[:, 1], pix[:, 0]], pix[:, 0])
    np.testing.assert_array_equal(r["y"][pix[:, 1], pix[:, 0]], pix[:, 1])


def test_opencv_sinusoidal_phase_matches_ours():
    pats = opencv_sinusoidal_patterns(320, 200, n_periods=10)
    assert len(pats) == 3
    imgs = np.stack(pats) / 255.0
    # OpenCV frame n adds n 2 pi / 3 to the phase: the contract's step -n (mod 3)
    ours, mod, _ = wrapped_phase(imgs, [0, 2, 1], 3)
    # its pattern is 0.5 + 0.5 sin(2 pi x / P + n 2 pi / 3) = cos(... - pi / 2): our phase is
    # 2 pi x / 32 - pi / 2 up to 8-bit rounding
    x = np.arange(320)
    expected = np.mod(2 * np.pi * x / 32 - np.pi / 2, 2 * np.pi)
    err = np.angle(np.exp(1j * (ours - expected[None, :])))
    assert np.abs(err).max() < 0.01
    r = opencv_peer_decode("psp", pats, 320, 200, n_periods=10)
    diff = np.angle(np.exp(1j * (ours - r["wrapped"])))
    offset = np.angle(np.mean(np.exp(1j * diff)))
    assert np.abs(np.angle(np.exp(1j * (diff - offset)))).max() < 0.02


def test_main_times_the_peers_on_a_capture():
    from frontends.cli_fringe import pattern_sequence
    from frontends.fringe_io import Capture

    spec = pattern_sequence(128, 64, [16, 128], gray=True)
    seq = render_sequence(spec)
    cams = [seq[:, :48, :100], seq[:, 8:56, 10:110]]  # two "cameras" over parts of the source
    cap = Capture(
        None, spec, [c.astype(np.float32) for c in cams], [np.zeros((48, 100), bool)] * 2, 8
    )
    out = main(cap)
    g = out["graycode"]
    assert g["getProjPixel_pixels"] > 1000 and g["decoded_fraction"] > 0.95
    assert g["decode_pair_s"] >= 0 and out["sinusoidal"]["psp_s"] >= 0
