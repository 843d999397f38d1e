"""One config for every command: `--config` sections are used, options given override them, the
resolved config is written beside the outputs, unknown keys are one clear line."""

from __future__ import annotations

import tomllib
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from frontends.cli import app
from tests.frontends import test_cli_calibrate

SHIFT_PX = 40  # the true disparity of the synthetic pair
board_images = test_cli_calibrate.board_images  # the fixture: seven views of a 9x6 board


def _pair(folder: Path) -> tuple[Path, Path]:
    """A rectified pair of a fronto-parallel textured plane: right = left shifted by SHIFT_PX."""
    rng = np.random.default_rng(7)
    tex = cv2.GaussianBlur(rng.uniform(0, 255, (240, 320 + SHIFT_PX)), (0, 0), 1.5)
    tex = cv2.normalize(tex, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    left, right = tex[:, :-SHIFT_PX], tex[:, SHIFT_PX:]  # x_right = x_left - SHIFT_PX
    paths = folder / "l.png", folder / "r.png"
    for p, img in zip(paths, (left, right), strict=True):
        cv2.imwrite(str(p), cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_GRAY2BGR))
    return paths


def _stereo(tmp_path: Path, name: str, *args: str) -> tuple[np.ndarray, dict]:
    """Run `endofuse stereo` on the pair; (disparity read by OpenCV, written config)."""
    left, right = _pair(tmp_path)
    out = tmp_path / name
    r = CliRunner().invoke(app, ["stereo", str(left), str(right), "--out", str(out), *args])
    assert r.exit_code == 0, r.output
    disp = cv2.imread(str(out / "disparity.pfm"), cv2.IMREAD_UNCHANGED)
    return disp, tomllib.loads((out / "config.toml").read_text())


def test_stereo_keeps_the_configs_max_disparity_unless_the_option_is_given(tmp_path):
    cfg = tmp_path / "narrow.toml"
    cfg.write_text("[depth]\nmax_disparity = 32\n")
    # The config's 32 px range cannot reach the true 40 px (the bug: the CLI's 128 replaced it).
    disp, written = _stereo(tmp_path, "config", "--config", str(cfg))
    assert written["depth"]["max_disparity"] == 32
    inner = disp[:, 64:-16]  # the left border has no match in the right image
    found = inner[np.isfinite(inner)]
    assert found.size and found.max() < 32
    # --max-disparity overrides it: the pair's 40 px is found.
    disp, written = _stereo(tmp_path, "option", "--config", str(cfg), "--max-disparity", "64")
    assert written["depth"]["max_disparity"] == 64
    inner = disp[:, 64:-16]
    ok = np.isfinite(inner)
    assert ok.mean() > 0.9
    np.testing.assert_allclose(np.median(inner[ok]), SHIFT_PX, atol=0.25)
    assert np.mean(np.abs(inner[ok] - SHIFT_PX) < 1.0) > 0.95
    # Without either: the default range (128) finds it too, and the other keys are the defaults.
    disp, written = _stereo(tmp_path, "default")
    assert written["depth"]["max_disparity"] == 128
    inner = disp[:, 64:-16]
    np.testing.assert_allclose(np.nanmedian(inner), SHIFT_PX, atol=0.25)


def test_unknown_config_key_is_one_line_naming_key_and_file(tmp_path):
    left, right = _pair(tmp_path)
    cfg = tmp_path / "typo.toml"
    cfg.write_text("[depth]\nmax_disparty = 64\n")
    r = CliRunner().invoke(
        app, ["stereo", str(left), str(right), "--out", str(tmp_path / "o"), "--config", str(cfg)]
    )
    assert r.exit_code == 2
    assert (
        r.output.strip()
        == f"endofuse: error: {cfg}: unknown key 'depth.max_disparty' in the config"
    )
    assert not (tmp_path / "o").exists()


def test_calibrate_camera_takes_the_board_and_model_from_the_config(board_images, tmp_path):
    from frontends.calib_io import load_calibration
    from frontends.cli_calibrate import app as calibrate_app

    CAM, _read = test_cli_calibrate.CAM, test_cli_calibrate._read
    cfg = tmp_path / "calib.toml"
    cfg.write_text('[calibration]\nboard = "9x6"\nsquare = 20.0\nmodel = "rational"\n')
    images = [str(p) for p in board_images]
    out = tmp_path / "CAM.yaml"
    args = ["camera", *images, "--out", str(out), "--no-progress", "--config", str(cfg)]
    r = CliRunner().invoke(calibrate_app, args)
    assert r.exit_code == 0, r.output
    cam = load_calibration(out)
    np.testing.assert_allclose(cam.K[[0, 1], [0, 1]], CAM.K[[0, 1], [0, 1]], rtol=4e-3)
    assert _read(out, "calibration_model") == "rational" and cam.D.size == 8
    assert _read(out, "square_size") == 20.0 and _read(out, "unit") == "mm"
    written = tomllib.loads((tmp_path / "CAM.config.toml").read_text())
    assert (
        written["calibration"]["board"] == "9x6" and written["calibration"]["model"] == "rational"
    )
    # Options given override the file: a pinhole model, a 10 mm square (the intrinsics do not
    # depend on the square's size; the file records it).
    r = CliRunner().invoke(calibrate_app, [*args, "--model", "pinhole", "--square", "10"])
    assert r.exit_code == 0, r.output
    cam = load_calibration(out)
    np.testing.assert_allclose(cam.K[[0, 1], [0, 1]], CAM.K[[0, 1], [0, 1]], rtol=4e-3)
    assert _read(out, "calibration_model") == "pinhole" and cam.D.size == 5
    assert _read(out, "square_size") == 10.0
    written = tomllib.loads((tmp_path / "CAM.config.toml").read_text())
    assert written["calibration"]["model"] == "pinhole" and written["calibration"]["square"] == 10
    # Without a board anywhere: one line.
    r = CliRunner().invoke(calibrate_app, ["camera", *images, "--out", str(out), "--square", "20"])
    assert r.exit_code == 2
    assert r.output.strip() == (
        "endofuse: error: --board is required (or board in the config's calibration section)"
    )


