"""Dot extraction, correspondence and triangulation on the simulated rig (true parameters)."""

from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial import cKDTree

from engine.active.dots import (
    DUPLICATE,
    INCONSISTENT,
    MATCHED,
    MatchConfig,
    average_frames,
    burst_refine,
    extract_dots,
    irregular_blobs,
    match_dots,
    scan,
    spots,
)
from engine.active.rays import ActiveRig, projector_rays, triangulate
from engine.active.refine import RefineConfig
from engine.camera import project_distorted
from engine.errors import CalibrationError, FrameError
from engine.geometry import fitting
from frontends.sources.sim import dots as ds

MM = 1e-3


@pytest.fixture(scope="module")
def sim():
    rig = ds.default_rig()
    ar = ActiveRig(rig.camera, rig.projector, rig.R, rig.T, rig.dots, rig.dot_rows, rig.dot_cols)
    return rig, ar


_TARGETS = {
    "plane": lambda: ds.plane_target(20 * MM),
    "step": lambda: ds.step_target(20.0),
    "step60": lambda: ds.step_target(60.0),
    "cylinders": ds.cylinders_target,
}


@pytest.fixture(scope="module")
def shots(sim):
    """Target, rendered shot (seed 5) and scan per target name, rendered once per module."""
    rig, ar = sim
    cache = {}

    def get(name):
        if name not in cache:
            target = _TARGETS[name]()
            shot = ds.render_dots(rig, target, seed=5)
            cache[name] = (target, shot, scan(shot.image, ar))
        return cache[name]

    return get


def test_extraction_on_blurred_noisy_dots():
    rng = np.random.default_rng(0)
    h, w = 120, 160
    true = np.array([[30.3, 40.7], [80.55, 60.2], [121.9, 31.15], [60.0, 95.45]])
    v, u = np.mgrid[0:h, 0:w]
    img = np.full((h, w), 4.0)
    for (x, y), a in zip(true, (40, 200, 90, 25), strict=True):
        img += a * np.exp(-((u - x) ** 2 + (v - y) ** 2) / (2 * 2.2**2))
    img += rng.normal(0, 2.0, img.shape)
    det = extract_dots(np.clip(img, 0, 255).astype(np.uint8))
    assert len(det.uv) == 4
    d, _ = cKDTree(true).query(det.uv)
    np.testing.assert_allclose(d, 0, atol=0.15)  # sub-pixel centres of gravity


def test_weak_dots_found():
    rng = np.random.default_rng(1)
    h, w = 120, 160
    v, u = np.mgrid[0:h, 0:w]
    img = np.full((h, w), 4.0)
    weak = np.array([[30.4, 30.6], [60.2, 80.3], [100.7, 40.1], [130.2, 70.8]])
    for x, y in weak:  # peak 9 DN over 2 DN read noise (a far or grazing dot)
        img += 9.0 * np.exp(-((u - x) ** 2 + (v - y) ** 2) / (2 * 2.5**2))
    img += rng.normal(0, 2.0, img.shape)
    det = extract_dots(np.clip(np.rint(img), 0, 255).astype(np.uint8))
    assert len(det.uv) == 4  # all four, and no noise blob
    d, _ = cKDTree(weak).query(det.uv)
    np.testing.assert_array_less(d, 0.5)


def test_lopsided_dots_have_biased_centres(shots):
    _, shot, _ = shots("step60")
    det = extract_dots(shot.image)
    d, _ = cKDTree(shot.dot_uv[shot.dot_visible]).query(det.uv)
    lop = irregular_blobs(det) & (det.asymmetry > 0.4)
    assert lop.sum() >= 3
    # Dots cut by the step's creases: their centres are off the true dot, so they are left out.
    assert np.median(d[lop]) > 3 * np.median(d[~lop & (d < 3)])


