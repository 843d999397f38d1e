"""`endofuse calibrate fringe` and the rig folder: rig.json read back by the json module and an
independent B-spline evaluation (scipy), clear one-line errors, and a simulated calibration
folder calibrated end to end and compared with the simulator's true rays and poses."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from scipy.interpolate import BSpline
from typer.testing import CliRunner

from engine.active.fringe.raymodel import FringeRig, RayField
from engine.errors import CalibrationError, InputError
from frontends.cli import app
from frontends.fringe_rig_io import read_rig, write_rig
from frontends.sources.sim import fringe as sim


def _field(w, h, seed):
    rng = np.random.default_rng(seed)
    coef = rng.normal(0, 1e-3, (9, 11, 4))
    coef[..., 2:] *= 100
    return RayField(w, h, (8, 6), coef)


def _scipy_value(d: dict, name: str, u: float, v: float) -> float:
    """A stored field at pixel (u, v), by scipy's B-splines on the same uniform knots."""
    kx, ky = d["knots"]

    def knots(length, n):
        h = length / n
        return -0.5 + h * np.arange(-3, n + 4)

    bu = BSpline.design_matrix([u], knots(d["width"], kx), 3).toarray()[0]
    bv = BSpline.design_matrix([v], knots(d["height"], ky), 3).toarray()[0]
    return float(bv @ np.asarray(d[name]) @ bu)


def test_rig_round_trip(tmp_path):
    rig = FringeRig(
        (_field(64, 48, 0), _field(64, 48, 1)),
        _field(40, 30, 2),
        {"model": "telecentric affine"},
        {"cam0": {"rms_um": 0.5, "p95_um": 0.9}},
        [np.eye(4), np.diag([1.0, 1.0, 1.0, 1.0])],
    )
    out = write_rig(tmp_path / "rig", rig, "[fringe]\n")
    doc = json.loads((out / "rig.json").read_text())
    assert doc["units"] == "metres" and len(doc["cameras"]) == 2
    assert (out / "config.toml").read_text() == "[fringe]\n"
    back = read_rig(out)
    for a, b in zip((*rig.cameras, rig.projector), (*back.cameras, back.projector), strict=True):
        np.testing.assert_array_equal(a.coef, b.coef)
    # the stored coefficients mean what the engine evaluates: scipy agrees at pixel centres
    u, v = 17.0, 29.0
    f = rig.cameras[1].values(np.array([u]), np.array([v]))[0]
    cam = doc["cameras"][1]
    for i, name in enumerate(("ox", "oy", "sx", "sy")):
        assert _scipy_value(cam, name, u, v) == pytest.approx(f[i], rel=1e-6, abs=1e-12)


def test_read_rig_errors(tmp_path):
    with pytest.raises(InputError, match="no rig.json"):
        read_rig(tmp_path)
    (tmp_path / "rig.json").write_text("{not json")
    with pytest.raises(InputError, match="not readable JSON"):
        read_rig(tmp_path)
    (tmp_path / "rig.json").write_text(json.dumps({"format": "other"}))
    with pytest.raises(CalibrationError, match="expected 'endofuse-fringe-rig/1'"):
        read_rig(tmp_path)
    doc = {"format": "endofuse-fringe-rig/1", "units": "metres", "cameras": [{"width": 3}]}
    (tmp_path / "rig.json").write_text(json.dumps(doc))
    with pytest.raises(CalibrationError, match="camera 0: ray field: expected width"):
        read_rig(tmp_path)


def _run(*args):
    r = CliRunner().invoke(app, ["calibrate", "fringe", *map(str, args)])
    return r.exit_code, r.output


def test_cli_bad_input(tmp_path):
    calib = tmp_path / "calib"
    calib.mkdir()
    code, msg = _run(calib, "--out", tmp_path / "rig")
    assert code == 2 and "no target.json" in msg and "Traceback" not in msg
    (calib / "target.json").write_text(json.dumps({"kind": "display", "width": 800}))
    code, msg = _run(calib, "--out", tmp_path / "rig")
    assert code == 2 and "target.json" in msg and "positive pitch" in msg
    (calib / "target.json").write_text(sim.Display().to_json().__repr__().replace("'", '"'))
    for k in (0, 1):
        (calib / f"pose{k}").mkdir()
    code, msg = _run(calib, "--out", tmp_path / "rig")
    assert code == 2 and "2 pose folders: expected at least 3" in msg
    (calib / "pose2").mkdir()
    code, msg = _run(calib, "--out", tmp_path / "rig")
    assert code == 2 and "pose0/display" in msg and len(msg.strip().splitlines()) <= 2
    assert not (tmp_path / "rig").exists()


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory):
    """A simulated rig's calibration folder (4 unknown poses) and `calibrate fringe` on it."""
    root = tmp_path_factory.mktemp("fringe_calib")
    rig = sim.make_rig(0, "default")
    sim.write_calibration(rig, root / "calib", n_poses=4, seed=0)
    code, msg = _run(root / "calib", "--out", root / "rig")
    assert code == 0, msg
    yield rig, root, msg
    shutil.rmtree(root, ignore_errors=True)


@pytest.mark.slow
def test_cli_calibrates_a_simulated_rig(calibrated):
    truth, root, msg = calibrated
    assert "ray residuals RMS/p95 um" in msg
    rig = read_rig(root / "rig")
    assert len(rig.cameras) == 4 and len(rig.poses) == 4
    # poses recovered without being given
    for T, Tt in zip(rig.poses, sim.calibration_poses(truth, 4, 0), strict=True):
        c = (np.trace(T[:3, :3].T @ Tt[:3, :3]) - 1) / 2
        assert np.degrees(np.arccos(np.clip(c, -1, 1))) < 0.02
        assert np.linalg.norm(T[:3, 3] - Tt[:3, 3]) < 3e-6

    # camera and projector rays against the truth at z in [-3, 0] mm (measured on this rig:
    # cameras 1.1-2.9 um RMS, projector 0.8-2.9 um; the aim is under 1 um)
    def err(field, o, d, u, v):
        out = []
        for z in (-3e-3, -1.5e-3, 0.0):
            X = o + d * ((z - o[:, 2]) / d[:, 2])[:, None]
            out.append(np.linalg.norm(field.at_z(u, v, z) - X, axis=1) * 1e6)
        return np.concatenate(out)

    for i, cam in enumerate(truth.cameras):
        gu, gv = np.meshgrid(
            np.arange(20, cam.width - 20, 8.0), np.arange(20, cam.height - 20, 8.0)
        )
        o, d = sim.true_camera_rays(truth, i, gu.ravel(), gv.ravel())
        e = err(rig.cameras[i], o, d, gu.ravel(), gv.ravel())
        assert np.sqrt(np.mean(e**2)) < 4.0, (i, np.sqrt(np.mean(e**2)))
        assert rig.residuals_um[f"cam{i}"]["rms_um"] < 2.0
    p = truth.projector
    gx, gy = np.meshgrid(np.arange(40, p.width - 40, 8.0), np.arange(40, p.height - 40, 8.0))
    o, d = sim.true_projector_rays(truth, gx.ravel(), gy.ravel())
    e = err(rig.projector, o, d, gx.ravel(), gy.ravel())
    assert np.sqrt(np.mean(e**2)) < 4.0, np.sqrt(np.mean(e**2))
