"""Calibration validation on the real sets in ../shared/data/calib (and one synthetic stage case).

- OpenCV stereo set (9x6, 25 mm) against its intrinsics.yml (M1, D1, M2, D2) and the mono sample's
  left_intrinsics.yml; the peer is OpenCV's own sample procedure (classic detector,
  cornerSubPix 11x11, calibrateCamera, no outlier rejection), timed in the same run.
- Corner accuracy against the opencv-extra reference corner files (mean / max px).
- Laparoscope stereo set (14x10, 3 mm, 1920x1080) against its authors' calibration: focal
  lengths (within 1 %) and baseline (within 2 %), as `endofuse calibrate stereo` gives them with
  its defaults (mono intrinsics fixed in the stereo step), with `--joint` and with `--fix-k3`.
- da Vinci stereo set (9x6; its reference XML is unreliable): RMS only.
- A synthetic stage (Tsai) case like the dot-matrix endoscope: K, stage pose errors.

Writes bench/results/bench_calibration.json. Run: python -m bench.bench_calibration
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from engine.calib.calibrate import (  # noqa: E402
    Board,
    calibrate_camera,
    calibrate_stereo,
    detect_board,
    render_board,
)
from engine.types import CameraModel  # noqa: E402

DATA = ROOT.parent / "shared" / "data" / "calib"


def _fs(path: Path, key: str) -> np.ndarray:
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    m = fs.getNode(key).mat()
    fs.release()
    return m


def _intr(K: np.ndarray) -> dict:
    return {"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2]}


def _compare(K: np.ndarray, ref: np.ndarray) -> dict:
    return {
        "ours": {k: round(float(v), 3) for k, v in _intr(K).items()},
        "reference": {k: round(float(v), 3) for k, v in _intr(ref).items()},
        "fx_err_pct": round(100 * float(K[0, 0] / ref[0, 0] - 1), 3),
        "fy_err_pct": round(100 * float(K[1, 1] / ref[1, 1] - 1), 3),
        "pp_err_px": round(float(np.hypot(K[0, 2] - ref[0, 2], K[1, 2] - ref[1, 2])), 2),
    }


def _peer_calibrate(files: list[str], pattern: tuple[int, int], square: float) -> dict:
    """OpenCV's calibration sample: classic detector, cornerSubPix 11x11, calibrateCamera."""
    t0 = time.perf_counter()
    obj = np.zeros((pattern[0] * pattern[1], 3), np.float32)
    obj[:, :2] = np.mgrid[: pattern[0], : pattern[1]].T.reshape(-1, 2) * square
    ops, ips, size = [], [], None
    for f in files:
        g = cv2.imread(f, cv2.IMREAD_GRAYSCALE)
        size = g.shape[::-1]
        ok, c = cv2.findChessboardCorners(
            g, pattern, flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
        )
        if ok:
            crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01)
            ips.append(cv2.cornerSubPix(g, c, (11, 11), (-1, -1), crit))
            ops.append(obj)
    rms, K, D, _, _ = cv2.calibrateCamera(ops, ips, size, None, None)
    return {"K": K, "rms": float(rms), "views": len(ips), "seconds": time.perf_counter() - t0}


