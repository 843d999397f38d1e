"""`endofuse texture RUN_DIR`: texture the surface of a saved run and write RUN_DIR/textured/.

Stages: load -> surface (TSDF mesh or Poisson of the fused points) -> view scoring and selection
-> colour correction and seam levelling (texture/color.py) -> charts and atlas bake -> export.

Lengths are the run's (keyframes/cameras.json "unit"): metres, or the arbitrary unit of a
monocular run without a known scale (engine/units.py), where the texel density is then per scene
unit and the exported OBJ/PLY headers say so.
"""

from __future__ import annotations

import json
import logging
import shutil
import time
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d

from engine import units
from engine.config import Config
from engine.errors import InputError
from engine.io.atomic import write_text
from engine.run_dir import TEXTURE_FIGURES, RunDir
from texture import atlas as atlas_mod
from texture import export, surface
from texture import views as views_mod
from texture.render import model_border_jump

log = logging.getLogger(__name__)

SURFACES = ("tsdf", "poisson")


def length_unit(run_dir: Path) -> str:
    """The length unit of a run directory's geometry, from keyframes/cameras.json.

    Args:
        run_dir: a run directory written by `endofuse run`.

    Returns:
        units.METRES, or units.ARBITRARY for a monocular run without a known scale.
    """
    return RunDir(run_dir).length_unit()


def load_views(run_dir: Path) -> views_mod.Views:
    """Read RUN_DIR/keyframes/cameras.json and the keyframe images.

    Args:
        run_dir: a run directory written by `endofuse run`.

    Returns:
        The Views (poses T_world_image, in metres for a metric run).
    """
    rd = RunDir(run_dir)
    cams = rd.read_cameras()
    if not cams.keyframes:
        raise InputError("the run has no keyframes to texture from", path=rd.cameras)
    images = rd.read_keyframe_images(cams)
    poses = []
    for kf in cams.keyframes:
        T = kf.T_world_image.copy()
        T[:3, 3] *= cams.metres_per_unit
        poses.append(T)
    return views_mod.make_views(images, cams.K, poses, [kf.id for kf in cams.keyframes])


def load_surface(
    run_dir: Path, kind: str, centers: np.ndarray, poisson_depth: int = 9
) -> surface.Surface:
    """The surface to texture: RUN_DIR/mesh.ply, or a Poisson surface of RUN_DIR/points.ply.

    Args:
        run_dir: the run directory. kind: "tsdf" or "poisson".
        centers: (V, 3) keyframe camera centres (normals are oriented towards them).
        poisson_depth: octree depth of the Poisson solve.

    Returns:
        The checked, cleaned surface.
    """
    run_dir = Path(run_dir)
    if kind == "tsdf":
        path = RunDir(run_dir).mesh
        if not path.is_file():
            raise InputError("no TSDF mesh: expected mesh.ply from `endofuse run`", path=path)
        m = o3d.io.read_triangle_mesh(str(path))
        s = surface.from_open3d(m)
        return surface.clean(surface.check_surface(s, path=path))
    if kind == "poisson":
        path = RunDir(run_dir).points
        if not path.is_file():
            raise InputError("no fused points: expected points.ply from `endofuse run`", path=path)
        pcd = o3d.io.read_point_cloud(str(path))
        pts = np.asarray(pcd.points)
        if len(pts) < 10:
            raise InputError(f"{len(pts)} fused points; Poisson needs at least 10", path=path)
        cols = (np.asarray(pcd.colors) * 255).astype(np.uint8) if pcd.has_colors() else None
        normals = surface.orient_normals(pts, centers)
        s = surface.poisson_surface(pts, normals, cols, depth=poisson_depth)
        return surface.check_surface(s, path=path)
    raise InputError(f"unknown surface {kind!r}; expected one of {', '.join(SURFACES)}")


def _keep_faces(
    s: surface.Surface, faces: np.ndarray, keep: np.ndarray
) -> tuple[surface.Surface, np.ndarray]:
    """The surface with only the kept faces (of `faces`, its oriented faces) and the vertices
    they use: (surface, its oriented faces renumbered)."""
    used = np.zeros(len(s.vertices), bool)
    used[faces[keep].ravel()] = True
    new_index = np.cumsum(used) - 1
    colors = None if s.vertex_colors is None else s.vertex_colors[used]
    kept = surface.Surface(s.vertices[used], new_index[s.faces[keep]], colors)
    return kept, new_index[faces[keep]]


