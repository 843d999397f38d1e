"""Textured models against real images: read an exported model back, render it and the TSDF
mesh's vertex colours into a camera by ray casting, and score the render against a held-out
image (coverage of the lit region; photometric MAE after each method's best global gain).

Used by the texture benchmarks and the real-data texture tests.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np


def read_textured_obj(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, list, np.ndarray]:
    """The exported OBJ: vertices, faces, face-corner uv (F, 3, 2), atlas pages, page per face."""
    verts, uvs, faces, fuv, page = [], [], [], [], []
    mats: dict[str, int] = {}
    cur = -1
    for line in path.read_text().splitlines():
        if line.startswith("v "):
            verts.append([float(x) for x in line.split()[1:4]])
        elif line.startswith("vt "):
            uvs.append([float(x) for x in line.split()[1:3]])
        elif line.startswith("usemtl "):
            cur = mats.setdefault(line.split()[1], len(mats))
        elif line.startswith("f "):
            c = [w.split("/") for w in line.split()[1:4]]
            faces.append([int(a) - 1 for a, _ in c])
            fuv.append([int(b) - 1 for _, b in c])
            page.append(cur)
    # Material name -> atlas PNG, from the MTL file.
    pngs, name = {}, None
    for line in path.with_suffix(".mtl").read_text().splitlines():
        if line.startswith("newmtl "):
            name = line.split()[1]
        elif line.startswith("map_Kd "):
            pngs[name] = cv2.imread(str(path.parent / line.split()[1]), cv2.IMREAD_COLOR)
    pages = [pngs[n] for n, _ in sorted(mats.items(), key=lambda kv: kv[1])]
    uv = np.asarray(uvs)[np.asarray(fuv)]
    return np.asarray(verts), np.asarray(faces, np.int64), uv, pages, np.asarray(page)


def read_vertex_colour_mesh(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vertices, faces and BGR vertex colours (0..255) of a PLY mesh."""
    import open3d as o3d

    m = o3d.io.read_triangle_mesh(str(path))
    rgb = np.asarray(m.vertex_colors) * 255.0
    return np.asarray(m.vertices), np.asarray(m.triangles, np.int64), rgb[:, ::-1].copy()


def best_gain(R: np.ndarray, A: np.ndarray) -> float:
    """The gain g minimising sum |g R - A|: the R-weighted median of A / R."""
    ok = R > 1.0
    r, w = A[ok] / R[ok], R[ok]
    order = np.argsort(r)
    cw = np.cumsum(w[order])
    return float(r[order][np.searchsorted(cw, 0.5 * cw[-1])])


def render_models(run: Path, models: dict, cam, T_world_cam: np.ndarray) -> dict:
    """Each method's render (float BGR) and hit mask in one camera."""
    from texture.render import MeshRaycaster, render_atlas, render_vertex_colors

    v, f, c = read_vertex_colour_mesh(run / "mesh.ply")
    out = {
        "a_vertex_colours": render_vertex_colors(MeshRaycaster(v, f).cast(cam, T_world_cam), f, c)
    }
    for k, (mv, mf, uv, pages, page) in models.items():
        out[k] = render_atlas(MeshRaycaster(mv, mf).cast(cam, T_world_cam), uv, pages, page)
    return {k: (np.asarray(r, np.float64), np.asarray(m, bool)) for k, (r, m) in out.items()}


def view_figures(
    real: np.ndarray, valid: np.ndarray, renders: dict, png: Path | None = None
) -> dict:
    """Coverage and photometric error of one view against a real image.

    Args:
        real: the real image (BGR uint8). valid: its lit region (bool).
        renders: method -> (render float BGR, hit mask), e.g. from render_models.
        png: if given, real | each method (after its gain) is written there.

    Returns:
        valid_px, coverage per method (share of the valid region rendered), pixels_compared
        (valid, no highlights, rendered by every method), photometric_mae_gain and gain per
        method (the MAE after the method's best global gain, best_gain).
    """
    from engine.masks import specular_mask

    common = valid & (specular_mask(real, dilate_px=3) == 0)
    for _, m in renders.values():
        common &= m
    A = real.astype(np.float64)[common].reshape(-1)
    fig: dict = {
        "valid_px": int(valid.sum()),
        "coverage": {
            k: round(float((m & valid).sum() / max(valid.sum(), 1)), 4)
            for k, (_, m) in renders.items()
        },  # fmt: skip
        "pixels_compared": int(common.sum()),
        "photometric_mae_gain": {},
        "gain": {},
    }
    row = [real.astype(np.float64)]
    for k in renders:
        R = renders[k][0][common].reshape(-1)
        g = best_gain(R, A) if len(R) else 1.0
        fig["photometric_mae_gain"][k] = (
            round(float(np.mean(np.abs(g * R - A))), 3) if len(R) else None
        )
        fig["gain"][k] = round(g, 4)
        row.append(np.where(renders[k][1][..., None], g * renders[k][0], 0.0))
    if png is not None:
        strip = np.concatenate([np.clip(r, 0, 255) for r in row], axis=1).astype(np.uint8)
        cv2.imwrite(str(png), strip)
    return fig


def keyframe_view(run: Path, index: int | None = None):
    """(camera, T_world_cam, image, lit mask, keyframe id) of a keyframe (default: the middle)."""
    from engine.types import CameraModel
    from texture import run as trun

    views = trun.load_views(run)
    i = len(views.images) // 2 if index is None else index
    cam = CameraModel(K=views.K, D=np.zeros(5), width=views.width, height=views.height)
    return cam, views.T_world_image[i], views.images[i], views.valid, views.ids[i]
