"""A recorded source gives the same outputs whatever the machine's load: the workers' results (the
back-end thread, the BA child process, the vocabulary training) are applied at fixed frames, and
the fused mesh is written in an order set by its geometry. Each recording runs twice, the second
time beside CPU-bound processes on every core, and the two runs' trajectory.tum, keyframes.tum,
mesh.ply and points.ply must be byte-identical. (The live side, run.json saying a live run is not
deterministic, is tested with a real stream in tests/frontends/test_live.py.)"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh

from engine.config import Config, LoopConfig
from engine.slam.loop import StereoLoopCloser
from engine.slam.mapper import canonical_mesh
from engine.slam.mono.engine import MonoEngine
from engine.slam.mono.place import Vocabulary
from frontends.runner import Runner
from frontends.sources.sim.synthetic import SyntheticStereoSource

ROOT = Path(__file__).resolve().parents[2]
LOAD_S = 240  # each busy process ends by itself after this, if the test does not stop it first


@contextmanager
def machine_loaded() -> Iterator[None]:
    """CPU-bound child processes (pure Python busy loops), one per core, while the block runs."""
    code = f"import time\nend = time.monotonic() + {LOAD_S}\nwhile time.monotonic() < end: pass"
    procs = [subprocess.Popen([sys.executable, "-c", code]) for _ in range(os.cpu_count() or 2)]
    try:
        yield
    finally:
        for p in procs:
            p.kill()
            p.wait(timeout=10)


def _same_outputs(a: Path, b: Path) -> None:
    """The two runs' trajectories (and fused mesh and points) are byte-identical."""
    for name in ("mesh.ply", "points.ply"):
        ma, mb = trimesh.load(a / name, process=False), trimesh.load(b / name, process=False)
        assert len(ma.vertices) > 100 and np.array_equal(ma.vertices, mb.vertices), name
        assert (a / name).read_bytes() == (b / name).read_bytes(), name
    for name in ("trajectory.tum", "keyframes.tum"):
        ta, tb = (a / name).read_bytes(), (b / name).read_bytes()
        if ta != tb:
            A, B = np.loadtxt(a / name, ndmin=2), np.loadtxt(b / name, ndmin=2)
            n = min(len(A), len(B))
            d = np.abs(A[:n, 1:4] - B[:n, 1:4]).max() if n else np.nan
            pytest.fail(f"{name} differs: {len(A)} vs {len(B)} poses, max |dt| {d:.3g}")


@pytest.mark.slow
def test_default_recording_gives_the_same_trajectory_under_load(tmp_path: Path) -> None:
    """`endofuse run` on the embedded stereo recording (80 frames), then again on a loaded
    machine: the same trajectory and keyframes, byte for byte; run.json says deterministic."""
    runs = []
    for i in range(2):
        out = tmp_path / f"run{i}"
        cmd = [sys.executable, "-m", "frontends.cli", "run", "--max-frames", "80", "--out",
               str(out), "--no-progress"]  # fmt: skip
        if i == 0:
            p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
        else:
            with machine_loaded():
                p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
        assert p.returncode == 0, p.stderr
        run = json.loads((out / "run.json").read_text())
        assert run["status"] == "complete" and run["frames"] == 80 and run["keyframes"] >= 3
        assert run["deterministic"] is True and "recorded source" in run["determinism"]
        runs.append(out)
    tum = np.loadtxt(runs[0] / "trajectory.tum", ndmin=2)  # t tx ty tz qx qy qz qw, metres
    assert len(tum) == 80 and np.linalg.norm(tum[-1, 1:4] - tum[0, 1:4]) > 1e-3  # it moved
    _same_outputs(*runs)


class _Frames(list):
    """In-memory frames of a synthetic recording, with its calibration (a FrameSource)."""

    calibration = None


@pytest.fixture(scope="module")
def mono_recording() -> _Frames:
    src = SyntheticStereoSource(
        seed=1, n_frames=80, mono=True, loop=True, width=320, height=240, atlas_width=1024
    )
    frames = _Frames(src)
    frames.calibration = src.calibration
    return frames


