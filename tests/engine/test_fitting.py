"""Fits against synthetic point sets with known geometry."""

import numpy as np
import pytest

from engine.errors import InputError
from engine.geometry import fitting


def _plane_points(n, d, rng, count=400, noise=1e-5):
    n = np.asarray(n, float) / np.linalg.norm(n)
    u = np.cross(n, [1.0, 0, 0])
    u /= np.linalg.norm(u)
    v = np.cross(n, u)
    a, b = rng.uniform(-0.01, 0.01, (2, count))
    return n * d + np.outer(a, u) + np.outer(b, v) + rng.normal(0, noise, (count, 1)) * n


def test_plane_and_pair():
    rng = np.random.default_rng(0)
    n1 = np.array([0.1, -0.05, 1.0])
    n1 /= np.linalg.norm(n1)
    P = _plane_points(n1, 0.03, rng)
    f = fitting.fit_plane(P)
    np.testing.assert_allclose(f.normal, n1, atol=1e-3)
    np.testing.assert_allclose(f.d, 0.03, atol=5e-6)
    Q = _plane_points(n1, 0.0392, rng)
    u = np.cross(n1, [0, 1.0, 0])
    R = _plane_points(u / np.linalg.norm(u), 0.001, rng, count=200)
    out = rng.uniform(-0.02, 0.05, (30, 3))  # outliers
    fits = fitting.fit_planes(np.vstack([P, Q, R, out]), 3, 1e-4)
    assert len(fits) == 3
    par = [
        (i, j)
        for i in range(3)
        for j in range(i + 1, 3)
        if min(fitting.plane_angle(fits[i], fits[j]), 180 - fitting.plane_angle(fits[i], fits[j]))
        < 1
    ]
    assert len(par) == 1
    i, j = par[0]
    k = 3 - i - j
    np.testing.assert_allclose(fitting.plane_separation(fits[i], fits[j]), 0.0092, atol=1e-5)
    a = fitting.plane_angle(fits[k], fits[i])
    np.testing.assert_allclose(min(a, 180 - a), 90.0, atol=0.1)


def test_refinement_drops_biased_edge_points_and_leaves_no_ghost_plane():
    rng = np.random.default_rng(2)
    n = np.array([0.0, 0.0, 1.0])
    P = _plane_points(n, 0.03, rng, count=600, noise=1e-5)
    # A strip of edge points pulled 0.2 mm off the plane (dots cut by a crease).
    edge = P[:60].copy()
    edge[:, 2] += 2e-4 * (edge[:, 0] > 0) - 2e-4 * (edge[:, 0] <= 0)
    Q = _plane_points([1.0, 0.05, 0.0], 0.011, rng, count=300, noise=1e-5)
    fits = fitting.fit_planes(np.vstack([P[60:], edge, Q]), 3, 3e-4, min_points=15)
    f = fits[0]
    np.testing.assert_allclose(abs(f.normal @ n), 1.0, atol=1e-6)
    np.testing.assert_allclose(f.d, 0.03, atol=3e-6)
    assert not f.inliers[540:600].any()  # the biased strip is not among the inliers
    # The plane's whole band is used up: no parallel ghost of it comes back as a third plane.
    for g in fits[1:]:
        assert abs(g.normal @ n) < 0.5


def test_cylinder_robust_to_outliers():
    rng = np.random.default_rng(4)
    r, c, axis = 0.014385, np.array([0.003, 0.0, 0.050]), np.array([0.0, 1.0, 0.0])
    th = rng.uniform(-0.9, 0.5, 500) - np.pi / 2  # an 80 deg arc facing the viewer
    h = rng.uniform(-0.01, 0.01, 500)
    P = c + np.outer(h, axis) + r * np.column_stack([np.cos(th), np.zeros(500), np.sin(th)])
    P += rng.normal(0, 1e-5, P.shape)
    P[:15] += rng.uniform(1e-4, 2.5e-4, (15, 1)) * (P[:15] - c) / r  # outliers off the surface
    f = fitting.fit_cylinder(P, threshold=3e-4)
    np.testing.assert_allclose(f.diameter, 2 * r, atol=2e-5)
    assert not f.inliers[:15].any()