def opencv_stereo_set() -> dict:
    d = DATA / "opencv-stereo-chessboard"
    board = Board(9, 6, 0.025)
    out: dict = {}
    dets = {}
    for side, key in (("left", "M1"), ("right", "M2")):
        files = sorted(str(f) for f in d.glob(f"{side}[0-9][0-9].jpg"))
        t0 = time.perf_counter()
        dets[side] = [detect_board(cv2.imread(f, cv2.IMREAD_GRAYSCALE), board) for f in files]
        names = [Path(f).name for f in files]
        res = calibrate_camera(dets[side], board, names)
        secs = time.perf_counter() - t0
        # The sample's own model: fixed aspect ratio, no tangential terms, k3 = 0.
        flags = cv2.CALIB_FIX_ASPECT_RATIO | cv2.CALIB_ZERO_TANGENT_DIST | cv2.CALIB_FIX_K3
        res_s = calibrate_camera(dets[side], board, names, flags=flags)
        peer = _peer_calibrate(files, (9, 6), 0.025)
        M = _fs(d / "intrinsics.yml", key)
        out[side] = {
            "default_model": {
                **_compare(res.camera.K, M),
                "rms_px": round(res.rms, 4),
                "views": len(res.names),
                "rejected": list(res.rejected),
                "seconds": round(secs, 2),
            },
            "sample_model": {
                **_compare(res_s.camera.K, M),
                "rms_px": round(res_s.rms, 4),
                "rejected": list(res_s.rejected),
            },
            "peer_opencv_sample": {
                **_compare(peer["K"], M),
                "rms_px": round(peer["rms"], 4),
                "views": peer["views"],
                "seconds": round(peer["seconds"], 2),
            },
        }
        if side == "left":
            L = _fs(d / "left_intrinsics.yml", "camera_matrix")
            out[side]["vs_left_intrinsics_yml"] = _compare(res.camera.K, L)
    names = [f"pair{i:02d}" for i in range(len(dets["left"]))]
    st = calibrate_stereo(dets["left"], dets["right"], board, names)
    out["stereo"] = {
        "rms_px": round(st.rms, 4),
        "baseline_mm": round(st.rig.baseline * 1e3, 3),
        "rejected": list(st.rejected),
        "left": _compare(st.rig.left.K, _fs(d / "intrinsics.yml", "M1")),
        "right": _compare(st.rig.right.K, _fs(d / "intrinsics.yml", "M2")),
    }
    return out


def corner_accuracy() -> dict:
    d = DATA / "opencv-extra-cameracalibration"
    cases = [(f"chess{i}.png", f"chess_corners{i}.dat", "chessboard") for i in range(1, 10)]
    cases += [
        (f"small_chessboard{i}.png", f"small_chessboard{i}.dat", "chessboard") for i in range(1, 4)
    ]
    cases += [
        (f"circles/circles{i}.png", f"circles/circles_corners{i}.dat", "circles")
        for i in (1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 13, 14)
    ]
    cases += [
        (
            f"asymmetric_circles/acircles{i}.png",
            f"asymmetric_circles/acircles_corners{i}.dat",
            "acircles",
        )
        for i in range(1, 10)
    ]
    rows_out = []
    per_kind: dict[str, dict[str, list]] = {}
    for img_name, dat, kind in cases:
        ref = _fs(d / dat, "corners")
        r = ref.reshape(-1, 2).astype(np.float64)
        img = cv2.imread(str(d / img_name), cv2.IMREAD_GRAYSCALE)
        row = {"image": img_name, "points": len(r)}
        methods = (
            {"ours": "auto", "sb": "sb", "classic": "classic"}
            if kind == "chessboard"
            else {"ours": "auto"}
        )
        for label, method in methods.items():
            det = None
            for cols, rows in ((ref.shape[1], ref.shape[0]), (ref.shape[0], ref.shape[1])):
                det = detect_board(img, Board(cols, rows, 1.0, kind=kind), method=method)
                if det is not None:
                    break
            if det is None:
                row[label] = None
                continue
            dist = np.linalg.norm(r[:, None] - det.image_points[None], axis=2).min(axis=1)
            row[label] = {
                "mean_px": round(float(dist.mean()), 4),
                "max_px": round(float(dist.max()), 4),
            }
            per_kind.setdefault(f"{kind}/{label}", {"d": []})["d"].append(dist)
        if kind == "chessboard":
            # Peer: the OpenCV sample's classic detector + cornerSubPix 11x11.
            ok, c = cv2.findChessboardCorners(img, (ref.shape[1], ref.shape[0]))
            if ok:
                crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01)
                c = cv2.cornerSubPix(img, c, (11, 11), (-1, -1), crit).reshape(-1, 2)
                dist = np.linalg.norm(r[:, None] - c[None], axis=2).min(axis=1)
                row["peer_classic_subpix11"] = {
                    "mean_px": round(float(dist.mean()), 4),
                    "max_px": round(float(dist.max()), 4),
                }
                per_kind.setdefault("chessboard/peer", {"d": []})["d"].append(dist)
        rows_out.append(row)
    summary = {
        k: {
            "mean_px": round(float(np.concatenate(v["d"]).mean()), 4),
            "max_px": round(float(np.concatenate(v["d"]).max()), 4),
            "images": len(v["d"]),
        }
        for k, v in per_kind.items()
    }
    return {"summary": summary, "images": rows_out}


