"""`endofuse scan dots` (points from one dot image, or a burst of a still scene) and
`endofuse fit plane|planes|cylinder`.

scan dots writes DIR/points.ply (metres, camera frame) and DIR/report.json (dots found, matched,
rejected by reason, ray-gap statistics in metres).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import cv2
import numpy as np
import typer

from engine.active.creases import refit_planes
from engine.active.dots import REJECTION_REASONS, average_frames, burst_refine, spots
from engine.active.dots import scan as scan_image
from engine.config import Config, FitConfig
from engine.errors import EndofuseError, InputError
from engine.geometry import fitting
from engine.io.atomic import write_text
from engine.io.ply import write_ply
from frontends.rig_io import load_rig

app = typer.Typer(help="Active-stereo scans.", no_args_is_help=True)
fit_app = typer.Typer(help="Fit shapes to a point cloud (PLY, metres).", no_args_is_help=True)


def _fail(e: EndofuseError) -> None:
    typer.echo(f"endofuse: error: {e}", err=True)
    raise typer.Exit(2)


@app.callback()
def _scan() -> None:
    """Active-stereo scans."""


@fit_app.callback()
def _fit() -> None:
    """Fit shapes to a point cloud."""


@app.command()
def dots(
    images: Annotated[
        list[Path],
        typer.Argument(
            help="camera image of the projected dots; several: a burst of one still scene, "
            "averaged before the dots are found (noise falls as 1/sqrt(frames))"
        ),
    ],
    rig: Annotated[Path, typer.Option(help="RIG.yaml from `calibrate projector`")],
    out: Annotated[Path, typer.Option(help="output folder")],
    rerun: Annotated[
        Path | None,
        typer.Option(help="also log dots, epipolar lines, matches, rays, points to FILE.rrd"),
    ] = None,
    config: Annotated[
        Path | None,
        typer.Option(help="TOML config: its dots section (extract, match, refine)"),
    ] = None,
) -> None:
    """Reconstruct the dots of one image or burst: DIR/points.ply, DIR/report.json and
    DIR/config.toml (the resolved config; [dots.refine] as used for this burst)."""
    image = images[0]
    try:
        cfg = Config.load(config)
        r = load_rig(rig)
        frames = []
        for path in images:
            f = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
            if f is None:
                raise InputError("cannot read image", path=path)
            frames.append(f)
        img = frames[0] if len(frames) == 1 else average_frames(frames, [str(p) for p in images])
        try:
            # A burst's second pass is stricter (burst_refine); the config's own values stay.
            refine = burst_refine(len(frames), cfg.dots.refine)
            det, m, irregular = scan_image(
                img, r, extract=cfg.dots.extract, match=cfg.dots.match, refine=refine
            )
        except EndofuseError as e:
            raise type(e)(e.message, path=image) from e
        out.mkdir(parents=True, exist_ok=True)
        ok = m.matched
        sp = spots(r, m)
        comments = ["unit metres", "frame camera"]
        extra = {"creased": m.creased[ok]}
        if sp is not None:  # the spots, for `fit planes` to leave out those cut by a crease
            comments += [
                "projector_centre_m " + " ".join(f"{v:.9g}" for v in sp.origin),
                f"spot_cone_rad {sp.cone:.9g}",
                f"spot_sigma_px {m.spot_sigma_px:.9g}",
                f"window_sigma_px {cfg.dots.extract.window_sigma:.9g}",
            ]
            extra |= {f"spot_d{a}": sp.directions[:, k] for k, a in enumerate("xyz")}
            # Each point's projector dot and observed centre, for `fit planes --rig` to refit
            # with the dots whose spot falls across a crease.
            extra |= {"dot": m.proj_index[ok].astype(np.int32)}
            extra |= {"cam_u": m.cam_uv[ok, 0], "cam_v": m.cam_uv[ok, 1]}
        write_ply(out / "points.ply", m.points[ok], comments=tuple(comments), extra=extra)
        summary = m.summary()
        report = {
            "image": str(image),
            "frames": len(frames),
            "images": [str(p) for p in images],
            "rig": str(rig),
            "unit": "m",
            "dots_found": len(det.uv),
            "irregular_blobs": int(irregular.sum()),
            "matched": summary["matched"],
            "rejected": summary["rejected"] + int(irregular.sum()),
            "rejected_by_reason": {k: summary[k] for k in REJECTION_REASONS},
            # Groups of matches the epipolar lines could not tell from a grid-step shift.
            "ambiguous_groups": summary["ambiguous groups"],
            "ray_gap_m": summary["gap_m"],
            "spot_sigma_px": m.spot_sigma_px,
        }
        write_text(out / "report.json", json.dumps(report, indent=2))
        used = cfg.with_overrides({"dots": {"refine": refine.model_dump()}})
        write_text(out / "config.toml", used.to_toml())
    except EndofuseError as e:
        _fail(e)
    if rerun is not None:
        from frontends.rerun_dots import log_scan  # rerun is a heavy import

        shown = np.clip(np.rint(img), 0, 255).astype(np.uint8)  # a burst's mean, as 8 bits
        if log_scan(rerun, shown, r, det, m, irregular):
            typer.echo(f"rerun recording -> {rerun}")
        else:
            typer.echo(f"endofuse: warning: could not write the rerun recording {rerun}", err=True)
    typer.echo(
        f"{len(det.uv)} dots, {summary['matched']} matched, {report['rejected']} rejected"
        f" -> {out / 'points.ply'}"
    )


def _read_points(path: Path) -> tuple[np.ndarray, dict[str, np.ndarray], list[str]]:
    """A PLY point cloud: its points (metres), its per-vertex properties and header comments
    (a binary cloud as `scan dots` writes is read directly, any other through open3d)."""
    if not path.is_file():
        raise InputError("point cloud not found", path=path)
    props, comments = _read_props(path)
    if {"x", "y", "z"} <= props.keys():
        pts = np.column_stack([props[a] for a in "xyz"]).astype(np.float64)
    else:
        import open3d as o3d  # heavy import, only for other kinds of PLY

        pts = np.asarray(o3d.io.read_point_cloud(str(path)).points)
    if len(pts) == 0:
        raise InputError("no points in the file (expected a PLY point cloud)", path=path)
    return pts, props, comments


_PLY_TYPES = {"float": "<f4", "double": "<f8", "uchar": "u1", "int": "<i4", "uint": "<u4"}


def _read_props(path: Path) -> tuple[dict[str, np.ndarray], list[str]]:
    """The per-vertex properties and the header comments of a binary PLY point cloud (as
    `scan dots` writes); no properties for another kind of PLY."""
    with open(path, "rb") as fh:
        head = []
        while (line := fh.readline()) and line.strip() != b"end_header":
            head.append(line.decode("ascii", "replace").split())
        body = fh.read()
    comments = [" ".join(h[1:]) for h in head if h[:1] == ["comment"]]
    props = [h for h in head if h[:1] == ["property"]]
    counts = [h for h in head if h[:2] == ["element", "vertex"] and len(h) == 3]
    if (
        ["format", "binary_little_endian", "1.0"] not in head
        or any(h[1] not in _PLY_TYPES for h in props)
        or len(counts) != 1
    ):
        return {}, comments  # ascii, a list property (faces) or an unknown type
    n = int(counts[0][2])
    dtype = np.dtype([(h[2], _PLY_TYPES[h[1]]) for h in props])
    if len(body) < n * dtype.itemsize:
        raise InputError("truncated PLY vertex data", path=path)
    rec = np.frombuffer(body, dtype, count=n)
    return {name: rec[name] for name in dtype.names}, comments


def _spots(props: dict[str, np.ndarray], head: dict[str, str]) -> fitting.Spots | None:
    """The projector spots a scan's PLY carries (None if it has none); head: its header
    comments as key -> value."""
    if (
        not {"spot_dx", "spot_dy", "spot_dz"} <= props.keys()
        or not {
            "projector_centre_m",
            "spot_cone_rad",
        }
        <= head.keys()
    ):
        return None
    d = np.stack([props[f"spot_d{a}"] for a in "xyz"], axis=1).astype(float)
    o = np.array(head["projector_centre_m"].split(), float)
    return fitting.Spots(o, d, float(head["spot_cone_rad"]))


def _mm(text: str, want: int, option: str, expected: str) -> np.ndarray:
    """The `want` numbers of an option given in mm ('X Y Z', commas allowed), in metres;
    `expected` describes them in the error."""
    try:
        v = np.array([float(x) for x in text.replace(",", " ").split()])
    except ValueError:
        v = np.zeros(0)
    if v.size != want:
        raise InputError(f"{option} {text!r}: expected {expected} (mm)")
    return v * 1e-3


ThreshOpt = Annotated[float | None, typer.Option(help="inlier distance, mm", show_default="0.3")]
ConfigOpt = Annotated[
    Path | None, typer.Option(help="TOML config: its fit section (options given override it)")
]


def _fit_config(config: Path | None, **given: object) -> FitConfig:
    """The [fit] section of the config file (None: defaults) with the options given over it."""
    return Config.load(config, overrides={"fit": given}).fit


BoxOpt = Annotated[
    str | None,
    typer.Option(
        help="fit only the points inside this box: 'XMIN XMAX YMIN YMAX ZMIN ZMAX' in mm, in the "
        "points' frame (a scan's camera frame), e.g. to pick one of two touching cylinders"
    ),
]


def _cloud(path: Path, box: str | None) -> tuple[np.ndarray, dict[str, np.ndarray], dict]:
    """The points of a PLY (metres), their per-vertex properties, both cut to the box (mm) when
    given, and its header comments as key -> value."""
    P, props, comments = _read_points(path)
    head = dict(c.split(" ", 1) for c in comments if " " in c)
    if box is None:
        return P, props, head
    b = _mm(box, 6, "--box", "six numbers XMIN XMAX YMIN YMAX ZMIN ZMAX").reshape(3, 2)
    inside = np.all((P >= b[:, 0]) & (P <= b[:, 1]), axis=1)
    if not inside.any():
        raise InputError(f"no points inside the box {box} mm", path=path)
    return P[inside], {k: v[inside] for k, v in props.items()}, head


def _creased(props: dict[str, np.ndarray], creased: bool) -> np.ndarray | None:
    """The points' `creased` flags, if asked and present."""
    return props["creased"] > 0 if creased and "creased" in props else None


