"""Multi-view fringe projection (issue 17) against its published targets, on simulated rigs.

Every rig is calibrated FROM ITS CALIBRATION CAPTURES, as a user does (`endofuse calibrate fringe
CALIB --out RIG`), never from the simulator's truth; the truth only scores the scans. Per rig:
- a flat plane scanned with K = 2..5 rays (`--max-rays K`): plane-fit standard deviation beside
  the Cramer-Rao-style bound of the simulated noise (engine.eval.fringe.depth_bound), and the
  share of the flat region (seen by every camera) measured with K rays;
- the translation stage: six planes 100 um apart, the five steps at nine points;
- the two-step specimen (0.68 and 2.57 mm): step heights, merged and branch coverage of the
  visible surfaces (lit by the projector and seen by at least one camera, from the truth);
- the ramp: the depth range in range (RMS error at most 2x the range image's in-focus noise)
  merged against the best branch;
- gross outliers (over 50 um off the true surface, its walls included) on every specimen, the
  component board's coverage;
- speed: decoding and reconstructing one 4-camera capture, and OpenCV structured_light
  GrayCodePattern and SinusoidalPattern decoding of the same frames (bench/fringe_peer.py).

Generated captures are cached under bench/.cache/fringe, keyed by the rig, the specimen and the
source of the simulator and pattern code, so a re-run only decodes and reconstructs.

Run: python -m bench.bench_fringe [out_dir] [--rigs default:0,default:1]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from engine.config import FringeConfig
from engine.eval import fringe as ev
from engine.geometry.fitting import fit_plane, robust_sigma

log = logging.getLogger(__name__)

ROOT = Path(__file__).resolve().parents[1]
CACHE = Path(os.environ.get("ENDOFUSE_FRINGE_CACHE", ROOT / "bench" / ".cache" / "fringe"))
UM = 1e-6
RIGS = (("default", 0), ("default", 1))
KS = (2, 3, 4, 5)
OUTLIER_M = 50 * UM
ERODE_PX = 3  # region edges left out of the flat and level regions (projector pixels)
STAGE_WINDOW = 5  # half width of the window a stage point's height is averaged over (pixels)
RAMP_BIN_M = 50 * UM
# `calibrate fringe` settings: 3 pose / ray-field rounds (the default 10 take 150 s each on this
# loaded machine; the camera ray RMS moved from 0.71-0.89 to 0.45-0.78 um from round 1 to 2).
CALIB = {"iterations": 3}
KINDS = ("plane", "stage", "two_step", "ramp", "components", "coin")
BOUND_POINTS = 20000  # flat-region points the bound's RMS is taken over
TARGETS = {
    "plane_std_um_5_rays": "<= 1.0, strictly smaller with each added ray",
    "plane_coverage_pct": ">= 90 for every K",
    "stage_step_mean_error_um": "<= 0.5",
    "stage_step_std_um": "<= 0.6",
    "two_step_error_um": "<= 2",
    "two_step_merged_coverage_pct": ">= 95, every branch less",
    "ramp_range_ratio": ">= 2.5",
    "outliers_pct": "<= 1 on every specimen",
    "components_merged_coverage_pct": ">= 97, above every branch",
    "decode_and_reconstruct_s": "<= 2",
}
PUBLISHED = {
    "plane_std_um": [1.83, 1.38, 1.02, 0.95],
    "stage_step_std_um": "< 0.6",
    "ramp_range_mm": "about 1 (one branch) to about 2.5 (merged)",
}
_CODE = ("frontends/sources/sim/fringe.py", "engine/active/fringe/capture.py")  # make captures
_CALIB_CODE = _CODE + (
    "engine/active/fringe/calibrate.py",
    "engine/active/fringe/raymodel.py",
    "engine/active/fringe/decode.py",
    "frontends/fringe_rig_io.py",
)


def _key(*parts: object, code: tuple[str, ...] = _CODE) -> str:
    """A cache key from the parameters and the source of the code that makes the files."""
    h = hashlib.sha1(repr(parts).encode())
    for f in code:
        p = ROOT / f
        h.update(p.read_bytes() if p.is_file() else b"-")
    return h.hexdigest()[:12]


def _cached(folder: Path, make) -> Path:
    """folder, made by make(tmp) into a temp folder renamed into place (a crash leaves none)."""
    if folder.is_dir():
        return folder
    tmp = folder.with_name(folder.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    make(tmp)
    tmp.rename(folder)
    return folder


def calibrated_rig(fs, rig_true, name: str, seed: int):
    """The rig calibrated from its simulated calibration captures by `endofuse calibrate fringe`
    (the calibration folder and the rig cached); returns (FringeRig, calibration seconds, the
    key of the calibration code that made it)."""
    from frontends.fringe_rig_io import read_rig

    calib_key = _key(name, seed)
    calib = _cached(
        CACHE / f"{name}-calib-{calib_key}",
        lambda d: fs.write_calibration(rig_true, d / "CALIB", seed=seed),
    )
    # Keyed on the captures and the settings; the calibration code's hash is recorded beside.
    base = CACHE / f"{name}-{_key(name, seed, calib_key, CALIB, code=())}"
    t0 = time.perf_counter()
    seconds = None

    def make(d: Path) -> None:
        nonlocal seconds
        exe = Path(sys.executable).with_name("endofuse")
        conf = d / "calib.toml"
        conf.write_text("".join(f"[fringe.calib]\n{k} = {v}\n" for k, v in CALIB.items()))
        cmd = [str(exe), "calibrate", "fringe", str(calib / "CALIB"), "--out", str(d / "rig")]
        cmd += ["--config", str(conf)]
        r = subprocess.run(cmd, capture_output=True, text=True)
        if r.returncode:
            raise RuntimeError(f"calibrate fringe failed: {r.stderr.strip()[-400:]}")
        seconds = round(time.perf_counter() - t0, 1)
        (d / "seconds").write_text(str(seconds))
        (d / "code").write_text(_key(code=_CALIB_CODE))

    rig_dir = _cached(base.with_name(base.name + "-rig"), make)
    if seconds is None:
        seconds = float((rig_dir / "seconds").read_text())
    return read_rig(rig_dir / "rig"), seconds, (rig_dir / "code").read_text()


def scan_folder(fs, rig_true, name: str, specimen, tag: str, seed: int) -> Path:
    """The capture folder of one specimen on one rig (cached)."""
    folder = CACHE / f"{name}-{tag}-{_key(name, tag, seed)}"
    return _cached(folder, lambda d: fs.write_scan(rig_true, specimen, d / "CAPTURE", seed=seed))


def decode_all(capture, cfg: FringeConfig) -> list:
    """Every camera of a capture decoded."""
    from engine.active.fringe.decode import decode

    return [
        decode(capture.spec, im, cfg.decode, sat)
        for im, sat in zip(capture.images, capture.saturated, strict=True)
    ]


def first_hit(height, origins: np.ndarray, dirs: np.ndarray, z_lo: float, z_hi: float, dz: float):
    """z of each ray's first hit on a height field (rays along +z from above z_lo), NaN where it
    misses: marched in steps of dz from z_lo to z_hi, then bisected."""
    o, d = origins, dirs / dirs[:, 2:]

    def f(z):  # > 0 once the ray is inside the material (deeper than the surface)
        x = o[:, 0] + (z - o[:, 2]) * d[:, 0]
        y = o[:, 1] + (z - o[:, 2]) * d[:, 1]
        with np.errstate(invalid="ignore"):
            return z - height(x, y)

    n = len(o)
    lo = np.full(n, np.nan)
    hi = np.full(n, np.nan)
    prev = np.full(n, z_lo)
    open_ = np.ones(n, bool)
    for z in np.arange(z_lo + dz, z_hi + dz, dz):
        fz = f(np.full(n, z))
        hit = open_ & (fz >= 0)
        lo[hit], hi[hit] = prev[hit], z
        open_ &= ~hit
        prev[:] = z
        if not open_.any():
            break
    ok = np.isfinite(lo)
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        inside = f(np.where(ok, mid, 0.0)) >= 0
        hi = np.where(ok & inside, mid, hi)
        lo = np.where(ok & ~inside, mid, lo)
    return np.where(ok, hi, np.nan)


def truth(fs, rig_true, specimen, pw: int, ph: int, cam_sizes) -> dict:
    """The true surface on the projector grid: z per projector pixel, the world points, and per
    camera whether it sees each point (inside its image, not hidden by the specimen)."""
    gx, gy = np.meshgrid(np.arange(pw, dtype=float), np.arange(ph, dtype=float))
    o, d = fs.true_projector_rays(rig_true, gx.ravel(), gy.ravel())
    o, d = np.asarray(o, float), np.asarray(d, float)
    z_lo, z_hi = specimen.z_range[0] - 50 * UM, specimen.z_range[1] + 50 * UM
    z = first_hit(specimen.height, o, d, z_lo, z_hi, min(specimen.step, 20 * UM))
    X = o + ((z - o[:, 2]) / d[:, 2])[:, None] * d
    seen = []
    for i, (w, h) in enumerate(cam_sizes):
        fin = np.isfinite(z)
        vis = np.zeros(len(z), bool)

        px = rig_true.cameras[i].pixels(X[fin])  # the true optics' exact inverse
        inside = (px >= -0.5).all(axis=1) & (px[:, 0] <= w - 0.5) & (px[:, 1] <= h - 0.5)
        idx = np.flatnonzero(fin)[inside]
        _, dc = fs.true_camera_rays(rig_true, i, px[inside, 0], px[inside, 1])
        dc = dc / dc[:, 2:]
        # Back along the camera ray towards the rig: hidden where the ray runs inside material.
        hidden = np.zeros(len(idx), bool)
        for t in np.arange(20 * UM, max(z[idx].max() - z_lo, 0) + 20 * UM, 20 * UM):
            q = X[idx] - t * dc
            with np.errstate(invalid="ignore"):
                hidden |= (q[:, 2] > specimen.height(q[:, 0], q[:, 1]) + 2 * UM) & (q[:, 2] >= z_lo)
        vis[idx[~hidden]] = True
        seen.append(vis.reshape(ph, pw))
    return {"z": z.reshape(ph, pw), "points": X.reshape(ph, pw, 3), "seen": np.stack(seen)}


def _cfg(cfg: FringeConfig, **scan) -> object:
    return cfg.scan.model_copy(update=scan)


def _bilinear(img: np.ndarray, px: np.ndarray) -> np.ndarray:
    """img at sub-pixel (u, v) (NaN outside or where px is NaN)."""
    h, w = img.shape
    out = np.full(len(px), np.nan)
    ok = np.isfinite(px).all(axis=1)
    u, v = px[ok, 0].clip(0, w - 1.001), px[ok, 1].clip(0, h - 1.001)
    u0, v0 = u.astype(int), v.astype(int)
    a, b = u - u0, v - v0
    out[ok] = (
        img[v0, u0] * (1 - a) * (1 - b)
        + img[v0, u0 + 1] * a * (1 - b)
        + img[v0 + 1, u0] * (1 - a) * b
        + img[v0 + 1, u0 + 1] * a * b
    )
    return out


def _finest(spec) -> dict[str, tuple[float, int]]:
    """axis -> (finest phase period, its step count) of a capture's sequence."""
    out: dict[str, tuple[float, int]] = {}
    for f in spec.frames:
        if f.kind == "phase" and (f.axis not in out or f.period < out[f.axis][0]):
            out[f.axis] = (float(f.period), int(f.steps))
    return out