def test_cylinder():
    rng = np.random.default_rng(1)
    r, c, axis = 0.006170, np.array([-0.004, 0.001, 0.037]), np.array([0.05, 1.0, 0.02])
    axis /= np.linalg.norm(axis)
    e1 = np.cross(axis, [1.0, 0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    th = rng.uniform(-1.2, 1.2, 600) + np.pi / 2  # the half facing a viewer
    h = rng.uniform(-0.01, 0.01, 600)
    P = c + np.outer(h, axis) + r * (np.outer(np.cos(th), e1) + np.outer(np.sin(th), e2))
    P += rng.normal(0, 1e-5, P.shape)
    f = fitting.fit_cylinder(P, threshold=1e-4)
    np.testing.assert_allclose(f.diameter, 2 * r, atol=2e-5)
    np.testing.assert_allclose(abs(f.axis @ axis), 1.0, atol=1e-4)
    assert np.max(np.abs(f.distance(P))) < 1e-4


def test_point_distance_and_bad_input():
    np.testing.assert_allclose(fitting.point_distance([0, 0, 0], [0.003, 0.004, 0]), 0.005)
    with pytest.raises(InputError, match="at least 3 points"):
        fitting.fit_plane(np.zeros((2, 3)))


def test_cylinder_and_planes_exclude_flagged_points():
    # A band of flagged points along one edge sits 60-120 um inside the surface (spots cut by
    # an occluding edge): trimming alone keeps them and biases the radius; excluded, it is exact.
    rng = np.random.default_rng(7)
    r, c, axis = 0.014385, np.array([0.003, 0.0, 0.050]), np.array([0.0, 1.0, 0.0])
    th = rng.uniform(-0.7, 0.3, 600) - np.pi / 2
    h = rng.uniform(-0.01, 0.01, 600)
    P = c + np.outer(h, axis) + r * np.column_stack([np.cos(th), np.zeros(600), np.sin(th)])
    P += rng.normal(0, 1e-5, P.shape)
    flag = th < -np.pi / 2 - 0.55
    P[flag] -= rng.uniform(6e-5, 1.2e-4, (flag.sum(), 1)) * (P[flag] - c) / r
    biased = fitting.fit_cylinder(P, threshold=3e-4)
    f = fitting.fit_cylinder(P, threshold=3e-4, exclude=flag)
    assert abs(biased.diameter - 2 * r) > 5e-5
    np.testing.assert_allclose(f.diameter, 2 * r, atol=2e-5)
    assert len(f.inliers) == (~flag).sum()
    with pytest.raises(InputError, match="exclusion mask"):
        fitting.fit_cylinder(P, exclude=flag[:10])
    # Planes: excluded points are never inliers.
    Q = _plane_points([0, 0, -1], 0.03, rng)
    ex = np.zeros(len(Q), bool)
    ex[:50] = True
    fits = fitting.fit_planes(Q, 1, 1e-4, exclude=ex)
    assert not fits[0].inliers[:50].any() and fits[0].inliers[50:].mean() > 0.8


def test_parallel_planes_share_the_normal_of_the_well_seen_face():
    # A large face and a small one 9.2 mm behind it, seen by 15 points over 1.5 mm: alone, the
    # small face's tilt is noise-bound; with the common normal its distance is exact to noise.
    rng = np.random.default_rng(5)
    n = np.array([0.2, 0.1, 1.0])
    n /= np.linalg.norm(n)
    A = _plane_points(n, 0.03, rng, count=400, noise=4e-5)
    small = _plane_points(n, 0.0392, rng, count=15, noise=4e-5)
    B = n * 0.0392 + (small - n * 0.0392) * 0.075  # shrink the 20 mm patch to 1.5 mm
    B += rng.normal(0, 4e-5, (len(B), 1)) * n
    fa, fb, sep = fitting.fit_parallel_planes(A, B)
    np.testing.assert_allclose(fa.normal, n, atol=1e-3)
    np.testing.assert_allclose(fb.normal, fa.normal)
    np.testing.assert_allclose(sep, 0.0092, atol=3e-5)
    np.testing.assert_allclose([fa.d, fb.d], [0.03, 0.0392], atol=3e-5)
    alone = fitting.fit_plane(B)
    a = fitting.plane_angle(alone, fa)
    assert min(a, 180 - a) > 0.5  # what the common normal saves the small face from
    with pytest.raises(InputError, match="at least 3"):
        fitting.fit_parallel_planes(A, B[:2])


def test_fit_planes_cli_prints_the_common_normal_separation(tmp_path):
    from typer.testing import CliRunner

    from engine.io.ply import write_ply
    from frontends.cli_scan import fit_app

    rng = np.random.default_rng(6)
    n = np.array([0.0, 0.1, 1.0]) / np.linalg.norm([0.0, 0.1, 1.0])
    u = np.cross(n, [1.0, 0, 0])
    pts = [
        _plane_points(n, 0.03, rng, noise=2e-5),
        _plane_points(n, 0.0392, rng, noise=2e-5),
        _plane_points(u / np.linalg.norm(u), 0.001, rng, count=200, noise=2e-5),
    ]
    write_ply(tmp_path / "p.ply", np.vstack(pts).astype(np.float32))
    r = CliRunner().invoke(fit_app, ["planes", str(tmp_path / "p.ply"), "--threshold", "0.1"])
    assert r.exit_code == 0, r.output
    line = next(s for s in r.output.splitlines() if "common normal" in s)
    sep = float(line.split("common normal: separation ")[1].split(" mm")[0])
    np.testing.assert_allclose(sep, 9.2, atol=0.01)
    ang = float(line.split("angle to plane ")[1].split(" ")[1])
    np.testing.assert_allclose(min(ang, 180 - ang), 90.0, atol=0.1)


def _scanned_cylinder(rng, r, c, count=340, sigma0=4e-5):
    """Points of a vertical cylinder seen from the origin, each displaced along its viewing
    ray by Gaussian noise of its own sigma (growing with range squared, times a per-point
    brightness factor of 1-4, as a triangulating scanner's): (points, sigma)."""
    th = rng.uniform(-0.6, 0.12, count) - np.pi / 2  # the arc facing the viewer
    h = rng.uniform(-0.011, 0.012, count)
    X = c + np.column_stack([r * np.cos(th), h, r * np.sin(th)])
    rng_ = np.linalg.norm(X, axis=1)
    sigma = sigma0 * (rng_ / 0.036) ** 2 * rng.uniform(1.0, 4.0, count)
    return X + (rng.normal(0, 1, count) * sigma / rng_)[:, None] * X, sigma


def test_cylinder_ml_fit_along_rays_beats_the_radial_fit_and_knows_its_uncertainty():
    # Truth: the 28.77 mm cylinder 50 mm away. Over noise draws, the maximum-likelihood fit
    # (residuals along the viewing rays, weighted by 1/sigma) has a smaller diameter error than
    # the equal-weight radial fit, and its diameter_std predicts its own spread.
    rng = np.random.default_rng(11)
    r, c = 0.014385, np.array([0.011, 0.0, 0.0504])
    plain, ml, ml_std = [], [], []
    for _ in range(60):
        P, s = _scanned_cylinder(rng, r, c)
        plain.append(fitting.fit_cylinder(P).diameter - 2 * r)
        f = fitting.fit_cylinder(P, origin=np.zeros(3), sigma=s)
        ml.append(f.diameter - 2 * r)
        ml_std.append(f.diameter_std)
        np.testing.assert_allclose(abs(f.axis[1]), 1.0, atol=2e-3)
    rms_plain, rms_ml = np.sqrt(np.mean(np.square(plain))), np.sqrt(np.mean(np.square(ml)))
    assert rms_ml < 0.85 * rms_plain, (rms_ml, rms_plain)  # theory: 0.73 (sigma 1-4x)
    assert abs(np.mean(ml)) < 3 * rms_ml / np.sqrt(60)  # unbiased
    np.testing.assert_allclose(np.median(ml_std), np.std(ml), rtol=0.3)


def test_cylinder_fit_options_are_checked():
    rng = np.random.default_rng(3)
    r, c = 0.006, np.array([0.0, 0.0, 0.04])
    P, s = _scanned_cylinder(rng, r, c, count=60, sigma0=0.0)
    with pytest.raises(InputError, match="sigma has 5 entries"):
        fitting.fit_cylinder(P, origin=np.zeros(3), sigma=s[:5] + 1)
    with pytest.raises(InputError, match="positive"):
        fitting.fit_cylinder(P, sigma=np.zeros(len(P)))
    with pytest.raises(InputError, match="origin has 2 entries"):
        fitting.fit_cylinder(P, origin=np.zeros((2, 3)))
    # Noise-free points: the fit along rays from per-point origins is exact and certain.
    f = fitting.fit_cylinder(P, origin=np.zeros((60, 3)), sigma=np.full(60, 1e-5))
    np.testing.assert_allclose(f.diameter, 2 * r, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(np.cross(f.centre - c, [0, 1.0, 0])), 0, atol=1e-9)
    assert f.diameter_std < 1e-9


def test_cylinder_fit_leaves_out_limb_points_seen_edge_on():
    # The 12.34 mm cylinder 37 mm away, seen from the origin from one limb to past its middle
    # (-80..+40 deg about the axis); the points seen more than 60 deg from the surface normal
    # lie 0.1 mm outside, as a dot scan's limb does. The plain fit takes them in and grows;
    # max_incidence_deg=60 leaves exactly those out and recovers the diameter.
    rng = np.random.default_rng(4)
    r, c = 6.17e-3, np.array([-0.004, 0.0, 0.037])
    th = np.radians(rng.uniform(-80, 40, 500))
    n = np.column_stack([np.sin(th), np.zeros_like(th), -np.cos(th)])
    P = c + r * n + np.column_stack([np.zeros_like(th), rng.uniform(-0.012, 0.012, 500), 0 * th])
    u = P / np.linalg.norm(P, axis=1, keepdims=True)
    limb = np.degrees(np.arccos(np.abs(np.sum(n * u, axis=1)))) > 60
    P = P + 1e-4 * n * limb[:, None] + u * rng.normal(0, 2e-6, (500, 1))
    assert 20 < limb.sum() < 200
    kw = {"threshold": 3e-4, "origin": np.zeros(3)}
    plain = fitting.fit_cylinder(P, **kw)
    f = fitting.fit_cylinder(P, max_incidence_deg=60, **kw)
    assert plain.diameter - 2 * r > 2e-5
    assert abs(f.diameter - 2 * r) < 2e-6
    assert np.mean(f.inliers == ~limb) > 0.98
    with pytest.raises(InputError, match="needs the origin"):
        fitting.fit_cylinder(P, max_incidence_deg=60)


def test_fit_cylinder_cli_prints_diameter_with_its_uncertainty(tmp_path):
    from typer.testing import CliRunner

    from engine.io.ply import write_ply
    from frontends.cli_scan import fit_app

    # A 20 mm cylinder (axis along y, 45 mm away) seen from the origin over +-40 deg of its arc;
    # noise along the viewing rays growing with range^2, as a dot scan's.
    rng = np.random.default_rng(8)
    r, c = 0.010, np.array([0.0, 0.0, 0.045])
    a, y = rng.uniform(-0.7, 0.7, 600), rng.uniform(-0.008, 0.008, 600)
    P = c + np.column_stack([r * np.sin(a), y, -r * np.cos(a)])
    rng_ = np.linalg.norm(P, axis=1)
    P += (P / rng_[:, None]) * rng.normal(0, 3e-5, (600, 1)) * (rng_[:, None] / 0.035) ** 2
    # Beside it, a second object (a plane 20 mm to the side) that the box leaves out.
    Q = np.column_stack([rng.uniform(0.03, 0.05, 300), rng.uniform(-0.01, 0.01, 300),
                         np.full(300, 0.04)])  # fmt: skip
    write_ply(tmp_path / "c.ply", np.vstack([P, Q]).astype(np.float64))
    box = ["--box", "-15 15 -10 10 0 60"]
    for flag in ("--along-rays", "--no-along-rays", "--max-incidence=90"):
        out = CliRunner().invoke(fit_app, ["cylinder", str(tmp_path / "c.ply"), flag, *box])
        assert out.exit_code == 0, out.output
        d, sd = (float(v) for v in out.output.split("diameter ")[1].split(" mm")[0].split(" +- "))
        assert 0 < sd < 0.2
        assert abs(d - 20.0) < 3 * sd + 0.005, (flag, d, sd)
        assert "warning" not in out.output
    for bad, msg in (("1 2 3", "expected six numbers"), ("0 1 0 1 0 1", "no points inside")):
        out = CliRunner().invoke(fit_app, ["cylinder", str(tmp_path / "c.ply"), "--box", bad])
        assert out.exit_code == 2 and msg in out.output, out.output
    # The plane alone fits no cylinder: the fit says so, and names the way out.
    out = CliRunner().invoke(
        fit_app, ["cylinder", str(tmp_path / "c.ply"), "--box", "25 55 -10 10 0 60"]
    )
    assert out.exit_code == 0 and "do not pin a cylinder down" in out.output, out.output


def _crease_scene(rng, bias=1.5e-3):
    """A floor z = 40 mm and a 10 mm wall x = -3 mm standing on it, its face towards the camera
    (at the origin; seen obliquely, as the step's riser is), lit by a dot grid from a projector
    2 mm beside the camera: (points, spots, true cut mask, each ray's angle to the crease over
    the cone, floor, wall, mask of the points on the wall). A dot whose ray passes the crease
    line (seen from the projector) closer than the cone is cut; its point is pushed `bias` along
    its camera ray, as a cut spot's biased centre does."""
    o = np.array([0.002, 0.0, 0.0])
    floor, wall = (np.array([0.0, 0, 1]), 0.04), (np.array([-1.0, 0, 0]), 0.003)
    ax, ay = np.meshgrid(np.radians(np.linspace(-12, 12, 121)), np.radians(np.linspace(-8, 8, 17)))
    d = np.column_stack([np.tan(ax.ravel()), np.tan(ay.ravel()), np.ones(ax.size)])
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    t_f = (floor[1] - o @ floor[0]) / (d @ floor[0])
    with np.errstate(divide="ignore"):
        t_w = (wall[1] - o @ wall[0]) / (d @ wall[0])
    on_wall = (d[:, 0] < 0) & (t_w < t_f)
    X = o + np.where(on_wall, t_w, t_f)[:, None] * d
    keep = np.where(on_wall, X[:, 2] > 0.03, X[:, 0] > -0.003)  # not over the wall's top
    X, d, on_wall = X[keep], d[keep], on_wall[keep]
    cone = np.radians(0.8)
    m = np.cross(np.array([-0.003, 0, 0.04]) - o, [0.0, 1, 0])  # the plane (projector, crease)
    rel = np.arcsin(np.abs(d @ (m / np.linalg.norm(m)))) / cone
    cut = rel < 1
    ray = X / np.linalg.norm(X, axis=1, keepdims=True)
    # A scan's noise: 0.15 mm along the rays (triangulation), 0.05 mm across.
    shift = bias * cut * np.where(on_wall, 1.0, -1.0) + rng.normal(0, 1.5e-4, len(X))
    return (
        X + shift[:, None] * ray + rng.normal(0, 5e-5, X.shape),
        fitting.Spots(o, d, cone),
        cut,
        rel,
        floor,
        wall,
        on_wall,
    )


def test_spots_cut_by_a_crease_are_found_and_left_out_of_the_plane_fits():
    P, spots, cut, rel, floor, wall, on_wall = _crease_scene(np.random.default_rng(11))
    assert 20 <= cut.sum() <= 0.2 * len(P)
    true = [
        fitting.PlaneFit(floor[0], floor[1], 0, 0, ~on_wall),
        fitting.PlaneFit(wall[0], wall[1], 0, 0, on_wall),
    ]
    flag = fitting.spots_across_creases(true, spots)
    # The rim is sampled at 16 rays: exact away from a 2 % band at the cone's edge.
    assert flag[rel < 0.97].all() and not flag[rel > 1.01].any()

    def wall_angle(fits):
        w = max(fits, key=lambda f: abs(f.normal @ wall[0]))
        f = max(fits, key=lambda f: abs(f.normal @ floor[0]))
        return abs(fitting.plane_angle(w, f) - 90), w

    angles = []
    for seed in range(11, 15):  # four scans of the scene
        P, spots, cut, *_ = _crease_scene(np.random.default_rng(seed))
        plain = fitting.fit_planes(P, 2, 3e-4, min_points=15)
        clear = fitting.fit_planes(P, 2, 3e-4, min_points=15, spots=spots)
        a_plain, w_plain = wall_angle(plain)
        a_clear, _ = wall_angle(clear)
        assert (w_plain.inliers & cut).sum() >= 20  # the biased cut spots pass the plain band
        assert not any((f.inliers & cut).any() for f in clear)  # and none is left with the test
        angles.append((a_plain, a_clear))
    a_plain, a_clear = np.mean(angles, axis=0)
    assert a_clear < 0.6 * a_plain  # they tilted the wall
    # A non-finite point is ignored with its spot, as every fit ignores it.
    Q = P.copy()
    Q[5] = np.nan
    with_nan = fitting.fit_planes(Q, 2, 3e-4, min_points=15, spots=spots)
    assert len(with_nan) == 2 and not any((f.inliers & np.delete(cut, 5)).any() for f in with_nan)
    with pytest.raises(InputError, match="spots has"):
        fitting.fit_planes(P, 2, 3e-4, spots=fitting.Spots(spots.origin, spots.directions[:5], 0.1))


def test_fit_distance_cli_snaps_the_picks_to_the_cloud(tmp_path):
    from typer.testing import CliRunner

    from engine.io.ply import write_ply
    from frontends.cli_scan import fit_app

    # A 0.5 mm grid on the plane z = 30 mm; picks 0.1 mm off two grid points 7 and 4 steps apart.
    g = np.arange(-10, 11) * 0.5e-3
    x, y = np.meshgrid(g, g)
    P = np.column_stack([x.ravel(), y.ravel(), np.full(x.size, 0.03)])
    write_ply(tmp_path / "g.ply", P)
    run = CliRunner().invoke
    r = run(fit_app, ["distance", str(tmp_path / "g.ply"), "--a", "-1.6 0 30.1", "--b", "1.9 2 30"])
    assert r.exit_code == 0, r.output
    d = float(r.output.split("distance ")[1].split(" mm")[0])
    np.testing.assert_allclose(d, np.hypot(3.5, 2.0), atol=1e-4)  # (-1.5, 0) to (2, 2) mm
    # With a radius, each pick is the centroid of a symmetric patch: the grid point itself.
    r = run(
        fit_app,
        ["distance", str(tmp_path / "g.ply"), "--a", "0 0 30", "--b", "3 0 30", "--radius", "0.6"],
    )
    assert r.exit_code == 0, r.output
    assert "(5 point(s);" in r.output  # the point and its 4 neighbours at 0.5 mm
    np.testing.assert_allclose(
        float(r.output.split("distance ")[1].split(" mm")[0]), 3.0, atol=1e-4
    )
    r = run(fit_app, ["distance", str(tmp_path / "g.ply"), "--a", "0 0", "--b", "3 0 30"])
    assert r.exit_code == 2 and "expected three numbers" in r.output
    r = run(
        fit_app,
        ["distance", str(tmp_path / "g.ply"), "--a", "0 0 40", "--b", "3 0 30", "--radius", "1"],
    )
    assert r.exit_code == 2 and "no point within 1.0 mm" in r.output