def _points(
    path: Path, box: str | None, creased: bool
) -> tuple[np.ndarray, np.ndarray | None, fitting.Spots | None]:
    """The points of a PLY (metres), their `creased` flags (if asked and present) and their
    projector spots (if present), cut to the box (mm) when given."""
    P, props, head = _cloud(path, box)
    return P, _creased(props, creased), _spots(props, head)


def _crease_inputs(path: Path, props: dict[str, np.ndarray], head: dict, rig: Path) -> tuple:
    """What `refit_planes` needs besides the planes and points, from the rig file and the dots
    and observed centres a `scan dots` PLY records (its properties and header comments, as
    `_cloud` gives them): (rig, projector dots, camera centres, spot sigma, window sigma)."""
    need = {"dot", "cam_u", "cam_v"}
    if not need <= props.keys() or not {"spot_sigma_px", "window_sigma_px"} <= head.keys():
        raise InputError(
            "--rig needs a PLY from `scan dots` that records each point's dot and centre "
            "(properties dot, cam_u, cam_v; comments spot_sigma_px, window_sigma_px)",
            path=path,
        )
    pi = props["dot"].astype(np.int64)
    uv = np.column_stack([props["cam_u"], props["cam_v"]]).astype(float)
    r = load_rig(rig)
    if pi.size and (pi.min() < 0 or pi.max() >= len(r.dots)):
        raise InputError(f"the PLY's dots run to {pi.max()}; the rig has {len(r.dots)}", path=rig)
    return r, pi, uv, float(head["spot_sigma_px"]), float(head["window_sigma_px"])