def _region_colors(labels: np.ndarray) -> np.ndarray:
    """(F, 3) uint8 RGB: a distinct colour per chosen view (grey where none)."""
    # One colour per label value, then a lookup (cvtColor's SIMD body and scalar tail round
    # differently, so converting per face would give one view two colours).
    n = int(labels.max()) + 1 if len(labels) else 0
    hues = (np.arange(max(n, 1)) * 47 % 180).astype(np.uint8)
    hsv = np.stack([hues, np.full_like(hues, 200), np.full_like(hues, 230)], axis=1)
    lut = np.concatenate([cv2.cvtColor(hsv[None], cv2.COLOR_HSV2RGB)[0], [[128, 128, 128]]])
    return lut[np.where(labels >= 0, labels, len(lut) - 1)].astype(np.uint8)


def _log_textured(sink: object, name: str, v: np.ndarray, at, pages: list[np.ndarray]) -> None:
    """Log a baked model to the sink: one mesh per atlas page (wedge vertices, v-down uv)."""
    uv = np.stack([at.wedge_uv[:, 0], 1.0 - at.wedge_uv[:, 1]], axis=1)
    for k, page in enumerate(pages):
        tris = at.wedge_faces[at.atlas_index == k]
        sink.on_texture(
            name=name if len(pages) == 1 else f"{name}/page_{k}",
            vertices=v[at.vmap],
            triangles=tris,
            texcoords=uv,
            texture=page,
        )


