"""texture.run.main and `endofuse texture` on a synthetic run directory; bad run dirs."""

from __future__ import annotations

import json
import tomllib

import cv2
import numpy as np
import pytest
import trimesh
from typer.testing import CliRunner

from engine.errors import InputError
from engine.io.ply import write_ply
from frontends.cli_texture import app
from tests.texture.test_views import FOCAL, H, K, W, albedo, grid_plane, look_at, render
from texture import run


def make_run_dir(root, n_views: int = 3):
    """A run dir like `endofuse run` writes: keyframes + cameras.json, mesh.ply, points.ply."""
    v, f = grid_plane(30, 0.02, 0.05)
    kf = root / "keyframes"
    kf.mkdir(parents=True)
    entries = []
    for i in range(n_views):
        x = -0.005 + 0.005 * i
        T = look_at((x, 0.0, 0.015), (x, 0.0, 0.05))
        cv2.imwrite(str(kf / f"kf_{i:06d}.png"), render(v, f, T))
        entries.append(
            {"id": i, "timestamp": float(i), "file": f"kf_{i:06d}.png", "T_world_image": T.tolist()}
        )
    cams = {"K": K.tolist(), "width": W, "height": H, "unit": "m", "keyframes": entries}
    (kf / "cameras.json").write_text(json.dumps(cams))
    rgb = np.clip(albedo(v)[:, ::-1], 0, 255).astype(np.uint8)
    write_ply(root / "mesh.ply", v, f, colors=rgb)
    rng = np.random.default_rng(0)
    p = np.concatenate([rng.uniform(-0.01, 0.01, (6000, 2)), np.full((6000, 1), 0.05)], axis=1)
    write_ply(root / "points.ply", p, colors=np.clip(albedo(p)[:, ::-1], 0, 255).astype(np.uint8))
    return v, f


def test_main_writes_the_textured_model(tmp_path):
    v, f = make_run_dir(tmp_path)
    out = run.main(tmp_path)
    fig = json.loads((out / "texture.json").read_text())
    for name in (
        "model.obj",
        "model.mtl",
        "model.glb",
        "model_vertex_colors.ply",
        "model_atlas_0.png",
    ):
        assert (out / name).is_file(), name
    assert fig["faces"] == len(f)
    assert fig["unit"] == "m" and (out / "model.obj").read_text().startswith(
        "# endofuse textured model; unit metres\n"
    )
    share = sum(fig["share_of_faces_per_view"].values())
    np.testing.assert_allclose(share, 1 - fig["faces_without_view"] / len(f), atol=1e-3)
    # Default density: the images' resolution on the surface (FOCAL px over 3.5 cm).
    np.testing.assert_allclose(fig["texels_per_mm"], FOCAL / 35.0, rtol=0.1)
    atlas = cv2.imread(str(out / "model_atlas_0.png"))
    assert list(atlas.shape[1::-1]) == fig["atlas_size"]
    m = trimesh.load(out / "model.obj", process=False, force="mesh")
    assert len(m.faces) == len(f)
    assert set(fig["seconds"]) >= {"surface", "view_selection", "atlas", "bake", "export"}
    assert fig["border_color_jump_after"] is not None


def test_poisson_surface_no_correction_and_face_budget(tmp_path):
    make_run_dir(tmp_path)
    out = run.main(tmp_path, surface="poisson", faces=800, color_correction=False, texel_mm=3.0)
    fig = json.loads((out / "texture.json").read_text())
    assert 0 < fig["faces"] <= 800
    assert fig["texels_per_mm"] == 3.0
    assert fig["border_color_jump_after"] is None
    m = trimesh.load(out / "model.obj", process=False, force="mesh")
    # The trimmed Poisson surface stays on the plane of the points and inside their extent.
    np.testing.assert_allclose(m.vertices[:, 2], 0.05, atol=5e-4)
    assert np.abs(m.vertices[:, :2]).max() < 0.0105


def test_run_dir_without_keyframes(tmp_path):
    make_run_dir(tmp_path)
    (tmp_path / "keyframes" / "cameras.json").unlink()
    with pytest.raises(InputError, match="cameras.json"):
        run.main(tmp_path)
    r = CliRunner().invoke(app, [str(tmp_path)])
    assert r.exit_code == 2
    assert "endofuse: error:" in r.output and "cameras.json" in r.output