def test_triangulation_accuracy():
    o1, o2 = np.zeros(3), np.array([0.002, 0, 0])
    X = np.array([[0.001, -0.003, 0.03], [-0.004, 0.002, 0.045]])
    d1 = X / np.linalg.norm(X, axis=1, keepdims=True)
    d2 = (X - o2) / np.linalg.norm(X - o2, axis=1, keepdims=True)
    P, gap, _, _ = triangulate(o1, d1, o2, d2)
    np.testing.assert_allclose(P, X, atol=1e-12)
    np.testing.assert_allclose(gap, 0, atol=1e-12)
    shift = np.array([0, 1e-5, 0])  # skew rays: the gap is the offset
    _, gap, _, _ = triangulate(o1, d1, o2 + shift, d2)
    np.testing.assert_allclose(gap, 1e-5, rtol=0.05)


def _true_uv(rig, ar, target):
    X, vis, uv, _ = ds.dot_truth(rig, target)
    return X, vis, uv


def test_correspondence_missing_and_spurious(sim):
    rig, ar = sim
    X, vis, uv = _true_uv(rig, ar, ds.plane_target(30 * MM))
    rng = np.random.default_rng(3)
    idx = np.flatnonzero(vis)
    keep = idx[rng.random(len(idx)) > 0.1]  # 10 % of the dots missing
    spurious = rng.uniform([50, 50], [700, 520], (25, 2))  # glint-like extra blobs
    cam = np.vstack([uv[keep] + rng.normal(0, 0.05, (len(keep), 2)), spurious])
    m = match_dots(ar, cam)
    truth = np.concatenate([keep, np.full(len(spurious), -1)])
    ok = m.status == MATCHED
    wrong = ok & (m.proj_index != truth)
    assert wrong.sum() == 0  # no silent mismatch
    assert ok[: len(keep)].mean() > 0.9
    np.testing.assert_allclose(m.points[ok], X[m.proj_index[ok]], atol=0.15 * MM)
    # A second camera dot on top of a real one: only one of them may keep the projector dot.
    dup = np.vstack([uv[keep], uv[keep[100]] + [0.6, 0.0]])
    m2 = match_dots(ar, dup)
    claims = m2.proj_index[m2.proj_index == keep[100]]
    assert len(claims) <= 1
    assert (m2.status == DUPLICATE).sum() + (m2.proj_index == -1).sum() >= 1


# Known gap (issue 5): at this seed, step 20 deg keeps three dots along the riser's crease with
# face B 0.51-0.57 mm off, and step 60 deg a dim (10 DN) face-A dot by its crease 0.55 mm off: spots
# across a crease, flagged `creased` and left uncorrected (the plane fits leave them out, and
# `fit planes --rig --corrected` corrects such dots). The surface check (surface_tol) rejects
# them, but it is off for one frame: it costs the step's riser. Strict, so the test reports
# when it is fixed.
_OFF_GAP = pytest.mark.xfail(strict=True, reason="crease dots 0.51-0.57 mm off the surface")


def test_a_dot_under_a_glint_is_rejected_by_its_distance_from_the_epipolar_line():
    # At this seed a stray glint lands 2.4 px from a dot of the 15 mm plane: the merged blob is
    # neither brighter (both saturate) nor much larger than its neighbours, but its centre moves
    # about 2 px, 0.29 mm in depth where the noise is 0.01 mm. Across the epipolar line that is
    # 0.74 px, against a 99th percentile of 0.04 px for the scan's other dots.
    rig = ds.default_rig()
    target = ds.plane_target(15 * MM)
    shot = ds.render_dots(rig, target, ds.DotNoise(), seed=1008)
    worst = {}
    for k in (0.0, MatchConfig().line_k):
        _, m, _ = scan(shot.image, rig, match=MatchConfig(line_k=k))
        worst[k] = ds.surface_distance(target, m.points[m.matched]).max()
    assert worst[0.0] > 0.2 * MM
    assert worst[MatchConfig().line_k] < 0.1 * MM
    assert 1 <= m.summary()["off epipolar line"] <= 5


