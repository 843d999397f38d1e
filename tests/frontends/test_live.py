"""LiveSource against real streams on loopback: ffmpeg serves MJPEG over HTTP on 127.0.0.1.

Protocol: `ffmpeg -re [-stream_loop -1] -i in.avi -c:v copy -f mpjpeg -listen 1
http://127.0.0.1:PORT/live.mjpg` (one client, frames paced at 25 fps). cv2's FFmpeg backend
reads it reliably; the JPEG packets are copied, so each received frame decodes exactly like the
corresponding frame of in.avi. Every server is killed in fixture teardown.
"""

from __future__ import annotations

import re
import shutil
import signal
import socket
import subprocess
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import cv2
import numpy as np
import psutil
import pytest

from engine.errors import StreamError
from frontends.sources.live import LiveSource

FFMPEG = shutil.which("ffmpeg")
pytestmark = pytest.mark.skipif(FFMPEG is None, reason="ffmpeg not installed")

W, H, FPS, N_FRAMES = 160, 120, 25, 50


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def make_clip(path: Path, packed: bool = False) -> Path:
    """A 2 s MJPEG clip of ffmpeg's test pattern (packed: pattern | its negative)."""
    vf = ["-vf", "split[a][b];[b]negate[c];[a][c]hstack"] if packed else []
    cmd = [
        FFMPEG, "-y", "-loglevel", "error", "-f", "lavfi",
        "-i", f"testsrc=size={W}x{H}:rate={FPS}", *vf, "-frames:v", str(N_FRAMES),
        "-c:v", "mjpeg", "-q:v", "3", str(path),
    ]  # fmt: skip
    subprocess.run(cmd, check=True, timeout=30)
    return path


def decode_all(path: Path) -> list[np.ndarray]:
    cap = cv2.VideoCapture(str(path), cv2.CAP_FFMPEG)
    frames = []
    while True:
        ok, im = cap.read()
        if not ok:
            break
        frames.append(im)
    cap.release()
    return frames