def laparoscope() -> dict:
    from frontends.calib_io import load_calibration

    d = DATA / "laparoscope-stereo-chessboard"
    ref = load_calibration(d)
    board = Board(14, 10, 0.003)
    files = sorted((d / "left").glob("*.png"))
    t0 = time.perf_counter()
    left = [detect_board(cv2.imread(str(f), 0), board, max_side=960) for f in files]
    right = [
        detect_board(
            cv2.imread(str(d / "right" / f.name.replace("left", "right")), 0), board, max_side=960
        )
        for f in files
    ]
    detect_s = time.perf_counter() - t0
    # Our corners against the authors' own (*.points.txt).
    gaps = []
    for f, dl, dr in zip(files, left, right, strict=True):
        for det, pts in ((dl, f), (dr, d / "right" / f.name.replace("left", "right"))):
            p = np.loadtxt(str(pts) + ".points.txt")
            gaps.append(np.linalg.norm(p[:, None] - det.image_points[None], axis=2).min(axis=1))
    gaps = np.concatenate(gaps)
    out: dict = {
        "pairs_found": int(
            sum(a is not None and b is not None for a, b in zip(left, right, strict=True))
        ),
        "detect_seconds": round(detect_s, 2),
        "corner_gap_to_authors_px": {
            "mean": round(float(gaps.mean()), 4),
            "max": round(float(gaps.max()), 4),
        },
        "authors": {
            "baseline_mm": round(ref.baseline * 1e3, 4),
            "left": _intr(ref.left.K),
            "right": _intr(ref.right.K),
        },
    }
    # Each variant is the `endofuse calibrate stereo` command itself (its defaults, then one
    # flag), its YAML read back with OpenCV: the figures are what a user gets.
    variants = {"cli_default": [], "cli_joint": ["--joint"], "cli_fix_k3": ["--fix-k3"]}
    for name, flags in variants.items():
        with tempfile.TemporaryDirectory() as tmp:
            yaml = Path(tmp) / "rig.yaml"
            cmd = [sys.executable, "-m", "frontends.cli", "calibrate", "stereo", *map(str, files)]
            cmd += ["--right", *(str(d / "right" / f.name.replace("left", "right")) for f in files)]
            cmd += ["--board", "14x10", "--square", "3", "--out", str(yaml), *flags]
            t0 = time.perf_counter()
            done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, check=True)
            secs = time.perf_counter() - t0
            K1, K2, T = _fs(yaml, "K1"), _fs(yaml, "K2"), _fs(yaml, "T")
            fs = cv2.FileStorage(str(yaml), cv2.FILE_STORAGE_READ)
            unit = fs.getNode("unit").string()
            fs.release()
        baseline_mm = float(np.linalg.norm(T)) * (1.0 if unit == "mm" else 1e3)
        rms = re.search(r"RMS ([0-9.]+) px over", done.stdout)
        out[name] = {
            "command": "endofuse calibrate stereo ... --board 14x10 --square 3 " + " ".join(flags),
            "left": _compare(K1, ref.left.K),
            "right": _compare(K2, ref.right.K),
            "baseline_mm": round(baseline_mm, 4),
            "baseline_err_pct": round(100 * (baseline_mm / (ref.baseline * 1e3) - 1), 3),
            "rms_px": float(rms.group(1)) if rms else None,
            "seconds": round(secs, 2),
        }
    return out


