"""The simulated fringe-projection microscope: optics, rendering against the truth, folders."""

from __future__ import annotations

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

from engine.active.fringe.capture import CaptureSpec, FrameSpec, render_sequence
from engine.errors import InputError
from frontends.sources.sim import fringe as F

MM, UM = 1e-3, 1e-6


@pytest.fixture(scope="module")
def rig():
    return F.make_rig(0)


def _plane_hits(rig, i, z0, us, vs):
    """Independent truth: camera i's true rays of pixels (us, vs) meet the plane z = z0."""
    o, d = F.true_camera_rays(rig, i, us, vs)
    return o + ((z0 - o[:, 2]) / d[:, 2])[:, None] * d


def test_rays_invert_and_fit_neither_affine_nor_pinhole(rig):
    u, v = np.meshgrid(np.linspace(0, 639, 17), np.linspace(0, 479, 13))
    for dev in (*rig.cameras, rig.projector):
        uu, vv = u * (dev.width - 1) / 639, v * (dev.height - 1) / 479
        o, d = dev.rays(uu, vv)
        for z in (-2.5 * MM, 0.5 * MM):
            X = o + z * d
            np.testing.assert_allclose(dev.pixels(X), np.c_[uu.ravel(), vv.ravel()], atol=1e-6)
    # A projective (3x4, DLT) camera includes the affine one; fitted to points on three planes
    # it leaves more than a pixel at the corners (distortion + the rays' spread).
    for i in range(4):
        o, d = F.true_camera_rays(rig, i, u, v)
        X = np.concatenate([o + (z * MM - o[:, 2:]) / d[:, 2:] * d for z in (0.5, -1.0, -2.5)])
        uv = np.tile(np.c_[u.ravel(), v.ravel()], (3, 1))
        Xh = np.c_[X / MM, np.ones(len(X))]
        A = np.zeros((2 * len(X), 12))
        A[0::2, 0:4], A[0::2, 8:12] = Xh, -uv[:, :1] * Xh
        A[1::2, 4:8], A[1::2, 8:12] = Xh, -uv[:, 1:] * Xh
        P = np.linalg.svd(A)[2][-1].reshape(3, 4)
        p = Xh @ P.T
        err = np.hypot(*(p[:, :2] / p[:, 2:] - uv).T)
        assert err.max() > 1.0, (i, err.max())
        assert err.max() < 20.0  # a few pixels of distortion, not garbage


def test_rigs_differ_by_seed_and_variant():
    a, b = F.make_rig(0), F.make_rig(1)
    assert not np.allclose(a.cameras[0].dist, b.cameras[0].dist)
    assert not np.allclose(a.cameras[1].R, b.cameras[1].R)
    sizes = {
        (r.cameras[0].width, r.cameras[0].height)
        for r in map(lambda v: F.make_rig(0, v), F.VARIANTS)
    }
    assert len(sizes) == len(F.VARIANTS)
    tilts = [
        np.degrees(np.arccos(c.axis[2])) for r in (a, F.make_rig(0, "steep")) for c in r.cameras
    ]
    assert all(24 < t < 42 for t in tilts) and max(tilts) - min(tilts) > 8
    # staggered focus heights, towards the rig
    fz = [c.focus_z for c in a.cameras]
    assert np.all(np.diff(fz) < -0.6 * MM)
    with pytest.raises(InputError, match="unknown rig variant"):
        F.make_rig(0, "nope")
    with pytest.raises(InputError, match="unknown specimen"):
        F.specimens("nope")