@pytest.fixture(scope="module")
def clip(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_clip(tmp_path_factory.mktemp("live") / "in.avi")


@pytest.fixture
def serve() -> Iterator[Callable[..., tuple[str, subprocess.Popen]]]:
    """Start ffmpeg MJPEG-over-HTTP servers on loopback; kill them all at teardown."""
    procs: list[subprocess.Popen] = []

    def start(path: Path, loop: bool = True) -> tuple[str, subprocess.Popen]:
        port = free_port()
        url = f"http://127.0.0.1:{port}/live.mjpg"
        cmd = [
            FFMPEG, "-loglevel", "quiet", "-re", *(["-stream_loop", "-1"] if loop else []),
            "-i", str(path), "-c:v", "copy", "-f", "mpjpeg", "-listen", "1", url,
        ]  # fmt: skip
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        procs.append(proc)
        # Wait until ffmpeg listens (probing with a connection would use up its one client).
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            conns = psutil.Process(proc.pid).net_connections(kind="tcp")
            if any(c.status == psutil.CONN_LISTEN and c.laddr.port == port for c in conns):
                return url, proc
            assert proc.poll() is None, "ffmpeg server exited early"
            time.sleep(0.05)
        raise AssertionError("ffmpeg server did not start listening")

    yield start
    for p in procs:
        if p.poll() is None:
            p.kill()
        p.wait(timeout=5)


def match_index(frame: np.ndarray, reference: list[np.ndarray]) -> int:
    """Index of the reference frame the received one equals (mean abs difference < 1)."""
    errs = [np.abs(frame.astype(np.int16) - r).mean() for r in reference]
    k = int(np.argmin(errs))
    assert errs[k] < 1.0, f"received frame matches no source frame (best error {errs[k]:.1f})"
    return k


def test_frames_arrive_with_size_and_content(clip: Path, serve) -> None:
    url, _ = serve(clip)
    reference = decode_all(clip)
    src = LiveSource(url, queue_size=8, stall_timeout_s=3.0)
    assert src.frame_size() == (W, H) and src.mode == "mono" and len(src) == 0
    frames = []
    for f in src:
        frames.append(f)
        if len(frames) == 12:
            break
    assert src.stopped_reason == "closed"
    assert all(f.image.shape == (H, W, 3) and f.image.dtype == np.uint8 for f in frames)
    ts = np.array([f.timestamp for f in frames])
    assert np.all(np.diff(ts) > 0)
    # each frame is the source frame its arrival number says (testsrc changes every frame;
    # arrival order is stream order, so this holds with or without drops)
    k0 = match_index(frames[0].image, reference)
    ks = [match_index(f.image, reference) for f in frames]
    assert ks == [(k0 + f.index - frames[0].index) % N_FRAMES for f in frames]


def test_clean_end_delivers_every_frame(clip: Path, serve) -> None:
    url, _ = serve(clip, loop=False)
    src = LiveSource(url, queue_size=N_FRAMES + 10, stall_timeout_s=3.0)
    frames = list(src)  # ends without an error (on_end="stop" for URLs)
    assert src.stopped_reason == "ended" and src.dropped == 0
    assert len(frames) == src.received == N_FRAMES
    assert [f.index for f in frames] == list(range(N_FRAMES))


def test_slow_consumer_drops_oldest_and_stays_bounded(clip: Path, serve) -> None:
    url, _ = serve(clip)
    src = LiveSource(url, queue_size=3, stall_timeout_s=3.0)
    seen, max_queued = [], 0
    for f in src:
        max_queued = max(max_queued, src.queued)
        seen.append(f.index)
        if len(seen) == 12:
            break
        time.sleep(0.12)  # the engine is ~3x slower than the 25 fps stream
    # after a long pause the queue holds the NEWEST frames (the oldest were dropped)
    time.sleep(0.5)
    with src._cond:
        queued = [f.index for f in src._queue]
        received = src.received
    assert queued == list(range(received - 3, received))
    src.close()
    assert src.dropped > 0 and max_queued <= 3
    # every received frame was either yielded, dropped, or is still queued
    missing = set(range(src.received)) - set(seen)
    assert len(missing) == src.dropped + src.queued
    assert seen == sorted(seen)


def test_quiet_stream_ends_after_timeout(clip: Path, serve) -> None:
    """A stream that goes quiet after it delivered frames has ended (a UDP sender that stops
    looks the same): iteration ends, saying why."""
    url, proc = serve(clip)
    src = LiveSource(url, queue_size=4, stall_timeout_s=1.5)
    kept = []
    t_last = None
    for f in src:
        kept.append(f)
        t_last = time.monotonic()
        if len(kept) == 5:
            proc.send_signal(signal.SIGSTOP)  # the sender hangs, the connection stays open
    waited = time.monotonic() - t_last
    assert src.stopped_reason == "quiet" and len(kept) >= 5
    assert src.end_reason == (
        f"the stream went quiet: no frame for 1.5 s ({src.received} frames received, "
        f"{src.dropped} dropped)"
    )
    assert waited >= 1.5  # not before the stall timeout (a lower bound, not a timing claim)
    # Capture times are on the monotonic clock: every kept frame was captured before now.
    assert all(src.clock_origin < src.clock_origin + f.timestamp < time.monotonic() for f in kept)


def test_stalled_stream_raises_when_end_is_an_error(clip: Path, serve) -> None:
    url, proc = serve(clip)
    src = LiveSource(url, queue_size=4, stall_timeout_s=1.5, on_end="raise")
    kept = []
    with pytest.raises(StreamError, match=r"stream stalled: no frame for 1.5 s") as e:
        for f in src:
            kept.append(f)
            if len(kept) == 5:
                proc.send_signal(signal.SIGSTOP)
    assert e.value.path == url and src.stopped_reason == "stalled" and len(kept) >= 5


def test_killed_stream_ends_and_keeps_frames(clip: Path, serve) -> None:
    url, proc = serve(clip)
    src = LiveSource(url, queue_size=4, stall_timeout_s=3.0)
    kept = []
    for f in src:  # ends (rule: a prompt end of data on a URL ends iteration)
        kept.append(f.index)
        if len(kept) == 5:
            proc.kill()
    assert src.stopped_reason == "ended"
    assert len(kept) >= 5 and kept == sorted(kept)


def test_killed_stream_raises_when_end_is_an_error(clip: Path, serve) -> None:
    url, proc = serve(clip)
    src = LiveSource(url, queue_size=4, stall_timeout_s=3.0, on_end="raise")
    kept = []
    with pytest.raises(StreamError, match="stream ended after") as e:
        for f in src:
            kept.append(f)
            if len(kept) == 5:
                proc.kill()
    assert e.value.path == url and len(kept) >= 5


def test_side_by_side_stream_is_split(tmp_path: Path, serve) -> None:
    url, _ = serve(make_clip(tmp_path / "sbs.avi", packed=True))
    src = LiveSource(url, layout="side-by-side", stall_timeout_s=3.0)
    assert src.mode == "stereo" and src.frame_size() == (W, H)
    f = next(iter(src))
    src.close()
    assert f.image.shape == (H, W, 3) and f.right.shape == (H, W, 3)
    # the right half is the negative of the left (JPEG: compare means away from the seam)
    inner = np.s_[8:-8, 8:-8]
    diff = np.abs(255.0 - f.right[inner].astype(float) - f.image[inner]).mean()
    assert diff < 6.0


def test_unreachable_url_and_missing_device() -> None:
    url = f"http://127.0.0.1:{free_port()}/nothing.mjpg"
    with pytest.raises(StreamError, match="cannot open live stream") as e:
        LiveSource(url, open_timeout_s=2.0)
    assert e.value.path == url
    with pytest.raises(StreamError, match="cannot open live device") as e:
        LiveSource("97")
    assert e.value.path == "97"


def _pack_side_by_side(rec: Path, n: int, packed: Path) -> Path:
    """The first n frames of a recording's left and right videos side by side, as MJPEG."""
    cmd = [
        FFMPEG, "-y", "-loglevel", "error",
        "-i", str(rec / "left.mp4"), "-i", str(rec / "right.mp4"), "-filter_complex", "hstack",
        "-frames:v", str(n), "-c:v", "mjpeg", "-q:v", "2", str(packed),
    ]  # fmt: skip
    subprocess.run(cmd, check=True, timeout=60)
    return packed


def test_endofuse_run_ingests_a_live_stereo_stream(serve, tmp_path: Path) -> None:
    """`endofuse run URL` end to end: the default recording packed side by side, served as MJPEG."""
    import json
    import sys

    root = Path(__file__).resolve().parents[2]
    rec = root / "recordings" / "default"
    n = 60
    packed = _pack_side_by_side(rec, n, tmp_path / "sbs.avi")
    url, _ = serve(packed, loop=False)
    out = tmp_path / "live_run"
    p = subprocess.run(
        [sys.executable, "-m", "frontends.cli", "run", url, "--layout", "side-by-side", "--calib",
         str(rec / "calib.yaml"), "--out", str(out), "--no-progress", "--live-queue", str(2 * n)],
        cwd=root, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert p.returncode == 0, p.stderr
    run = json.loads((out / "run.json").read_text())
    assert run["status"] == "complete" and run["tracking_losses"] == 0
    # The queue holds the whole clip, so however slow the machine nothing is dropped: every frame
    # the server sent is processed.
    assert run["dropped_frames"] == 0 and run["frames"] == n
    assert run["keyframes"] >= 2
    assert (out / "mesh.ply").is_file() and (out / "trajectory.tum").is_file()
    # A live run takes the workers' results when ready: it says its outputs depend on the load
    # (a recorded run says the opposite: tests/engine/test_determinism.py).
    assert run["deterministic"] is False and "live source" in run["determinism"]
    assert "deterministic = false" in (out / "config.toml").read_text()


def test_endofuse_run_ends_cleanly_when_a_udp_sender_stops(tmp_path: Path) -> None:
    """`endofuse run udp://...`: an MPEG-TS sender on loopback sends the recording packed side
    by side, then stops (UDP never says so). The run ends complete, exit 0, saying why, with
    the capture-to-pose latency and the dropped frames in run.json and the final line."""
    import json
    import sys

    root = Path(__file__).resolve().parents[2]
    rec = root / "recordings" / "default"
    n = 40
    packed = _pack_side_by_side(rec, n, tmp_path / "sbs.avi")
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out = tmp_path / "udp_run"
    run = subprocess.Popen(
        [sys.executable, "-m", "frontends.cli", "run", f"udp://127.0.0.1:{port}", "--layout",
         "side-by-side", "--calib", str(rec / "calib.yaml"), "--out", str(out)],
        cwd=root, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        # Send once the run listens on the port (UDP sent before is lost).
        deadline = time.monotonic() + 60
        while not any(
            c.laddr.port == port for c in psutil.Process(run.pid).net_connections(kind="udp")
        ):
            assert run.poll() is None, run.communicate()[1]
            assert time.monotonic() < deadline, "endofuse never opened the UDP port"
            time.sleep(0.05)
        send = [
            FFMPEG, "-loglevel", "error", "-re", "-i", str(packed), "-c:v", "mpeg2video",
            "-q:v", "2", "-g", "1", "-f", "mpegts", f"udp://127.0.0.1:{port}?pkt_size=1316",
        ]  # fmt: skip
        subprocess.run(send, check=True, timeout=60)  # the sender stops here
        stdout, stderr = run.communicate(timeout=300)
    finally:
        if run.poll() is None:
            run.kill()
            run.wait(timeout=10)
    assert run.returncode == 0, stderr
    assert stderr == ""  # nothing from FFmpeg's UDP/MPEG-TS demuxer on the terminal
    info = json.loads((out / "run.json").read_text())
    assert info["status"] == "complete" and info["error"] is None
    # Ended (the data stopped) or went quiet (no frame for the stall timeout): said either way.
    assert re.fullmatch(
        r"stream ended after \d+ frames \(\d+ dropped\)|the stream went quiet: no frame for 5 s "
        r"\(\d+ frames received, \d+ dropped\)",
        info["end_reason"],
    ), info["end_reason"]
    # Every frame processed or dropped came from the sender (the queue of 4 is drained at the end).
    assert info["frames"] >= 2 and info["frames"] + info["dropped_frames"] <= n
    lat = info["latency"]
    assert lat["count"] == info["frames"]
    assert 0 < lat["p50_ms"] <= lat["p95_ms"] <= lat["max_ms"]
    line = stdout.splitlines()[0]
    assert line.startswith(f"complete: {info['frames']} frames, ")
    assert f"{info['dropped_frames']} dropped" in line and line.endswith(info["end_reason"])
    assert f"p50 {lat['p50_ms']:.0f} / p95 {lat['p95_ms']:.0f} / max {lat['max_ms']:.0f} ms" in line
