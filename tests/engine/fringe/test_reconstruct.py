"""Multi-view fringe reconstruction on a geometric stand-in rig with known truth: a vertical
telecentric projector and four telecentric cameras tilted 30 deg around it (one with radial
distortion), decoded maps computed from the true surface, phase noise ~ 1/modulation."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from engine.active.fringe.intersect import ray_covariance
from engine.active.fringe.reconstruct import correspond, reconstruct
from engine.config import FringeScanConfig
from engine.errors import CalibrationError, InputError

PITCH = 10e-6  # projector pixel on the specimen (m)
PW, PH = 96, 72
CW, CH = 150, 120
TILT = np.deg2rad(30)


@dataclass
class Telecentric:
    """A telecentric device: pixel (u, v) -> ray along dir from a sensor point, distortion k1."""

    width: int
    height: int
    dir: np.ndarray
    e1: np.ndarray
    e2: np.ndarray
    centre: np.ndarray
    pitch: float
    k1: float = 0.0

    def sensor(self, u, v):
        a = (np.asarray(u, float) - (self.width - 1) / 2) * self.pitch
        b = (np.asarray(v, float) - (self.height - 1) / 2) * self.pitch
        s = 1 + self.k1 * (a**2 + b**2) / (self.width * self.pitch / 2) ** 2
        return self.centre + (a * s)[..., None] * self.e1 + (b * s)[..., None] * self.e2

    def rays(self, u, v):
        S = self.sensor(u, v).reshape(-1, 3)
        o = S - (S[:, 2] / self.dir[2])[:, None] * self.dir
        return o, np.broadcast_to(self.dir, o.shape).copy()


@dataclass
class Rig:
    cameras: tuple
    projector: Telecentric


@dataclass
class Dec:
    x: np.ndarray
    y: np.ndarray
    modulation: np.ndarray
    valid: np.ndarray


def make_rig(k1=(0.0, 0.02, 0.0, 0.0)) -> Rig:
    centre = np.array([(PW - 1) / 2 * PITCH, (PH - 1) / 2 * PITCH, 0.0])
    proj = Telecentric(
        PW, PH, np.array([0, 0, 1.0]), np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), centre, PITCH
    )
    cams = []
    for k, az in enumerate(np.deg2rad([0, 90, 180, 270])):
        d = np.array([np.sin(TILT) * np.cos(az), np.sin(TILT) * np.sin(az), np.cos(TILT)])
        e1 = np.array([-np.sin(az), np.cos(az), 0.0])
        e2 = np.cross(d, e1)
        cams.append(Telecentric(CW, CH, d, e1, e2, centre, 8e-6, k1[k]))
    return Rig(tuple(cams), proj)


def plane(z0=-0.1e-3, gx=0.02, gy=-0.01):
    """z = z0 + gx x + gy y (metres)."""
    return lambda x, y: z0 + gx * (x - PW * PITCH / 2) + gy * (y - PH * PITCH / 2)


def first_hit(o, d, height, walls=()):
    """The first point along each ray o + t d (t increasing, towards +z) on a height field given as
    planes: height is a list of (z(x, y) function, region(x, y) mask function); walls: vertical
    planes x = c between z-limits (a step's side), which the vertical projector leaves dark."""
    best_t = np.full(len(o), np.inf)
    P = np.full((len(o), 3), np.nan)
    lit = np.zeros(len(o), bool)
    for zf, region in height:
        # z(o + t d) = zf(x, y) for a plane zf: solve linearly with two evaluations.
        f0 = o[:, 2] - zf(o[:, 0], o[:, 1])
        p1 = o + d
        f1 = p1[:, 2] - zf(p1[:, 0], p1[:, 1])
        t = -f0 / (f1 - f0)
        X = o + t[:, None] * d
        hit = region(X[:, 0], X[:, 1]) & (t < best_t)
        best_t[hit], P[hit], lit[hit] = t[hit], X[hit], True
    for c, zlo, zhi in walls:
        t = (c - o[:, 0]) / d[:, 0]
        X = o + t[:, None] * d
        hit = (X[:, 2] >= zlo) & (X[:, 2] <= zhi) & (t < best_t)
        best_t[hit], P[hit], lit[hit] = t[hit], X[hit], False
    return P, lit


def decode_truth(rig, scene, mods, noise_px, seed=0):
    """Each camera's decoded (x, y): the projector pixel of its first hit, plus Gaussian noise of
    noise_px / modulation source pixels; valid where lit and inside the projector."""
    rng = np.random.default_rng(seed)
    out = []
    for cam, m in zip(rig.cameras, mods, strict=True):
        v, u = np.mgrid[0:CH, 0:CW].astype(float)
        o, d = cam.rays(u.ravel(), v.ravel())
        P, lit = first_hit(o, d, *scene)
        x = (P[:, 0] / PITCH).reshape(CH, CW) + rng.normal(size=(CH, CW)) * noise_px / m
        y = (P[:, 1] / PITCH).reshape(CH, CW) + rng.normal(size=(CH, CW)) * noise_px / m
        valid = lit.reshape(CH, CW) & (x > -0.5) & (x < PW - 0.5) & (y > -0.5) & (y < PH - 0.5)
        out.append(
            Dec(np.where(valid, x, np.nan), np.where(valid, y, np.nan), np.full((CH, CW), m), valid)
        )
    return out


def plane_scene(z=None):
    z = z or plane()
    return ([(z, lambda x, y: np.ones(x.shape, bool))], ())


STEP_X, STEP_H = 48 * PITCH + PITCH / 2, 0.3e-3


def step_scene():
    """Base z = 0 for x < STEP_X, a block 0.3 mm high (z = -0.3 mm) beyond: each side camera's
    view of the base next to the wall is hidden by the block."""
    base = (lambda x, y: np.zeros_like(x), lambda x, y: x < STEP_X)
    top = (lambda x, y: np.full_like(x, -STEP_H), lambda x, y: x >= STEP_X)
    return ([base, top], [(STEP_X, -STEP_H, 0.0)])


def step_truth():
    xs = np.arange(PW) * PITCH
    return np.broadcast_to(np.where(xs >= STEP_X, -STEP_H, 0.0), (PH, PW))


def test_exact_maps_give_exact_points():
    """Noise-free decoded maps (one camera distorted, so its map is curved): every point on the
    true plane within 0.05 um and on its projector pixel's ray."""
    rig, zf = make_rig(), plane()
    dec = decode_truth(rig, plane_scene(zf), [0.3, 0.3, 0.3, 0.3], 0.0)
    res = reconstruct(rig, dec, FringeScanConfig())
    P = res.points
    np.testing.assert_allclose(P[:, 2], zf(P[:, 0], P[:, 1]), atol=5e-8)
    np.testing.assert_allclose(P[:, :2], res.proj_xy * PITCH, atol=5e-8)
    assert res.report["coverage"]["merged"] > 0.97
    assert set(np.unique(res.n_rays)) == {5}
    for i in range(4):
        b = res.branch_range[i]
        ok = np.isfinite(b)
        assert ok.mean() > 0.97
        yy, xx = np.nonzero(ok)
        np.testing.assert_allclose(b[ok], zf(xx * PITCH, yy * PITCH), atol=5e-8)


def test_correspond_subpixel_on_a_curved_map():
    """The distorted camera's positions of the projector pixels: rays through them hit the
    plane at those projector pixels (the Newton step lands on the exact (u, v))."""
    rig, zf = make_rig(), plane()
    dec = decode_truth(rig, plane_scene(zf), [0.3] * 4, 0.0)
    u, v, m = correspond(dec[1], 1, PW, PH)
    ok = np.isfinite(u)
    assert ok.mean() > 0.97
    o, d = rig.cameras[1].rays(u[ok], v[ok])
    P, _ = first_hit(o, d, *plane_scene(zf))
    g = np.nonzero(ok)[0]
    np.testing.assert_allclose(P[:, 0] / PITCH, g % PW, atol=2e-3)
    np.testing.assert_allclose(P[:, 1] / PITCH, g // PW, atol=2e-3)
    np.testing.assert_allclose(m[ok], 0.3)


def test_noise_falls_with_each_added_ray_as_predicted():
    """Equal modulation in every camera: the plane-fit sigma with K = 2..5 rays falls with each
    ray, within 15 % of the intersection's own prediction sqrt(A^-1_zz) for the noise."""
    rig, zf = make_rig(), plane()
    noise_px = 0.01  # at modulation 0.25: 0.04 source pixels
    dec = decode_truth(rig, plane_scene(zf), [0.25] * 4, noise_px, seed=4)
    sig = []
    for K in (2, 3, 4, 5):
        res = reconstruct(rig, dec, FringeScanConfig(max_rays=K))
        assert res.report["coverage"]["merged"] > 0.95
        assert np.mean(res.n_rays == K) > 0.97
        P = res.points[res.n_rays == K]
        s = float(np.std(P[:, 2] - zf(P[:, 0], P[:, 1])))
        # Prediction: each camera ray's offset ~ the source noise on the surface, mapped
        # through the camera's foreshortening; the projector ray is (nearly) exact.
        s_src = noise_px / 0.25 * PITCH
        dirs = np.array([[[0, 0, 1.0]] + [list(c.dir) for c in rig.cameras[: K - 1]]])
        # An error of s_src along the tilt shifts the camera ray by s_src cos(tilt) across it.
        wc = 1 / (s_src * np.cos(TILT)) ** 2
        w = np.array([[FringeScanConfig().projector_weight * wc] + [wc] * (K - 1)])
        pred = np.sqrt(ray_covariance(dirs, w)[0, 2, 2])
        assert abs(s / pred - 1) < 0.15, (K, s, pred)
        sig.append(s)
    assert all(a > b for a, b in zip(sig, sig[1:], strict=False)), sig


def test_max_rays_keeps_the_highest_modulation_cameras():
    rig, zf = make_rig(), plane()
    dec = decode_truth(rig, plane_scene(zf), [0.1, 0.4, 0.2, 0.3], 0.005, seed=2)
    res = reconstruct(rig, dec, FringeScanConfig(max_rays=3))
    # Cameras 1 and 3 (modulation 0.4 and 0.3) wherever they both see the point.
    assert res.cameras[:, [1, 3]].all(axis=1).mean() > 0.95
    assert not res.cameras[:, [0, 2]].any()
    np.testing.assert_allclose(res.modulation, 0.4)


def test_step_merges_occluded_views():
    """A 0.3 mm step: cameras 0 and 2 (looking along x) each lose the base beside the wall to
    occlusion; the merged image covers more than every branch and every point is within 2 um."""
    rig = make_rig()
    dec = decode_truth(rig, step_scene(), [0.25] * 4, 0.01, seed=5)
    res = reconstruct(rig, dec, FringeScanConfig())
    truth = step_truth()
    cov = res.report["coverage"]
    for i in range(4):
        assert cov["merged"] > cov["branches"][f"cam{i}"]
    assert min(cov["branches"][f"cam{i}"] for i in (0, 2)) < cov["merged"] - 0.05
    ok = np.isfinite(res.range_image)
    err = np.abs(res.range_image[ok] - truth[ok])
    assert err.max() < 2e-6, err.max()
    assert cov["merged"] > 0.97
    # Points only two rays see exist (the occluded side), and they are right too.
    assert (res.n_rays == 2).sum() > 0


def test_wrong_unwrapping_is_dropped_or_rejected():
    """Camera 1 unwrapped one period (20 source pixels) wrong in a patch: with four cameras the
    bad ray drops and the points stay right; its branch rejects the patch; with only cameras 1
    and 3 the two disagree and the patch is rejected, never a silent outlier."""
    rig, zf = make_rig(), plane()
    dec = decode_truth(rig, plane_scene(zf), [0.25] * 4, 0.005, seed=6)
    x = dec[1].x.copy()
    x[30:70, 40:90] += 20
    dec[1] = Dec(x, dec[1].y, dec[1].modulation, dec[1].valid)
    res = reconstruct(rig, dec, FringeScanConfig())
    P = res.points
    assert np.abs(P[:, 2] - zf(P[:, 0], P[:, 1])).max() < 2e-6
    assert res.report["coverage"]["merged"] > 0.95
    b = res.branch_range[1]
    yy, xx = np.nonzero(np.isfinite(b))
    assert np.abs(b[yy, xx] - zf(xx * PITCH, yy * PITCH)).max() < 2e-6
    assert res.report["coverage"]["branches"]["cam1"] < res.report["coverage"]["branches"]["cam3"]
    two = reconstruct(rig, dec, FringeScanConfig(), cameras=[1, 3])
    P = two.points
    assert np.abs(P[:, 2] - zf(P[:, 0], P[:, 1])).max() < 2e-6
    assert two.report["coverage"]["merged"] < res.report["coverage"]["merged"] - 0.05


def test_one_camera_is_its_branch():
    rig, zf = make_rig(), plane()
    dec = decode_truth(rig, plane_scene(zf), [0.25] * 4, 0.005, seed=8)
    one = reconstruct(rig, dec, FringeScanConfig(), cameras=[2])
    full = reconstruct(rig, dec, FringeScanConfig())
    assert np.all(one.n_rays == 2)
    np.testing.assert_array_equal(one.range_image, one.branch_range[2])
    assert list(one.branch_range) == [2]
    # Alone it is not checked against the other cameras, so where all agree it equals the
    # full run's branch.
    both = np.isfinite(one.range_image) & np.isfinite(full.branch_range[2])
    assert both.mean() > 0.95
    np.testing.assert_allclose(one.range_image[both], full.branch_range[2][both], atol=1e-9)


def test_bad_input():
    rig = make_rig()
    dec = decode_truth(rig, plane_scene(), [0.25] * 4, 0.0)
    with pytest.raises(CalibrationError, match="rig has 4 cameras, the capture 3"):
        reconstruct(rig, dec[:3], FringeScanConfig())
    with pytest.raises(InputError, match="cameras"):
        reconstruct(rig, dec, FringeScanConfig(), cameras=[4])


def test_mixed_pixels_at_a_blurred_edge_give_no_outliers():
    """Defocus blurs camera 0's view of the step's occlusion edge: its decoded map runs as a
    ramp from the base's coordinates to the top's over a few pixels instead of jumping across
    the dark wall (mixed pixels, each a plausible but wrong position; no kink inside the ramp).
    Camera 0 alone (no other camera to vote) gives no point more than 50 um off the surface and
    keeps the flat parts."""
    rig = make_rig()
    dec = decode_truth(rig, step_scene(), [0.25] * 4, 0.002, seed=9)
    d = dec[0]
    x, y, valid = d.x.copy(), d.y.copy(), d.valid.copy()
    ramps = 0
    for c in range(CW):  # camera 0's rows (v) run along x, across the wall
        ok = np.nonzero(valid[:, c])[0]
        gaps = np.nonzero(np.diff(ok) > 1)[0]
        for g in gaps:  # the dark wall between two valid runs: a ramp 3 pixels beyond each side
            a, b = ok[g] - 3, ok[g + 1] + 3
            if a < 0 or b >= CH or not (valid[a, c] and valid[b, c]):
                continue
            t = np.linspace(0, 1, b - a + 1)
            x[a : b + 1, c] = x[a, c] + t * (x[b, c] - x[a, c])
            y[a : b + 1, c] = y[a, c] + t * (y[b, c] - y[a, c])
            valid[a : b + 1, c] = True
            ramps += 1
    assert ramps > CW // 2
    dec[0] = Dec(x, y, d.modulation, valid)
    res = reconstruct(rig, dec, FringeScanConfig(), cameras=[0])
    P = res.points
    err = np.abs(P[:, 2] - np.where(P[:, 0] >= STEP_X, -STEP_H, 0.0))
    assert err.max() < 50e-6, np.sort(err)[-5:]
    assert res.report["coverage"]["merged"] > 0.8


def test_points_only_defocused_cameras_see_are_not_reported():
    """Camera 1 alone sees a patch where it is defocused (modulation a fifth of its in-focus
    value, so five times the noise): with max_noise_ratio 3 the patch is left out of the merged
    image and of camera 1's branch; with 0 (keep all) it is reported, with the larger error."""
    rig, zf = make_rig(), plane()
    dec = decode_truth(rig, plane_scene(zf), [0.25] * 4, 0.005, seed=9)
    patch = np.zeros((CH, CW), bool)
    patch[30:70, 40:90] = True
    d1 = dec[1]
    rng = np.random.default_rng(3)
    noise = rng.normal(size=(2, CH, CW)) * 0.005 * 4 / 0.05  # the extra noise at modulation 0.05
    x = np.where(patch, d1.x + noise[0], d1.x)
    y = np.where(patch, d1.y + noise[1], d1.y)
    dec[1] = Dec(x, y, np.where(patch, 0.05, d1.modulation), d1.valid)
    for i in (0, 2, 3):  # the other cameras do not see the patch
        d = dec[i]
        hide = np.zeros((CH, CW), bool)
        px = np.round(np.nan_to_num(d.x, nan=-1)).astype(int)
        py = np.round(np.nan_to_num(d.y, nan=-1)).astype(int)
        inside = (px >= 0) & (py >= 0) & (px < PW) & (py < PH)
        seen_by_1 = np.zeros((PH, PW), bool)
        v1, u1 = np.nonzero(patch & d1.valid)
        seen_by_1[np.round(d1.y[v1, u1]).astype(int), np.round(d1.x[v1, u1]).astype(int)] = True
        hide[inside] = seen_by_1[py[inside], px[inside]]
        dec[i] = Dec(np.where(hide, np.nan, d.x), np.where(hide, np.nan, d.y), d.modulation,
                     d.valid & ~hide)  # fmt: skip
    kept = reconstruct(rig, dec, FringeScanConfig(max_noise_ratio=0))
    cut = reconstruct(rig, dec, FringeScanConfig(max_noise_ratio=3))
    lone = np.isfinite(kept.range_image) & ~np.isfinite(cut.range_image)
    assert lone.sum() > 150, lone.sum()  # the patch, reported without the cut
    assert cut.report["rejected"]["noise_over_max_ratio"] > 150
    yy, xx = np.nonzero(lone)
    err_lone = np.abs(kept.range_image[yy, xx] - zf(xx * PITCH, yy * PITCH))
    P = cut.points
    err_cut = np.abs(P[:, 2] - zf(P[:, 0], P[:, 1]))
    assert np.median(err_lone) > 3 * np.median(err_cut), (np.median(err_lone), np.median(err_cut))
    # Camera 1's branch leaves its defocused patch out too.
    b_kept, b_cut = kept.branch_range[1], cut.branch_range[1]
    assert (np.isfinite(b_kept) & ~np.isfinite(b_cut)).sum() > 150