def _mono_run(frames: _Frames, out: Path, deterministic: bool = True) -> MonoEngine:
    cfg = Config.load(None, "mono")
    assert cfg.run.async_backend and cfg.mono.ba_process  # the BA child process and the worker
    cfg.run.deterministic = deterministic
    eng = MonoEngine(cfg, frames.calibration)
    Runner(eng, frames, out, cfg, progress=False, save_keyframes=False).run()
    return eng


@pytest.mark.slow
def test_mono_recording_gives_the_same_trajectory_under_load(mono_recording, tmp_path) -> None:
    """MonoEngine with its windowed BA in the child process and depth/fusion on the worker
    thread: two runs, the second on a loaded machine, byte-identical trajectories (before the
    fixed join frames two runs on an idle machine already differed)."""
    a = _mono_run(mono_recording, tmp_path / "a")
    with machine_loaded():
        b = _mono_run(mono_recording, tmp_path / "b")
    assert not a.ba_worker.in_process and a.ba_solves >= 5 and a.ba_solves == b.ba_solves
    assert len(a.kf_times) == len(b.kf_times) >= 10
    _same_outputs(tmp_path / "a", tmp_path / "b")


@pytest.mark.parametrize("train_s", [0.0, 1.5])
def test_vocabulary_is_joined_at_a_fixed_keyframe_however_long_it_trains(monkeypatch, train_s):
    """The stereo loop closer trains its vocabulary on a thread from the train_after-th keyframe
    and uses it from train_join keyframes later: not sooner when the training is instant, not
    later when it is slow (it is waited for), so loop search starts at the same keyframe."""
    train = Vocabulary.train

    def timed_train(self, *args):
        time.sleep(train_s)
        return train(self, *args)

    monkeypatch.setattr(Vocabulary, "train", timed_train)
    rng = np.random.default_rng(0)
    grey = cv2.GaussianBlur(rng.integers(0, 256, (240, 320), dtype=np.uint8), (0, 0), 1.5)
    uv = rng.uniform((40, 40), (280, 200), (150, 2))
    P = np.c_[rng.normal(0, 0.01, (150, 2)), np.full(150, 0.05)]  # metres, camera frame
    K = np.array([[300.0, 0, 160], [0, 300, 120], [0, 0, 1]])
    lc = StereoLoopCloser(LoopConfig(train_after_keyframes=4, train_join_keyframes=3), K)
    assert lc.threaded and lc.deterministic
    indexed = []
    for k in range(9):
        lc.add_keyframe(k, grey, uv, P, np.arange(150) + 1000 * k)
        indexed.append(lc.index is not None)
    # Trained from keyframe 3 (the 4th), joined at keyframe 6 (3 later), every earlier indexed.
    assert indexed == [False] * 6 + [True] * 3
    assert sorted(lc.index.vectors) == list(range(9))


def test_canonical_mesh_orders_a_mesh_by_its_geometry_alone() -> None:
    """A mesh and the same mesh with its vertices, triangles and each triangle's corners in
    another order (as Open3D's hash map gives them) come out identical, the same surface."""
    box = trimesh.creation.icosphere(subdivisions=2)
    V, F = np.asarray(box.vertices), np.asarray(box.faces)
    C = (np.abs(V) * 255).astype(np.uint8)
    rng = np.random.default_rng(3)
    perm = rng.permutation(len(V))
    inv = np.argsort(perm)
    F2 = inv[F][rng.permutation(len(F))]  # vertex k of the copy is V[perm[k]]
    F2 = np.roll(F2, 1, axis=1)  # corners rotated: orientation kept
    a, b = canonical_mesh(V, F, C), canonical_mesh(V[perm], F2, C[perm])
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)
    # The same surface: triangle corners as points, outward normals, vertex colours follow.
    out = trimesh.Trimesh(a[0], a[1], process=False)
    assert out.is_watertight and out.is_winding_consistent and out.volume > 0
    np.testing.assert_allclose(out.volume, box.volume, rtol=1e-12)
    np.testing.assert_array_equal(a[2], (np.abs(a[0]) * 255).astype(np.uint8))
    assert np.all(np.diff(a[0][:, 0]) >= 0)  # sorted by x first
