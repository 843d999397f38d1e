"""The dot matrix of a real grating (beams at equal angles or equal direction-cosine steps) and of
the ideal pixel grid, turned 3-12 deg against the baseline: each rig is calibrated from the
simulator's own checkerboard and screen images through the CLI (`endofuse calibrate camera
--stage-z`, `calibrate projector`), then a plane at 40 mm and the two cylinders are scanned and
fitted through the CLI and checked against the truth within the seed's published bounds
(bench/results/bench_dots.json "published")."""

import json
import re
from dataclasses import replace

import cv2
import numpy as np
import open3d as o3d
import pytest
from typer.testing import CliRunner

from engine.active.dots import (
    MatchConfig,
    dot_noise,
    extract_dots,
    irregular_blobs,
    match_dots,
    scan,
)
from engine.active.projector import fit_dot_rays
from engine.errors import CalibrationError
from frontends.cli import app
from frontends.rig_io import load_rig, save_rig
from frontends.sources.sim import dots as ds

MM = 1e-3
runner = CliRunner()
# The seed's published figures (bench_dots.json "published"): per-point depth error under 2 %;
# the step's angle 90.38-91.22 deg (so a plane within 1.22 deg); cylinders 12.67 +- 0.23 and
# 28.62 +- 0.36 mm for 12.34 and 28.77 (so within 0.33 + 0.23 and 0.15 + 0.36 mm of the truth).
DEPTH_PCT = 2.0
ANGLE_DEG = 1.22
DIAMETER_TOL_MM = {12.34: 0.33 + 0.23, 28.77: 0.15 + 0.36}
SCREENS = ds.STAGE_Z_SCREENS[::2]  # 16, 28 and 40 mm: each dot's ray from 3 screens


def _cli(*args: str) -> str:
    r = runner.invoke(app, [str(a) for a in args])
    assert r.exit_code == 0, r.output
    return r.output


@pytest.fixture(scope="module")
def camera_file(tmp_path_factory):
    """CAM.yaml from the simulator's two stage checkerboards (the camera is that of every rig)."""
    d = tmp_path_factory.mktemp("camera")
    rig = ds.default_rig()
    files = []
    for i, z in enumerate(ds.STAGE_Z_CAMERA):
        files.append(d / f"board_{z / MM:g}mm.png")
        cv2.imwrite(str(files[-1]), ds.render_checkerboard(rig, z, seed=i))
    out = d / "CAM.yaml"
    zs = [f"{z / MM:g}" for z in ds.STAGE_Z_CAMERA]
    _cli("calibrate", "camera", *files, "--board", "15x11", "--square", "0.9", "--stage-z", *zs,
         "--out", out, "--no-progress")  # fmt: skip
    return out


def _calibrate(rig, camera_file, d) -> tuple[str, object]:
    """`calibrate projector` on the rig's screens: (its output, the rig file read back)."""
    files = []
    for i, z in enumerate(SCREENS):
        files.append(d / f"screen_{z / MM:g}mm.png")
        cv2.imwrite(str(files[-1]), ds.render_screen(rig, z, seed=10 + i).image)
    zs = [f"{z / MM:g}" for z in SCREENS]
    out = d / "RIG.yaml"
    text = _cli("calibrate", "projector", *files, "--camera", camera_file, "--stage-z", *zs,
                "--out", out)  # fmt: skip
    return text, load_rig(out)


def _scan(rig_true, target, rig_file, d, seed) -> tuple[np.ndarray, dict]:
    """`scan dots` of the target: the points read back by Open3D, and report.json."""
    cv2.imwrite(str(d / "dots.png"), ds.render_dots(rig_true, target, seed=seed).image)
    _cli("scan", "dots", d / "dots.png", "--rig", rig_file, "--out", d / target.name)
    P = np.asarray(o3d.io.read_point_cloud(str(d / target.name / "points.ply")).points)
    return P, json.loads((d / target.name / "report.json").read_text())


