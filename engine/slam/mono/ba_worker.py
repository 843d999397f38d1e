"""Windowed bundle adjustment in a child process, beside monocular tracking.

GTSAM holds the GIL while it optimises (measured: a Python thread beside a 0.7 s
LevenbergMarquardtOptimizer.optimize() gets ~3 % of its free run), so a worker *thread* would stall
tracking for the whole BA. Like ORB-SLAM's local-mapping thread, the BA runs instead in a child
process (`python -m engine.slam.mono.ba_worker`, started once per run) that reads pickled problems
on stdin and writes the results on stdout; tracking goes on meanwhile and applies the result at a
fixed later frame (MonoEngine: deterministic runs wait for it there) or, live, when it is ready.
One problem at a time; if the process cannot start or dies, the BA runs in the caller.
"""

from __future__ import annotations

import logging
import os
import pickle
import subprocess
import sys
import threading
from concurrent.futures import Future
from typing import Any

import numpy as np

from engine.slam.mono.ba import windowed_ba

log = logging.getLogger(__name__)


def _solve(problem: dict[str, Any]):
    return windowed_ba(**problem)


def _pack_dict(d: dict) -> tuple[np.ndarray, np.ndarray]:
    """{int id: array} -> (ids, stacked arrays): one array pickles in a fraction of the time
    of thousands of small ones (the pickling runs on the tracking thread)."""
    ids = np.fromiter(d, np.int64, len(d))
    vals = np.array(list(d.values()), np.float64)
    return ids, vals


def _unpack_dict(packed: tuple[np.ndarray, np.ndarray]) -> dict:
    ids, vals = packed
    return dict(zip(ids.tolist(), vals, strict=True))


def pack_problem(problem: dict[str, Any]) -> dict[str, Any]:
    """A windowed_ba problem with its poses, points and observations as a few arrays."""
    out = dict(problem)
    out["poses"], out["points"] = _pack_dict(problem["poses"]), _pack_dict(problem["points"])
    obs = np.array(problem["obs"], np.float64).reshape(-1, 4)
    out["obs"] = (obs[:, :2].astype(np.int64), obs[:, 2:])
    return out


def unpack_problem(packed: dict[str, Any]) -> dict[str, Any]:
    """The inverse of pack_problem."""
    out = dict(packed)
    out["poses"], out["points"] = _unpack_dict(packed["poses"]), _unpack_dict(packed["points"])
    kj, uv = packed["obs"]
    out["obs"] = list(zip(*kj.T.tolist(), *uv.T.tolist(), strict=True)) if len(kj) else []
    return out


class BAWorker:
    """Runs `windowed_ba(**problem)` in a child process; `submit` returns a Future of its result.

    Args:
        in_process: run every problem in the caller instead (deterministic, for tests, or when a
            child process is not wanted).
    """

    def __init__(self, in_process: bool = False):
        self.in_process = in_process
        self._proc: subprocess.Popen | None = None
        self._pending: Future | None = None
        self._lock = threading.Lock()
        self._reader: threading.Thread | None = None
        self._ended: subprocess.Popen | None = None  # the child whose output the reader saw end

    def start(self) -> None:
        """Start the child process now (it imports gtsam meanwhile) rather than at the first
        problem; nothing when problems run in the caller."""
        if not self.in_process:
            self._start()

    def _start(self) -> bool:
        if self._proc is not None:
            # A child whose output has ended is dead even while the OS has not reaped it yet.
            if self._ended is not self._proc and self._proc.poll() is None:
                return True
            self._proc.kill()
            log.warning(
                "BA worker process ended (code %s): starting a new one", self._proc.wait(timeout=10)
            )
        try:
            self._proc = subprocess.Popen(
                [sys.executable, "-m", "engine.slam.mono.ba_worker"],
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
            )
        except OSError as e:
            log.warning("BA worker process did not start (%s): BA runs on the tracking thread", e)
            self.in_process = True
            return False
        self._reader = threading.Thread(target=self._read, name="endofuse-ba-reader", daemon=True)
        self._reader.start()
        return True

    def _read(self) -> None:
        """Reader thread: each result on the child's stdout completes the pending Future."""
        proc = self._proc
        assert proc is not None and proc.stdout is not None
        while True:
            try:
                ok, payload = pickle.load(proc.stdout)
            except (EOFError, pickle.UnpicklingError, OSError):
                with self._lock:
                    self._ended = proc
                    fut, self._pending = self._pending, None
                if fut is not None and not fut.done():
                    fut.set_exception(RuntimeError("BA worker process ended"))
                return
            with self._lock:
                fut, self._pending = self._pending, None
            if fut is None:
                continue
            if ok:
                poses, points, inlier = payload
                fut.set_result((_unpack_dict(poses), _unpack_dict(points), inlier))
            else:
                fut.set_exception(RuntimeError(payload))

    @property
    def busy(self) -> bool:
        """A problem is being solved."""
        with self._lock:
            return self._pending is not None and not self._pending.done()

    def submit(self, problem: dict[str, Any]) -> Future:
        """Solve one windowed BA problem (the keyword arguments of windowed_ba).

        Returns:
            A Future of (poses, points, inlier). Only one problem may be in flight: wait for the
            previous Future first.
        """
        fut: Future = Future()
        if self.in_process or not self._start():
            fut.set_result(_solve(problem))
            return fut
        with self._lock:
            if self._pending is not None and not self._pending.done():
                raise RuntimeError("a BA problem is already in flight")
            self._pending = fut
        assert self._proc is not None and self._proc.stdin is not None
        try:
            pickle.dump(pack_problem(problem), self._proc.stdin, protocol=pickle.HIGHEST_PROTOCOL)
            self._proc.stdin.flush()
        except OSError as e:
            log.warning("BA worker process is gone (%s): BA runs on the tracking thread", e)
            with self._lock:
                self._pending = None
            self.in_process = True
            fut = Future()
            fut.set_result(_solve(problem))
        return fut

    def close(self) -> None:
        """Stop the child process (a pending result is waited for first)."""
        with self._lock:
            fut = self._pending
        if fut is not None:
            try:
                fut.result(timeout=60)
            except Exception:  # the caller has given up on it
                pass
        proc, self._proc = self._proc, None
        if proc is None:
            return
        try:
            assert proc.stdin is not None
            proc.stdin.close()
            proc.wait(timeout=10)
        except (OSError, subprocess.TimeoutExpired):
            proc.kill()
        if self._reader is not None:
            self._reader.join(timeout=5)


def _serve() -> None:
    """Child process: read problems on stdin until it closes, write (ok, result) on stdout."""
    logging.basicConfig(level=logging.WARNING)
    # The results channel is a private copy of stdout; anything a library prints goes to stderr.
    inp, out = sys.stdin.buffer, os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)
    while True:
        try:
            problem = pickle.load(inp)
        except EOFError:
            return
        try:
            poses, points, inlier = _solve(unpack_problem(problem))
            reply = (True, (_pack_dict(poses), _pack_dict(points), np.asarray(inlier)))
        except Exception as e:  # reported to the parent, which keeps its estimates
            reply = (False, f"{type(e).__name__}: {e}")
        pickle.dump(reply, out, protocol=pickle.HIGHEST_PROTOCOL)
        out.flush()


if __name__ == "__main__":
    _serve()
