"""A recorded source gives the same outputs whatever the machine's load: the workers' results (the
back-end thread, the BA child process, the vocabulary training) are applied at fixed frames. Each
recording runs twice, the second time beside CPU-bound processes on every core, and the two
trajectory.tum files must be byte-identical. (The live side, run.json saying a live run is not
deterministic, is tested with a real stream in tests/frontends/test_live.py.)"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest

from engine.config import Config
from engine.mono.engine import MonoEngine
from frontends.runner import Runner
from frontends.sources.synthetic import SyntheticStereoSource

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


def _same_trajectories(a: Path, b: Path) -> None:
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
    _same_trajectories(*runs)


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
    _same_trajectories(tmp_path / "a", tmp_path / "b")
