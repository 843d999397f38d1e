"""PLY meshes and point clouds: the body by trimesh's exporter, our comment lines in the header.

trimesh writes binary little-endian PLY (float32 positions, RGBA uchar colours, named per-vertex
properties) but only its own header comment; write_ply puts the caller's comments (the length
unit: "unit metres", or the arbitrary scale of a monocular run, engine/units.py) in its place.
read_ply reads a file back with trimesh and the comments from the header.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import numpy.typing as npt
import trimesh
from trimesh.exchange.ply import export_ply

from engine.errors import InputError
from engine.io.atomic import atomic_open

_TRIMESH_COMMENT = b"comment https://github.com/mikedh/trimesh\n"


def _property(val: npt.ArrayLike) -> np.ndarray:
    """A per-vertex property as a PLY type: uchar for booleans and uint8, int for other
    integers, float for the rest."""
    a = np.asarray(val).ravel()
    if a.dtype == bool or a.dtype == np.uint8:
        return a.astype(np.uint8)
    return a.astype(np.int32 if np.issubdtype(a.dtype, np.integer) else np.float32)


def write_ply(
    path: str | os.PathLike,
    vertices: npt.ArrayLike,
    faces: npt.ArrayLike | None = None,
    colors: npt.ArrayLike | None = None,
    normals: npt.ArrayLike | None = None,
    comments: tuple[str, ...] = ("unit metres",),
    extra: dict[str, npt.ArrayLike] | None = None,
) -> Path:
    """Write points or a triangle mesh as binary PLY, atomically.

    Args:
        vertices: Nx3 positions (written as float32; metres unless a comment says otherwise).
        faces: Mx3 vertex indices, or None for a point cloud.
        colors: Nx3 uint8 RGB per vertex (written as RGBA, alpha 255). normals: Nx3 per vertex.
        comments: header comment lines (the unit goes here).
        extra: further per-vertex properties by name (e.g. {"creased": flags}), after the
            standard ones (readers that do not know them ignore them): uchar for booleans and
            uint8, int for other integers, float for the rest.

    Returns:
        The written path.
    """
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    ours = "".join(f"comment {line}\n" for line in comments).encode("ascii")
    if len(v) == 0:  # trimesh cannot export nothing: an empty file with our header
        return _write_empty(path, ours, faces is not None)
    c = None if colors is None else np.asarray(colors, dtype=np.uint8).reshape(-1, 3)
    if faces is None:
        geo = trimesh.PointCloud(v, colors=c)
    else:
        F = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
        geo = trimesh.Trimesh(v, F, vertex_colors=c, process=False, validate=False)
    attrs: dict[str, np.ndarray] = {}
    if normals is not None:
        n = np.asarray(normals, dtype=np.float32).reshape(-1, 3)
        attrs.update(nx=n[:, 0], ny=n[:, 1], nz=n[:, 2])
    attrs.update({name: _property(val) for name, val in (extra or {}).items()})
    geo.vertex_attributes = attrs
    body = export_ply(geo, encoding="binary")
    if not body.count(_TRIMESH_COMMENT) == 1:
        raise RuntimeError("unexpected PLY header from trimesh (its comment line is missing)")
    with atomic_open(path, "wb") as fh:
        fh.write(body.replace(_TRIMESH_COMMENT, ours, 1))
    return Path(path)


def _write_empty(path: str | os.PathLike, comments: bytes, mesh: bool) -> Path:
    """A PLY with no vertices (and no faces), atomically: a scan with no point still writes
    a file every reader opens."""
    head = b"ply\nformat binary_little_endian 1.0\n" + comments
    head += b"element vertex 0\nproperty float x\nproperty float y\nproperty float z\n"
    if mesh:
        head += b"element face 0\nproperty list uchar int vertex_indices\n"
    with atomic_open(path, "wb") as fh:
        fh.write(head + b"end_header\n")
    return Path(path)


@dataclass(frozen=True)
class PlyData:
    """A PLY file read back: vertices Nx3 float64, faces Mx3 int64 (empty for a point cloud),
    RGB colours Nx3 uint8 or None, the header's comment lines, further per-vertex properties."""

    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray | None
    comments: list[str]
    properties: dict[str, np.ndarray] = field(default_factory=dict)


def ply_comments(path: str | os.PathLike) -> list[str]:
    """The comment lines of a PLY header (without the leading "comment ")."""
    p = Path(path)
    try:
        with open(p, "rb") as f:
            head = f.read(65536)
    except OSError as e:
        raise InputError(f"unreadable PLY file ({e.strerror})", path=p) from e
    if not head.startswith(b"ply") or b"end_header" not in head:
        raise InputError("not a PLY file (expected a 'ply' ... 'end_header' header)", path=p)
    lines = head[: head.index(b"end_header")].decode("ascii", "replace").splitlines()
    return [s[len("comment ") :] for s in lines if s.startswith("comment ")]


def read_ply(path: str | os.PathLike) -> PlyData:
    """Read a PLY mesh or point cloud (trimesh).

    Args:
        path: the file.

    Returns:
        The PlyData.
    """
    p = Path(path)
    comments = ply_comments(p)
    try:
        geo = trimesh.load(p, file_type="ply", process=False)
    except Exception as e:  # trimesh raises several types for a damaged file
        raise InputError(f"unreadable PLY file ({e})", path=p) from e
    if isinstance(geo, trimesh.Scene):  # trimesh's answer to a file with no vertices
        if len(geo.geometry):
            raise InputError("a PLY of several geometries (expected one mesh or cloud)", path=p)
        return PlyData(np.zeros((0, 3)), np.zeros((0, 3), np.int64), None, comments)
    v = np.asarray(geo.vertices, dtype=np.float64).reshape(-1, 3)
    faces = np.asarray(getattr(geo, "faces", np.zeros((0, 3))), dtype=np.int64).reshape(-1, 3)
    raw = geo.metadata.get("_ply_raw", {}).get("vertex", {}).get("data")
    names = [] if raw is None else list(raw.dtype.names or [])
    colors = None
    if {"red", "green", "blue"} <= set(names):
        colors = np.stack([raw[k] for k in ("red", "green", "blue")], axis=1).astype(np.uint8)
    standard = {"x", "y", "z", "red", "green", "blue", "alpha"}
    props = {k: np.asarray(raw[k]).ravel() for k in names if k not in standard}
    return PlyData(v, faces, colors, comments, props)
