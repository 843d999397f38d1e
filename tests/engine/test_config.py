"""The one typed config: TOML in, overrides, the resolved TOML out, one-line errors."""

from __future__ import annotations

import tomllib

import pytest

from engine.active.dots import burst_refine
from engine.config import Config, RefineConfig
from engine.errors import InputError


def test_resolved_toml_reads_back_to_the_same_config(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text(
        "[depth]\nmax_disparity = 64\n[texture]\nfaces = 5000\n[texture.scoring]\n"
        "max_angle_deg = 75.0\n[dots.match]\nz_max = 0.1\n[dots.crease]\n"
        "starts = [[0.0, 0.0], [3.0, 0.0]]\n[calibration.projector]\ndot_rows = 16\n"
    )
    for mode in ("stereo", "rgbd", "mono"):
        cfg = Config.load(f, mode)
        text = cfg.to_toml()
        data = tomllib.loads(text)  # an independent TOML reader
        assert data["depth"]["max_disparity"] == 64 and data["texture"]["faces"] == 5000
        assert data["texture"]["scoring"]["max_angle_deg"] == 75.0
        assert data["dots"]["match"]["z_max"] == 0.1
        assert data["dots"]["crease"]["starts"] == [[0.0, 0.0], [3.0, 0.0]]
        assert data["calibration"]["projector"]["dot_rows"] == 16
        assert data["run"]["mode"] == mode
        again = tmp_path / f"{mode}.toml"
        again.write_text(text)
        assert Config.load(again) == cfg
    # Mode defaults under the file: RGB-D is room scale unless the file says otherwise.
    assert Config.load(f, "rgbd").fusion.voxel_size_m == 0.01
    assert Config.load(f).fusion.voxel_size_m is None


def test_overrides_apply_only_when_given(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text("[depth]\nmax_disparity = 64\nblock_size = 7\n")
    cfg = Config.load(f, overrides={"depth": {"max_disparity": None, "block_size": 9}})
    assert (cfg.depth.max_disparity, cfg.depth.block_size) == (64, 9)
    # with_overrides keeps the rest, and which values were set (the burst rule relies on it).
    c2 = cfg.with_overrides({"dots": {"refine": {"surface_tol": 2e-4}}})
    assert c2.depth == cfg.depth and c2.dots.refine.surface_tol == 2e-4
    assert c2.dots.refine.model_fields_set == {"surface_tol"}


def test_unknown_or_bad_keys_are_named_with_the_file(tmp_path):
    f = tmp_path / "c.toml"
    for text, expected in (
        ("[depth]\nmax_disparty = 64\n", "unknown key 'depth.max_disparty'"),
        ("[textures]\nfaces = 1\n", "unknown key 'textures'"),
        ("[dots.refine]\nreach = 'two'\n", "invalid config key 'dots.refine.reach'"),
        ("[texture]\nfaces = 0\n", "invalid config key 'texture.faces'"),
        ("[depth\n", "not valid TOML"),
    ):
        f.write_text(text)
        with pytest.raises(InputError) as e:
            Config.load(f)
        assert str(e.value).startswith(f"{f}: {expected}") and "\n" not in str(e.value)
    with pytest.raises(InputError, match="^invalid config option 'texture.faces'"):
        Config.load(None, overrides={"texture": {"faces": -3}})


def test_a_burst_keeps_the_refine_values_the_config_sets(tmp_path):
    # Eight frames: the burst's stricter surface test, unless the config sets its own.
    burst = burst_refine(8)
    assert burst.strict_smooth and burst.surface_tol > 0 and burst.crease_tol > 0
    f = tmp_path / "c.toml"
    f.write_text("[dots.refine]\nsurface_tol = 0.0\n")
    own = burst_refine(8, Config.load(f).dots.refine)
    assert own.surface_tol == 0.0
    assert own.strict_smooth and own.crease_tol == burst.crease_tol
    assert burst_refine(1, Config.load(f).dots.refine) == RefineConfig(surface_tol=0.0)