def test_sequences_follow_the_contract():
    s = F.scan_sequence()
    assert CaptureSpec.from_json(json.loads(json.dumps(s.to_json()))) == s
    kinds = [f.kind for f in s.frames]
    assert kinds[:2] == ["white", "black"] and kinds.count("phase") == 8
    gray_x = [f for f in s.frames if f.kind == "gray" and f.axis == "x"]
    assert {f.bits for f in gray_x} == {5} and sum(f.inverse for f in gray_x) == 5
    m = F.scan_sequence(gray=False)
    assert {f.kind for f in m.frames} == {"white", "black", "phase"}
    assert max(f.period or 0 for f in m.frames) >= 640
    # display: the binary edges fall exactly on the finest Gray stripe boundaries (where the
    # Gray code word changes), one binary edge per stripe
    d = F.display_sequence(800, 600)
    imgs = render_sequence(d)
    for axis, n in (("x", 800), ("y", 600)):
        idx = [k for k, f in enumerate(d.frames) if f.axis == axis]
        prof = [imgs[k][0] if axis == "x" else imgs[k][:, 0] for k in range(len(d.frames))]
        gray = [k for k in idx if d.frames[k].kind == "gray"]
        word_edges = np.flatnonzero(np.any([np.diff(prof[k]) != 0 for k in gray], axis=0))
        kb = next(k for k in idx if d.frames[k].kind == "binary" and not d.frames[k].inverse)
        ki = next(k for k in idx if d.frames[k].kind == "binary" and d.frames[k].inverse)
        np.testing.assert_array_equal(np.flatnonzero(np.diff(prof[kb])), word_edges)
        bits = d.frames[gray[0]].bits
        assert len(word_edges) == 2**bits - 1 and 8 <= n / 2**bits <= 24
        np.testing.assert_array_equal(imgs[ki], 1 - imgs[kb])


def test_specimens_truth():
    c = F.make_rig(0).centre
    st = F.specimens("stage", centre=c)
    z = [s.height(c[0], c[1]) for s in st]
    np.testing.assert_allclose(np.diff(z), -100 * UM, atol=1e-12)
    ts = F.specimens("two_step", centre=c)
    base, s1, s2 = (ts.height(c[0] + dx * MM, c[1]) for dx in (-2.0, 0.0, 2.0))
    np.testing.assert_allclose([base - s1, base - s2], [0.68 * MM, 2.57 * MM], atol=1e-12)
    ramp = F.specimens("ramp", centre=c)
    span = ramp.height(c[0] - 3 * MM, c[1]) - ramp.height(c[0] + 3 * MM, c[1])
    assert 2.8 * MM < span < 3.3 * MM
    coin = F.specimens("coin", centre=c)
    x, y = np.meshgrid(np.linspace(-3, 3, 301) * MM + c[0], np.linspace(-3, 3, 301) * MM + c[1])
    relief = np.ptp(coin.height(x, y))
    assert 20 * UM < relief < 100 * UM
    comp = F.specimens("components", centre=c)
    tall = [b[4] for b in comp.truth["boxes"]]
    assert min(tall) >= 0.3 * MM and max(tall) <= 1.0 * MM


@pytest.fixture(scope="module")
def plane_scan(rig):
    """The plane at camera 1's focus height: white, black and four phase steps in x."""
    z0 = rig.cameras[1].focus_z
    plane = F.specimens("plane", centre=rig.centre, z=z0, tilt_deg=0.0)
    frames = [FrameSpec("white"), FrameSpec("black")] + [
        FrameSpec("phase", "x", period=20.0, step=s, steps=4) for s in range(4)
    ]
    spec = CaptureSpec("projector", rig.projector.width, rig.projector.height, tuple(frames))
    return plane, z0, F.render_scan(rig, plane, spec, seed=3)


def test_plane_images_agree_with_truth(rig, plane_scan):
    plane, z0, scan = plane_scan
    cam = rig.cameras[1]
    img = scan.images[1].astype(float) / 255
    # in-focus interior pixels, away from the specular-free plane's view border
    vs, us = np.mgrid[40 : cam.height - 40 : 3, 40 : cam.width - 40 : 3]
    X = _plane_hits(rig, 1, z0, us.ravel(), vs.ravel())
    xp, yp = rig.projector.pixels(X).T
    inside = (xp > 5) & (xp < rig.projector.width - 6) & (yp > 5) & (yp < rig.projector.height - 6)
    assert inside.mean() > 0.9
    a = plane.albedo(X[:, 0], X[:, 1])[inside]
    got = img[:, vs.ravel(), us.ravel()][:, inside]
    noise = rig.noise / 255
    white, black = a * (rig.ambient + rig.gain), a * rig.ambient
    for g, want in ((got[0], white), (got[1], black)):
        r = g - want
        assert abs(r.mean()) < 0.5 / 255 and r.std() < 1.6 * noise, (r.mean() * 255, r.std() * 255)
    # the phase frames equal the contract's formula at the projector coordinate of the true hit
    for s in range(4):
        pat = 0.5 + 0.5 * np.cos(2 * np.pi * xp[inside] / 20 - np.pi / 2 * s)
        r = got[2 + s] - a * (rig.ambient + rig.gain * pat)
        assert abs(r.mean()) < 1.0 / 255 and r.std() < 2.0 * noise, (
            s,
            r.mean() * 255,
            r.std() * 255,
        )
    # the truth returned agrees with the independent hits
    np.testing.assert_allclose(scan.truth[1].z[vs, us].ravel(), X[:, 2], atol=0.05 * UM)


