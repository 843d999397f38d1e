"""Active dot-matrix stereo against the published miniaturised 3-D endoscope figures.

Everything runs on a rig calibrated FROM IMAGES, as `endofuse calibrate camera --stage-z` and
`endofuse calibrate projector` do (engine.calib.calibrate.calibrate_camera on checkerboards at 19.75
and 24.75 mm; engine.active.projector.calibrate_projector on plain screens at 16-46 mm), never on
the simulator's true parameters. Targets: a plane at 15-45 mm (5 mm steps), the step target
(9.2 mm) turned by 0/20/40/60 deg about an axis 43 mm away, two touching cylinders (12.34 and
28.77 mm). Peers timed in the same run: OpenCV SimpleBlobDetector (dot centres) and Open3D
segment_plane (plane fit).

The simulator's beam model is selectable (--beams): the ideal pixel grid through the projector's
distortion (bench_dots.json) or a grating's beams at equal angles or equal direction-cosine
steps (bench_dots_<beams>.json), with the grid turned by --grid-angle degrees.

Run: python -m bench.bench_dots [out_dir] [--beams grid|equal_angle|direction_cosine]
[--grid-angle DEG] [--shots N]
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict, replace
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial import cKDTree

from engine.active.creases import refit_planes
from engine.active.dots import (
    ExtractConfig,
    average_frames,
    burst_refine,
    extract_dots,
    scan,
    spots,
)
from engine.active.projector import calibrate_projector, error_3d, stage_plane
from engine.active.rays import camera_rays, intersect_plane, projector_rays
from engine.calib.calibrate import Board, calibrate_camera, detect_board
from engine.camera import project_distorted
from engine.geometry import fitting
from frontends.sources.sim import dots as ds

MM = 1e-3
SHOTS = 10  # noise seeds of each step rotation and of the cylinders
BURST = 8  # frames of a burst of the still scene (scan dots IMAGES...), averaged before the scan
VISIBLE_DN = 10.0  # 5 read-noise sigmas (Rose's detectability criterion)
VISIBLE_DEFINITION = (
    "visible: the dot's projector ray hits the target first at a point the camera sees inside "
    "the image, with an expected peak level (dot gain x Lambert cos x 1/d^2, before blur) of at "
    f"least {VISIBLE_DN:g} DN = 5 read-noise sigmas; lit_and_seen: the same without the "
    "brightness bound; bright: peak >= 15 DN"
)
PUBLISHED = {
    "plane_depth_error_pct_mean_per_point_max": "< 2",
    "step_angle_deg_range": "90.38-91.22",
    "step_separation_mm_range": "9.01-9.38",
    "cylinder_small_mm": "12.67 +- 0.23 (true 12.34)",
    "cylinder_large_mm": "28.62 +- 0.36 (true 28.77)",
    "cylinder_point_to_surface_pct": "2.7",
    "calib_3d_error_camera_pct": "2.1",
    "calib_3d_error_projector_pct": "2.4",
}


def calibrate(rig: ds.DotRig, noise: ds.DotNoise) -> tuple[object, object, float]:
    """Camera (stage checkerboards) then projector (screens), from rendered images.

    Returns:
        (camera calibration, projector calibration, camera 3-D error as a fraction).
    """
    board = Board(ds.BOARD[0], ds.BOARD[1], ds.SQUARE)
    imgs = [
        ds.render_checkerboard(rig, z, seed=i, noise=noise) for i, z in enumerate(ds.STAGE_Z_CAMERA)
    ]
    dets = [detect_board(im, board) for im in imgs]
    cam = calibrate_camera(
        dets, board, ["board_19.75mm", "board_24.75mm"], stage_z=list(ds.STAGE_Z_CAMERA)
    )
    # Camera 3-D error: corner rays meet the board planes; compare with the board grid.
    est, ref = [], []
    T_cs = np.linalg.inv(cam.T_stage_camera)
    for det, z in zip(dets, ds.STAGE_Z_CAMERA, strict=True):
        n, d = stage_plane(cam.T_stage_camera, z)
        X = intersect_plane(np.zeros(3), camera_rays(cam.camera, det.image_points), n, d)
        Xs = X @ cam.T_stage_camera[:3, :3].T + cam.T_stage_camera[:3, 3]
        grid = ds.board_points(ds.BOARD, ds.SQUARE, z)
        _, i = cKDTree(grid[:, :2]).query(Xs[:, :2])
        est.append(X)
        ref.append(grid[i] @ T_cs[:3, :3].T + T_cs[:3, 3])
    cam_e3 = error_3d(np.concatenate(est), np.concatenate(ref))
    screens = [
        ds.render_screen(rig, z, seed=10 + i, noise=noise).image
        for i, z in enumerate(ds.STAGE_Z_SCREENS)
    ]
    proj = calibrate_projector(
        cam.camera, cam.T_stage_camera, screens, ds.STAGE_Z_SCREENS, ds.DOT_ROWS, ds.DOT_COLS
    )
    return cam, proj, cam_e3


def dot_stats(rig_true: ds.DotRig, target: ds.Target, shot: ds.DotShot, m, irregular) -> dict:
    """Reconstruction coverage and off-surface errors of one scan against the truth."""
    ok = m.matched
    pts = m.points[ok]
    rec = np.zeros(len(shot.dot_xyz), bool)
    rec[m.proj_index[ok]] = True
    lit = shot.dot_visible
    vis = lit & (shot.dot_signal >= VISIBLE_DN)
    strong = lit & (shot.dot_signal >= 15.0)
    off = ds.surface_distance(target, pts)
    # Stricter: the distance to the surface the dot really hit (a point between two surfaces,
    # e.g. a spot cut by an occluding edge, is near the other one but off its own).
    prim = shot.dot_prim[m.proj_index[ok]]
    own = np.full(len(pts), np.inf)
    for k, p in enumerate(target.primitives):
        own[prim == k] = ds.surface_distance(ds.Target("p", (p,)), pts[prim == k])
    crease = m.creased[ok] if m.creased is not None else np.zeros(len(pts), bool)
    # Depth error along each camera ray against the true surface.
    t_true, _, _ = ds.intersect(target.primitives, np.zeros(3), m.cam_rays[ok])
    t_est = np.linalg.norm(pts, axis=1)
    rel = np.abs(t_est - t_true) / t_true
    rel = rel[np.isfinite(rel)]
    return {
        "visible_dots": int(vis.sum()),
        "lit_and_seen_dots": int(lit.sum()),
        "reconstructed_lit_and_seen_pct": round(
            100 * float((rec & lit).sum()) / max(lit.sum(), 1), 2
        ),
        "found": int(len(irregular)),
        "matched": int(ok.sum()),
        "reconstructed_visible_pct": round(100 * float((rec & vis).sum()) / max(vis.sum(), 1), 2),
        "reconstructed_bright_pct": round(
            100 * float((rec & strong).sum()) / max(strong.sum(), 1), 2
        ),
        "max_off_surface_mm": round(float(off.max()) * 1e3, 4) if len(off) else None,
        "over_0.5mm": int(np.sum(off > 0.5 * MM)),
        "max_off_own_surface_mm": round(float(own.max()) * 1e3, 4) if len(own) else None,
        "over_0.5mm_own_surface": int(np.sum(own > 0.5 * MM)),
        "creased_flagged": int(crease.sum()),
        "ambiguous_group_dots": int(m.summary()["ambiguous group"]),
        "over_0.5mm_own_surface_not_creased": int(np.sum((own > 0.5 * MM) & ~crease)),
        "mean_depth_error_pct": round(100 * float(np.mean(rel)), 4) if len(rel) else None,
    }


def off_surface(target: ds.Target, m) -> dict:
    """One scan's matched points against the true surface: how many, the largest distance, how
    many lie over 0.5 mm (the goal's bound) and over 2 mm (a mismatch, not a biased centre)."""
    return _off_points(target, m.points[m.matched])


def _off_points(target: ds.Target, X: np.ndarray) -> dict:
    """`off_surface` of points X."""
    off = ds.surface_distance(target, X)
    return {
        "points": int(len(off)),
        "max_mm": round(float(off.max()) / MM, 4) if len(off) else 0.0,
        "over_0.5mm": int(np.sum(off > 0.5 * MM)),
        "over_2mm": int(np.sum(off > 2 * MM)),
    }


def _pool(shots: list[dict]) -> dict:
    """off_surface figures pooled over shots."""
    return {
        "shots": len(shots),
        "points": sum(o["points"] for o in shots),
        "max_mm": max(o["max_mm"] for o in shots),
        "over_0.5mm": sum(o["over_0.5mm"] for o in shots),
        "over_2mm": sum(o["over_2mm"] for o in shots),
    }


def plane_case(rig_true, rig, z, noise, seed) -> dict:
    """The plane at z: one shot's fit and dot figures, and the same for a burst of BURST frames
    of it (`burst`: its first frame is the shot)."""
    target = ds.plane_target(z)
    shot = ds.render_dots(rig_true, target, noise, seed=seed, frames=BURST)
    out = {"z_mm": round(z / MM, 2)}
    n_true, d_true = target.truth["normal"], target.truth["d"]
    for key, image, refine in (
        ("", shot.image, None),
        ("burst", average_frames(shot.burst), burst_refine(BURST)),
    ):
        _, m, irr = scan(image, rig, refine=refine)
        f = fitting.fit_plane(m.points[m.matched])
        ang = np.degrees(np.arccos(np.clip(abs(f.normal @ n_true), -1, 1)))
        fig = {
            "distance_mm": round(f.d / MM, 4),
            "true_distance_mm": round(d_true / MM, 4),
            "distance_error_pct": round(100 * abs(f.d - d_true) / d_true, 4),
            "normal_error_deg": round(float(ang), 4),
            "rms_mm": round(f.rms / MM, 4),
        }
        fig.update(dot_stats(rig_true, target, shot, m, irr))
        fig["off_surface_shots"] = [off_surface(target, m)]
        if key:
            out[key] = fig
        else:
            out.update(fig)
    return out


def _step_planes(P: np.ndarray, sp: fitting.Spots | None) -> list[fitting.PlaneFit]:
    """The step's three planes from one scan's points. sp: the points' projector spots, whose
    spots cut by the faces' creases are left out (None: all points kept)."""
    return fitting.fit_planes(P, 3, 0.3 * MM, min_points=15, spots=sp)


def _step_fit(P: np.ndarray, fits: list[fitting.PlaneFit]) -> dict:
    """The step's figures from its three planes (`_step_planes`): the angles of the riser to the
    two parallel faces and their separation, each face fitted alone (as published) and the
    parallel pair with one common normal (fitting.fit_parallel_planes)."""
    out: dict = {"planes_found": len(fits)}
    if len(fits) != 3:
        return out
    # Identify the two parallel planes and the riser among the fits.
    par = {(i, j): fitting.plane_tilt(fits[i], fits[j]) for i in range(3) for j in range(i + 1, 3)}
    i, j = min(par, key=par.get)
    A, B, C = fits[i], fits[j], fits[3 - i - j]
    obtuse = [fitting.plane_angle(C, A), fitting.plane_angle(C, B)]
    obtuse = [a if a >= 90 else 180 - a for a in obtuse]  # the obtuse reading, as published
    sep = 0.5 * (
        fitting.plane_separation(A, B, P[B.inliers]) + fitting.plane_separation(B, A, P[A.inliers])
    )
    An, _, sep_c = fitting.fit_parallel_planes(P[A.inliers], P[B.inliers])
    a_c = fitting.plane_angle(C, An)
    out.update(
        {
            "angles_deg": [round(a, 4) for a in obtuse],
            "max_angle_error_deg": round(max(abs(a - 90) for a in obtuse), 4),
            "separation_mm": round(sep / MM, 4),
            "separation_error_mm": round(abs(sep - 9.2 * MM) / MM, 4),
            "common_normal_angle_deg": round(a_c if a_c >= 90 else 180 - a_c, 4),
            "common_normal_separation_mm": round(sep_c / MM, 4),
            "points_per_plane": [int(A.inliers.sum()), int(B.inliers.sum()), int(C.inliers.sum())],
            "riser_points": int(C.inliers.sum()),
        }
    )
    return out


def _crease_fit(rig, m, P: np.ndarray, fits: list[fitting.PlaneFit], target) -> dict:
    """`_step_fit` of the planes refitted with the dots whose spot falls across a crease
    (`refit_planes` of scan m's centres), with the off-surface figures of the points whose
    crease dots are corrected by the model."""
    if len(fits) != 3:
        return _step_fit(P, fits)
    ok = m.matched
    window = ExtractConfig().window_sigma
    r = refit_planes(rig, fits, P, m.proj_index[ok], m.cam_uv[ok], m.spot_sigma_px, window)
    return _step_fit(P, r.planes) | {
        "crease_dots": int(r.crease_dots.sum()),
        "crease_corrected_off_surface": _off_points(target, r.points),
    }


def step_case(rig_true, rig, rot, noise, seed, shots: int = SHOTS) -> dict:
    """One shot's full figures (seed), plus the plane figures of `shots` noise seeds (seed,
    seed + 10, ...): per shot, and the worst angle and separation errors over them; the same
    without leaving out the spots cut by a crease (`without_spot_test`) and with the planes
    refitted to those crease dots (`crease_spots`); the same for a burst of BURST frames of each
    shot (`burst`: its first frame is the shot)."""
    target = ds.step_target(rot)
    out: dict = {"rotation_deg": rot}
    per_shot, per_shot_all, per_shot_crease, offs, burst, burst_offs = [], [], [], [], [], []
    for s in range(seed, seed + 10 * shots, 10):
        shot = ds.render_dots(rig_true, target, noise, seed=s, frames=BURST)
        _, m, irr = scan(shot.image, rig)
        P = m.points[m.matched]
        offs.append(off_surface(target, m))
        fits = _step_planes(P, spots(rig, m))
        fit = _step_fit(P, fits)
        per_shot.append({"seed": s} | fit)
        per_shot_all.append({"seed": s} | _step_fit(P, _step_planes(P, None)))
        per_shot_crease.append({"seed": s} | _crease_fit(rig, m, P, fits, target))
        _, mb, irr_b = scan(average_frames(shot.burst), rig, refine=burst_refine(BURST))
        Pb = mb.points[mb.matched]
        burst.append({"seed": s} | _step_fit(Pb, _step_planes(Pb, spots(rig, mb))))
        burst_offs.append(off_surface(target, mb))
        if s == seed:
            out["burst_reconstructed_visible_pct"] = dot_stats(rig_true, target, shot, mb, irr_b)[
                "reconstructed_visible_pct"
            ]
            vis = shot.dot_visible & (shot.dot_signal >= VISIBLE_DN)
            out["visible_dots_per_plane_ABC"] = [
                int((vis & (shot.dot_prim == k)).sum()) for k in range(3)
            ]
            out.update(fit)
            out.update(dot_stats(rig_true, target, shot, m, irr))
            out["riser_tilt_cramer_rao_deg"] = _riser_bounds(rig_true, noise, target, fits, m)
    out["over_shots"] = _worst(per_shot)
    out["over_shots"]["without_spot_test"] = _worst(per_shot_all)
    out["over_shots"]["crease_spots"] = _worst(per_shot_crease)
    out["per_shot"] = per_shot
    out["per_shot_crease_spots"] = per_shot_crease
    out["crease_corrected_off_surface_shots"] = [
        f["crease_corrected_off_surface"]
        for f in per_shot_crease
        if "crease_corrected_off_surface" in f
    ]
    out["off_surface_shots"] = offs
    out["burst"] = {"frames": BURST, "over_shots": _worst(burst), "per_shot": burst}
    out["burst"]["off_surface_shots"] = burst_offs
    return out


def _riser_bounds(rig_true, noise, target, fits, m) -> dict:
    """The riser tilt's Cramer-Rao bound (degrees) from the riser dots the spot-tested fits
    (`_step_planes` of scan m) keep in this shot, and from every visible riser dot (what a model
    of the spots cut by a crease uses)."""
    n0 = target.truth["planes"][2][0]
    clean = _noise_free(rig_true, noise, target)
    out = {}
    if len(fits) == 3:
        riser = max(fits, key=lambda f: abs(f.normal @ n0))
        kept = m.proj_index[m.matched][riser.inliers]
        out["kept_dots"] = round(_riser_bound(rig_true, noise, target, clean, kept), 4)
    every = np.flatnonzero(
        clean.dot_visible & (clean.dot_prim == 2) & (clean.dot_signal >= VISIBLE_DN)
    )
    out["all_visible_dots"] = round(_riser_bound(rig_true, noise, target, clean, every), 4)
    out["faces_AB_angle_all_visible_dots"] = _face_bounds(rig_true, noise, target, clean)
    return out


def _worst(per_shot: list[dict]) -> dict:
    """The ranges and worst errors of the step figures over shots."""
    ok = [f for f in per_shot if f["planes_found"] == 3]
    worst = {"shots": len(per_shot), "shots_with_3_planes": len(ok)}
    if ok:
        ang = [a for f in ok for a in f["angles_deg"]]
        ang_c = [f["common_normal_angle_deg"] for f in ok]
        sep = [f["separation_mm"] for f in ok]
        sep_c = [f["common_normal_separation_mm"] for f in ok]
        worst.update(
            {
                "angle_range_deg": [min(ang), max(ang)],
                "max_angle_error_deg": round(max(abs(a - 90) for a in ang), 4),
                "separation_range_mm": [min(sep), max(sep)],
                "max_separation_error_mm": round(max(abs(x - 9.2) for x in sep), 4),
                "common_normal_angle_range_deg": [min(ang_c), max(ang_c)],
                "common_normal_max_angle_error_deg": round(max(abs(a - 90) for a in ang_c), 4),
                "common_normal_separation_range_mm": [min(sep_c), max(sep_c)],
                "common_normal_max_separation_error_mm": round(max(abs(x - 9.2) for x in sep_c), 4),
            }
        )
    return worst


def cylinder_case(rig_true, rig, noise, seed, shots: int = SHOTS) -> dict:
    """One shot's full figures (seed), plus each diameter's mean +- std over `shots` noise
    seeds (seed, seed + 1, ...), as the published +- figures are, the mean of the fits' own
    1-sigma diameter uncertainty, and the Cramer-Rao bound of the first shot's diameter."""
    out, burst = _cylinder_shot(rig_true, rig, noise, seed, bound=True)
    shots_ = [(out, burst)] + [
        _cylinder_shot(rig_true, rig, noise, s) for s in range(seed + 1, seed + shots)
    ]
    for key, pick in (("", 0), ("burst_", 1)):
        for name in ("small", "large"):
            vals = [sh[pick][name]["diameter_mm"] for sh in shots_]
            fit_std = [sh[pick][name]["diameter_std_fit_mm"] for sh in shots_]
            d = out[name]
            d[key + "shots"] = shots
            d[key + "diameter_mean_mm"] = round(float(np.mean(vals)), 4)
            d[key + "diameter_std_mm"] = round(float(np.std(vals, ddof=1)), 4)
            d[key + "diameter_std_fit_mean_mm"] = round(float(np.mean(fit_std)), 4)
            d[key + "mean_error_mm"] = round(abs(float(np.mean(vals)) - d["true_mm"]), 4)
            d[key + "max_error_mm"] = round(max(abs(v - d["true_mm"]) for v in vals), 4)
        out[key + "off_surface_shots"] = [sh[pick]["off_surface"] for sh in shots_]
    out.pop("off_surface")
    out["burst_frames"] = BURST
    out["burst_reconstructed_visible_pct"] = burst["reconstructed_visible_pct"]
    return out


def _cylinder_shot(rig_true, rig, noise, seed, bound: bool = False) -> tuple[dict, dict]:
    """The cylinders' figures of one shot (seed) and of a burst of BURST frames of it (its
    first frame is the shot); the Cramer-Rao bounds of the shot's with bound."""
    target = ds.cylinders_target()
    shot = ds.render_dots(rig_true, target, noise, seed=seed, frames=BURST)
    clean = _noise_free(rig_true, noise, target) if bound else None
    single = _cylinder_figures(rig_true, rig, noise, target, shot, shot.image, clean)
    mean = average_frames(shot.burst)
    return single, _cylinder_figures(
        rig_true, rig, noise, target, shot, mean, refine=burst_refine(BURST)
    )


def _cylinder_figures(rig_true, rig, noise, target, shot, image, clean=None, refine=None) -> dict:
    """The cylinders' diameters, fits and coverage from a scan of image (of shot's scene);
    with clean (`_noise_free`), each diameter's Cramer-Rao bound from the dots the fit used."""
    _, m, irr = scan(image, rig, refine=refine)
    P = m.points[m.matched]
    creased = m.creased[m.matched]
    # Split the points by the nearer true cylinder (the user's selection of each patch).
    dist = np.stack([ds.surface_distance(ds.Target("c", (p,)), P) for p in target.primitives])
    lab = np.argmin(dist, axis=0)
    out = {}
    for k, name, true_d in ((0, "small", 12.34), (1, "large", 28.77)):
        # Crease-flagged dots (spots cut by the small cylinder's occluding edge) and limb dots
        # seen over 60 deg from the surface normal are left out, as `endofuse fit cylinder` does
        # by default. The maximum-likelihood fit: residuals along the camera rays, whose
        # triangulation error grows with range squared.
        Q, ex = P[lab == k], creased[lab == k]
        f = fitting.fit_cylinder(
            Q,
            threshold=0.3 * MM,
            exclude=ex,
            origin=np.zeros(3),
            sigma=np.sum(Q**2, axis=1),
            max_incidence_deg=fitting.CYLINDER_MAX_INCIDENCE_DEG,
        )
        pi = m.proj_index[m.matched][lab == k][~ex][f.inliers]
        Q = Q[~ex]
        r = np.abs(f.distance(Q))
        out[name] = {
            "diameter_mm": round(f.diameter / MM, 4),
            "true_mm": true_d,
            "error_mm": round(abs(f.diameter / MM - true_d), 4),
            "diameter_std_fit_mm": round(f.diameter_std / MM, 4),
            "points": int(len(Q)),
            "creased_excluded": int(ex.sum()),
            "point_to_surface_mean_mm": round(float(np.mean(r)) / MM, 4),
            "point_to_surface_pct": round(100 * float(np.mean(r / np.linalg.norm(Q, axis=1))), 4),
            "axis_error_deg": round(
                float(np.degrees(np.arccos(min(1.0, abs(f.axis @ np.array([0, 1.0, 0])))))), 4
            ),
        }
        if clean is not None:
            b = _diameter_bound(rig_true, noise, target, clean, k, pi)
            out[name]["diameter_cramer_rao_std_mm"] = round(b / MM, 4)
    out.update(dot_stats(rig_true, target, shot, m, irr))
    out["off_surface"] = off_surface(target, m)
    return out


def _noise_free(rig_true, noise, target) -> ds.DotShot:
    """The target's dot image without read noise, shot noise or glints (the Cramer-Rao bounds'
    expected image; its dot truth is any shot's)."""
    return ds.render_dots(
        rig_true, target, replace(noise, read_noise=0.0, shot=0.0, glints=0), seed=0
    )


def _centre_information(noise, clean: ds.DotShot, uv) -> np.ndarray:
    """Each dot centre's Fisher information (Nx2x2, per pixel^2) from the noise-free image
    `clean` (`_noise_free`): its gradients over the read + shot + quantisation noise variance in
    a 13x13 window about the dot; its inverse is the smallest covariance any unbiased centre
    estimator reaches (Cramer-Rao)."""
    img = clean.image.astype(float)
    gu, gv = np.gradient(img, axis=1), np.gradient(img, axis=0)
    var = noise.read_noise**2 + noise.shot**2 * img + 1.0 / 12
    info = []
    for u, v in np.rint(uv).astype(int):
        win = (slice(v - 6, v + 7), slice(u - 6, u + 7))
        g = np.stack([gu[win].ravel(), gv[win].ravel()], 1)
        info.append(g.T @ (g / var[win].ravel()[:, None]))
    return np.array(info)


def _bound(rig_true, noise, clean: ds.DotShot, pi, hits, x0, h) -> np.ndarray:
    """Cramer-Rao covariance of a surface's parameters x from the dots pi on it. The dots'
    projector rays are fixed (the grating casts them); a change of the surface moves where each
    ray hits it (hits(x, origins, dirs) -> Nx3), hence that hit's image in the camera, which the
    centre measures with the information of `_centre_information`. (A model that held the
    camera rays fixed instead would put the error along the camera ray, where it is not: on a
    face seen obliquely that under-states the bound by the ratio of the two rays' incidences.)
    h: the finite-difference steps of the parameters."""
    o_p, d_p = projector_rays(rig_true, pi)
    info = _centre_information(noise, clean, clean.dot_uv[pi])

    def image(x):
        return project_distorted(rig_true.camera, hits(x, o_p, d_p))

    J = np.stack([(image(x0 + e) - image(x0 - e)) / (2 * e.sum()) for e in np.diag(h)], 2)
    return np.linalg.inv(np.einsum("nip,nij,njq->pq", J, info, J))


def _tilt_bound(rig_true, noise, plane, t, clean: ds.DotShot, pi) -> float:
    """Cramer-Rao bound (1 sigma, degrees) of a plane's (normal, offset) tilt towards the unit
    vector t (perpendicular to its normal) from these dots (projector indices pi) on it; the
    plane's two tilts and offset are the parameters (`_bound`)."""
    n0, d0 = plane
    s = np.cross(n0, t)

    def hits(x, o, d):
        n = n0 + x[0] * t + x[1] * s
        n /= np.linalg.norm(n)
        return o + ((d0 + x[2] - o @ n) / (d @ n))[:, None] * d

    cov = _bound(rig_true, noise, clean, pi, hits, np.zeros(3), np.full(3, 1e-7))
    return float(np.degrees(np.sqrt(cov[0, 0])))


def _riser_bound(rig_true, noise, target, clean: ds.DotShot, pi) -> float:
    """`_tilt_bound` of the step riser about the vertical rotation axis."""
    n0 = target.truth["planes"][2][0]
    t = np.cross([0.0, 1.0, 0.0], n0)
    return _tilt_bound(rig_true, noise, target.truth["planes"][2], t / np.linalg.norm(t), clean, pi)


def _face_bounds(rig_true, noise, target, clean: ds.DotShot) -> list[float]:
    """`_tilt_bound` of each parallel face's angle to the riser (its tilt towards the riser's
    normal, about their crease) from all its visible dots: the limit of that face fitted alone."""
    nR = target.truth["planes"][2][0]
    out = []
    for k in (0, 1):
        pi = np.flatnonzero(
            clean.dot_visible & (clean.dot_prim == k) & (clean.dot_signal >= VISIBLE_DN)
        )
        if len(pi) < 3:  # no plane from its dots
            out.append(None)
            continue
        out.append(round(_tilt_bound(rig_true, noise, target.truth["planes"][k], nR, clean, pi), 4))
    return out


def _diameter_bound(rig_true, noise, target, clean: ds.DotShot, k, pi) -> float:
    """Cramer-Rao bound (1 sigma, metres) of cylinder k's diameter from these dots (projector
    indices pi) on it; the cylinder's five parameters (axis position across, two tilts, radius)
    are the parameters (`_bound`)."""
    cyl = target.primitives[k]
    e1, e2 = fitting.perpendicular_basis(cyl.axis)

    def hits(x, o, d):
        ax = cyl.axis + x[2] * e1 + x[3] * e2
        c = ds.Cylinder(cyl.centre + x[0] * e1 + x[1] * e2, ax / np.linalg.norm(ax), x[4], 1.0)
        return o + ds.intersect((c,), o, d)[0][:, None] * d

    x0 = np.array([0, 0, 0, 0, cyl.radius])
    cov = _bound(rig_true, noise, clean, pi, hits, x0, np.full(5, 1e-7))
    return float(2 * np.sqrt(cov[4, 4]))


def peers(rig_true, rig, noise) -> dict:
    """Ours against OpenCV SimpleBlobDetector (centres) and Open3D segment_plane (plane)."""
    import open3d as o3d

    shot = ds.render_dots(rig_true, ds.plane_target(30 * MM), noise, seed=99)
    vis = shot.dot_uv[shot.dot_visible]
    t0 = time.perf_counter()
    det = extract_dots(shot.image)
    t_ours = time.perf_counter() - t0
    prm = cv2.SimpleBlobDetector_Params()
    prm.filterByColor, prm.blobColor = True, 255
    prm.minThreshold, prm.thresholdStep = 8, 4
    prm.filterByArea, prm.minArea = True, 3
    prm.filterByCircularity = prm.filterByConvexity = prm.filterByInertia = False
    t0 = time.perf_counter()
    kps = cv2.SimpleBlobDetector_create(prm).detect(shot.image)
    t_cv = time.perf_counter() - t0
    uv_cv = np.array([k.pt for k in kps]).reshape(-1, 2)

    def err(uv):
        d, _ = cKDTree(vis).query(uv)
        d = d[d < 3]
        return {
            "found": int(len(d)),
            "median_px": round(float(np.median(d)), 4),
            "p99_px": round(float(np.percentile(d, 99)), 4),
        }

    _, m, _ = scan(shot.image, rig)
    P = m.points[m.matched]
    t0 = time.perf_counter()
    f = fitting.ransac_plane(P, 0.3 * MM)
    t_fit = time.perf_counter() - t0
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P))
    t0 = time.perf_counter()
    model, _ = pc.segment_plane(0.3 * MM, 3, 500)
    t_o3d = time.perf_counter() - t0
    n_true, d_true = ds.plane_target(30 * MM).truth["normal"], ds.plane_target(30 * MM).truth["d"]
    n_o3d = np.array(model[:3]) / np.linalg.norm(model[:3])
    d_o3d = -model[3] / np.linalg.norm(model[:3])
    if d_o3d < 0:
        n_o3d, d_o3d = -n_o3d, -d_o3d
    return {
        "centres_ours": {**err(det.uv), "ms": round(1e3 * t_ours, 2)},
        "centres_opencv_simpleblob": {**err(uv_cv), "ms": round(1e3 * t_cv, 2)},
        "plane_ours": {
            "distance_error_pct": round(100 * abs(f.d - d_true) / d_true, 4),
            "normal_error_deg": round(
                float(np.degrees(np.arccos(min(1, abs(f.normal @ n_true))))), 4
            ),
            "ms": round(1e3 * t_fit, 2),
        },
        "plane_open3d_segment_plane": {
            "distance_error_pct": round(100 * abs(d_o3d - d_true) / d_true, 4),
            "normal_error_deg": round(float(np.degrees(np.arccos(min(1, abs(n_o3d @ n_true))))), 4),
            "ms": round(1e3 * t_o3d, 2),
        },
    }