@pytest.mark.slow
@pytest.mark.parametrize("angle", [3.0, 7.0, 12.0])
@pytest.mark.parametrize("beams", ds.BEAMS)
def test_a_grating_rig_calibrated_from_its_images_scans_within_the_published_bounds(
    beams, angle, camera_file, tmp_path
):
    rig_true = ds.default_rig(beams=beams, grid_angle_deg=angle)
    text, rig = _calibrate(rig_true, camera_file, tmp_path)
    # The screens' residual about the rays is at the noise level (a few hundredths of a pixel;
    # an inverse camera on an ideal grid leaves about 0.9 px for equal-angle beams).
    rms = float(re.search(r"RMS ([0-9.]+) px", text).group(1))
    assert rms < 0.06, text
    assert 0 < rig.calib_sigma_px < 0.06
    np.testing.assert_allclose(rig.projector_centre, rig_true.projector_centre, atol=0.01 * MM)
    rig_file = tmp_path / "RIG.yaml"

    # A plane at 40 mm: fitted through the CLI, every point read back near the true plane.
    plane = ds.plane_target(40 * MM)
    P, rep = _scan(rig_true, plane, rig_file, tmp_path, seed=3)
    assert rep["matched"] > 800, rep
    assert rep["rejected_by_reason"]["ambiguous group"] == sum(
        g["dots"] for g in rep["ambiguous_groups"]
    )
    out = _cli("fit", "plane", tmp_path / plane.name / "points.ply")
    n = np.array(json.loads(re.search(r"normal (\[[^]]*\])", out).group(1)))
    dist = float(re.search(r"distance ([0-9.]+) mm", out).group(1))
    angle_err = np.degrees(np.arccos(min(1.0, abs(n @ plane.truth["normal"]))))
    assert angle_err < ANGLE_DEG, out
    assert abs(dist - plane.truth["d"] / MM) < 0.02 * plane.truth["d"] / MM, out
    # Depth error per point along its camera ray (a group shifted by one grid step would put
    # its points millimetres off the plane).
    t_true, _, _ = ds.intersect(
        plane.primitives, np.zeros(3), P / np.linalg.norm(P, axis=1)[:, None]
    )
    depth_pct = 100 * np.abs(np.linalg.norm(P, axis=1) - t_true) / t_true
    assert np.mean(depth_pct) < DEPTH_PCT and depth_pct.max() < 2.0, depth_pct.max()

    # The cylinders, each picked by a box as a user does: the contact line is at x = 0, the
    # small cylinder reaches x = 1.44 mm behind it, the large one is hidden at x < 0.
    cyl = ds.cylinders_target()
    P, rep = _scan(rig_true, cyl, rig_file, tmp_path, seed=4)
    assert np.max(ds.surface_distance(cyl, P)) < 1.0 * MM
    ply = tmp_path / cyl.name / "points.ply"
    boxes = ("-40 0 -40 40 0 100", "1.5 40 -40 40 0 100")
    for box, (_, _, r) in zip(boxes, cyl.truth["cylinders"], strict=True):
        out = _cli("fit", "cylinder", ply, "--box", box)
        got = float(re.search(r"diameter ([0-9.]+)", out).group(1))
        true = round(2 * r / MM, 2)
        assert abs(got - true) < DIAMETER_TOL_MM[true], out


