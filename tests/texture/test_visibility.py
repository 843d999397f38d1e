"""Visibility on a rough surface with known truth: a plane wrinkled like a TSDF mesh (sub-voxel
noise, faces tilted by tens of degrees), an occluder, and fusion artefacts no view can see (a
closed bubble behind the plane, a sheet turned away from the cameras)."""

from __future__ import annotations

import json

import numpy as np
import open3d as o3d
import pytest
import trimesh

from engine.config import ViewScoreConfig
from engine.io.ply import write_ply
from tests.texture.test_run import make_run_dir
from tests.texture.test_views import (
    H,
    W,
    albedo,
    face_adjacency,
    grid_plane,
    look_at,
    project_world,
    render,
    views_of,
)
from texture import run
from texture.views import (
    face_normals,
    hidden_faces,
    keep_faces,
    median_edge_length,
    sample_colors,
    score_views,
    select_views,
)

OCCLUDER = (40, 40, 220)  # BGR of the occluder in the images: far from every albedo colour


def wrinkled_plane(n: int, size: float, z: float, amp: float, seed: int = 0):
    """grid_plane with every vertex moved along z by uniform noise of +-amp edge lengths."""
    v, f = grid_plane(n, size, z)
    rng = np.random.default_rng(seed)
    v[:, 2] += rng.uniform(-amp, amp, len(v)) * size / n
    return v, f


def bubble(center, radius: float):
    """A closed sphere (outward normals): the kind of blob a TSDF leaves behind a surface."""
    s = o3d.geometry.TriangleMesh.create_sphere(radius=radius, resolution=10)
    s.translate(center)
    return np.asarray(s.vertices), np.asarray(s.triangles)


def paint(p: np.ndarray) -> np.ndarray:
    """The albedo on the plane, a flat colour on the occluder (z < 0.04)."""
    out = albedo(p)
    out[p[:, 2] < 0.04] = OCCLUDER
    return out


def scene():
    """The rough plane (z = 5 cm, 2 cm wide), a 6 mm occluder at 3 cm, a bubble 3 mm behind the
    plane, a sheet beside the plane turned away from the cameras; a frontal camera A and one 70
    deg off the normal, B. Returns the mesh, the part each face belongs to and the views."""
    parts = [
        wrinkled_plane(60, 0.02, 0.05, amp=0.3),
        grid_plane(2, 0.006, 0.03),
        bubble((-0.004, 0.0, 0.0525), 0.001),
        grid_plane(4, 0.004, 0.05),
    ]
    parts[3] = (parts[3][0] + [0.014, 0.0, 0.0], parts[3][1][:, ::-1])  # normals towards +z
    v, f, part, off = [], [], [], 0
    for k, (pv, pf) in enumerate(parts):
        v.append(pv)
        f.append(pf + off)
        part.append(np.full(len(pf), k))
        off += len(pv)
    v, f, part = np.concatenate(v), np.concatenate(f), np.concatenate(part)
    a = look_at((0, 0, 0), (0, 0, 0.05))
    b = look_at((0.04 * np.sin(np.deg2rad(70)), 0, 0.05 - 0.04 * np.cos(np.deg2rad(70))),
                (0, 0, 0.05))  # fmt: skip
    poses = [a, b]
    views = views_of(v, f, poses, images=[render(v, f, T, fn=paint) for T in poses])
    return v, f, part, views


def test_rough_plane_is_seen_despite_tilted_faces():
    """Camera B sees the whole plane in its frame at 70 deg (the truth: its wrinkles are 0.3 edge
    lengths); a tenth of the wrinkled faces tilt past 80 deg from B or dip behind a neighbour's
    bump, which the raw face normals and a relative occlusion epsilon took for 'not seen'."""
    v, f, part, views = scene()
    plane = part == 0
    tilt = np.degrees(np.arccos(np.abs(face_normals(v, f)[plane, 2])))
    assert np.median(tilt) > 10, "the plane is rough"
    px = project_world(views.T_world_image[1], v[f].mean(axis=1))
    framed = plane & (px >= 3).all(axis=1) & (px[:, 0] <= W - 4) & (px[:, 1] <= H - 4)
    assert framed.sum() > 0.8 * plane.sum()
    s = score_views(v, f, views)
    assert s.seen[1, framed].mean() >= 0.99, s.seen[1, framed].mean()
    # The raw face normals, no ring smoothing, and a hit tolerance under the roughness: B
    # loses a large share of the plane (the visibility this replaces).
    strict = ViewScoreConfig(normal_rings=0, occlusion_tol=0.05, max_angle_deg=80.0)
    assert score_views(v, f, views, strict).seen[1, framed].mean() < 0.95  # 0.90