ExcludeOpt = Annotated[
    bool | None,
    typer.Option(
        help="leave out points flagged `creased` by `scan dots` (spots cut by an edge or a "
        "crease; used only when the PLY has the flag)",
        show_default="planes no, cylinder yes",
    ),
]


@fit_app.command()
def plane(
    points: Annotated[Path, typer.Argument(help="POINTS.ply (metres)")],
    threshold: ThreshOpt = None,
    box: BoxOpt = None,
    config: ConfigOpt = None,
) -> None:
    """Fit one plane (RANSAC, then least squares)."""
    try:
        threshold = _fit_config(config, threshold_mm=threshold).threshold_mm
        f = fitting.ransac_plane(_points(points, box, False)[0], threshold * 1e-3)
    except EndofuseError as e:
        _fail(e)
    typer.echo(
        f"plane: normal {np.round(f.normal, 5).tolist()} distance {f.d * 1e3:.4f} mm "
        f"rms {f.rms * 1e3:.4f} mm inliers {int(f.inliers.sum())}/{len(f.inliers)}"
    )


@fit_app.command()
def planes(
    points: Annotated[Path, typer.Argument(help="POINTS.ply (metres)")],
    count: Annotated[int | None, typer.Option(help="planes to find", show_default="3")] = None,
    threshold: ThreshOpt = None,
    exclude_creased: ExcludeOpt = None,
    min_points: Annotated[
        int | None, typer.Option(help="smallest plane kept (points)", show_default="15")
    ] = None,
    box: BoxOpt = None,
    spot_test: Annotated[
        bool | None,
        typer.Option(
            help="leave out the points whose projector spot reaches across the line where two "
            "found planes meet (their centres are biased), then refit; needs a PLY from "
            "`scan dots`, which records the spots",
            show_default="on",
        ),
    ] = None,
    rig: Annotated[
        Path | None,
        typer.Option(
            help="RIG.yaml of the scan: refit the planes with the dots whose spot falls across "
            "a crease, by a model of the spot cast onto the found faces (with the spot test; "
            "a PLY from `scan dots`)"
        ),
    ] = None,
    corrected: Annotated[
        Path | None,
        typer.Option(
            help="with --rig, write the points to this PLY with the crease dots' points "
            "re-triangulated from their centres less the bias the model gives them (metres, "
            "camera frame; property crease_corrected)"
        ),
    ] = None,
    config: ConfigOpt = None,
) -> None:
    """Fit several planes; print their angles and the separation of parallel ones."""
    try:
        cfg = Config.load(
            config,
            overrides={
                "fit": {
                    "count": count,
                    "threshold_mm": threshold,
                    "exclude_creased": exclude_creased,
                    "min_points": min_points,
                    "spot_test": spot_test,
                }
            },
        )
        fc = cfg.fit
        count, threshold, min_points, spot_test = (
            fc.count,
            fc.threshold_mm,
            fc.min_points,
            fc.spot_test,
        )
        exclude_creased = bool(fc.exclude_creased)
        if corrected is not None and rig is None:
            raise InputError("--corrected needs --rig (the crease-spot model)")
        P, props, head = _cloud(points, box)
        ex, sp = _creased(props, exclude_creased), _spots(props, head)
        if rig is not None and not (spot_test and sp is not None):
            raise InputError("--rig refits after the spot test: needs it on and a `scan dots` PLY")
        crease_inputs = _crease_inputs(points, props, head, rig) if rig is not None else None
        fits = fitting.fit_planes(
            P,
            count,
            threshold * 1e-3,
            min_points=min_points,
            exclude=ex,
            spots=sp if spot_test else None,
        )
        if len(fits) < 2:
            raise InputError(f"found {len(fits)} plane(s); need 2 or more", path=points)
        if crease_inputs is not None:
            r, pi, uv, sigma, window = crease_inputs
            res = refit_planes(r, fits, P, pi, uv, sigma, window, cfg.dots.crease)
            fits = res.planes
            if corrected is not None:
                write_ply(
                    corrected,
                    res.points,
                    comments=("unit metres", "frame camera"),
                    extra={"crease_corrected": res.crease_dots},
                )
    except EndofuseError as e:
        _fail(e)
    if spot_test:
        typer.echo(
            "spot test: points whose spot crosses a crease left out"
            if sp is not None
            else "spot test: off (the PLY records no projector spots; `scan dots` writes them)"
        )
    if rig is not None:
        typer.echo(
            f"crease spots: planes refitted with {int(res.crease_dots.sum())} dots cut by a crease"
            + (f"; their points corrected in {corrected}" if corrected is not None else "")
        )
    for i, f in enumerate(fits):
        typer.echo(
            f"plane {i}: normal {np.round(f.normal, 5).tolist()} distance "
            f"{f.d * 1e3:.4f} mm rms {f.rms * 1e3:.4f} mm points {int(f.inliers.sum())}"
        )
    for i in range(len(fits)):
        for j in range(i + 1, len(fits)):
            a = fitting.plane_angle(fits[i], fits[j])
            line = f"planes {i}-{j}: angle {a:.3f} deg"
            if fitting.plane_tilt(fits[i], fits[j]) < 10:
                sep = fitting.plane_separation(fits[i], fits[j], P[fits[j].inliers])
                line += f", separation {sep * 1e3:.4f} mm"
                pi, _, sep_c = fitting.fit_parallel_planes(P[fits[i].inliers], P[fits[j].inliers])
                line += f"; common normal: separation {sep_c * 1e3:.4f} mm"
                for k in set(range(len(fits))) - {i, j}:
                    line += f", angle to plane {k} {fitting.plane_angle(pi, fits[k]):.3f} deg"
            typer.echo(line)