def test_per_dot_rays_through_one_centre_are_recovered_from_their_screen_points():
    # Rays of a non-grid matrix through a centre 2 mm aside; 3 screens, points with 1 um noise.
    rng = np.random.default_rng(0)
    c = np.array([2.0, 0.02, 0.05]) * MM
    d = rng.normal([0, 0, 1], 0.15, (50, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    idx, pts = [], []
    for z in (16 * MM, 28 * MM, 40 * MM):
        t = (z - c[2]) / d[:, 2]
        pts.append(c + t[:, None] * d + rng.normal(0, 1e-6, (50, 3)))
        idx.append(np.arange(50))
    idx[1] = idx[1][5:]  # dots 0-4 seen on two screens only
    pts[1] = pts[1][5:]
    got_c, got_d, fitted = fit_dot_rays(np.concatenate(idx), np.concatenate(pts), 51, c + 1e-4)
    assert fitted[:50].all() and not fitted[50]  # dot 50 is never seen
    np.testing.assert_allclose(got_c, c, atol=2e-6)
    ang = np.arccos(np.clip(np.sum(got_d[:50] * d, axis=1), -1, 1))
    assert np.degrees(ang).max() < 0.01
    with pytest.raises(CalibrationError, match="2 or more screens"):
        fit_dot_rays(np.arange(3), np.zeros((3, 3)), 3, c)


def test_the_residual_scale_is_kept_in_the_rig_file_and_old_files_still_read(tmp_path):
    rig = ds.default_rig()

    p = save_rig(tmp_path / "rig.yaml", replace(rig, calib_sigma_px=0.0321))
    assert load_rig(p).calib_sigma_px == pytest.approx(0.0321)
    old = save_rig(tmp_path / "old.yaml", rig)  # a rig without it, as older files are
    assert "calib_sigma_px" not in old.read_text()
    back = load_rig(old)
    assert back.calib_sigma_px is None
    np.testing.assert_allclose(back.dots, rig.dots)
    bad = tmp_path / "bad.yaml"
    bad.write_text(re.sub(r"calib_sigma_px: .*", "calib_sigma_px: x", p.read_text()))
    with pytest.raises(CalibrationError, match="calib_sigma_px is not a number"):
        load_rig(bad)


def test_a_group_shifted_by_one_grid_step_is_reported_not_accepted():
    # Equal-angle beams with the grid 3 deg off the baseline: a one-column shift moves a dot
    # only 0.6 px across its epipolar line, within the candidates' 1 px. In this 40 mm shot two
    # groups (8 and 7 dots) settle one column off, consistently with their neighbours; their
    # line distances say the shift fits better, so they are rejected and reported.
    rig = ds.default_rig(beams="equal_angle", grid_angle_deg=3.0)
    shot = ds.render_dots(rig, ds.plane_target(40 * MM), seed=0)

    def wrong(m):
        ok = m.matched
        return int(
            np.sum(np.linalg.norm(m.points[ok] - shot.dot_xyz[m.proj_index[ok]], axis=1) > 1 * MM)
        )

    _, blind, _ = scan(shot.image, rig, match=MatchConfig(group_k=0))
    assert wrong(blind) >= 5  # without the test the shifted groups are accepted
    _, m, _ = scan(shot.image, rig)
    s = m.summary()
    assert wrong(m) == 0 and s["matched"] > 950, s
    assert s["ambiguous group"] >= wrong(blind)
    shifts = [g["shift"] for g in s["ambiguous groups"]]
    assert shifts and all(abs(c) + abs(r) == 1 for c, r in shifts), shifts
    assert all(g["margin"] < MatchConfig().group_k ** 2 for g in s["ambiguous groups"])


def test_a_dim_group_one_column_off_on_a_turned_step_is_reported_not_accepted():
    # Issue 21's case: equal-angle beams, grid 3 deg off the baseline, the step turned 40 deg,
    # seed 202. A group of dim dots (about a third of the median peak) on the far face settles
    # one column off: the shift runs almost along their epipolar lines (a few hundredths to
    # 0.3 px across them), and their centres scatter two to three times more than the bright
    # dots'. Scored with one scale for all the dots, that scatter reads as evidence for the
    # wrong column and the group is kept, millimetres off the step; scored with each dot's
    # own centre noise it is ambiguous, rejected and reported.
    rig = ds.default_rig(beams="equal_angle", grid_angle_deg=3.0)
    target = ds.step_target(40)
    shot = ds.render_dots(rig, target, seed=202)
    det = extract_dots(shot.image)
    irr = irregular_blobs(det)

    def off_mm(m):
        ok = m.matched
        return ds.surface_distance(target, m.points[ok]) / MM, m.proj_index[ok], np.flatnonzero(ok)

    # One scale for all the dots (match_dots without their noise): the shifted group is kept.
    off, proj, rows = off_mm(match_dots(rig, det.uv[~irr]))
    far = off > 2.0
    assert far.sum() >= 5, off.max()
    noise = dot_noise(det)[~irr]
    assert np.median(noise[rows[far]]) > 1.5 * np.median(noise)  # the group is dim

    _, m, _ = scan(shot.image, rig)
    off, _, _ = off_mm(m)
    s = m.summary()
    assert off.max() < 2.0 and s["matched"] > 850, (off.max(), s["matched"])
    assert s["ambiguous group"] >= far.sum(), s
    shifts = [g["shift"] for g in s["ambiguous groups"]]
    assert [1, 0] in shifts or [-1, 0] in shifts, shifts
