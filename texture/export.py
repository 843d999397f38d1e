"""Export of the textured model: OBJ + MTL + PNG atlases, GLB (trimesh), PLY with vertex colours.

Every file is written atomically (temporary file, then rename); lengths are metres, or the
arbitrary unit of a monocular run, which the OBJ and PLY headers then state (engine/units.py).
"""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np
import PIL.Image
import trimesh

from engine import units
from engine.errors import InputError
from engine.geometry.sampling import bilinear_sample
from engine.io.atomic import atomic_open
from engine.io.ply import write_ply
from texture.atlas import Atlas, texel_coords

log = logging.getLogger(__name__)


def write_png(path: Path, image_bgr: np.ndarray) -> Path:
    """Write a BGR uint8 image as PNG, atomically.

    Args:
        path: target file. image_bgr: HxWx3 uint8.

    Returns:
        The path.
    """
    ok, buf = cv2.imencode(".png", image_bgr)
    if not ok:
        raise InputError("PNG encoding failed", path=path)
    with atomic_open(path, "wb") as f:
        f.write(buf.tobytes())
    return Path(path)


def write_obj(
    out_dir: Path,
    vertices: np.ndarray,
    faces: np.ndarray,
    atlas: Atlas,
    images: list[np.ndarray],
    name: str = "model",
    unit: str = units.METRES,
) -> list[Path]:
    """Write NAME.obj, NAME.mtl and NAME_atlas_K.png (one material per atlas).

    Args:
        out_dir: folder. vertices: (M, 3) in unit. faces: (F, 3). atlas: the UVs.
        images: the baked atlases (BGR). name: file stem.
        unit: the length unit, stated in the OBJ header (engine/units.py).

    Returns:
        The written paths (obj, mtl, pngs).
    """
    out_dir = Path(out_dir)
    pngs = [write_png(out_dir / f"{name}_atlas_{k}.png", im) for k, im in enumerate(images)]
    mtl = [
        f"# endofuse texture atlases\nnewmtl atlas_{k}\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\n"
        f"illum 1\nmap_Kd {p.name}\n"
        for k, p in enumerate(pngs)
    ]
    with atomic_open(out_dir / f"{name}.mtl", "w") as f:
        f.write("\n".join(mtl))
    # One texture coordinate per wedge; faces index vertices and wedges (1-based).
    fv, fw = faces + 1, atlas.wedge_faces + 1
    with atomic_open(out_dir / f"{name}.obj", "w") as f:
        f.write(f"# endofuse textured model; {units.unit_comment(unit)}\nmtllib {name}.mtl\n")
        f.write(("v %.7g %.7g %.7g\n" * len(vertices)) % tuple(vertices.ravel()))
        f.write(("vt %.7f %.7f\n" * len(atlas.wedge_uv)) % tuple(atlas.wedge_uv.ravel()))
        for k in range(len(images)):
            sel = atlas.atlas_index == k
            rows = np.stack([fv[sel], fw[sel]], axis=2).ravel().tolist()
            f.write(f"usemtl atlas_{k}\n")
            f.write(("f %d/%d %d/%d %d/%d\n" * int(sel.sum())) % tuple(rows))
    return [out_dir / f"{name}.obj", out_dir / f"{name}.mtl", *pngs]


def write_glb(
    path: Path, vertices: np.ndarray, faces: np.ndarray, atlas: Atlas, images: list[np.ndarray]
) -> Path:
    """Write a binary glTF (one textured mesh per atlas), atomically.

    Args:
        path: the .glb file. vertices: (M, 3) metres. faces: (F, 3). atlas: the UVs.
        images: the baked atlases (BGR).

    Returns:
        The path.
    """
    scene = trimesh.Scene()
    for k, im in enumerate(images):
        sel = np.nonzero(atlas.atlas_index == k)[0]
        used, tri = np.unique(atlas.wedge_faces[sel].ravel(), return_inverse=True)
        vidx, uv, tri = atlas.vmap[used], atlas.wedge_uv[used], tri.reshape(-1, 3)
        tex = PIL.Image.fromarray(np.ascontiguousarray(im[..., ::-1]))
        mesh = trimesh.Trimesh(
            vertices=vertices[vidx],
            faces=tri,
            process=False,
            visual=trimesh.visual.TextureVisuals(uv=uv, image=tex),
        )
        scene.add_geometry(mesh, geom_name=f"atlas_{k}")
    data = scene.export(file_type="glb")
    with atomic_open(path, "wb") as f:
        f.write(data)
    return Path(path)


def vertex_colors_from_atlas(
    n_vertices: int, faces: np.ndarray, atlas: Atlas, images: list[np.ndarray]
) -> np.ndarray:
    """Per-vertex RGB: the atlas colour at the vertex's corners, averaged over its faces.

    Args:
        n_vertices: M. faces: (F, 3). atlas: the UVs. images: the baked atlases (BGR).

    Returns:
        (M, 3) uint8 RGB (grey for vertices of no face).
    """
    tex = texel_coords(atlas)
    acc = np.zeros((n_vertices, 3))
    cnt = np.zeros(n_vertices)
    for k, im in enumerate(images):
        sel = np.nonzero(atlas.atlas_index == k)[0]
        col = bilinear_sample(im, tex[sel].reshape(-1, 2))
        np.add.at(acc, faces[sel].ravel(), col)
        np.add.at(cnt, faces[sel].ravel(), 1)
    rgb = np.where(cnt[:, None] > 0, acc / np.maximum(cnt, 1)[:, None], 128.0)[:, ::-1]
    return np.clip(rgb + 0.5, 0, 255).astype(np.uint8)


def write_vertex_ply(
    path: Path,
    vertices: np.ndarray,
    faces: np.ndarray,
    rgb: np.ndarray,
    unit: str = units.METRES,
) -> Path:
    """Write the mesh with RGB vertex colours as binary PLY, atomically.

    Args:
        path: target file. vertices: (M, 3) in unit. faces: (F, 3). rgb: (M, 3) uint8.
        unit: the length unit, stated in a header comment (engine/units.py).

    Returns:
        The path.
    """
    return write_ply(
        path,
        vertices,
        faces,
        colors=rgb,
        comments=(units.unit_comment(unit), "endofuse textured model, vertex colours"),
    )