def test_a_patch_beyond_the_targets_is_matched_to_its_own_dots(sim):
    # A 5x5 patch of the matrix falls through a hole in a 30 mm plane onto a surface at 90 mm.
    # With the epipolar segment cut at 60 mm, those dots have no true candidate and several take
    # the grid's alias inside the range, consistently enough to pass every neighbour test.
    rig, ar = sim
    X, vis, uv = _true_uv(rig, ar, ds.plane_target(30 * MM))
    o, d = projector_rays(ar)
    rows, cols = np.divmod(np.arange(len(X)), rig.dot_cols)
    patch = (rows >= 14) & (rows < 19) & (cols >= 14) & (cols < 19)
    far = o + ((0.09 - o[2]) / d[patch, 2])[:, None] * d[patch]
    idx = np.flatnonzero(vis)
    cam = uv[idx].copy()
    cam[patch[idx]] = project_distorted(rig.camera, far)
    cam += np.random.default_rng(0).normal(0, 0.05, cam.shape)
    wrong = {}
    for z_max in (0.06, MatchConfig().z_max):
        # (line_k=0: the epipolar-line test, which also catches some of these aliases, is off.)
        m = match_dots(ar, cam, MatchConfig(z_max=z_max, line_k=0.0))
        wrong[z_max] = int(((m.status == MATCHED) & (m.proj_index != idx)).sum())
        if z_max == MatchConfig().z_max:  # the far patch itself is reconstructed, at 90 mm
            inside = patch[idx]  # its rows of cam, in the order of `far`
            got = m.status[inside] == MATCHED
            # Parallax moves the far dots about 2 dot spacings sideways in the camera: the columns
            # that land among the plane's dots are left out (a real plane would hide them).
            assert got.sum() >= 15
            np.testing.assert_allclose(m.points[inside][got], far[got], atol=0.6 * MM)
    assert wrong[0.06] > 0  # the scene does provoke the alias
    assert wrong[MatchConfig().z_max] == 0


@pytest.mark.parametrize(
    ("rotation", "seed", "noise_scale", "z_max"),
    [
        # A crease dot and two neighbours taken by the alias 1 row and 5 columns off (43 mm).
        (40.0, 1002, 1.0, MatchConfig().z_max),
        # Face A's far end (60-67 mm) beyond a segment cut at 60 mm: aliased inside the range.
        (60.0, 200, 0.25, 0.06),
    ],
)
def test_a_small_patch_that_agrees_only_with_itself_is_not_matched(
    rotation, seed, noise_scale, z_max
):
    # The dot grid turned against the baseline repeats along the epipolar line (1 row and 5
    # columns over, within 0.05 px): a few neighbouring dots can all take that alias and confirm
    # each other. Found in renders (the step target, these seeds): points 8-16 mm off. Matches
    # form groups through consistent neighbours; a group of fewer than min_island is rejected.
    rig = ds.default_rig()
    base = ds.DotNoise()
    noise = replace(base, read_noise=base.read_noise * noise_scale, shot=base.shot * noise_scale)
    target = ds.step_target(rotation)
    shot = ds.render_dots(rig, target, noise, seed=seed)
    worst = {}
    for least in (0, MatchConfig().min_island):
        # line_k=0, group_k=0: without the epipolar-line and the group-shift tests, which
        # catch some of these aliases too.
        cfg = MatchConfig(z_max=z_max, min_island=least, line_k=0.0, group_k=0.0)
        _, m, _ = scan(shot.image, rig, match=cfg)
        worst[least] = ds.surface_distance(target, m.points[m.matched]).max()
    assert worst[0] > 2 * MM  # the alias is there without the group test
    assert worst[MatchConfig().min_island] < 0.6 * MM
    assert m.summary()["small group"] >= 1  # and the scan reports what it rejected
    _, m, _ = scan(shot.image, rig, match=MatchConfig(z_max=z_max))  # both tests on
    assert ds.surface_distance(target, m.points[m.matched]).max() < 0.6 * MM