def test_staggered_focus_blurs_the_fringes(rig, plane_scan):
    """At camera 1's focus height camera 1 sees the highest fringe modulation; the cameras
    focused farther away see less, in order of their defocus."""
    _, z0, scan = plane_scan
    mods = []
    for i in range(4):
        I = scan.images[i].astype(float)
        c = slice(120, -120)
        B = 0.5 * np.hypot(I[2] - I[4], I[3] - I[5])[c, c]
        mods.append(np.median(B / np.maximum(I[0] - I[1], 1)[c, c]))
    defocus = [abs(c.focus_z - z0) for c in rig.cameras]
    # in focus B / (white - black) is 0.5 (the pattern's 0.5 + 0.5 cos) less the optics' blur
    assert np.argmax(mods) == 1 and mods[1] > 0.4, mods
    assert np.argmin(mods) == np.argmax(defocus) and min(mods) < 0.1, mods


@pytest.fixture(scope="module")
def components_scan(rig):
    comp = F.specimens("components", centre=rig.centre)
    spec = CaptureSpec(
        "projector", rig.projector.width, rig.projector.height, (FrameSpec("white"),)
    )
    return comp, F.render_scan(rig, comp, spec, cameras=[0, 2])


def test_walls_occlude_and_specular_saturates(rig, components_scan):
    comp, scan = components_scan
    board = comp.truth["board"]
    tested, seen = 0, {0: 0, 2: 0}
    for bx, by, hw, _, _ in comp.truth["boxes"]:
        # a board point 0.1 mm behind the box for camera 0 (which looks along +x): its ray
        # towards camera 0 passes the box less than 0.3 mm above the board
        P = np.array([[bx + hw + 0.1 * MM, by, board]])
        uv = [np.rint(rig.cameras[i].pixels(P)[0]).astype(int) for i in (0, 2)]
        if not all(0 <= u < 640 and 0 <= v < 480 for u, v in uv):
            continue
        tested += 1
        for k, (u, v) in enumerate(uv):
            if abs(scan.truth[k].z[v, u] - board) < 1 * UM:
                seen[(0, 2)[k]] += 1
    assert tested >= 3 and seen == {0: 0, 2: tested}, (tested, seen)
    # camera 0 sees the walls facing -x; their pixels get no projector light
    w0 = scan.truth[0].wall & ~(scan.truth[0].sigma > 3)
    assert w0.mean() > 0.01
    white = scan.images[0][0]
    assert np.median(white[w0]) < 0.25 * np.median(white[~scan.truth[0].wall])
    # the shiny pad saturates in camera 0 (facing it), nowhere in camera 2
    assert (scan.images[0][0] == 255).sum() > 100
    assert (scan.images[1][0] == 255).sum() == 0


