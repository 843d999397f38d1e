"""The SLAM spine on real recordings, run as a user runs it: `endofuse run DATASET` then
`endofuse eval traj` of the run's trajectory.tum against the dataset's own poses (written as TUM).

- KITTI 07, first 160 frames (../shared/data/trajectories/kitti07-mono-160): the monocular engine
  on 90.6 m of driving with true ground truth; Sim(3)-aligned ATE as a share of the path.
- EuRoC V1_01, 20 stereo pairs (../shared/data/trajectories/euroc-v101-micro): the stereo engine
  on a MAV that barely moves (a test of stillness and of the metric scale): SE(3)-aligned and
  unaligned ATE in millimetres.

The bounds are the figures measured on this machine (a recorded source gives the same trajectory
whatever the load, see test_determinism.py) plus a stated margin.
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest
import trimesh

from engine.camera import pose_inverse
from engine.io.trajectory import read_tum, write_tum
from tests.conftest import endofuse_cli, require_data

pytestmark = [pytest.mark.realdata, pytest.mark.slow]

ROOT = Path(__file__).resolve().parents[2]


def _cli(*args: str) -> subprocess.CompletedProcess:
    return endofuse_cli(*args)


def _run_and_eval(
    source, folder: Path, out: Path, align: str, names: tuple[str, ...]
) -> tuple[Path, dict[str, dict]]:
    """`endofuse run folder`, the source's ground truth written as TUM, `endofuse eval traj` of
    the run's NAME.tum for each name: (run dir, {name: its figures})."""
    run = out / "run"
    _cli("run", str(folder), "--out", str(run), "--no-progress")
    t_ref, P_ref = source.ground_truth()
    gt = write_tum(out / "gt.tum", t_ref, P_ref)  # world-from-camera, metres
    evs = {}
    for name in names:
        dest = out / f"{name}.eval.json"
        _cli("eval", "traj", str(run / f"{name}.tum"), str(gt), "--align", align,
             "--max-diff", "0.001", "--out", str(dest))  # fmt: skip
        evs[name] = json.loads(dest.read_text())
    return run, evs


# ------------------------------------------------------------------------------ KITTI 07 mono

# Measured (default config): ATE 0.344 % of the path over the 160 frames, 0.318 % over the 66
# keyframes; bound with a 30 % margin. Before the BA join was capped in time (8 frames, 0.8 s of
# driving) the same run gave 6.8 %.
KITTI_ATE_PERCENT = 0.45
# Measured: 20-frame step lengths 0.816-1.084 x the true ones (6.8 % run: 0.22-1.39).
KITTI_SCALE_TOL = 0.25


@pytest.fixture(scope="module")
def kitti(tmp_path_factory):
    from frontends.sources.datasets_mono import KittiMonoSource

    folder = require_data("trajectories", "kitti07-mono-160")
    src = KittiMonoSource(folder)
    run, evs = _run_and_eval(
        src, folder, tmp_path_factory.mktemp("kitti"), "sim3", ("trajectory", "keyframes")
    )
    return src, run, evs["trajectory"], evs["keyframes"]


def test_kitti07_mono_ate_against_the_true_poses(kitti):
    src, run, ev, ev_kf = kitti
    info = json.loads((run / "run.json").read_text())
    assert info["status"] == "complete" and info["frames"] == 160
    # Every frame has a pose (those before the two-view initialisation too).
    assert ev["n_matched"] == 160
    assert ev["path_length_ref_m"] == pytest.approx(90.6, abs=0.1)
    assert ev["ate_percent"] < KITTI_ATE_PERCENT, ev["ate"]
    assert ev_kf["ate_percent"] < KITTI_ATE_PERCENT, ev_kf["ate"]


def test_kitti07_mono_scale_holds_along_the_drive(kitti):
    """Scale drift: the run's step lengths over 2 s windows, in the ATE fit's metres, against
    the true ones."""
    src, run, ev, _ = kitti
    t, P = read_tum(run / "trajectory.tum")
    t_ref, P_ref = src.ground_truth()
    G = P_ref[np.searchsorted(t_ref, t)]
    s = ev["ate"]["scale"]
    step = 20  # frames (2 s at 10 Hz, 11 m of driving)
    est = s * np.linalg.norm(P[step:, :3, 3] - P[:-step, :3, 3], axis=1)
    ref = np.linalg.norm(G[step:, :3, 3] - G[:-step, :3, 3], axis=1)
    ratio = est / ref
    assert np.all(np.abs(ratio - 1.0) < KITTI_SCALE_TOL), (ratio.min(), ratio.max())


# ------------------------------------------------------------------------------ EuRoC stereo

# Measured: ATE 0.529 mm (SE(3)), largest unaligned error 1.71 mm at the last frame (the MAV
# moves 1.66 mm in that second), RPE 0.009 deg: bounds with a 50 % margin.
EUROC_ATE_M = 0.0008
EUROC_UNALIGNED_M = 0.0026
EUROC_RPE_DEG = 0.014


@pytest.fixture(scope="module")
def euroc(tmp_path_factory):
    from frontends.sources.datasets import EurocSource

    folder = require_data("trajectories", "euroc-v101-micro")
    src = EurocSource(folder)
    # (two keyframes in 20 frames: too few for an ATE of keyframes.tum)
    run, evs = _run_and_eval(src, folder, tmp_path_factory.mktemp("euroc"), "se3", ("trajectory",))
    return src, run, evs["trajectory"]


def test_euroc_stereo_holds_still_in_metres(euroc):
    src, run, ev = euroc
    info = json.loads((run / "run.json").read_text())
    assert info["status"] == "complete" and info["frames"] == 20
    assert info["tracking_losses"] == 0 and info["units"]["length"] == "m"
    assert ev["n_matched"] == 20
    assert ev["ate"]["rmse"] < EUROC_ATE_M, ev["ate"]
    # Unaligned: world = cam0 of the first frame, so the run's poses are the true ones
    # relative to the first (metric stereo: no scale to fit).
    t, P = read_tum(run / "trajectory.tum")
    t_ref, G = src.ground_truth()
    G = G[np.searchsorted(t_ref, t - 1e-4)]
    rel = np.einsum("ij,njk->nik", pose_inverse(G[0]), G)
    err = np.linalg.norm(P[:, :3, 3] - rel[:, :3, 3], axis=1)
    assert err.max() < EUROC_UNALIGNED_M, err
    assert ev["rpe"]["rot_deg"]["rmse"] < EUROC_RPE_DEG, ev["rpe"]
    # The fused mesh reads back (trimesh) in metres, in front of the first camera, at the depth
    # of the Vicon room's walls (measured median 2.58 m; a rig read in the wrong unit is off by
    # 1000): within 40 %.
    mesh = trimesh.load(run / "mesh.ply", process=False)
    assert len(mesh.faces) > 1000 and np.all(mesh.vertices[:, 2] > 0)
    assert 1.5 < np.median(mesh.vertices[:, 2]) < 3.6, np.median(mesh.vertices[:, 2])
