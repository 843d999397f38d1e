"""Fringe calibration's geometric core: poses recovered without being given, camera rays, the
projector's rays; on crossings generated from the simulator's true optics (telecentric cameras
with distortion and a near-telecentric ray spread), no images."""

from __future__ import annotations

import numpy as np
import pytest

from engine.active.fringe.calibrate import (
    Crossings,
    PoseCapture,
    _edge_coordinate,
    calibrate,
    fit_projector,
    plane_points,
    refine_poses,
    start_poses,
)
from engine.config import FringeCalibConfig, FringeDecodeConfig
from engine.errors import CalibrationError
from frontends.sources.sim import fringe as sim

NOISE_PX = 0.05  # crossing position noise, camera pixels (about 0.5 um on the target)


def _crossings(rig, poses, seed):
    """Every display crossing of the default binary period seen by each camera in each pose,
    projected through the true optics, plus Gaussian pixel noise."""
    d = rig.display
    px = 2 * d.width / 2 ** np.floor(np.log2(2 * d.width / 24))
    py = 2 * d.height / 2 ** np.floor(np.log2(2 * d.height / 24))
    gx, gy = np.meshgrid(
        _edge_coordinate(np.arange(1, int(2 * d.width / px)), px),
        _edge_coordinate(np.arange(1, int(2 * d.height / py)), py),
    )
    disp = np.column_stack([gx.ravel(), gy.ravel()])
    rng = np.random.default_rng(seed)
    obs = []
    for cam in rig.cameras:
        row = []
        for T in poses:
            X = np.column_stack([disp * d.pitch, np.zeros(len(disp))]) @ T[:3, :3].T + T[:3, 3]
            uv = cam.pixels(X)
            ok = (uv[:, 0] > 2) & (uv[:, 0] < cam.width - 3)
            ok &= (uv[:, 1] > 2) & (uv[:, 1] < cam.height - 3)
            row.append(Crossings(uv[ok] + rng.normal(0, NOISE_PX, (ok.sum(), 2)), disp[ok]))
        obs.append(row)
    return obs


def _pose_errors(got, truth):
    """(rotation errors in degrees, translation errors in um) per pose."""
    rot, tr = [], []
    for T, Tt in zip(got, truth, strict=True):
        c = (np.trace(T[:3, :3].T @ Tt[:3, :3]) - 1) / 2
        rot.append(np.degrees(np.arccos(np.clip(c, -1, 1))))
        tr.append(np.linalg.norm(T[:3, 3] - Tt[:3, 3]) * 1e6)
    return np.array(rot), np.array(tr)


def _ray_errors_um(rig, i, field):
    """Position error (um) of a fitted camera ray field against the true rays at z in [-3, 0] mm
    over a pixel grid."""
    cam = rig.cameras[i]
    gu, gv = np.meshgrid(np.arange(4, cam.width - 4, 6.0), np.arange(4, cam.height - 4, 6.0))
    gu, gv = gu.ravel(), gv.ravel()
    o, d = sim.true_camera_rays(rig, i, gu, gv)
    errs = []
    for z in (-3e-3, -1.5e-3, 0.0):
        truth = o + d * ((z - o[:, 2]) / d[:, 2])[:, None]
        errs.append(np.linalg.norm(field.at_z(gu, gv, z) - truth, axis=1) * 1e6)
    return np.concatenate(errs)