def test_run_dir_with_missing_image_or_empty_mesh(tmp_path):
    make_run_dir(tmp_path)
    (tmp_path / "keyframes" / "kf_000001.png").unlink()
    with pytest.raises(InputError, match="kf_000001.png.*frame 1"):
        run.main(tmp_path)
    make_run_dir(tmp_path / "b")
    write_ply(tmp_path / "b" / "mesh.ply", np.zeros((3, 3)), np.zeros((0, 3), np.int64))
    with pytest.raises(InputError, match="mesh.ply.*0 faces"):
        run.main(tmp_path / "b")


def test_cli_options(tmp_path):
    make_run_dir(tmp_path)
    r = CliRunner().invoke(app, [str(tmp_path), "--surface", "cube"])
    assert r.exit_code == 2 and "--surface must be one of" in r.output
    r = CliRunner().invoke(app, [str(tmp_path), "--no-color-correction", "--texel-mm", "2"])
    assert r.exit_code == 0, r.output
    fig = json.loads((tmp_path / "textured" / "texture.json").read_text())
    assert fig["texels_per_mm"] == 2.0 and not fig["color_correction"]


def test_cli_config_texture_section_and_overrides(tmp_path):
    """`endofuse texture --config`: the [texture] section is used, an option given overrides
    it, the resolved config is written beside the model; an unknown key is one clear line."""
    make_run_dir(tmp_path)
    cfg = tmp_path / "tex.toml"
    cfg.write_text("[texture]\nfaces = 300\ncolor_correction = false\ntexel_mm = 2.5\n")
    r = CliRunner().invoke(app, [str(tmp_path), "--config", str(cfg)])
    assert r.exit_code == 0, r.output
    out = tmp_path / "textured"
    fig = json.loads((out / "texture.json").read_text())
    model = trimesh.load(out / "model.obj", process=False, force="mesh")
    assert 0 < len(model.faces) <= 300 and fig["faces"] == len(model.faces)
    assert fig["texels_per_mm"] == 2.5 and not fig["color_correction"]
    written = tomllib.loads((out / "config.toml").read_text())
    assert written["texture"]["faces"] == 300 and written["texture"]["texel_mm"] == 2.5
    assert written["texture"]["view_blend_power"] == fig["view_blend_power"]
    # Options given on the command line win over the file; the others keep the file's.
    r = CliRunner().invoke(
        app, [str(tmp_path), "--config", str(cfg), "--faces", "1000", "--color-correction"]
    )
    assert r.exit_code == 0, r.output
    fig = json.loads((out / "texture.json").read_text())
    model = trimesh.load(out / "model.obj", process=False, force="mesh")
    assert 300 < len(model.faces) <= 1000 and fig["color_correction"]
    assert fig["texels_per_mm"] == 2.5
    written = tomllib.loads((out / "config.toml").read_text())
    assert written["texture"]["faces"] == 1000 and written["texture"]["color_correction"]
    cfg.write_text("[texture]\nface = 300\n")
    r = CliRunner().invoke(app, [str(tmp_path), "--config", str(cfg)])
    assert r.exit_code == 2
    assert r.output.strip() == f"endofuse: error: {cfg}: unknown key 'texture.face' in the config"


def test_cli_rerun_recording(tmp_path):
    from tests.frontends.test_rerun_sink import _load

    v, f = make_run_dir(tmp_path)
    rrd = tmp_path / "tex.rrd"
    r = CliRunner().invoke(app, [str(tmp_path), "--rerun", str(rrd)])
    assert r.exit_code == 0, r.output
    out = tmp_path / "textured"
    fig = json.loads((out / "texture.json").read_text())
    temporal, _ = _load(rrd)

    def last(entity, component):
        return [row[component] for row in temporal[entity] if row.get(component) is not None][-1]

    # Regions: one colour per chosen view; the faces per colour match texture.json's shares.
    cols = np.asarray(last("/world/texture/regions", "Mesh3D:vertex_colors"), np.uint32)
    assert cols.shape == (3 * len(f),)  # packed RGBA, one per unshared face corner
    face_col = cols[::3]
    assert (face_col == cols[1::3]).all() and (face_col == cols[2::3]).all()
    counts = sorted(np.unique(face_col, return_counts=True)[1].tolist())
    shares = [round(s * len(f)) for s in fig["share_of_faces_per_view"].values() if s > 0]
    if fig["faces_without_view"]:
        shares.append(fig["faces_without_view"])
    assert counts == sorted(shares)
    # One gain field per keyframe, as images of the run's size.
    gains = [e for e in temporal if e.startswith("/texture/gain/")]
    assert sorted(gains) == [f"/texture/gain/{i:06d}" for i in range(3)]
    # The model after correction carries the exported atlas (RGB); the one before, the atlas of
    # a run without colour correction (same charts: they do not depend on the colours).
    atlas = cv2.imread(str(out / "model_atlas_0.png"))
    run.main(tmp_path, color_correction=False)
    atlas_raw = cv2.imread(str(out / "model_atlas_0.png"))
    for name, expected in (("before_correction", atlas_raw), ("after_correction", atlas)):
        buf = last(f"/world/texture/{name}", "Mesh3D:albedo_texture_buffer")
        tex = np.asarray(buf, np.uint8).reshape(expected.shape)[..., ::-1]
        np.testing.assert_array_equal(tex, expected)
        uv = np.asarray(last(f"/world/texture/{name}", "Mesh3D:vertex_texcoords"))
        assert uv.shape[1] == 2 and uv.min() >= 0 and uv.max() <= 1
    assert not np.array_equal(atlas, atlas_raw)