def main(
    run_dir: str | Path,
    config: Config | None = None,
    sink: object | None = None,
    **settings: object,
) -> Path:
    """Texture the surface of a run and write RUN_DIR/textured/ (with the resolved config.toml).

    Args:
        run_dir: a run directory of `endofuse run` (keyframes/, mesh.ply, points.ply).
        config: the configuration; its [texture] section (engine.config.TextureConfig) is this
            stage's settings (None: the defaults).
        sink: optional observer with on_texture(**kw) (e.g. the Rerun sink): it gets the regions
            mesh coloured by chosen view (name "regions"), the gain fields (images
            "gain/<keyframe id>"), the baked model before and after correction (names
            "before_correction", "after_correction") and the GLB (path).
        settings: TextureConfig fields over the config's, e.g. faces=20000, albedo=True:
            surface: "tsdf" (the run's mesh) or "poisson" (Poisson of the fused points).
            faces: decimate to at most this many faces (None: keep).
            texel_mm: texels per millimetre of surface (None: the median resolution of the
                chosen images on the surface); a run of arbitrary scale has no millimetres: it
                refuses it. texels_per_unit: texels per unit of the run's length (a metre, or
                the arbitrary unit of a monocular run); instead of texel_mm.
            color_correction: run the colour correction and seam levelling of texture/color.py.
            seam_blend: with colour correction and albedo, Poisson-blend a strip of
                seam_strip_texels texels along the region borders in the atlas (local seam
                levelling, texture/atlas.bake).
            albedo: for a light that moves with the camera (an endoscope's tip light): estimate
                the surface's albedo, i.e. flatten the light (fall-off, vignetting, incidence)
                with texture/color.py's tip-light model, one view per face, seam levelling. Off
                (the default): the model looks like the video (photoreal) under any light:
                every texel is the score-weighted mean of the views that see its face
                (view_blend_power), after the colour correction's gains without a light model.
                Measured (bench_texture_real, bench_texture): the blend matches held-out real
                frames better than the vertex colours; the albedo estimate flattens the scope
                light on the synthetic recording but matches real frames far worse (the real
                frames carry the light).
            poisson_depth, chart_method ("projection" or "xatlas", texture/atlas.py),
            max_atlas (largest atlas side), padding, smoothness, min_region_faces, scoring:
            see TextureConfig.

    Returns:
        The textured/ folder.
    """
    config = (config or Config()).with_overrides({"texture": settings})
    tc = config.texture
    run_dir = Path(run_dir)
    rd = RunDir(run_dir).require()
    out = rd.textured
    secs: dict[str, float] = {}
    t0 = time.perf_counter()

    def lap(name: str) -> None:
        nonlocal t0
        t1 = time.perf_counter()
        secs[name] = round(t1 - t0, 3)
        t0 = t1

    # Load the keyframes and the surface.
    views = load_views(run_dir)
    unit = length_unit(run_dir)
    if tc.texel_mm is not None and tc.texels_per_unit is not None:
        raise InputError("give texels per mm or texels per unit, not both", path=run_dir)
    if tc.texel_mm is not None and unit != units.METRES:
        raise InputError(
            f"texels per mm need a metric run; this one has an {units.ARBITRARY_NOTE}: give "
            "texels per unit (--texels-per-unit) instead",
            path=run_dir,
        )
    lap("load_views")
    s = load_surface(run_dir, tc.surface, views.centers, tc.poisson_depth)
    if tc.faces is not None:
        s = surface.decimate(s, tc.faces)
    v, f = s.vertices, views_mod.orient_faces(s.vertices, s.faces, views.centers)
    lap("surface")
    # Score the views; drop the faces no view sees from the front unoccluded (fusion artefacts
    # behind the observed surface); choose a view per face.
    samples = views_mod.score_views(v, f, views, tc.scoring)
    n_hidden = 0
    hidden = views_mod.hidden_faces(samples, len(f))
    if hidden.all():
        raise InputError(
            f"none of the {len(f)} faces of the surface faces a keyframe unoccluded: expected "
            "keyframe poses in the surface's world frame",
            path=rd.cameras,
        )
    if hidden.any():
        n_hidden = int(hidden.sum())
        log.info("%d of %d faces face no keyframe unoccluded: removed", n_hidden, len(f))
        s, f = _keep_faces(s, f, ~hidden)
        v = s.vertices
        samples = views_mod.keep_faces(samples, ~hidden)
    pairs, edges = views_mod.face_adjacency(f)
    labels = views_mod.select_views(
        samples, len(f), pairs, smoothness=tc.smoothness, min_region_faces=tc.min_region_faces
    )
    lap("view_selection")
    reg = _region_colors(labels)
    fv = np.repeat(np.arange(len(f)), 3)
    if sink is not None:
        # Regions coloured by the chosen view (faces unshared so each has its own colour).
        sink.on_texture(
            name="regions", vertices=v[f.ravel()], triangles=np.arange(3 * len(f)).reshape(-1, 3),
            vertex_colors=reg[fv],
        )  # fmt: skip
    # Colour correction and seam levelling.
    jump_before = views_mod.border_color_jump(v, f, labels, views, pairs_edges=(pairs, edges))
    offsets, gains, jump_after = None, None, None
    bake_views = views
    color_correction, albedo = tc.color_correction, tc.albedo
    if color_correction and len(views.images) < 2:
        log.warning("one keyframe: no other view to correct colours against; correction skipped")
        color_correction = False
    if color_correction:
        from texture import color

        gains = color.correct_colors(samples, labels, views, light="tip" if albedo else None)
        bake_views = views_mod.apply_gains(views, gains)
        # Seam levelling evens out the borders of one-view regions; a blend has none.
        offsets = color.level_seams(v, f, labels, bake_views) if albedo else None
        jump_after = views_mod.border_color_jump(
            v, f, labels, bake_views, offsets, pairs_edges=(pairs, edges)
        )
    lap("color_correction")
    # Charts and bake.
    ppm = atlas_mod.pixels_per_metre(v, f, labels, views)
    # Texels per unit of length (per metre for a metric run).
    texels_per_m = (
        tc.texel_mm * 1000.0
        if tc.texel_mm is not None
        else tc.texels_per_unit
        if tc.texels_per_unit is not None
        else float(np.nanmedian(ppm))
        if np.isfinite(ppm).any()
        else 10000.0
    )
    at = atlas_mod.make_atlas(
        v,
        f,
        labels,
        views,
        texels_per_m,
        max_size=tc.max_atlas,
        padding=tc.padding,
        method=tc.chart_method,
    )
    lap("atlas")
    strip = tc.seam_strip_texels if color_correction and tc.seam_blend and albedo else 0.0
    vw = None if albedo else views_mod.blend_weights(samples, len(f), tc.view_blend_power)
    images = atlas_mod.bake(
        v,
        f,
        labels,
        at,
        bake_views,
        offsets,
        s.vertex_colors,
        pad_px=tc.padding,
        seam_strip=strip,
        view_weights=vw,
    )
    lap("bake")
    if sink is not None:
        # Gain fields, and the model before (an extra bake) and after the colour correction.
        if gains is not None:
            from texture import color

            fields = color.gain_fields(gains)
            sink.on_texture(images={f"gain/{views.ids[i]:06d}": g for i, g in enumerate(fields)})
            raw = atlas_mod.bake(
                v, f, labels, at, views, None, s.vertex_colors, pad_px=tc.padding, view_weights=vw
            )
            _log_textured(sink, "before_correction", v, at, raw)
        _log_textured(
            sink, "after_correction" if gains is not None else "before_correction", v, at, images
        )
        lap("rerun")
    # Export.
    # Written into a fresh folder swapped in whole at the end: no file of an earlier texturing
    # is left beside these, and that one stays until this one is complete.
    part = rd.textured.with_name(".textured.partial")
    shutil.rmtree(part, ignore_errors=True)
    part.mkdir()
    written = export.write_obj(part, v, f, at, images, unit=unit)
    glb = export.write_glb(part / "model.glb", v, f, at, images)
    rgb = export.vertex_colors_from_atlas(len(v), f, at, images)
    export.write_vertex_ply(part / "model_vertex_colors.ply", v, f, rgb, unit=unit)
    export.write_vertex_ply(
        part / "regions.ply", v[f.ravel()], np.arange(3 * len(f)).reshape(-1, 3), reg[fv], unit=unit
    )
    lap("export")
    n_views = len(views.images)
    share = np.bincount(labels[labels >= 0], minlength=n_views) / max(len(f), 1)
    # Densities per mm of a metric run, per scene unit of an arbitrary-scale one.
    per, to_per = ("mm", 1e-3) if unit == units.METRES else ("unit", 1.0)
    px = float(np.nanmedian(ppm)) * to_per if np.isfinite(ppm).any() else None
    figures = {
        "unit": unit,
        "scale": "metric" if unit == units.METRES else units.ARBITRARY_NOTE,
        "surface": tc.surface,
        "faces": int(len(f)),
        "vertices": int(len(v)),
        "keyframes": n_views,
        "charts": at.n_charts,
        "atlases": at.n_atlases,
        "atlas_size": [at.width, at.height],
        f"texels_per_{per}": round(at.texels_per_m * to_per, 4),
        f"image_px_per_{per}_median": None if px is None else round(px, 4),
        "faces_without_view": int((labels < 0).sum()),
        "faces_hidden_removed": n_hidden,
        "regions": int(len(np.unique(views_mod.label_regions(labels, pairs)[0]))),
        "share_of_faces_per_view": {
            str(views.ids[i]): round(float(share[i]), 5) for i in range(n_views)
        },
        "color_correction": bool(color_correction),
        "albedo": bool(albedo),
        "view_blend_power": None if albedo else tc.view_blend_power,
        "border_color_jump_before": round(jump_before, 3),
        "border_color_jump_after": None if jump_after is None else round(jump_after, 3),
        "seam_blend_texels": strip,
        "border_color_jump_model": round(
            model_border_jump(v, f, labels, at.uv, images, at.atlas_index), 3
        ),
        "seconds": secs,
        "seconds_total": round(sum(secs.values()), 3),
        "files": [p.name for p in written]
        + [glb.name, "model_vertex_colors.ply", "regions.ply", "config.toml"],
    }
    write_text(part / TEXTURE_FIGURES, json.dumps(figures, indent=1) + "\n")
    write_text(part / "config.toml", config.to_toml())
    _swap_in(part, out)
    log.info(
        "textured %d faces from %d views in %.1f s -> %s",
        len(f),
        n_views,
        figures["seconds_total"],
        out,
    )
    if sink is not None:
        sink.on_texture(path=out / glb.name)
    return out


def _swap_in(new: Path, out: Path) -> None:
    """Replace the folder `out` by `new` (two renames; the old one is removed after)."""
    old = out.with_name(out.name + ".old")
    shutil.rmtree(old, ignore_errors=True)
    if out.exists():
        out.rename(old)
    new.rename(out)
    shutil.rmtree(old, ignore_errors=True)
