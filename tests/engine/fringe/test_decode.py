"""Decoding on synthetic fringes with known source coordinates: phase recovery against the
Cramer-Rao-style sigma, gamma, Gray code with and without complementary frames, temporal and
Gray-code unwrapping across a depth step, and the errors of undecodable captures."""

from __future__ import annotations

import numpy as np
import pytest

from engine.active.fringe.capture import CaptureSpec, FrameSpec, pattern_values
from engine.active.fringe.decode import decode, decode_gray, wrapped_phase
from engine.config import FringeDecodeConfig
from engine.errors import InputError

CFG = FringeDecodeConfig()


def sequence(width, height, periods, steps=4, gray_bits=0, inverse=False, axes="xy"):
    frames = [FrameSpec("white"), FrameSpec("black")]
    for axis in axes:
        for b in range(gray_bits):
            frames.append(FrameSpec("gray", axis=axis, bit=b, bits=gray_bits))
            if inverse:
                frames.append(FrameSpec("gray", axis=axis, bit=b, bits=gray_bits, inverse=True))
        for p in periods:
            frames += [
                FrameSpec("phase", axis=axis, period=p, step=n, steps=steps) for n in range(steps)
            ]
    return CaptureSpec("projector", width, height, tuple(frames))


def render(spec, xs, ys, *, ambient=0.1, gain=0.8, gamma=1.0, noise=0.0, seed=0, bits=8):
    """Camera images of a source seen at source coordinates (xs, ys) per camera pixel."""
    rng = np.random.default_rng(seed)
    out = []
    for f in spec.frames:
        p = pattern_values(f, spec.width, spec.height, xs, ys)
        img = ambient + gain * p**gamma + rng.normal(0, noise, xs.shape)
        if bits:
            img = np.round(np.clip(img, 0, 1) * (2**bits - 1)) / (2**bits - 1)
        out.append(img)
    return np.stack(out)


def source_map(h=120, w=160, step_at=None, jump=0.0):
    """Source coordinates per camera pixel: an affine map, plus a jump in x (a depth step that
    shifts the fringes) right of column step_at."""
    v, u = np.mgrid[0:h, 0:w].astype(float)
    xs = 30 + 2.3 * u + 0.2 * v
    ys = 20 + 0.1 * u + 2.1 * v
    if step_at is not None:
        xs = xs + np.where(u >= step_at, jump, 0.0)
    return xs, ys


def test_phase_noise_matches_theory_and_falls_with_steps():
    # continuous phase ramp, no quantisation: sigma_phi = sigma_I sqrt(2 / N) / B
    rng = np.random.default_rng(1)
    phi = np.linspace(0, 40 * np.pi, 200_000) % (2 * np.pi)
    a, b, sigma = 0.5, 0.3, 0.01
    errs = {}
    for n in (3, 4, 8):
        imgs = np.stack([a + b * np.cos(phi - 2 * np.pi * k / n) for k in range(n)])
        imgs = imgs + rng.normal(0, sigma, imgs.shape)
        got, mod, off = wrapped_phase(imgs[:, None, :], range(n), n)
        err = np.angle(np.exp(1j * (got[0] - phi)))
        errs[n] = err.std()
        theory = sigma * np.sqrt(2 / n) / b
        assert errs[n] == pytest.approx(theory, rel=0.05), (n, errs[n], theory)
        assert np.median(mod) == pytest.approx(b, rel=0.01)
        assert np.median(off) == pytest.approx(a, abs=1e-3)
    assert errs[8] < errs[4] < errs[3]


def test_any_order_and_subset_of_steps():
    phi = np.linspace(0.1, 6.2, 50)
    steps = [5, 1, 3, 6]  # 4 of 8 steps, shuffled
    imgs = np.stack([0.4 + 0.2 * np.cos(phi - 2 * np.pi * s / 8) for s in steps])
    got, mod, _ = wrapped_phase(imgs[:, None, :], steps, 8)
    np.testing.assert_allclose(got[0], phi, atol=2e-6)  # float32 arithmetic
    np.testing.assert_allclose(mod[0], 0.2, atol=1e-6)
    with pytest.raises(ValueError):
        wrapped_phase(imgs[:2, None, :], [0, 4], 8)


@pytest.mark.parametrize("gamma", [2.2, 3.0])
def test_gamma_error_falls_with_steps(gamma):
    phi = np.linspace(0, 2 * np.pi, 2000, endpoint=False)
    err = {}
    for n in (4, 8):
        imgs = np.stack([(0.5 + 0.5 * np.cos(phi - 2 * np.pi * k / n)) ** gamma for k in range(n)])
        got, _, _ = wrapped_phase(imgs[:, None, :], range(n), n)
        err[n] = np.abs(np.angle(np.exp(1j * (got[0] - phi)))).max()
    # 4 steps alias the 3rd and 5th harmonics of the gamma curve; 8 steps only the 7th and 9th
    assert err[4] > 0.005
    assert err[8] < err[4] / 10