@pytest.mark.parametrize(
    "name",
    [
        "plane",
        pytest.param("step", marks=_OFF_GAP),
        pytest.param("step60", marks=_OFF_GAP),
        "cylinders",
    ],
)
def test_targets_end_to_end(shots, name):
    target, shot, (det, m, irr) = shots(name)
    ok = m.matched
    off = ds.surface_distance(target, m.points[ok])
    assert off.max() < 0.5 * MM  # no mismatch: every point on the surface
    rec = np.zeros(len(shot.dot_xyz), bool)
    rec[m.proj_index[ok]] = True
    bright = shot.dot_visible & (shot.dot_signal >= 15)
    assert (rec & bright).sum() / bright.sum() > 0.98
    visible = shot.dot_visible & (shot.dot_signal >= 10)  # 5 read-noise sigmas (the bench's)
    assert (rec & visible).sum() / visible.sum() > 0.95  # weak dots too


def test_surface_check_rejects_off_surface_dots_and_reports_them(sim, shots):
    # With the surface check on (surface_tol 0.45 mm), step 60 deg's crease dots 0.55 mm off are
    # rejected: every kept point within 0.5 mm of the true surface, the visible and bright dots
    # still covered, and the rejected ones reported as off-surface (status inconsistent).
    rig, ar = sim
    target, shot, _ = shots("step60")
    _, m, _ = scan(shot.image, ar, refine=RefineConfig(surface_tol=0.45 * MM))
    ok = m.matched
    assert ds.surface_distance(target, m.points[ok]).max() < 0.5 * MM
    rec = np.zeros(len(shot.dot_xyz), bool)
    rec[m.proj_index[ok]] = True
    visible = shot.dot_visible & (shot.dot_signal >= 10)
    assert (rec & visible).sum() / visible.sum() > 0.95
    rej = m.off_surface
    assert 0 < m.summary()["off surface"] == rej.sum() <= 0.05 * ok.sum()
    assert np.all(m.status[rej] == INCONSISTENT) and np.all(m.proj_index[rej] == -1)


def test_shape_correction_moves_centres_to_the_rays(sim, shots):
    # On the cylinders the spots' centres of gravity slide along the epipolar lines (slope,
    # curvature, shading); the expected-shape correction must bring them nearer the true images
    # of the dots' projector rays.
    rig, ar = sim
    _, shot, (_, cor, _) = shots("cylinders")
    _, raw, _ = scan(shot.image, ar, refine=RefineConfig(correct=False))
    errs = []
    for m in (raw, cor):
        ok = m.matched
        X = m.points[ok]
        uv = project_distorted(rig.camera, X)  # the corrected centre's image on its ray
        errs.append(np.linalg.norm(uv - shot.dot_uv[m.proj_index[ok]], axis=1))
    assert np.percentile(errs[1], 95) < 0.85 * np.percentile(errs[0], 95)
    assert np.mean(errs[1]) < np.mean(errs[0])


def test_bad_input(sim):
    rig, ar = sim
    with pytest.raises(FrameError, match="only 0 dots"):
        scan(np.zeros((rig.camera.height, rig.camera.width), np.uint8), ar)
    with pytest.raises(FrameError, match="768x576"):
        scan(np.zeros((100, 100), np.uint8), ar)
    with pytest.raises(CalibrationError, match="1024x2"):
        ActiveRig(rig.camera, rig.projector, rig.R, rig.T, rig.dots[:10], 32, 32)


def test_projector_rays_hit_dots(sim):
    rig, ar = sim
    o, d = projector_rays(ar, [0, 500, 1023])
    X = o + 0.03 * d
    uv = project_distorted(rig.projector, X @ rig.R.T + rig.T)
    np.testing.assert_allclose(uv, rig.dots[[0, 500, 1023]], atol=1e-3)