CYLINDER_ILL_POSED = 0.1  # a diameter 1-sigma over this fraction of it, or fewer than half the
# points within the threshold: no one cylinder in the points


@fit_app.command()
def cylinder(
    points: Annotated[Path, typer.Argument(help="POINTS.ply (metres)")],
    threshold: ThreshOpt = None,
    exclude_creased: ExcludeOpt = None,
    along_rays: Annotated[
        bool | None,
        typer.Option(
            help="the points are a scan in its camera frame (as `scan dots` writes): residuals "
            "along the viewing rays from the origin, weighted by range^2 (the triangulation "
            "noise; maximum likelihood); --no-along-rays: radial distances, for any point cloud",
            show_default="on",
        ),
    ] = None,
    max_incidence: Annotated[
        float | None,
        typer.Option(
            help="with --along-rays, leave out points whose viewing ray meets the fitted surface "
            "more than this many degrees from its normal (a limb seen edge-on, where a scan's "
            "depth is least certain); 90: keep them",
            show_default=f"{fitting.CYLINDER_MAX_INCIDENCE_DEG:g}",
        ),
    ] = None,
    box: BoxOpt = None,
    config: ConfigOpt = None,
) -> None:
    """Fit one cylinder (diameter with its 1-sigma uncertainty, and axis)."""
    try:
        fc = _fit_config(
            config,
            threshold_mm=threshold,
            exclude_creased=exclude_creased,
            along_rays=along_rays,
            max_incidence_deg=max_incidence,
        )
        threshold, along_rays, max_incidence = (
            fc.threshold_mm,
            fc.along_rays,
            fc.max_incidence_deg,
        )
        exclude_creased = True if fc.exclude_creased is None else fc.exclude_creased
        P, ex, _ = _points(points, box, exclude_creased)
        ml = (
            {
                "origin": np.zeros(3),
                "sigma": np.sum(P**2, axis=1),
                "max_incidence_deg": max_incidence if max_incidence < 90 else None,
            }
            if along_rays
            else {}
        )
        f = fitting.fit_cylinder(P, threshold=threshold * 1e-3, exclude=ex, **ml)
    except EndofuseError as e:
        _fail(e)
    n_in, n = int(f.inliers.sum()), len(f.inliers)
    typer.echo(
        f"cylinder: diameter {f.diameter * 1e3:.4f} +- {f.diameter_std * 1e3:.4f} mm axis "
        f"{np.round(f.axis, 5).tolist()} through {np.round(f.centre * 1e3, 4).tolist()} mm "
        f"rms {f.rms * 1e3:.4f} mm, {n_in} of {n} points"
    )
    if not f.diameter_std < CYLINDER_ILL_POSED * f.diameter or n_in < 0.5 * n:
        typer.echo(
            f"warning: these points do not pin a cylinder down (its diameter's 1-sigma is "
            f"{f.diameter_std * 1e3:.4g} mm; {n_in} of {n} points within {threshold} mm of it): "
            "a patch too flat, or more than one surface; select one cylinder's patch with --box",
            err=True,
        )