def test_calibration_poses_and_display_fills_views():
    for variant in F.VARIANTS:
        rig = F.make_rig(2, variant)
        poses = F.calibration_poses(rig, 6, seed=1)
        np.testing.assert_array_equal(poses[0], np.eye(4))
        disp = rig.display
        c = np.r_[disp.centre, 1.0]
        tilts = []
        for T in poses[1:]:
            assert (T @ c)[2] < -0.2 * MM
            np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)
            tilts.append(np.degrees(np.arccos(T[2, 2])))
            for i, cam in enumerate(rig.cameras):
                v, u = np.mgrid[0 : cam.height : 8, 0 : cam.width : 8]
                o, d = F.true_camera_rays(rig, i, u, v)
                n, t = T[:3, 2], T[:3, 3]
                X = o + (((t - o) @ n) / (d @ n))[:, None] * d
                xt = (X - t) @ T[:3, :3] / disp.pitch
                on = (xt[:, 0] > 0) & (xt[:, 0] < disp.width - 1)
                on &= (xt[:, 1] > 0) & (xt[:, 1] < disp.height - 1)
                assert on.mean() > 0.8, (variant, i, on.mean())
        assert min(tilts) > 4 and max(tilts) < 16
        zs = [(T @ c)[2] for T in poses[1:]]
        assert np.ptp(zs) > 1.5 * MM


@pytest.mark.slow
def test_calibration_folder_per_contract(tmp_path):
    from frontends.fringe_io import read_capture

    rig = F.make_rig(1)
    out = F.write_calibration(rig, tmp_path / "CALIB", n_poses=3, seed=0)
    target = json.loads((out / "target.json").read_text())
    assert target == {"kind": "display", "width": 800, "height": 600, "pitch": 1.266e-05}
    assert sorted(p.name for p in out.iterdir()) == ["pose0", "pose1", "pose2", "target.json"]
    for k in range(3):
        assert sorted(p.name for p in (out / f"pose{k}").iterdir()) == ["display", "projector"]
        disp = read_capture(out / f"pose{k}" / "display")
        proj = read_capture(out / f"pose{k}" / "projector")
        assert (disp.spec.source_kind, disp.spec.width, disp.spec.height) == ("display", 800, 600)
        assert (proj.spec.source_kind, proj.spec.width) == ("projector", rig.projector.width)
        assert len(disp.images) == len(proj.images) == 4
        img = cv2.imread(str(out / f"pose{k}" / "display" / "cam0" / "000.png"), -1)
        assert img.dtype == np.uint8 and img.shape == (480, 640)
    # values, read back by OpenCV: in pose 1 camera 2 sees the display's white frame where its
    # true rays meet the display (the dark frame there), nothing where they miss it
    T = F.calibration_poses(rig, 3, seed=0)[1]
    cam, disp = rig.cameras[2], rig.display
    v, u = np.mgrid[4 : cam.height : 6, 4 : cam.width : 6]
    o, d = F.true_camera_rays(rig, 2, u, v)
    n, t = T[:3, 2], T[:3, 3]
    xt = (o + (((t - o) @ n) / (d @ n))[:, None] * d - t) @ T[:3, :3] / disp.pitch
    margin = np.minimum.reduce(
        [xt[:, 0], disp.width - 1 - xt[:, 0], xt[:, 1], disp.height - 1 - xt[:, 1]]
    )
    frames = [
        cv2.imread(str(out / "pose1" / "display" / "cam2" / f"{k:03d}.png"), -1) for k in (0, 1)
    ]
    white, black = (f[v.ravel(), u.ravel()] / 255 for f in frames)
    inside, outside = margin > 30, margin < -30
    assert inside.mean() > 0.5
    lo = rig.display_dark + 0.93 * rig.display_gain - 0.04
    assert np.all(white[inside] > lo) and np.all(
        white[inside] < rig.display_dark + rig.display_gain + 0.04
    )
    assert np.abs(black[inside] - rig.display_dark).max() < 0.04
    if outside.any():
        assert np.all(white[outside] < 0.04)