def bound(rig, decoded, spec, points, proj_xy, sigma_i: float) -> dict[int, float]:
    """RMS over the points of the depth bound with K rays (ev.depth_bound) at noise sigma_i,
    each camera's modulation B read at its pixel of the point."""
    px = np.stack([ev.pixel_of(c.rays, points, c.width, c.height) for c in rig.cameras], axis=1)
    B = np.stack([_bilinear(d.modulation, px[:, i]) for i, d in enumerate(decoded)], axis=1)
    sig = {a: ev.source_noise(sigma_i, n, B, p) for a, (p, n) in _finest(spec).items()}
    out = {}
    for k in KS:
        b = ev.depth_bound(
            rig.projector.rays, [c.rays for c in rig.cameras], points, proj_xy, px, sig, k
        )
        out[k] = float(np.sqrt(np.nanmean(b**2))) if np.isfinite(b).any() else float("nan")
    return out


def _region_points(res, region: np.ndarray, n_rays: int | None = None):
    """The result's points whose projector pixel lies in region (and with n_rays rays)."""
    xy = res.proj_xy
    sel = region[xy[:, 1], xy[:, 0]]
    if n_rays is not None:
        sel &= res.n_rays == n_rays
    return res.points[sel], sel


def plane_case(rig, decoded, spec, tr, cfg, sigma_i) -> dict:
    """Plane-fit spread and coverage of the flat region with K = 2..5 rays, and the bound."""
    from scipy import ndimage

    from engine.active.fringe.reconstruct import reconstruct

    region = tr["seen"].all(axis=0) & np.isfinite(tr["z"])
    region = ndimage.binary_erosion(region, iterations=ERODE_PX)
    out = {"flat_region_px": int(region.sum()), "k": {}}
    res5 = None
    for k in KS:
        if k - 1 > len(rig.cameras):
            continue
        res = reconstruct(rig, decoded, _cfg(cfg, max_rays=k))
        P, _ = _region_points(res, region, k)
        n_region = int(region.sum())
        anyk = _region_points(res, region)[0]
        fit = fit_plane(P) if len(P) >= 3 else None
        r = fit.distance(P) if fit else np.array([])
        out["k"][k] = {
            "std_um": round(float(np.std(r)) / UM, 4) if fit else None,
            "robust_std_um": round(robust_sigma(r) / UM, 4) if fit else None,
            "coverage_k_rays_pct": round(100 * len(P) / n_region, 2),
            "coverage_pct": round(100 * len(anyk) / n_region, 2),
            "points": int(len(P)),
        }
        res5 = res
    P, sel = _region_points(res5, region)
    every = max(1, len(P) // BOUND_POINTS)  # an RMS over a regular subset is enough
    b = bound(rig, decoded, spec, P[::every], res5.proj_xy[sel][::every], sigma_i)
    for k, v in b.items():
        if k in out["k"]:
            out["k"][k]["bound_um"] = round(v / UM, 4)
    stds = [out["k"][k]["std_um"] for k in KS if k in out["k"]]
    out["strictly_decreasing"] = None not in stds and all(
        a > b for a, b in zip(stds, stds[1:], strict=False)
    )
    return out


def _window_mean(img: np.ndarray, x: int, y: int, r: int) -> float:
    w = img[max(y - r, 0) : y + r + 1, max(x - r, 0) : x + r + 1]
    return float(np.nanmean(w)) if np.isfinite(w).sum() >= 0.5 * w.size else float("nan")


def stage_case(ranges: list[np.ndarray], truths: list[dict]) -> dict:
    """The stage's steps at nine points (a 3x3 grid over the region measured in every position):
    each step's mean and spread over the points, and its true size."""
    region = np.logical_and.reduce([np.isfinite(r) for r in ranges])
    if not region.any():
        return {"points_px": [], "steps": [], "worst_mean_error_um": None, "worst_std_um": None}
    ys, xs = np.nonzero(region)
    gx = np.percentile(xs, [20, 50, 80]).astype(int)
    gy = np.percentile(ys, [20, 50, 80]).astype(int)
    pts = [(x, y) for y in gy for x in gx]
    z = np.array([[_window_mean(r, x, y, STAGE_WINDOW) for x, y in pts] for r in ranges])
    zt = np.array([[_window_mean(t["z"], x, y, STAGE_WINDOW) for x, y in pts] for t in truths])
    steps, true = np.abs(np.diff(z, axis=0)), np.abs(np.diff(zt, axis=0))
    out = []
    for s, t in zip(steps, true, strict=True):
        out.append(
            {
                "true_um": round(float(np.mean(t)) / UM, 4),
                "mean_um": round(float(np.nanmean(s)) / UM, 4),
                "std_um": round(float(np.nanstd(s, ddof=1)) / UM, 4),
                "mean_error_um": round(float(np.nanmean(s - t)) / UM, 4),
                "points": int(np.isfinite(s).sum()),
            }
        )
    return {
        "points_px": [list(map(int, p)) for p in pts],
        "steps": out,
        "worst_mean_error_um": max(abs(s["mean_error_um"]) for s in out),
        "worst_std_um": max(s["std_um"] for s in out),
    }


def _levels(z: np.ndarray, min_share: float = 0.02) -> list[float]:
    """The distinct heights of a stepped specimen (levels holding min_share of its pixels),
    farthest (the base) first."""
    v = np.round(z[np.isfinite(z)] / UM).astype(np.int64)
    vals, counts = np.unique(v, return_counts=True)
    keep = vals[counts >= min_share * len(v)]
    return sorted((float(k) * UM for k in keep), reverse=True)


def coverage_case(res, tr) -> dict:
    """Merged and per-branch coverage of the visible surface (lit by the projector and seen by
    at least one camera)."""
    vis = tr["seen"].any(axis=0) & np.isfinite(tr["z"])
    return {
        "visible_px": int(vis.sum()),
        "merged_pct": round(ev.coverage(res.range_image, vis), 2),
        "branches_pct": {
            f"cam{i}": round(ev.coverage(r, vis), 2) for i, r in res.branch_range.items()
        },
    }


def two_step_case(res, tr) -> dict:
    """Both step heights against the truth, and the coverage of the visible surfaces."""
    lv = _levels(tr["z"])
    lab = ev.level_labels(tr["z"], lv, tol=2 * UM, erode=ERODE_PX)
    xy = res.proj_xy
    got = ev.step_heights(res.points, lab[xy[:, 1], xy[:, 0]])
    true = [abs(v - lv[0]) for v in lv[1:]]
    return {
        "levels_mm": [round(v * 1e3, 4) for v in lv],
        "true_mm": [round(t * 1e3, 4) for t in true],
        "measured_mm": [round(g * 1e3, 5) for g in got],
        "error_um": [round((g - t) / UM, 3) for g, t in zip(got, true, strict=True)],
        "coverage": coverage_case(res, tr),
    }


def ramp_case(res, tr) -> dict:
    """Depth range in range of the merged range image against each branch's."""
    zt = np.where(tr["seen"].any(axis=0), tr["z"], np.nan)
    merged = ev.depth_range(zt, res.range_image, RAMP_BIN_M)
    branches = {f"cam{i}": ev.depth_range(zt, r, RAMP_BIN_M) for i, r in res.branch_range.items()}
    best = max(b["range_m"] for b in branches.values())

    def short(r):
        return {k: r[k] for k in ("range_m", "noise_m", "from_m", "to_m")}

    # One threshold for all: 2x the worst branch's in-focus noise.
    common = max(b["noise_m"] for b in branches.values())
    merged_c = ev.depth_range(zt, res.range_image, RAMP_BIN_M, noise=common)
    best_c = max(
        ev.depth_range(zt, r, RAMP_BIN_M, noise=common)["range_m"]
        for r in res.branch_range.values()
    )
    return {
        "true_z_span_mm": round(float(np.nanmax(zt) - np.nanmin(zt)) * 1e3, 3),
        "common_noise": {
            "noise_m": common,
            "merged_m": merged_c["range_m"],
            "best_branch_m": best_c,
            "ratio": round(merged_c["range_m"] / best_c, 3) if best_c > 0 else None,
        },
        "merged": short(merged),
        "branches": {k: short(v) for k, v in branches.items()},
        "ratio": round(merged["range_m"] / best, 3) if best > 0 else None,
        "bins_merged": merged["bins"],
        "bins_branches": {k: v["bins"] for k, v in branches.items()},
    }


def plot_ramp(ramp: dict, path: Path) -> None:
    """RMS error against true height on the ramp, merged and per branch (a PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.5), dpi=100)
    curves = {"merged": ramp["bins_merged"], **ramp["bins_branches"]}
    for name, bins in curves.items():
        b = np.array([x for x in bins if x[2] >= 0.5])  # measured on half the bin at least
        if len(b):
            ax.plot(-b[:, 0] * 1e3, b[:, 1] / UM, "k-" if name == "merged" else "-", label=name)
    ax.set_xlabel("height above z = 0 (mm, towards the rig)")
    ax.set_ylabel("RMS error (um)")
    ax.set_ylim(0, 12)
    ax.set_title("ramp: depth error by height, merged and each branch")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def outliers(res, specimen) -> dict:
    off = ev.off_surface(res.points, specimen.height, OUTLIER_M)
    return {
        "points": int(len(off)),
        "over_50um": int(off.sum()),
        "pct": round(100 * float(off.mean()), 4) if len(off) else None,
    }


def speed(rig, capture, cfg, repeats: int = 3) -> dict:
    """Decoding + reconstruction of one 4-camera capture (median of repeats), and the OpenCV
    structured_light peers on the same frames."""
    from engine.active.fringe.reconstruct import reconstruct

    dec_s, rec_s, cpu_s = [], [], []
    for _ in range(repeats):
        c0, t0 = time.process_time(), time.perf_counter()
        decoded = decode_all(capture, cfg)
        t1 = time.perf_counter()
        reconstruct(rig, decoded, cfg.scan)
        t2 = time.perf_counter()
        dec_s.append(t1 - t0)
        rec_s.append(t2 - t1)
        cpu_s.append(time.process_time() - c0)
    out = {
        "cameras": len(capture.images),
        "frames": len(capture.spec.frames),
        "image_size": list(capture.images[0].shape[1:][::-1]),
        "decode_s": round(float(np.median(dec_s)), 3),
        "reconstruct_s": round(float(np.median(rec_s)), 3),
        "decode_and_reconstruct_s": round(float(np.median(np.add(dec_s, rec_s))), 3),
        # CPU seconds of this process (all its threads): less sensitive to other jobs.
        "decode_and_reconstruct_cpu_s": round(float(np.median(cpu_s)), 3),
        "load_average_1min": round(os.getloadavg()[0], 2),
    }
    try:
        from bench import fringe_peer

        out["opencv"] = peer = fringe_peer.main(capture)
        g = peer.get("graycode", {})
        if "getProjPixel_us_per_pixel" in g:  # at its per-pixel rate over every camera pixel
            n = len(capture.images) * capture.images[0][0].size
            g["getProjPixel_all_pixels_s_extrapolated"] = round(
                g["getProjPixel_us_per_pixel"] * 1e-6 * n, 2
            )
    except ImportError as e:
        out["opencv"] = {"skipped": f"bench/fringe_peer.py not available: {e}"}
    return out


def rig_case(fs, variant: str, seed: int, cfg: FringeConfig, kinds=KINDS) -> dict:
    """Every figure of the specimens `kinds` on one simulated rig."""
    from engine.active.fringe.reconstruct import reconstruct
    from frontends.fringe_io import read_capture

    name = f"{variant}-s{seed}"
    rig_true = fs.make_rig(seed=seed, variant=variant)
    rig, calib_s, calib_code = calibrated_rig(fs, rig_true, name, seed)
    sigma_i = rig_true.noise / 255.0  # grey levels at 8 bit, as a fraction of full scale
    out: dict = {
        "rig": name,
        "noise_grey_levels_8bit": rig_true.noise,
        "bit_depth": rig_true.bit_depth,
        "calibration": {
            "seconds": calib_s,
            "config": CALIB,
            "code_key": calib_code,  # _key of the calibration code that made the rig
            "residuals_um": rig.residuals_um,
        },
        "specimens": {},
    }
    pw, ph = rig.projector.width, rig.projector.height

    def scan(specimen, tag):
        folder = scan_folder(fs, rig_true, name, specimen, tag, seed)
        cap = read_capture(folder / "CAPTURE")
        dec = decode_all(cap, cfg)
        sizes = [(im.shape[2], im.shape[1]) for im in cap.images]
        tf = folder / "truth.npz"  # beside the contract folder, never inside it
        if not tf.is_file():
            tr = truth(fs, rig_true, specimen, pw, ph, sizes)
            np.savez_compressed(folder / "truth.tmp.npz", **tr)
            (folder / "truth.tmp.npz").rename(tf)
        with np.load(tf) as f:
            return cap, dec, {k: f[k] for k in f.files}

    # Plane with K rays, and the speed on its capture: at the middle of the cameras' focus
    # heights, where every camera sees its fringes (placing the specimen, not calibrating).
    z_mid = float(np.mean([c.focus_z for c in rig_true.cameras]))
    plane = fs.specimens("plane", centre=rig_true.centre, z=z_mid)
    cap, dec, tr = scan(plane, f"plane_z{z_mid / UM:.0f}um")
    out["plane"] = plane_case(rig, dec, cap.spec, tr, cfg, sigma_i)
    res = reconstruct(rig, dec, cfg.scan)
    out["specimens"]["plane"] = {"outliers": outliers(res, plane), **coverage_case(res, tr)}
    out["speed"] = speed(rig, cap, cfg)
    # Translation stage.
    ranges, truths, off = [], [], []
    stage = fs.specimens("stage", centre=rig_true.centre) if "stage" in kinds else []
    for i, sp in enumerate(stage):
        _, dec, tr = scan(sp, f"stage{i}")
        res = reconstruct(rig, dec, cfg.scan)
        ranges.append(res.range_image)
        truths.append(tr)
        off.append(outliers(res, sp))
    if stage:
        out["stage"] = stage_case(ranges, truths)
        out["specimens"]["stage"] = {
            "outliers": {
                "points": sum(o["points"] for o in off),
                "over_50um": sum(o["over_50um"] for o in off),
                "pct": round(
                    100 * sum(o["over_50um"] for o in off) / sum(o["points"] for o in off), 4
                ),
            }
        }
    # Two-step, ramp, components, coin.
    for kind, fn in (
        ("two_step", two_step_case),
        ("ramp", ramp_case),
        ("components", lambda r, t: coverage_case(r, t)),
        ("coin", lambda r, t: coverage_case(r, t)),
    ):
        if kind not in kinds:
            continue
        sp = fs.specimens(kind, centre=rig_true.centre)
        _, dec, tr = scan(sp, kind)
        res = reconstruct(rig, dec, cfg.scan)
        out[kind] = fn(res, tr)
        out["specimens"][kind] = {"outliers": outliers(res, sp)}
    return out


def summary(rigs: dict) -> dict:
    """The targets' figures per rig (the rigs that ran each case)."""

    def each(case: str, fn) -> dict:
        return {n: fn(x[case]) for n, x in rigs.items() if case in x}

    return {
        "plane_std_um": each("plane", lambda p: [p["k"][k]["std_um"] for k in KS]),
        "plane_bound_um": each("plane", lambda p: [p["k"][k].get("bound_um") for k in KS]),
        "plane_strictly_decreasing": each("plane", lambda p: p["strictly_decreasing"]),
        "plane_coverage_k_rays_pct_min": each(
            "plane", lambda p: min(p["k"][k]["coverage_k_rays_pct"] for k in KS)
        ),
        "stage_worst_mean_error_um": each("stage", lambda s: s["worst_mean_error_um"]),
        "stage_worst_std_um": each("stage", lambda s: s["worst_std_um"]),
        "two_step_error_um": each("two_step", lambda t: t["error_um"]),
        "two_step_coverage_merged_best_branch_pct": each(
            "two_step",
            lambda t: [t["coverage"]["merged_pct"], max(t["coverage"]["branches_pct"].values())],
        ),
        "ramp_range_merged_best_branch_mm": each(
            "ramp",
            lambda r: [
                round(r["merged"]["range_m"] * 1e3, 3),
                round(max(b["range_m"] for b in r["branches"].values()) * 1e3, 3),
            ],
        ),
        "ramp_range_ratio": each("ramp", lambda r: r["ratio"]),
        # One error threshold for merged and branches alike (2x the worst branch's in-focus
        # noise): the merged image mixes cameras of different noise, so "its own in-focus noise"
        # is its best camera's, and the own-noise ratio above understates its range.
        "ramp_range_common_merged_best_branch_mm": each(
            "ramp",
            lambda r: [
                round(r["common_noise"]["merged_m"] * 1e3, 3),
                round(r["common_noise"]["best_branch_m"] * 1e3, 3),
            ],
        ),
        "ramp_range_common_ratio": each("ramp", lambda r: r["common_noise"]["ratio"]),
        "outliers_pct_max": each(
            "specimens", lambda sp: max(s["outliers"]["pct"] or 0 for s in sp.values())
        ),
        "components_coverage_merged_best_branch_pct": each(
            "components", lambda c: [c["merged_pct"], max(c["branches_pct"].values())]
        ),
        "decode_and_reconstruct_s": each("speed", lambda s: s["decode_and_reconstruct_s"]),
        "decode_and_reconstruct_cpu_s": each("speed", lambda s: s["decode_and_reconstruct_cpu_s"]),
    }


def main(out_dir: Path | None = None, rigs=RIGS, kinds=KINDS) -> dict:
    """Run every case on every rig, write bench/results/bench_fringe.json, print the summary."""
    from frontends.sources.sim import fringe as fs

    out_dir = Path(out_dir) if out_dir else Path(__file__).resolve().parent / "results"
    out_dir.mkdir(parents=True, exist_ok=True)
    CACHE.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    cfg = FringeConfig()
    per = {}
    for variant, seed, *own in rigs:  # (variant, seed[, its own kinds])
        per[f"{variant}-s{seed}"] = rig_case(fs, variant, seed, cfg, own[0] if own else kinds)
    result = {
        "targets": TARGETS,
        "published": PUBLISHED,
        "config": json.loads(cfg.model_dump_json()),
        "summary": summary(per),
        "rigs": per,
        "seconds": round(time.perf_counter() - t0, 1),
    }
    (out_dir / "bench_fringe.json").write_text(json.dumps(result, indent=2, default=float))
    for name, r in per.items():
        if "ramp" in r:
            plot_ramp(r["ramp"], out_dir / f"bench_fringe_ramp_{name}.png")
    for k, v in result["summary"].items():
        print(f"{k:40s} {v}")
    return result


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out_dir", nargs="?", type=Path)
    ap.add_argument(
        "--rigs",
        default=",".join(f"{v}:{s}" for v, s in RIGS),
        help="variant:seed[:kind+kind..],... of the simulated rigs (own kinds: a subset)",
    )
    ap.add_argument("--specimens", default=",".join(KINDS), help="a subset of " + ",".join(KINDS))
    a = ap.parse_args()
    main(
        a.out_dir,
        tuple(
            (q[0], int(q[1]), *([tuple(q[2].split("+"))] if len(q) > 2 else []))
            for q in (p.split(":") for p in a.rigs.split(","))
        ),
        tuple(a.specimens.split(",")),
    )