def _pick(P: np.ndarray, at: str, radius_mm: float, what: str) -> tuple[np.ndarray, float, int]:
    """The point picked at 'X Y Z' (mm): the nearest point of the cloud, or the centroid of the
    points within radius_mm of it; (point in metres, distance of the nearest point in mm, points
    used)."""
    q = _mm(at, 3, f"--{what}", "three numbers X Y Z")
    d = np.linalg.norm(P - q, axis=1)
    near = d <= radius_mm * 1e-3 if radius_mm > 0 else d == d.min()
    if not near.any():
        raise InputError(
            f"--{what} {at}: no point within {radius_mm} mm (the nearest is {d.min() * 1e3:.3f} mm "
            "away)"
        )
    return P[near].mean(axis=0), float(d.min() * 1e3), int(near.sum())


@fit_app.command()
def distance(
    points: Annotated[Path, typer.Argument(help="POINTS.ply (metres)")],
    a: Annotated[str, typer.Option(help="first pick 'X Y Z' in mm (the points' frame)")],
    b: Annotated[str, typer.Option(help="second pick 'X Y Z' in mm")],
    radius: Annotated[
        float | None,
        typer.Option(
            help="mm: each pick is the centroid of the points within this radius (less noise); "
            "0: the nearest point",
            show_default="0",
        ),
    ] = None,
    config: ConfigOpt = None,
) -> None:
    """The distance between two picked points (each snapped to the cloud)."""
    try:
        radius = _fit_config(config, radius_mm=radius).radius_mm
        P = _points(points, None, False)[0]
        pa, sa, na = _pick(P, a, radius, "a")
        pb, sb, nb = _pick(P, b, radius, "b")
    except EndofuseError as e:
        _fail(e)
    for name, p, snap, n in (("a", pa, sa, na), ("b", pb, sb, nb)):
        typer.echo(
            f"{name}: {np.round(p * 1e3, 4).tolist()} mm ({n} point(s); nearest point "
            f"{snap:.4f} mm from the pick)"
        )
    typer.echo(f"distance {fitting.point_distance(pa, pb) * 1e3:.4f} mm")


if __name__ == "__main__":
    app()