@pytest.mark.slow
@pytest.mark.parametrize(("seed", "variant"), [(0, "default"), (3, "steep")])
def test_three_unknown_poses_recovered(seed, variant):
    rig = sim.make_rig(seed, variant)
    truth = sim.calibration_poses(rig, 3, seed)
    obs = _crossings(rig, truth, seed)
    start, parametric = start_poses(obs, rig.display.pitch)
    # the affine start is near (distortion and ray spread bias it); the mirror is far off
    rot0, tr0 = _pose_errors(start, truth)
    assert rot0.max() < 2 and tr0.max() < 500, (rot0, tr0)
    sizes = [(c.width, c.height) for c in rig.cameras]
    poses, fields, reports = refine_poses(obs, sizes, rig.display.pitch, start, FringeCalibConfig())
    rot, tr = _pose_errors(poses, truth)
    assert rot.max() < 0.03, rot  # degrees
    assert tr.max() < 4.0, tr  # um: 3 poses tilted 6-14 deg leave the depth scale weak
    for i, f in enumerate(fields):
        e = _ray_errors_um(rig, i, f)
        rms = float(np.sqrt(np.mean(e**2)))
        # 0.05 px of crossing noise is ~0.6 um on the target; with only 3 poses the depth
        # scale is weakly fixed and the error grows to ~1 um at z = -3 mm (measured 0.2-0.9)
        assert rms < 1.5, f"camera {i}: RMS ray error {rms:.3f} um"
        assert np.percentile(e, 95) < 3.0
        # the residual report is the crossings' scatter about their rays: ~ the noise
        assert 0.3 < reports[i]["rms_um"] < 1.2
    assert set(parametric["cameras"]) == {"0", "1", "2", "3"}


def test_projector_rays_from_plane_points():
    """Points on three target planes with known projector coordinates give the projector's
    rays: checked against the true projector at the plane of the middle pose."""
    rig = sim.make_rig(1, "default")
    poses = sim.calibration_poses(rig, 3, 1)
    rng = np.random.default_rng(0)
    p = rig.projector
    xy, pts = [], []
    for T in poses:
        x, y = rng.uniform(0, p.width - 1, 6000), rng.uniform(0, p.height - 1, 6000)
        o, d = sim.true_projector_rays(rig, x, y)
        n, c = T[:3, 2], T[:3, 3]
        X = o + (((c - o) @ n) / (d @ n))[:, None] * d
        xy.append(np.column_stack([x, y]) + rng.normal(0, 0.02, (6000, 2)))
        pts.append(X)
    xy, pts = np.concatenate(xy), np.concatenate(pts)
    # a few gross outliers must be dropped, not bend the field
    pts[:30] += rng.normal(0, 200e-6, (30, 3))
    field, report, parametric = fit_projector(xy, pts, (p.width, p.height), FringeCalibConfig())
    assert report["outliers"] >= 30
    gx, gy = np.meshgrid(np.arange(0, p.width, 8.0), np.arange(0, p.height, 8.0))
    o, d = sim.true_projector_rays(rig, gx.ravel(), gy.ravel())
    z = -1.5e-3
    truth = o + d * ((z - o[:, 2]) / d[:, 2])[:, None]
    e = np.linalg.norm(field.at_z(gx.ravel(), gy.ravel(), z) - truth, axis=1) * 1e6
    assert np.sqrt(np.mean(e**2)) < 0.3, np.sqrt(np.mean(e**2))
    # plane_points puts a ray exactly on the pose's plane
    T = poses[2]
    X = plane_points(field, np.array([[10.0, 20.0], [300.0, 200.0]]), T)
    np.testing.assert_allclose((X - T[:3, 3]) @ T[:3, 2], 0, atol=1e-12)
    assert parametric["affine_rms_px"] < 5


def _tiny_capture(n_cams=2):
    from engine.active.fringe.capture import CaptureSpec, FrameSpec

    spec = CaptureSpec("display", 64, 48, (FrameSpec("white"), FrameSpec("black")))
    img = np.zeros((2, 30, 40))
    return PoseCapture(spec, [img] * n_cams, spec, [img] * n_cams)


def test_bad_input():
    target = {"kind": "display", "width": 64, "height": 48, "pitch": 1e-5}
    cfg, dcfg = FringeCalibConfig(), FringeDecodeConfig()
    with pytest.raises(CalibrationError, match="2 calibration poses: expected at least 3"):
        calibrate(target, [_tiny_capture()] * 2, cfg, dcfg)
    with pytest.raises(CalibrationError, match="pose1/display: 1 cameras, pose0 has 2"):
        calibrate(target, [_tiny_capture(), _tiny_capture(1), _tiny_capture()], cfg, dcfg)
    with pytest.raises(CalibrationError, match="expected the target's 80x48"):
        calibrate({**target, "width": 80}, [_tiny_capture()] * 3, cfg, dcfg)
    with pytest.raises(CalibrationError, match="binary fringe with its inverse"):
        calibrate(target, [_tiny_capture()] * 3, cfg, dcfg)