def test_creased_flag_marks_cut_spots_beside_the_occluding_edge(sim, shots):
    # On the cylinders, the spots cut by the small cylinder's silhouette land between the two
    # surfaces: the points off their own true surface must carry the `creased` flag, and the
    # flag must stay a small minority (a cylinder fit that leaves them out keeps its coverage).
    rig, ar = sim
    target, shot, _ = shots("cylinders")
    _, m, _ = scan(shot.image, ar, refine=RefineConfig(surface_tol=0.0))  # the flag alone
    ok = m.matched
    P, cr = m.points[ok], m.creased[ok]
    prim = shot.dot_prim[m.proj_index[ok]]
    own = np.full(len(P), np.inf)
    for k, p in enumerate(target.primitives):
        own[prim == k] = ds.surface_distance(ds.Target("p", (p,)), P[prim == k])
    far = own > 0.3 * MM
    assert far.sum() >= 3
    assert cr[far].mean() >= 0.8
    assert np.all(own[~cr] < 0.5 * MM)
    assert cr.mean() < 0.15


def _nearest_cylinder(target, P) -> np.ndarray:
    """Which true cylinder each point lies nearer (the user's selection of each patch)."""
    dist = [ds.surface_distance(ds.Target("c", (p,)), P) for p in target.primitives]
    return np.argmin(np.stack(dist), axis=0)


def _radial(target, k, P) -> tuple[np.ndarray, np.ndarray]:
    """Each point's radial error from true cylinder k (metres), and its offset across the axis."""
    c, a, r = target.truth["cylinders"][k]
    w = P - c - np.outer((P - c) @ a, a)
    return np.linalg.norm(w, axis=1) - r, w


def _cylinder_fits(target, m, **kw) -> list[fitting.CylinderFit]:
    """The maximum-likelihood fit (residuals along the camera rays, sigma growing with range
    squared) of each true cylinder's points in scan m, without its crease-flagged dots."""
    ok = m.matched
    P, cr = m.points[ok], m.creased[ok]
    lab = _nearest_cylinder(target, P)
    fits = []
    for k in (0, 1):
        Q, ex = P[lab == k], cr[lab == k]
        fits.append(
            fitting.fit_cylinder(
                Q, threshold=0.3 * MM, exclude=ex, origin=np.zeros(3), sigma=np.sum(Q**2, 1), **kw
            )
        )
    return fits


def test_cylinder_fits_on_a_scan_agree_with_the_truth_within_their_own_uncertainty(sim, shots):
    # Each fit's own sigma is what the centroid noise allows (Cramer-Rao, the bench: 0.01 mm
    # for the small, 0.18-0.27 mm for the large one, whose narrow arc leaves it noise-limited).
    # The small one is within the 0.1 mm (its error is mostly systematic: several of its
    # sigmas). The large one's errors over 4 shots scatter about the truth as its sigmas say.
    # The small cylinder's limb, seen over 60 deg from its normal, lies outside it (the spots'
    # shape correction rests on neighbourhoods the limb cuts); the default fit leaves it out.
    rig, ar = sim
    lim = fitting.CYLINDER_MAX_INCIDENCE_DEG
    target, _, (_, m, _) = shots("cylinders")
    small, large = _cylinder_fits(target, m, max_incidence_deg=lim)
    plain = _cylinder_fits(target, m)[0]
    assert 0 < small.diameter_std < 0.03 * MM and 0.1 * MM < large.diameter_std < 0.45 * MM
    assert abs(small.diameter - 12.34 * MM) < 0.03 * MM
    assert abs(small.diameter - 12.34 * MM) < abs(plain.diameter - 12.34 * MM)
    z = [(large.diameter - 28.77 * MM) / large.diameter_std]
    for seed in (6, 7, 8):
        _, mm, _ = scan(ds.render_dots(rig, target, seed=seed).image, ar)
        f = _cylinder_fits(target, mm, max_incidence_deg=lim)[1]
        z.append((f.diameter - 28.77 * MM) / f.diameter_std)
    assert abs(np.mean(z)) < 3 / np.sqrt(len(z)) and np.sqrt(np.mean(np.square(z))) < 2.0, z
    P, cr = m.points[m.matched], m.creased[m.matched]
    Q = P[(_nearest_cylinder(target, P) == 0) & ~cr]
    err, w = _radial(target, 0, Q)
    rho = np.linalg.norm(w, axis=1)
    cos = np.abs(np.sum(w / rho[:, None] * Q / np.linalg.norm(Q, axis=1)[:, None], axis=1))
    limb = cos < np.cos(np.radians(lim))
    assert limb.sum() >= 10 and np.mean(err[limb]) > np.mean(err[~limb]) + 5e-6