def test_scan_and_fit_take_their_sections_from_the_config(tmp_path):
    """`scan dots --config`: [dots.match] z_max bounds the working depths (of the step's two
    faces, 38 and 47 mm away, the far one is not reconstructed at its depth with z_max 43 mm);
    `fit --config`: [fit] threshold_mm, with --threshold over it."""
    import open3d as o3d

    from frontends.cli_scan import app as scan_app
    from frontends.cli_scan import fit_app
    from frontends.rig_io import save_rig
    from frontends.sources.sim import dots as ds

    rig = ds.default_rig()
    target = ds.step_target(0.0)
    image = tmp_path / "step.png"
    cv2.imwrite(str(image), ds.render_dots(rig, target, seed=4).image)
    rig_file = save_rig(tmp_path / "rig.yaml", rig)
    near = tmp_path / "near.toml"
    near.write_text("[dots.match]\nz_max = 0.043\n[fit]\nthreshold_mm = 0.01\n")
    z = {}
    for name, extra in (("default", []), ("near", ["--config", str(near)])):
        out = tmp_path / name
        args = ["dots", str(image), "--rig", str(rig_file), "--out", str(out), *extra]
        r = CliRunner().invoke(scan_app, args)
        assert r.exit_code == 0, r.output
        z[name] = np.asarray(o3d.io.read_point_cloud(str(out / "points.ply")).points)[:, 2]
        written = tomllib.loads((out / "config.toml").read_text())
        assert written["dots"]["match"]["z_max"] == (0.043 if name == "near" else 0.2)
    assert np.mean(z["default"] > 0.045) > 0.2  # the far face, reconstructed by default
    assert z["near"].size > 100 and z["near"].max() < 0.0435
    ply = str(tmp_path / "default" / "points.ply")

    def inliers(*extra: str) -> int:
        r = CliRunner().invoke(fit_app, ["plane", ply, *extra])
        assert r.exit_code == 0, r.output
        return int(r.output.split("inliers ")[1].split("/")[0])

    # A face's points scatter by a few hundredths of a mm: 0.01 mm keeps far fewer than 0.3.
    strict, default = inliers("--config", str(near)), inliers()
    assert strict < 0.6 * default
    assert inliers("--config", str(near), "--threshold", "0.3") == default


def test_synthetic_renderer_takes_its_section_from_the_config(tmp_path, monkeypatch, capsys):
    from frontends.sources.sim import synthetic

    seen = {}

    def render(out, seed, frames, fps, depth_every, crf, scene):
        seen.update(out=out, seed=seed, frames=frames, fps=fps, scene=scene, crf=crf)
        return out

    monkeypatch.setattr(synthetic, "render_recording", render)
    cfg = tmp_path / "sim.toml"
    cfg.write_text('[synthetic]\nseed = 3\nframes = 40\nscene = "plane"\n')
    synthetic.main(["--out", str(tmp_path / "rec"), "--config", str(cfg), "--frames", "12"])
    assert seen == {
        "out": tmp_path / "rec", "seed": 3, "frames": 12, "fps": 25.0, "scene": "plane", "crf": 16
    }  # fmt: skip
    cfg.write_text("[synthetic]\nframe = 40\n")
    with pytest.raises(SystemExit):
        synthetic.main(["--config", str(cfg)])
    assert f"{cfg}: unknown key 'synthetic.frame' in the config" in capsys.readouterr().err


def test_eval_traj_takes_the_alignment_from_the_config(tmp_path):
    """An estimate at twice the true scale: [eval] align = "sim3" gives an ATE of zero,
    --align se3 over it does not."""
    import json

    from engine.io.trajectory import write_tum

    rng = np.random.default_rng(3)
    t = np.arange(30) * 0.1
    poses = np.tile(np.eye(4), (30, 1, 1))
    poses[:, :3, 3] = np.cumsum(rng.normal(0, 0.01, (30, 3)), axis=0)
    scaled = poses.copy()
    scaled[:, :3, 3] *= 2.0
    gt, est = write_tum(tmp_path / "gt.tum", t, poses), write_tum(tmp_path / "est.tum", t, scaled)
    cfg = tmp_path / "eval.toml"
    cfg.write_text('[eval]\nalign = "sim3"\n')
    ate = {}
    for name, extra in (("config", []), ("option", ["--align", "se3"])):
        out = tmp_path / f"{name}.json"
        args = ["eval", "traj", str(est), str(gt), "--config", str(cfg), "--out", str(out)]
        r = CliRunner().invoke(app, [*args, *extra])
        assert r.exit_code == 0, r.output
        ate[name] = json.loads(out.read_text())["ate"]["rmse"]
    assert ate["config"] < 1e-9
    spread = np.sqrt(np.mean(np.sum((poses[:, :3, 3] - poses[:, :3, 3].mean(0)) ** 2, axis=1)))
    assert ate["option"] > 0.3 * spread
