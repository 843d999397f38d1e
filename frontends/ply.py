"""PLY writing (binary little-endian) with the unit in a comment; read back with open3d/trimesh."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from frontends.atomic import atomic_open


def _extra_type(val: np.ndarray) -> str:
    if val.dtype == bool or val.dtype == np.uint8:
        return "u1"
    return "<i4" if np.issubdtype(val.dtype, np.integer) else "<f4"


def write_ply(
    path: str | os.PathLike,
    vertices: np.ndarray,
    faces: np.ndarray | None = None,
    colors: np.ndarray | None = None,
    normals: np.ndarray | None = None,
    comments: tuple[str, ...] = ("unit metres",),
    extra: dict[str, np.ndarray] | None = None,
) -> Path:
    """Write points or a triangle mesh as binary PLY, atomically.

    Args:
        vertices: Nx3 positions (written as float32; metres unless a comment says otherwise).
        faces: Mx3 vertex indices, or None for a point cloud.
        colors: Nx3 uint8 RGB per vertex. normals: Nx3 per vertex.
        comments: header comment lines (the unit goes here).
        extra: further per-vertex properties by name (e.g. {"creased": flags}), after the
            standard ones (readers that do not know them ignore them): uchar for booleans and
            uint8, int for other integers, float for the rest.

    Returns:
        The written path.
    """
    v = np.asarray(vertices, dtype=np.float32).reshape(-1, 3)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if normals is not None:
        fields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    if colors is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    extra = extra or {}
    extra = {name: np.asarray(val).ravel() for name, val in extra.items()}
    fields += [(name, _extra_type(val)) for name, val in extra.items()]
    rec = np.empty(len(v), dtype=fields)
    for name, val in extra.items():
        rec[name] = val
    rec["x"], rec["y"], rec["z"] = v.T
    if normals is not None:
        n = np.asarray(normals, dtype=np.float32).reshape(-1, 3)
        rec["nx"], rec["ny"], rec["nz"] = n.T
    if colors is not None:
        c = np.asarray(colors, dtype=np.uint8).reshape(-1, 3)
        rec["red"], rec["green"], rec["blue"] = c.T
    names = {"<f4": "float", "u1": "uchar", "<i4": "int"}
    header = ["ply", "format binary_little_endian 1.0"]
    header += [f"comment {c}" for c in comments]
    header.append(f"element vertex {len(v)}")
    header += [f"property {names[t]} {n}" for n, t in fields]
    f_rec = None
    if faces is not None:
        F = np.asarray(faces, dtype=np.int32).reshape(-1, 3)
        f_rec = np.empty(len(F), dtype=[("n", "u1"), ("i", "<i4", (3,))])
        f_rec["n"] = 3
        f_rec["i"] = F
        header += [f"element face {len(F)}", "property list uchar int vertex_indices"]
    header.append("end_header")
    with atomic_open(path, "wb") as fh:
        fh.write(("\n".join(header) + "\n").encode("ascii"))
        fh.write(rec.tobytes())
        if f_rec is not None:
            fh.write(f_rec.tobytes())
    return Path(path)