def test_occluded_and_hidden_faces_are_not_textured():
    """No face takes a view that does not see it: the plane's faces in the occluder's shadow from
    A are not seen by A and take B; the bubble behind the plane and the sheet turned away are
    hidden from both views; every textured face's colour in its chosen image is the albedo at
    the face (not the occluder's colour)."""
    v, f, part, views = scene()
    s = score_views(v, f, views)
    cent = v[f].mean(axis=1)
    at_occ = cent * (0.03 / cent[:, 2:3])  # where the ray from A (the origin) crosses z = 3 cm
    shadow = (part == 0) & (np.abs(at_occ[:, 0]) < 0.0028) & (np.abs(at_occ[:, 1]) < 0.0028)
    assert shadow.sum() > 100
    assert not s.seen[0, shadow].any()
    assert not s.front[0, shadow].any()
    hidden = hidden_faces(s, len(f))
    np.testing.assert_array_equal(hidden, part >= 2)
    # Select on the kept faces: every kept face is textured, the shadow from B.
    kept = keep_faces(s, ~hidden)
    fk = f[~hidden]
    labels = select_views(kept, len(fk), face_adjacency(fk)[0])
    assert (labels >= 0).all()
    assert (labels[shadow[~hidden]] == 1).all()
    # The colour of each face in its chosen image against the truth at the face's centroid.
    col = sample_colors(views, kept)[labels, np.arange(len(fk))]
    truth = paint(cent[~hidden])
    err = np.abs(col - truth).max(axis=1)
    assert np.percentile(err, 99) < 12, np.percentile(err, 99)
    assert err.max() < 40, err.max()


def test_tolerance_follows_the_mesh_resolution():
    """The occlusion tolerance is in edge lengths: an occluder 4 edge lengths in front of the
    plane occludes it (tolerance 2), one within 1 edge length is the plane's own surface."""
    v, f = grid_plane(40, 0.02, 0.05)
    e = median_edge_length(v, f)
    np.testing.assert_allclose(e, 0.0005, rtol=1e-6)  # the grid's sides (the diagonals: 1/3)
    a = look_at((0, 0, 0), (0, 0, 0.05))
    for gap, occluded in ((4 * e, True), (0.8 * e, False)):
        ov, of = grid_plane(2, 0.004, 0.05 - gap)
        vv, ff = np.concatenate([v, ov]), np.concatenate([f, of + len(v)])
        s = score_views(vv, ff, views_of(vv, ff, [a]))
        cent = v[f].mean(axis=1)
        behind = (np.abs(cent[:, 0]) < 0.0015) & (np.abs(cent[:, 1]) < 0.0015)
        assert behind.sum() > 20
        assert (~s.seen[0, : len(f)][behind]).all() == occluded, gap / e


def test_run_drops_hidden_faces_and_textures_the_rest(tmp_path):
    """texture.run.main on a run whose mesh carries a bubble behind the plane: regions.ply (read
    with trimesh) holds the plane's faces only, none grey, and texture.json counts the removed
    ones; the exported OBJ is the plane (every vertex within the plane's z)."""
    v, f = make_run_dir(tmp_path)
    bv, bf = bubble((0.0, 0.0, 0.0525), 0.001)
    rgb = np.full((len(v) + len(bv), 3), 128, np.uint8)
    write_ply(tmp_path / "mesh.ply", np.concatenate([v, bv]), np.concatenate([f, bf + len(v)]),
              colors=rgb)  # fmt: skip
    out = run.main(tmp_path, color_correction=False)
    fig = json.loads((out / "texture.json").read_text())
    assert fig["faces_hidden_removed"] == len(bf)
    assert fig["faces"] == len(f)
    assert fig["faces_without_view"] == 0
    reg = trimesh.load(out / "regions.ply", process=False)
    assert len(reg.faces) == len(f)
    grey = (reg.visual.face_colors[:, :3] == 128).all(axis=1)
    assert not grey.any()
    m = trimesh.load(out / "model.obj", process=False, force="mesh")
    np.testing.assert_allclose(m.vertices[:, 2], 0.05, atol=1e-9)


def test_run_whose_keyframes_see_no_face_is_a_clear_error(tmp_path):
    """Keyframe poses that look away from the surface (every face hidden): one InputError naming
    cameras.json, and the CLI prints it as one line with a non-zero exit."""
    from typer.testing import CliRunner

    from engine.errors import InputError
    from frontends.cli_texture import app

    make_run_dir(tmp_path)
    cams_file = tmp_path / "keyframes" / "cameras.json"
    cams = json.loads(cams_file.read_text())
    for kf in cams["keyframes"]:
        kf["T_world_image"] = look_at((0, 0, 0.1), (0, 0, 0.2)).tolist()  # the plane behind
    cams_file.write_text(json.dumps(cams))
    with pytest.raises(InputError, match="faces a keyframe unoccluded") as e:
        run.main(tmp_path)
    assert "cameras.json" in str(e.value)
    r = CliRunner().invoke(app, [str(tmp_path)])
    assert r.exit_code != 0
    assert "faces a keyframe unoccluded" in r.output
    assert "Traceback" not in r.output