def _ply_header(path) -> list[str]:
    data = path.read_bytes()
    return data[: data.index(b"end_header")].decode("ascii").splitlines()


def test_arbitrary_scale_run_states_its_density_per_scene_unit(tmp_path):
    import open3d as o3d

    from engine import units

    v, f = make_run_dir(tmp_path)
    cams_file = tmp_path / "keyframes" / "cameras.json"
    cams = json.loads(cams_file.read_text())
    cams["unit"] = units.ARBITRARY  # as a mono run without known_scale_m writes it
    cams_file.write_text(json.dumps(cams))
    # Texels per mm mean nothing without millimetres: one line, exit 2.
    r = CliRunner().invoke(app, [str(tmp_path), "--texel-mm", "2"])
    assert r.exit_code == 2 and len(r.output.strip().splitlines()) == 1, r.output
    assert "texels per mm need a metric run" in r.output and "--texels-per-unit" in r.output
    out = run.main(tmp_path, color_correction=False)
    fig = json.loads((out / "texture.json").read_text())
    assert fig["unit"] == units.ARBITRARY and "known_scale_m" in fig["scale"]
    assert not any("_mm" in k for k in fig), sorted(fig)
    # The images' resolution on the surface per scene unit: FOCAL px over 0.035 units.
    np.testing.assert_allclose(fig["texels_per_unit"], FOCAL / 0.035, rtol=0.1)
    np.testing.assert_allclose(fig["image_px_per_unit_median"], FOCAL / 0.035, rtol=0.1)
    # Every exported header says so; the geometry stays in the run's unit (the plane z = 0.05).
    for name in ("model_vertex_colors.ply", "regions.ply"):
        assert f"comment {units.unit_comment(units.ARBITRARY)}" in _ply_header(out / name)
        m = o3d.io.read_triangle_mesh(str(out / name))
        np.testing.assert_allclose(np.asarray(m.vertices)[:, 2], 0.05, atol=1e-6)
    obj = out / "model.obj"
    assert obj.read_text().splitlines()[0].endswith(units.unit_comment(units.ARBITRARY))
    np.testing.assert_allclose(trimesh.load(obj, force="mesh").vertices[:, 2], 0.05, atol=1e-6)
    r = CliRunner().invoke(
        app, [str(tmp_path), "--no-color-correction", "--texels-per-unit", "2500"]
    )
    assert r.exit_code == 0 and "2500.0 texels per scene unit (arbitrary scale)" in r.output
    fig = json.loads((out / "texture.json").read_text())
    assert fig["texels_per_unit"] == 2500.0
    atlas = cv2.imread(str(out / "model_atlas_0.png"))
    assert list(atlas.shape[1::-1]) == fig["atlas_size"]


def test_texturing_again_leaves_no_file_of_the_earlier_texturing(tmp_path):
    make_run_dir(tmp_path)
    first = json.loads(
        (run.main(tmp_path, texel_mm=40, max_atlas=256) / "texture.json").read_text()
    )
    assert first["atlases"] > 1  # several model_atlas_N.png
    out = run.main(tmp_path)
    fig = json.loads((out / "texture.json").read_text())
    assert fig["atlases"] == 1
    assert sorted(p.name for p in out.iterdir()) == sorted([*fig["files"], "texture.json"])
    assert sorted(p.name for p in tmp_path.iterdir() if "textured" in p.name) == ["textured"]
    # The model the folder holds is the new one: its one atlas page textures every face.
    scene = trimesh.load(out / "model.obj")
    meshes = list(scene.geometry.values()) if isinstance(scene, trimesh.Scene) else [scene]
    assert sum(len(m.faces) for m in meshes) == fig["faces"]
