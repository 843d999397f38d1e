"""PLY and PFM files of engine/io, read back by other readers (open3d, trimesh, OpenCV)."""

from __future__ import annotations

import re

import cv2
import numpy as np
import open3d as o3d
import pytest
import trimesh

from engine import units
from engine.errors import InputError
from engine.io.pfm import read_pfm, write_pfm
from engine.io.ply import ply_comments, read_ply, write_ply


def _tetra():
    v = np.array([[0.0, 0.0, 0.0], [0.01, 0.0, 0.0], [0.0, 0.02, 0.0], [0.0, 0.0, 0.03]])
    f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    rgb = np.array([[255, 0, 0], [0, 255, 0], [0, 0, 255], [10, 20, 30]], np.uint8)
    return v, f, rgb


def test_ply_mesh_reads_back_in_open3d_and_trimesh(tmp_path):
    v, f, rgb = _tetra()
    flags = np.array([True, False, False, True])
    note = units.unit_comment(units.ARBITRARY)
    p = write_ply(tmp_path / "m.ply", v, f, rgb, comments=(note, "a mesh"), extra={"crease": flags})
    m = o3d.io.read_triangle_mesh(str(p))
    np.testing.assert_allclose(np.asarray(m.vertices), v, atol=1e-8)  # float32 on disk
    np.testing.assert_array_equal(np.asarray(m.triangles), f)
    np.testing.assert_allclose(np.asarray(m.vertex_colors) * 255, rgb, atol=1e-6)
    t = trimesh.load(p, process=False)
    np.testing.assert_allclose(t.volume, 0.01 * 0.02 * 0.03 / 6, rtol=1e-5)  # outward faces
    raw = t.metadata["_ply_raw"]["vertex"]["data"]
    np.testing.assert_array_equal(raw["crease"], flags.astype(np.uint8))
    # The unit comment (with the arbitrary-scale note) is in the header, trimesh's own is not.
    assert ply_comments(p) == [note, "a mesh"]
    back = read_ply(p)
    np.testing.assert_array_equal(back.colors, rgb)
    np.testing.assert_array_equal(back.properties["crease"], [1, 0, 0, 1])
    assert list(tmp_path.iterdir()) == [p]  # no temp file left behind


def test_ply_points_with_normals_read_back_in_open3d(tmp_path):
    rng = np.random.default_rng(2)
    P = rng.normal(size=(50, 3))
    N = P / np.linalg.norm(P, axis=1, keepdims=True)
    p = write_ply(tmp_path / "p.ply", P, normals=N, extra={"id": np.arange(50)})
    pc = o3d.io.read_point_cloud(str(p))
    np.testing.assert_allclose(np.asarray(pc.points), P, atol=1e-6)
    np.testing.assert_allclose(np.asarray(pc.normals), N, atol=1e-6)
    assert not pc.has_colors() and ply_comments(p) == ["unit metres"]
    back = read_ply(p)
    assert back.faces.shape == (0, 3) and back.colors is None
    np.testing.assert_array_equal(back.properties["id"], np.arange(50))


def test_ply_bad_files_are_refused_clearly(tmp_path):
    bad = tmp_path / "x.ply"
    bad.write_bytes(b"not a ply at all")
    with pytest.raises(InputError, match="not a PLY file") as e:
        read_ply(bad)
    assert str(bad) in str(e.value)
    with pytest.raises(InputError, match="unreadable"):
        read_ply(tmp_path / "missing.ply")


def test_pfm_round_trip_and_layout(tmp_path):
    rng = np.random.default_rng(1)
    a = rng.normal(size=(7, 5)).astype(np.float32)
    a[2, 3] = np.nan
    a[0, 0] = np.inf
    p = tmp_path / "x.pfm"
    write_pfm(p, a)
    np.testing.assert_array_equal(read_pfm(p), a)  # NaN positions compare equal
    c = rng.normal(size=(3, 4, 3)).astype(np.float32)
    write_pfm(p, c)
    np.testing.assert_array_equal(read_pfm(p), c)
    # Header, little-endian (negative scale) and the bottom row first in the file's RGB order,
    # as the spec says; OpenCV itself reads the file as BGR.
    raw = p.read_bytes()
    head = re.match(rb"PF\s+4\s+3\s+(-[0-9.]+)\s", raw)
    assert head is not None, raw[:20]
    stored = np.frombuffer(raw[head.end() :][: 4 * 12], "<f4")
    np.testing.assert_array_equal(stored, c[-1].ravel())
    np.testing.assert_array_equal(cv2.imread(str(p), cv2.IMREAD_UNCHANGED), c[..., ::-1])
    assert list(tmp_path.iterdir()) == [p]


def test_pfm_big_endian_file_and_bad_files(tmp_path):
    a = np.arange(12, dtype=np.float32).reshape(3, 4)
    big = tmp_path / "big.pfm"
    big.write_bytes(b"Pf\n4 3\n1.0\n" + np.flipud(a).astype(">f4").tobytes())
    np.testing.assert_array_equal(read_pfm(big), a)
    short = tmp_path / "short.pfm"
    short.write_bytes(b"Pf\n4 3\n-1.0\n" + b"\0" * 10)
    with pytest.raises(InputError, match="truncated") as e:
        read_pfm(short)
    assert str(short) in str(e.value)
    other = tmp_path / "x.pfm"
    other.write_bytes(b"P5\n4 3\n255\n")
    with pytest.raises(InputError, match="not a PFM file"):
        read_pfm(other)
    with pytest.raises(InputError, match="not found"):
        read_pfm(tmp_path / "none.pfm")


def test_pfm_with_a_non_unit_scale_reads_the_stored_floats(tmp_path):
    """Middlebury 2014 writes scale -1/255: the floats stored are the disparities themselves
    (the sign only gives the byte order), although OpenCV's reader divides by |scale|."""
    rng = np.random.default_rng(3)
    disp = rng.uniform(5.0, 60.0, (7, 9)).astype(np.float32)
    disp[2, 3] = np.inf
    path = tmp_path / "disp.pfm"
    # written by hand: header, then little-endian rows bottom to top
    path.write_bytes(b"Pf\n9 7\n-0.003922\n" + disp[::-1].astype("<f4").tobytes())
    got = read_pfm(path)
    assert np.isinf(got[2, 3])
    finite = np.isfinite(disp)
    np.testing.assert_allclose(got[finite], disp[finite], rtol=1e-6)


@pytest.mark.parametrize("mesh", [False, True])
def test_ply_with_no_vertex_is_a_valid_empty_file(tmp_path, mesh):
    """A scan with no matched dot still writes a PLY every reader opens, with its unit."""
    faces = np.zeros((0, 3), np.int64) if mesh else None
    p = write_ply(tmp_path / "e.ply", np.zeros((0, 3)), faces, comments=("unit metres",))
    head = p.read_bytes()
    assert head.endswith(b"end_header\n") and b"element vertex 0\n" in head
    got = read_ply(p)
    assert got.vertices.shape == (0, 3) and got.faces.shape == (0, 3)
    assert got.comments == ["unit metres"]
    assert len(o3d.io.read_point_cloud(str(p)).points) == 0