@pytest.mark.parametrize(
    ("periods", "gray_bits", "inverse"),
    [
        ((20,), 5, True),  # Gray stripe 640/32 = 20 = the period, complementary frames
        ((20,), 6, False),  # stripe 10 = half the period, white/black threshold
        ((20,), 6, True),
        ((640, 80, 20), 0, False),  # temporal unwrapping, the longest period covers the source
        ((40, 20), 4, True),  # Gray (stripe 40) then temporal
    ],
)
def test_decode_across_a_depth_step(periods, gray_bits, inverse):
    spec = sequence(640, 480, periods, gray_bits=gray_bits, inverse=inverse)
    # the step shifts the fringes by 47.3 source px (more than two periods of 20)
    xs, ys = source_map(step_at=80, jump=47.3)
    imgs = render(spec, xs, ys, noise=0.008, gamma=1.0)
    d = decode(spec, imgs, CFG)
    tx, ty = np.floor(xs + 0.5), np.floor(ys + 0.5)  # a camera pixel sees one source pixel
    assert d.valid.mean() > 0.995
    ex, ey = np.abs(d.x - tx)[d.valid], np.abs(d.y - ty)[d.valid]
    assert ex.max() < 0.5 and ey.max() < 0.5, (ex.max(), ey.max())  # no period error anywhere
    assert np.median(ex) < 0.1
    assert set(d.wrapped) == {f"{a}:{p:g}" for a in "xy" for p in periods}
    assert np.nanmedian(d.modulation) == pytest.approx(0.4, abs=0.02)


def test_gray_with_and_without_complement():
    spec = sequence(640, 480, (), gray_bits=7, inverse=True)
    xs, ys = source_map()
    # strong ambient light and an uneven gain: the inverse frames still read every bit
    imgs = render(spec, xs, ys, ambient=0.3, gain=0.25, noise=0.01)
    true_c = np.floor(np.floor(xs + 0.5) * 128 / 640).astype(int)
    with_inv, k = decode_gray(spec, imgs, "x", imgs[0], imgs[1])
    assert k == 7
    assert (with_inv == true_c).mean() > 0.999
    normal = [i for i, f in enumerate(spec.frames) if not f.inverse]
    spec_n = CaptureSpec("projector", 640, 480, tuple(spec.frames[i] for i in normal))
    no_inv, _ = decode_gray(spec_n, imgs[normal], "x", imgs[0], imgs[1])
    assert (no_inv == true_c).mean() > 0.99
    # no white/black and no inverse: the mean of the Gray frames as threshold
    bare = [i for i in normal if spec.frames[i].kind == "gray"]
    spec_b = CaptureSpec("projector", 640, 480, tuple(spec.frames[i] for i in bare))
    bare_c, _ = decode_gray(spec_b, imgs[bare], "x")
    assert (bare_c == true_c).mean() > 0.9
    # Gray alone decodes to the stripe centre: within half a stripe (2.5 px) of the truth
    d = decode(spec, imgs, CFG)
    assert np.nanmax(np.abs(d.x - np.floor(xs + 0.5))) <= 2.5


def test_masks_reject_dark_saturated_and_flat_pixels():
    spec = sequence(640, 480, (20,), gray_bits=6, inverse=True)
    xs, ys = source_map()
    imgs = render(spec, xs, ys, noise=0.005)
    imgs[:, :10, :] = 0.02 + 0 * imgs[:, :10, :]  # no light: no contrast, no modulation
    sat = np.zeros(xs.shape, bool)
    sat[50:60, 50:60] = True
    d = decode(spec, imgs, CFG, saturated=sat)
    assert not d.valid[:10].any() and d.masks["low_contrast"][:10].all()
    assert d.masks["low_modulation"][:10].all()
    assert not d.valid[50:60, 50:60].any() and d.masks["saturated"][50:60, 50:60].all()
    assert np.isnan(d.x[:10]).all() and np.isfinite(d.x[20:40]).all()


def test_inconsistent_gray_is_caught_by_unwrap_mask():
    # Gray stripes of 5 px, period 20: a fringe shifted by half a period (10 px) against the
    # stripes lies at least 5.5 px (0.275 periods) from its stripe, beyond max_unwrap_error
    spec = sequence(640, 480, (20,), gray_bits=7, inverse=True, axes="x")
    xs, ys = source_map()
    imgs = render(spec, xs, ys)
    shifted = render(spec, xs + 10.0, ys)
    ph = [i for i, f in enumerate(spec.frames) if f.kind == "phase"]
    imgs[np.ix_(ph, range(40, 60), range(40, 60))] = shifted[
        np.ix_(ph, range(40, 60), range(40, 60))
    ]
    d = decode(spec, imgs, CFG)
    assert d.masks["unwrap"][40:60, 40:60].mean() > 0.9
    assert not d.masks["unwrap"][:30].any()


def test_undecodable_captures_raise():
    xs, ys = source_map(h=8, w=8)
    spec = sequence(640, 480, (20,), axes="x")  # no Gray, period 20 < 640
    with pytest.raises(InputError, match="axis x: the longest period 20 px is shorter"):
        decode(spec, render(spec, xs, ys), CFG)
    two = CaptureSpec(
        "projector",
        640,
        480,
        (FrameSpec("phase", axis="x", period=800, step=0, steps=4),) * 2
        + (FrameSpec("phase", axis="x", period=800, step=2, steps=4),),
    )
    with pytest.raises(InputError, match="at least 3 distinct steps, got 2"):
        decode(two, render(two, xs, ys), CFG)
    with pytest.raises(InputError, match="2 images for 3 frames"):
        decode(two, render(two, xs, ys)[:2], CFG)


