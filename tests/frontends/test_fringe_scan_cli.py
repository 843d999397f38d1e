"""`endofuse scan fringe` end to end on a small rendered capture with known truth: a vertical
telecentric projector and four tilted telecentric cameras (tests/engine/fringe/
test_reconstruct.py's stand-in rig) over a 0.3 mm step, the capture rendered from the contract's
patterns and written as a contract folder, the rig as ray fields fitted to the true rays. The
outputs are read back with trimesh, Pillow, json and tomllib."""

from __future__ import annotations

import json
import tomllib

import numpy as np
import pytest
import trimesh
from PIL import Image
from typer.testing import CliRunner

from engine.active.fringe.capture import pattern_values
from engine.active.fringe.raymodel import FringeRig, RayField
from frontends.cli import app
from frontends.cli_fringe import pattern_sequence
from frontends.fringe_io import write_capture
from frontends.fringe_rig_io import write_rig
from tests.engine.fringe import test_reconstruct as tr
from tests.frontends.test_rerun_sink import _load


def _fit(dev) -> RayField:
    """A ray field through points on the device's true rays at two depths."""
    v, u = np.mgrid[0 : dev.height : 3, 0 : dev.width : 3].astype(float)
    o, d = dev.rays(u.ravel(), v.ravel())
    P = np.vstack([o + (z / d[:, 2:3]) * d for z in (-1e-3, 0.5e-3)])
    uu, vv = np.tile(u.ravel(), 2), np.tile(v.ravel(), 2)
    return RayField.fit(uu, vv, P, dev.width, dev.height, (6, 4), 1e-9)


def _render(rig, spec, seed: int = 0) -> list[np.ndarray]:
    """Each camera's frames (F, H, W) as 8-bit codes: albedo 0.8 x (0.1 + 0.8 x pattern) where
    the projector lights the first hit (phase frames by their formula at the continuous
    coordinate, as a projector's optics blur its pixels; the others by the contract's pixel
    values), the unlit step wall dark; noise 1 grey level."""
    rng = np.random.default_rng(seed)
    out = []
    for cam in rig.cameras:
        v, u = np.mgrid[0 : tr.CH, 0 : tr.CW].astype(float)
        o, d = cam.rays(u.ravel(), v.ravel())
        P, lit = tr.first_hit(o, d, *tr.step_scene())
        x, y = P[:, 0] / tr.PITCH, P[:, 1] / tr.PITCH
        inside = lit & (x > -0.5) & (x < tr.PW - 0.5) & (y > -0.5) & (y < tr.PH - 0.5)
        frames = []
        for f in spec.frames:
            if f.kind == "phase":
                s = x if f.axis == "x" else y
                val = 0.5 + 0.5 * np.cos(2 * np.pi * s / f.period - 2 * np.pi * f.step / f.steps)
            else:
                val = pattern_values(f, tr.PW, tr.PH, np.nan_to_num(x), np.nan_to_num(y))
            img = np.where(inside, 0.8 * (0.1 + 0.8 * val), 0.02)
            img = img.reshape(tr.CH, tr.CW) * 255 + rng.normal(size=(tr.CH, tr.CW))
            frames.append(np.clip(np.rint(img), 0, 254).astype(np.uint8))
        out.append(np.stack(frames))
    return out


@pytest.fixture(scope="module")
def folders(tmp_path_factory):
    """(capture folder, rig folder, stand-in rig, a 3-camera rig folder, a resized rig folder)."""
    root = tmp_path_factory.mktemp("fringe")
    rig = tr.make_rig()
    spec = pattern_sequence(tr.PW, tr.PH, [16], steps=4, gray=True)
    cap = write_capture(root / "capture", spec, _render(rig, spec))
    cams = tuple(_fit(c) for c in rig.cameras)
    proj = _fit(rig.projector)
    fr = FringeRig(cams, proj, {}, {}, [np.eye(4)])
    rig_dir = write_rig(root / "rig", fr)
    three = write_rig(root / "rig3", FringeRig(cams[:3], proj, {}, {}, [np.eye(4)]))
    big = RayField(tr.CW + 10, tr.CH, cams[1].knots, cams[1].coef)
    resized = write_rig(root / "rig_big", FringeRig((cams[0], big, *cams[2:]), proj, {}, {}, []))
    return cap, rig_dir, rig, three, resized


def _scan(args):
    r = CliRunner().invoke(app, ["scan", "fringe", *map(str, args)])
    return r


@pytest.fixture(scope="module")
def scanned(folders, tmp_path_factory):
    cap, rig_dir, *_ = folders
    out = tmp_path_factory.mktemp("out")
    rrd = out / "scan.rrd"
    r = _scan([cap, "--rig", rig_dir, "--out", out, "--rerun", rrd])
    assert r.exit_code == 0, r.output
    return out, r.output, rrd