def test_dots_beside_the_cylinders_contact_are_corrected_on_their_own_side(sim, shots):
    # Beside the line where the cylinders touch, a dot's neighbourhood spans both and its
    # quadric is no surface: without the one-sided surfaces such a dot stays as seen (on the
    # small cylinder about 45 um inside it) and is flagged creased, so the fits lose it. With
    # them, most are corrected on the quadric of their own side.
    _, ar = sim
    target, shot, (_, m, _) = shots("cylinders")
    _, plain, _ = scan(shot.image, ar, refine=RefineConfig(one_sided=False))
    both = m.matched & plain.matched
    new = both & plain.creased & ~m.creased
    assert m.creased.sum() < 0.5 * plain.creased.sum()
    small = np.flatnonzero(new)[_nearest_cylinder(target, m.points[new]) == 0]
    assert len(small) >= 10
    assert abs(np.median(_radial(target, 0, m.points[small])[0])) < 20e-6
    assert np.median(_radial(target, 0, plain.points[small])[0]) < -30e-6


def test_step_riser_seen_edge_on_is_fitted_without_the_spots_cut_by_its_creases(sim, tmp_path):
    # Step 0 deg: the riser is seen almost edge-on, and the spots cut by its two creases put
    # their points up to 2.4 mm along their rays. The spot test of the plane fits leaves them
    # out; through the CLI, the PLY of `scan dots` carries the spots to `fit planes`.
    from typer.testing import CliRunner

    from frontends.cli_scan import fit_app
    from tests.conftest import scan_dots_cli

    rig, ar = sim
    target = ds.step_target(0.0)
    nC = np.asarray(target.truth["planes"][2][0])

    def riser(P, pi, shot, sp):
        fits = fitting.fit_planes(P, 3, 0.3 * MM, min_points=15, spots=sp)
        C = min(fits, key=lambda f: abs(abs(f.normal @ nC) - 1))
        err = np.linalg.norm(P[C.inliers] - shot.dot_xyz[pi[C.inliers]], axis=1)
        return np.degrees(np.arccos(min(1.0, abs(C.normal @ nC)))), err.max()

    plain, clear = [], []
    for seed in range(5, 11):
        shot = ds.render_dots(rig, target, seed=seed)
        _, m, _ = scan(shot.image, ar)
        P, pi, sp = m.points[m.matched], m.proj_index[m.matched], spots(ar, m)
        assert sp is not None and len(sp.directions) == len(P)
        plain.append(riser(P, pi, shot, None))
        clear.append(riser(P, pi, shot, sp))
    (a_plain, e_plain), (a_clear, e_clear) = np.array(plain).T, np.array(clear).T
    assert (e_plain > 0.5 * MM).sum() >= 1  # cut spots' points in the plain riser fits
    assert (e_clear < 0.5 * MM).all()  # none with the spot test
    assert a_clear.mean() < 0.4 and a_clear.max() < 0.6  # true riser normal, deg
    assert a_clear.mean() < 0.5 * a_plain.mean()
    # The CLI on the last shot (the cut spots tilt its plain riser fit by degrees).
    _, ply = scan_dots_cli(shot.image, ar, tmp_path)
    errs = {}
    for opt in ([], ["--no-spot-test"]):
        r = CliRunner().invoke(fit_app, ["planes", str(ply), *opt])
        assert r.exit_code == 0, r.output
        assert ("spot test: points whose spot crosses a crease left out" in r.output) == (not opt)
        # The riser's angle to the parallel faces' common normal, against the true 90 deg.
        line = next(s for s in r.output.splitlines() if "common normal" in s)
        ang = float(line.split("angle to plane ")[1].split(" ")[1])
        errs[bool(opt)] = abs(min(ang, 180 - ang) - 90)
    assert errs[False] < 0.5 and errs[True] > 1.0