def test_coarse_from_outside_unwraps_the_longest_period():
    spec = sequence(640, 480, (160, 40), axes="x")  # no Gray code, longest period < width
    xs, ys = source_map()  # x from 30 to about 420: periods 0..2 of 160
    imgs = render(spec, xs, ys, noise=0.005)
    d = decode(spec, imgs, CFG, coarse={"x": xs + 60.0})  # within P / 2
    assert d.valid.mean() > 0.99
    assert np.abs(d.x - np.floor(xs + 0.5))[d.valid].max() < 0.5
    # a scalar: the right period index for the columns where x lies in 160..320 only
    d1 = decode(spec, imgs, CFG, coarse={"x": 240.0})
    inside = (xs > 165) & (xs < 315)
    np.testing.assert_allclose(d1.x[inside], np.floor(xs + 0.5)[inside], atol=0.5)


def test_gray_edges_under_blur_give_no_period_errors():
    import cv2

    # Gray stripes as wide as the period (20 px), defocused: at every stripe edge the Gray
    # reading and the phase wrap meet; a misread stripe there is a whole period off unless the
    # phase is unwrapped against the edge (cfg.edge_margin)
    spec = sequence(640, 480, (20,), gray_bits=5, inverse=True)
    v, u = np.mgrid[0:240, 0:320].astype(float)
    xs, ys = 13.3 + 0.9 * u + 0.05 * v, 7.1 + 0.03 * u + 0.9 * v  # 1.1 camera px per source px
    sharp = render(spec, xs, ys, bits=0, gain=0.4)
    rng = np.random.default_rng(3)
    blurred = np.stack([cv2.GaussianBlur(f, (0, 0), 2.5) for f in sharp])
    imgs = np.round(np.clip(blurred + rng.normal(0, 0.008, blurred.shape), 0, 1) * 255) / 255
    inner = (slice(10, -10), slice(10, -10))
    tx = np.floor(xs + 0.5)[inner]
    errs = {}
    for margin in (0.0, 0.3):
        d = decode(spec, imgs, FringeDecodeConfig(edge_margin=margin))
        e = np.abs(d.x[inner] - tx)
        ok = d.valid[inner]
        errs[margin] = (ok.mean(), (e[ok] > 5).mean())
    # measured: 0.32 % of valid pixels a period off without the edge rule, none with it
    assert errs[0.0][1] > 0.001
    assert errs[0.3][1] == 0 and errs[0.3][0] > 0.99, errs


def test_binary_fringes_refine_gray_stripes():
    # Gray stripes of 8 px (7 bits over 1024) and complementary binary fringes of period 8:
    # each stripe splits into its lit and dark half (4 px): the coordinate is that half's centre
    frames = [FrameSpec("white"), FrameSpec("black")]
    frames += [
        FrameSpec("gray", axis="x", bit=b, bits=7, inverse=i)
        for b in range(7)
        for i in (False, True)
    ]
    frames += [FrameSpec("binary", axis="x", period=8, inverse=i) for i in (False, True)]
    spec = CaptureSpec("display", 1024, 64, tuple(frames))
    v, u = np.mgrid[0:20, 0:400].astype(float)
    xs, ys = 3.0 + 2.4 * u, 5 + 0 * v
    imgs = render(spec, xs, ys, noise=0.005)
    d = decode(spec, imgs, CFG)
    truth = np.floor(xs + 0.5)
    # the half of pixel s: lit s = 8m .. 8m + 3, centre 8m + 1.5; dark 8m + 4 .. 8m + 7
    half_centre = np.floor(truth / 4) * 4 + 1.5
    assert d.valid.all()
    np.testing.assert_allclose(d.x, half_centre)
    gray_only = CaptureSpec("display", 1024, 64, tuple(frames[:-2]))
    g = decode(gray_only, imgs[:-2], CFG)
    np.testing.assert_allclose(g.x, np.floor(truth / 8) * 8 + 3.5)
    # a binary fringe that contradicts the Gray stripe (period 16 shifted by 8): rejected
    spec16 = CaptureSpec(
        "display",
        1024,
        64,
        (
            *frames[:-2],
            *(FrameSpec("binary", axis="x", period=16, inverse=i) for i in (False, True)),
        ),
    )
    shifted = imgs.copy()
    shifted[-2:] = render(spec16, xs + 8, ys, noise=0.005)[-2:]
    c = decode(spec16, shifted, CFG)
    assert c.masks["unwrap"].mean() > 0.95 and not c.valid.any()
    # binary frames alone are accepted: nothing decoded
    only = CaptureSpec("display", 1024, 64, tuple(frames[-2:]))
    b = decode(only, imgs[-2:], CFG)
    assert not b.valid.any() and np.isnan(b.x).all()