def test_points_ply_is_the_step(scanned):
    out, output, _ = scanned
    assert "points, coverage merged" in output and str(out / "points.ply") in output
    cloud = trimesh.load(out / "points.ply", file_type="ply", process=False)
    P = np.asarray(cloud.vertices, np.float64)
    raw = cloud.metadata["_ply_raw"]["vertex"]["data"]
    truth = np.where(P[:, 0] >= tr.STEP_X, -tr.STEP_H, 0.0)
    err = P[:, 2] - truth
    assert np.abs(err).max() < 5e-6, np.abs(err).max()
    assert np.std(err) < 1.5e-6
    # Both levels, lateral positions on the projector's pixel grid (its rays are vertical).
    assert (P[:, 2] < -0.2e-3).mean() > 0.3 and (P[:, 2] > -0.1e-3).mean() > 0.3
    grid = P[:, :2] / tr.PITCH
    np.testing.assert_allclose(grid, np.rint(grid), atol=0.01)
    n = np.asarray(raw["n_rays"])
    assert set(np.unique(n)) <= {2, 3, 4, 5} and (n == 5).mean() > 0.5
    assert np.all(np.asarray(raw["modulation"]) > 0.1)
    assert np.all(np.asarray(raw["residual_um"]) <= 20.0)
    head = (out / "points.ply").read_bytes()[:400]
    assert b"comment unit metres" in head


def test_range_tiff_and_report(scanned):
    out, *_ = scanned
    with Image.open(out / "range.tiff") as im:
        assert im.mode == "F"
        R = np.asarray(im, np.float32)
    assert R.shape == (tr.PH, tr.PW)
    ok = np.isfinite(R)
    np.testing.assert_allclose(R[ok], tr.step_truth()[ok], atol=5e-6)
    report = json.loads((out / "report.json").read_text())
    cloud = trimesh.load(out / "points.ply", file_type="ply", process=False)
    assert ok.sum() == len(cloud.vertices) == report["points"]
    np.testing.assert_allclose(np.sort(R[ok]), np.sort(cloud.vertices[:, 2]), atol=1e-9)
    cov = report["coverage"]
    assert cov["merged"] == pytest.approx(ok.mean())
    assert cov["merged"] > 0.95
    assert all(cov["merged"] > c for c in cov["branches"].values())
    assert sum(report["rays_per_point"].values()) == report["points"]
    assert report["unit"] == "m"
    assert {"decode", "correspond", "rays", "intersect", "decode_and_reconstruct"} <= set(
        report["timings_s"]
    )
    cfg = tomllib.loads((out / "config.toml").read_text())
    assert cfg["fringe"]["scan"]["max_residual_um"] == 20.0


def test_rerun_recording(scanned):
    out, output, rrd = scanned
    from frontends import rerun_fringe as rf

    assert f"rerun recording -> {rrd}" in output
    temporal, _ = _load(rrd)
    (row,) = [r for r in temporal["/" + rf.POINTS] if r.get("Points3D:positions")]
    cloud = trimesh.load(out / "points.ply", file_type="ply", process=False)
    np.testing.assert_allclose(np.asarray(row["Points3D:positions"]), cloud.vertices, atol=1e-9)
    assert "/" + rf.wrapped_entity(0, "x:16") in temporal


def test_max_rays_and_one_branch(folders, tmp_path):
    cap, rig_dir, *_ = folders
    r = _scan([cap, "--rig", rig_dir, "--out", tmp_path / "k2", "--max-rays", "2"])
    assert r.exit_code == 0, r.output
    raw = trimesh.load(tmp_path / "k2" / "points.ply", file_type="ply", process=False)
    assert np.all(np.asarray(raw.metadata["_ply_raw"]["vertex"]["data"]["n_rays"]) == 2)
    cfg = tomllib.loads((tmp_path / "k2" / "config.toml").read_text())
    assert cfg["fringe"]["scan"]["max_rays"] == 2
    r = _scan([cap, "--rig", rig_dir, "--out", tmp_path / "b0", "--cameras", "0"])
    assert r.exit_code == 0, r.output
    rep = json.loads((tmp_path / "b0" / "report.json").read_text())
    assert rep["cameras"] == ["cam0"]
    assert rep["coverage"]["merged"] == rep["coverage"]["branches"]["cam0"]
    # Camera 0 looks along +x: the block hides the base beside its wall.
    assert rep["coverage"]["merged"] < 0.95


@pytest.mark.parametrize(
    "case, expect",
    [
        ("three_cameras", "has 3 cameras, the capture"),
        ("resized", "camera 1 of the rig"),
        ("bad_camera", "cameras [7]: expected distinct indices from 0 to 3"),
        ("max_rays_1", "max_rays"),
        ("no_capture", "capture folder not found"),
        ("no_rig", "rig.json"),
    ],
)
def test_bad_input_is_one_line_and_writes_nothing(folders, tmp_path, case, expect):
    cap, rig_dir, _, three, resized = folders
    out = tmp_path / "out"
    args = {
        "three_cameras": [cap, "--rig", three],
        "resized": [cap, "--rig", resized],
        "bad_camera": [cap, "--rig", rig_dir, "--cameras", "7"],
        "max_rays_1": [cap, "--rig", rig_dir, "--max-rays", "1"],
        "no_capture": [tmp_path / "nothing", "--rig", rig_dir],
        "no_rig": [cap, "--rig", tmp_path / "norig"],
    }[case]
    r = _scan([*args, "--out", out])
    assert r.exit_code == 2, r.output
    lines = [ln for ln in r.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("endofuse: error: "), r.output
    assert expect in lines[0]
    if case == "three_cameras":
        assert str(three) in lines[0] and str(cap) in lines[0]
    assert not (out / "points.ply").exists() and not (out / "range.tiff").exists()