def davinci() -> dict:
    d = DATA / "davinci-stereo-chessboard"
    board = Board(9, 6, 1e-3)  # square size unknown: RMS does not depend on it
    idx = sorted(int(f.stem[4:]) for f in (d / "left").glob("left*.png"))
    left = [detect_board(cv2.imread(str(d / "left" / f"left{i}.png"), 0), board) for i in idx]
    right = [detect_board(cv2.imread(str(d / "right" / f"right{i}.png"), 0), board) for i in idx]
    names = [f"left{i}.png" for i in idx]
    out: dict = {"images": len(idx)}
    for side, dets in (("left", left), ("right", right)):
        res = calibrate_camera(dets, board, names)
        out[side] = {
            "found": int(sum(x is not None for x in dets)),
            "rms_px": round(res.rms, 4),
            "rejected": list(res.rejected),
            **_intr(res.camera.K),
        }
    st = calibrate_stereo(left, right, board, names)
    out["stereo"] = {
        "pairs": len(st.names),
        "rms_px": round(st.rms, 4),
        "rejected": list(st.rejected),
        "baseline_in_squares": round(st.rig.baseline / 1e-3, 4),
    }
    return out


def synthetic_stage() -> dict:
    cam = CameraModel(
        K=np.array([[823.5, 0, 380.0], [0, 825.1, 292.0], [0, 0, 1]]),
        D=np.array([-0.38, 0.18, 0.0005, -0.0003, -0.04]),
        width=768,
        height=576,
    )
    board = Board(11, 8, 0.0015)
    zs = [0.01975, 0.02475]
    R = cv2.Rodrigues(np.array([0.3, -0.2, 0.05]))[0]
    T_cs = np.eye(4)
    T_cs[:3, :3] = R
    T_cs[:3, 3] = -R @ (board.object_points().mean(axis=0) + [0, 0, zs[0]]) + [0, 0, zs[0]]
    rng = np.random.default_rng(0)
    dets = []
    for z in zs:
        T_sb = np.eye(4)
        T_sb[2, 3] = z
        img = render_board(board, cam, T_cs @ T_sb)
        img = np.clip(img + rng.normal(0, 2.0, img.shape), 0, 255).astype(np.uint8)
        dets.append(detect_board(img, board))
    res = calibrate_camera(dets, board, stage_z=zs)
    T_sc = np.linalg.inv(T_cs)
    dR = res.T_stage_camera[:3, :3].T @ T_sc[:3, :3]
    return {
        "noise": "Gaussian sigma 2 grey levels, 3x3 supersampled rendering",
        **_compare(res.camera.K, cam.K),
        "rms_px": round(res.rms, 4),
        "t_err_um": round(float(np.linalg.norm(res.T_stage_camera[:3, 3] - T_sc[:3, 3])) * 1e6, 2),
        "rot_err_deg": round(float(np.degrees(np.linalg.norm(cv2.Rodrigues(dR)[0]))), 4),
    }


def main(out_dir: Path | None = None) -> dict:
    """Run every validation and write bench_calibration.json.

    Args:
        out_dir: the results folder (default bench/results).

    Returns:
        The results.
    """
    out_dir = Path(out_dir) if out_dir is not None else ROOT / "bench" / "results"
    out_dir.mkdir(parents=True, exist_ok=True)
    results: dict = {}
    for name, fn in (
        ("opencv_stereo", opencv_stereo_set),
        ("corners", corner_accuracy),
        ("laparoscope", laparoscope),
        ("davinci", davinci),
        ("synthetic_stage", synthetic_stage),
    ):
        t0 = time.perf_counter()
        results[name] = fn()
        results[name]["bench_seconds"] = round(time.perf_counter() - t0, 1)
        print(f"{name}: {time.perf_counter() - t0:.1f} s", flush=True)
    (out_dir / "bench_calibration.json").write_text(json.dumps(results, indent=2, default=float))
    return results


if __name__ == "__main__":
    main()