def test_a_burst_rejects_the_spots_cut_by_an_edge_that_its_low_noise_exposes(sim):
    # The mean of 8 frames of the two cylinders: with the noise down by sqrt(8), spots cut by
    # the small cylinder's occluding edge pass the matching and land over 0.5 mm off the surface
    # unless the burst's surface check (burst_refine) rejects them; it keeps >= 95 % of the rest.
    rig, ar = sim
    target = ds.cylinders_target()
    shot = ds.render_dots(rig, target, seed=301, frames=8)
    mean = average_frames(shot.burst)
    off = {}
    for name, cfg in (("plain", RefineConfig()), ("burst", burst_refine(8))):
        _, m, _ = scan(mean, ar, refine=cfg)
        off[name] = ds.surface_distance(target, m.points[m.matched])
    assert off["plain"].max() > 0.5 * MM
    assert off["burst"].max() < 0.5 * MM
    assert len(off["burst"]) > 0.95 * len(off["plain"])
    assert burst_refine(1) == RefineConfig()
    with pytest.raises(FrameError, match="frame 1 is 100x50"):
        average_frames([shot.image, shot.image[:50, :100]])


def test_a_bursts_surface_check_tests_smooth_dots_on_their_own_surface_and_keeps_a_narrow_face(
    sim,
):
    # At 40 deg the far face ends at the matrix's first columns: their spots are cut by its
    # outer edge, the whole column is biased alike, and a half-neighbourhood along it agrees;
    # only the dot's own quadric exposes it (strict_smooth). At 0 deg the riser, seen 10 deg
    # from edge-on, is too narrow for a clean half-neighbourhood of its own: its crease dots are
    # kept by their own quadric (crease_tol).
    rig, ar = sim
    cfg = burst_refine(8)
    t40 = ds.step_target(40.0)
    mean = average_frames(ds.render_dots(rig, t40, seed=524, frames=8).burst)
    off = {}
    for name, c in (("lenient", cfg.model_copy(update={"strict_smooth": False})), ("default", cfg)):
        _, m, _ = scan(mean, ar, refine=c)
        off[name] = ds.surface_distance(t40, m.points[m.matched])
    # (Here, on the true rig, the cut dot lies 0.43 mm off; the next worst point 0.29 mm. The
    # one-sided surfaces correct most such columns: of seeds 520-531 only this one shows it.)
    assert off["lenient"].max() > 0.4 * MM
    assert off["default"].max() < 0.3 * MM
    t0 = ds.step_target(0.0)
    shot = ds.render_dots(rig, t0, seed=500, frames=8)
    mean = average_frames(shot.burst)
    riser = {}
    for name, c in (("faces only", cfg.model_copy(update={"crease_tol": 0.0})), ("default", cfg)):
        _, m, _ = scan(mean, ar, refine=c)
        riser[name] = int(np.sum(shot.dot_prim[m.proj_index[m.matched]] == 2))
        assert ds.surface_distance(t0, m.points[m.matched]).max() < 0.5 * MM
    assert riser["default"] >= riser["faces only"] + 20, riser