def test_display_edges_through_the_true_optics():
    """Pose0: the display's binary x and y edges (between pixels ceil(m P / 2) - 1 and
    ceil(m P / 2)) project through camera 0's true optics where I - I_inverse changes sign."""
    rig = F.make_rig(1)
    disp = rig.display
    full = F.display_sequence(disp.width, disp.height)
    binary = tuple(f for f in full.frames if f.kind == "binary")
    spec = CaptureSpec("display", disp.width, disp.height, binary)
    white = CaptureSpec(
        "projector", rig.projector.width, rig.projector.height, (FrameSpec("white"),)
    )
    d, _ = F.render_calibration_pose(rig, np.eye(4), 0, spec, white)
    cam = rig.cameras[0]  # focused at z = 0, where the display lies in pose0
    for axis in ("x", "y"):
        kb, ki = (k for k, f in enumerate(binary) if f.axis == axis)
        P = binary[kb].period
        D = (d.images[0][kb].astype(np.float32) - d.images[0][ki]) / 255
        amp = np.percentile(np.abs(D), 90)
        edges = np.ceil(np.arange(1, 2 * disp.width / P) * P / 2) - 0.5
        other = np.linspace(50, (disp.height if axis == "x" else disp.width) - 50, 40)
        e, o = np.meshgrid(edges, other)
        xy = np.c_[e.ravel(), o.ravel()] if axis == "x" else np.c_[o.ravel(), e.ravel()]
        uv = cam.pixels(np.c_[xy * disp.pitch, np.zeros(len(xy))])
        ok = (uv[:, 0] > 10) & (uv[:, 0] < cam.width - 11) & (uv[:, 1] > 10)
        ok &= uv[:, 1] < cam.height - 11
        assert ok.sum() > 200
        m = uv[ok].astype(np.float32)
        at = cv2.remap(D, m[:, :1], m[:, 1:], cv2.INTER_LINEAR)
        # half a pixel off the edge (across it) |D| is large: the test can see an offset
        step = np.array([1.0, 0.0] if axis == "x" else [0.0, 1.0]) * disp.pitch
        uv2 = cam.pixels(np.c_[xy[ok] * disp.pitch + step * 0.5, np.zeros(ok.sum())])
        u2 = uv2.astype(np.float32)
        off = cv2.remap(D, u2[:, :1], u2[:, 1:], cv2.INTER_LINEAR)
        assert np.median(np.abs(at)) < 0.03 * amp, (axis, np.median(np.abs(at)), amp)
        assert np.median(np.abs(off)) > 0.2 * amp, (axis, np.median(np.abs(off)), amp)


def test_cli_bad_input_is_one_line(tmp_path):
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "frontends.sources.sim.fringe",
            "--out",
            str(tmp_path / "o"),
            "--specimens",
            "plane,bogus",
        ],  # fmt: skip
        capture_output=True,
        text=True,
    )
    assert r.returncode == 2
    lines = (r.stdout + r.stderr).strip().splitlines()
    assert lines == ["endofuse: error: unknown specimen 'bogus', expected one of "
                     + ", ".join(F.KINDS)]  # fmt: skip
    assert not (tmp_path / "o").exists()


def test_sixteen_bit_rig_and_determinism():
    rig = F.make_rig(0, "fine")
    assert rig.bit_depth == 16
    z0 = rig.cameras[2].focus_z
    plane = F.specimens("plane", centre=rig.centre, z=z0, tilt_deg=0.0)
    p = rig.projector
    spec = CaptureSpec("projector", p.width, p.height, (FrameSpec("white"), FrameSpec("black")))
    a = F.render_scan(rig, plane, spec, seed=5, cameras=[2])
    b = F.render_scan(rig, plane, spec, seed=5, cameras=[2])
    c = F.render_scan(rig, plane, spec, seed=6, cameras=[2])
    assert a.images[0].dtype == np.uint16
    np.testing.assert_array_equal(a.images[0], b.images[0])
    assert not np.array_equal(a.images[0], c.images[0])
    # white - black = albedo x gain at 16 bit; noise rig.noise x 257 codes
    cam = rig.cameras[2]
    vs, us = np.mgrid[60 : cam.height - 60 : 4, 60 : cam.width - 60 : 4]
    X = _plane_hits(rig, 2, z0, us.ravel(), vs.ravel())
    alb = plane.albedo(X[:, 0], X[:, 1])
    img = a.images[0][:, vs.ravel(), us.ravel()].astype(float)
    r = (img[0] - img[1]) / 65535 - alb * rig.gain
    assert abs(np.median(r)) < 2e-3 and np.std(r) < 3 * rig.noise / 255