def _span(steps: list[dict], key: str, spot_test: bool = True, variant: str = "") -> list[float]:
    """The [min, max] of a step range figure over all rotations' shots (with the plane fits'
    spot test, or without it; or of a variant of the fits, e.g. "crease_spots")."""
    w = [s["over_shots"] if spot_test else s["over_shots"]["without_spot_test"] for s in steps]
    w = [o[variant] for o in w] if variant else w
    got = [o[key] for o in w if key in o]
    return [min(g[0] for g in got), max(g[1] for g in got)] if got else [np.nan, np.nan]


def main(
    out_dir: Path | None = None,
    beams: str = "grid",
    grid_angle: float = ds.GRID_ANGLE_DEG,
    shots: int = SHOTS,
) -> dict:
    """Run the benchmark on the simulator's beam model `beams` with its grid turned by
    grid_angle degrees, `shots` noise seeds per step rotation and for the cylinders; write
    bench/results/bench_dots.json (the ideal grid) or bench_dots_<beams>.json and print the
    table."""
    out_dir = Path(out_dir) if out_dir else Path(__file__).resolve().parent / "results"
    out_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    noise = ds.DotNoise()
    rig_true = ds.default_rig(beams=beams, grid_angle_deg=grid_angle)
    cam, proj, cam_e3 = calibrate(rig_true, noise)
    rig = proj.rig
    planes = [
        plane_case(rig_true, rig, z * MM, noise, 100 + i) for i, z in enumerate(range(15, 50, 5))
    ]
    steps = [
        step_case(rig_true, rig, r, noise, 200 + i, shots) for i, r in enumerate((0, 20, 40, 60))
    ]
    cyl = cylinder_case(rig_true, rig, noise, 300, shots)
    scans = planes + steps + [cyl]
    ours = {
        "plane_distance_error_pct_max": max(p["distance_error_pct"] for p in planes),
        "plane_normal_error_deg_max": max(p["normal_error_deg"] for p in planes),
        "plane_depth_error_pct_mean_per_point_max": max(p["mean_depth_error_pct"] for p in planes),
        # Over every shot of every rotation (5 noise seeds each): each face fitted alone, and
        # the parallel faces with one common normal; the dots whose spot crosses a crease
        # between the found planes left out of the fits (and the same without that test).
        "step_angle_deg_range": _span(steps, "angle_range_deg"),
        "step_separation_mm_range": _span(steps, "separation_range_mm"),
        "step_common_normal_angle_deg_range": _span(steps, "common_normal_angle_range_deg"),
        "step_common_normal_separation_mm_range": _span(steps, "common_normal_separation_range_mm"),
        "step_crease_spots": {
            k: _span(steps, k, variant="crease_spots")
            for k in (
                "angle_range_deg",
                "separation_range_mm",
                "common_normal_angle_range_deg",
                "common_normal_separation_range_mm",
            )
        },
        "step_without_spot_test": {
            k: _span(steps, k, spot_test=False)
            for k in (
                "angle_range_deg",
                "separation_range_mm",
                "common_normal_angle_range_deg",
                "common_normal_separation_range_mm",
            )
        },
        "step_shots_with_3_planes": [
            sum(s["over_shots"]["shots_with_3_planes"] for s in steps),
            sum(s["over_shots"]["shots"] for s in steps),
        ],
        "cylinder_small_mm": cyl["small"]["diameter_mm"],
        "cylinder_large_mm": cyl["large"]["diameter_mm"],
        "cylinder_small_mm_mean_std": [
            cyl["small"]["diameter_mean_mm"],
            cyl["small"]["diameter_std_mm"],
        ],
        "cylinder_large_mm_mean_std": [
            cyl["large"]["diameter_mean_mm"],
            cyl["large"]["diameter_std_mm"],
        ],
        "shots_per_target": shots,
        "burst_frames": BURST,
        "burst_step_common_normal_angle_deg_range": _span(
            [s["burst"] for s in steps], "common_normal_angle_range_deg"
        ),
        "burst_step_common_normal_separation_mm_range": _span(
            [s["burst"] for s in steps], "common_normal_separation_range_mm"
        ),
        "burst_step_angle_deg_range": _span([s["burst"] for s in steps], "angle_range_deg"),
        "burst_step_separation_mm_range": _span([s["burst"] for s in steps], "separation_range_mm"),
        "burst_cylinder_small_mm_mean_std_max_error": [
            cyl["small"][k]
            for k in ("burst_diameter_mean_mm", "burst_diameter_std_mm", "burst_max_error_mm")
        ],
        "burst_cylinder_large_mm_mean_std_max_error": [
            cyl["large"][k]
            for k in ("burst_diameter_mean_mm", "burst_diameter_std_mm", "burst_max_error_mm")
        ],
        "burst_plane_distance_error_pct_max": max(p["burst"]["distance_error_pct"] for p in planes),
        "burst_plane_normal_error_deg_max": max(p["burst"]["normal_error_deg"] for p in planes),
        "burst_off_surface_all_shots": _pool(
            [o for p in planes for o in p["burst"]["off_surface_shots"]]
            + [o for s in steps for o in s["burst"]["off_surface_shots"]]
            + cyl["burst_off_surface_shots"]
        ),
        "burst_reconstructed_visible_pct_min": min(
            [p["burst"]["reconstructed_visible_pct"] for p in planes]
            + [s["burst_reconstructed_visible_pct"] for s in steps + [cyl]]
        ),
        "cylinder_point_to_surface_pct": round(
            0.5 * (cyl["small"]["point_to_surface_pct"] + cyl["large"]["point_to_surface_pct"]), 4
        ),
        "calib_3d_error_camera_pct": round(100 * cam_e3, 4),
        "calib_3d_error_projector_pct": round(100 * proj.error_3d, 4),
        "reconstructed_visible_pct_min": min(s["reconstructed_visible_pct"] for s in scans),
        "reconstructed_bright_pct_min": min(s["reconstructed_bright_pct"] for s in scans),
        "max_off_surface_mm": max(s["max_off_surface_mm"] for s in scans),
        "points_over_0.5mm": sum(s["over_0.5mm"] for s in scans),
        # Every shot of every target (planes 1, step 4 x SHOTS, cylinders SHOTS).
        "off_surface_all_shots": _pool([o for s in scans for o in s["off_surface_shots"]]),
        # The step shots as scanned, and with the crease dots' points corrected by the model.
        "off_surface_step_shots": _pool([o for s in steps for o in s["off_surface_shots"]]),
        "off_surface_step_shots_crease_corrected": _pool(
            [o for s in steps for o in s["crease_corrected_off_surface_shots"]]
        ),
        "ambiguous_group_dots_first_shots": sum(s["ambiguous_group_dots"] for s in scans),
    }
    result = {
        "simulation": {
            "noise": asdict(noise),
            "camera": "768x576, 50 deg, k1 -0.32 k2 0.12",
            "projector": "32x32 dots over 35 deg, 512x512 virtual image, k1 -0.28 "
            f"k2 0.10, grid at {grid_angle:g} deg",
            "beams": beams,
            "grid_angle_deg": grid_angle,
            "baseline_mm": 2.0,
            "dot_gain": "uniform 0.55-1.0",
            "supersampling": 2,
        },
        "calibration": {
            "camera_rms_px": round(cam.rms, 4),
            "camera_fx": round(cam.camera.fx, 3),
            "true_fx": round(rig_true.camera.fx, 3),
            "projector_rms_px": round(proj.rms_px, 4),
            "projector_inverse_camera_rms_px": round(proj.model_rms_px, 4),
            "projector_per_dot_rays": proj.per_dot,
            "projector_residual_scale_px": round(rig.calib_sigma_px, 4),
            "projector_centre_mm": np.round(rig.projector_centre / MM, 4).tolist(),
            "true_projector_centre_mm": np.round(rig_true.projector_centre / MM, 4).tolist(),
            "grid_angle_deg": round(proj.grid_angle_deg, 4),
        },
        "visible_definition": VISIBLE_DEFINITION,
        "published": PUBLISHED,
        "ours": ours,
        "planes": planes,
        "steps": steps,
        "cylinders": cyl,
        "peers": peers(rig_true, rig, noise),
        "seconds": round(time.perf_counter() - t0, 1),
    }
    name = "bench_dots.json" if beams == "grid" else f"bench_dots_{beams}.json"
    (out_dir / name).write_text(json.dumps(result, indent=2, default=float))
    print(f"{'figure':40s} {'published':>28s}  ours")
    for k, v in ours.items():
        print(f"{k:40s} {PUBLISHED.get(k, ''):>28s}  {v}")
    return result


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out_dir", nargs="?", type=Path)
    ap.add_argument("--beams", choices=ds.BEAMS, default="grid")
    ap.add_argument("--grid-angle", type=float, default=ds.GRID_ANGLE_DEG)
    ap.add_argument("--shots", type=int, default=SHOTS, help="noise seeds per step rotation")
    a = ap.parse_args()
    main(a.out_dir, a.beams, a.grid_angle, a.shots)
