"""The simulated rig, projector calibration from its screens, the rig file and the CLIs."""

import json

import cv2
import numpy as np
import open3d as o3d
import pytest
from typer.testing import CliRunner

from engine.active.projector import calibrate_projector
from engine.errors import CalibrationError
from frontends.cli_scan import app as scan_app
from frontends.cli_scan import fit_app
from frontends.rig_io import load_rig, save_rig
from frontends.sources.sim import dots as ds

MM = 1e-3


def test_rig_is_faithful():
    rig = ds.default_rig()
    np.testing.assert_allclose(np.linalg.norm(rig.projector_centre), 2 * MM, rtol=0.01)
    assert (rig.camera.width, rig.camera.height) == (768, 576)
    assert rig.dots.shape == (32 * 32, 2)
    # The matrix spans about 35 deg: angle between the outer dots of the middle row.
    from engine.camera import undistort_points

    xy = undistort_points(rig.projector, rig.dots[[16 * 32, 16 * 32 + 31]])
    r = np.column_stack([xy, np.ones(2)])
    r /= np.linalg.norm(r, axis=1, keepdims=True)
    np.testing.assert_allclose(np.degrees(np.arccos(r[0] @ r[1])), 35.0 * 31 / 31, atol=1.5)


@pytest.mark.parametrize("rot", [0.0, 20.0, 40.0, 60.0])
def test_step_target_geometry(rot):
    # The step: two parallel planes 9.2 mm apart joined by a perpendicular plane, turned
    # about an axis about 43 mm from the camera; all three faces stay lit and in view.
    rig = ds.default_rig()
    t = ds.step_target(rot)
    (nA, dA), (nB, dB), (nC, dC) = t.truth["planes"]
    np.testing.assert_allclose(abs(nA @ nB), 1.0, atol=1e-12)
    np.testing.assert_allclose(nA @ nC, 0.0, atol=1e-12)
    np.testing.assert_allclose(abs(dB - dA), 9.2 * MM, atol=1e-9)
    # The axis (vertical, through (0, 0, 43 mm)) lies between A and B and on the riser.
    axis = np.array([0.0, 0.0, 43 * MM])
    assert (nA @ axis - dA) * (nB @ axis - dB) < 0
    np.testing.assert_allclose(nC @ axis - dC, 0.0, atol=1e-9)
    _, vis, _, prim = ds.dot_truth(rig, t)
    seen = [int((vis & (prim == k)).sum()) for k in range(3)]
    assert min(seen) >= 50, seen


def test_projector_calibration_and_rig_file(tmp_path):
    rig = ds.default_rig()
    zs = (18 * MM, 42 * MM)
    imgs = [ds.render_screen(rig, z, seed=i).image for i, z in enumerate(zs)]
    res = calibrate_projector(rig.camera, rig.T_stage_cam, imgs, zs, 32, 32)
    np.testing.assert_allclose(res.rig.projector_centre, rig.projector_centre, atol=0.01 * MM)
    assert res.error_3d < 0.001  # far below the published 2.4 %
    assert res.rms_px < 0.2
    p = save_rig(tmp_path / "rig.yaml", res.rig)
    back = load_rig(p)
    np.testing.assert_allclose(back.T, res.rig.T, atol=1e-12)
    np.testing.assert_allclose(back.dots, res.rig.dots)
    # Scan a plane through the CLI and fit it.
    target = ds.plane_target(25 * MM)
    cv2.imwrite(str(tmp_path / "plane.png"), ds.render_dots(rig, target, seed=4).image)
    r = CliRunner().invoke(
        scan_app,
        ["dots", str(tmp_path / "plane.png"), "--rig", str(p), "--out", str(tmp_path / "scan")],
    )
    assert r.exit_code == 0, r.output
    rep = json.loads((tmp_path / "scan" / "report.json").read_text())
    assert rep["matched"] > 900
    r = CliRunner().invoke(fit_app, ["plane", str(tmp_path / "scan" / "points.ply")])
    assert r.exit_code == 0, r.output
    d = float(r.output.split("distance ")[1].split(" mm")[0])
    np.testing.assert_allclose(d, target.truth["d"] / MM, rtol=0.005)


def test_bad_rig_file(tmp_path):
    rig = ds.default_rig()
    from engine.active.rays import ActiveRig

    ar = ActiveRig(rig.camera, rig.projector, rig.R, rig.T, rig.dots, 32, 32)
    p = save_rig(tmp_path / "rig.yaml", ar)
    text = p.read_text().replace("dot_rows: 32", "dot_rows: 30")
    bad = tmp_path / "bad.yaml"
    bad.write_text(text)
    with pytest.raises(CalibrationError, match="expected dot_rows x dot_cols"):
        load_rig(bad)
    r = CliRunner().invoke(
        scan_app,
        ["dots", str(tmp_path / "none.png"), "--rig", str(bad), "--out", str(tmp_path / "o")],
    )
    assert r.exit_code == 2 and "endofuse: error:" in r.output


def test_too_few_screens():
    rig = ds.default_rig()
    with pytest.raises(CalibrationError, match="two or more distances"):
        calibrate_projector(
            rig.camera, rig.T_stage_cam, [np.zeros((576, 768), np.uint8)], [0.02], 32, 32
        )


def test_scan_dots_averages_a_burst(tmp_path):
    # A burst of 8 frames of a still plane at 40 mm (dim dots): the frames' mean gives points
    # whose scatter about the true plane is about 1/sqrt(8) of one frame's.
    rig = ds.default_rig()
    p = save_rig(tmp_path / "rig.yaml", rig)
    target = ds.plane_target(40 * MM)
    shot = ds.render_dots(rig, target, seed=7, frames=8)
    assert len(shot.burst) == 8 and np.array_equal(shot.burst[0], shot.image)
    assert not np.array_equal(shot.burst[0], shot.burst[1])
    names = []
    for i, f in enumerate(shot.burst):
        names.append(str(tmp_path / f"f{i}.png"))
        cv2.imwrite(names[-1], f)
    spread = {}
    for n, files in (("one", names[:1]), ("burst", names)):
        out = tmp_path / n
        r = CliRunner().invoke(scan_app, ["dots", *files, "--rig", str(p), "--out", str(out)])
        assert r.exit_code == 0, r.output
        rep = json.loads((out / "report.json").read_text())
        assert rep["frames"] == len(files) and rep["images"] == files
        P = np.asarray(o3d.io.read_point_cloud(str(out / "points.ply")).points)
        spread[n] = np.std(P @ target.truth["normal"] - target.truth["d"])
        assert rep["matched"] > 900
    assert spread["burst"] < 0.5 * spread["one"], spread
    # A frame of another size is named, and nothing is written.
    cv2.imwrite(str(tmp_path / "small.png"), shot.image[:100, :100])
    r = CliRunner().invoke(
        scan_app, ["dots", names[0], str(tmp_path / "small.png"), "--rig", str(p), "--out", "x"]
    )
    assert r.exit_code == 2 and "small.png" in r.output and "one size" in r.output
