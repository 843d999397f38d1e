"""Live reader: a device (V4L2 index) or a network stream URL, read on a background thread.

A reader thread pulls frames from cv2.VideoCapture and puts them, stamped with the monotonic
clock (seconds since the stream was opened), into a bounded queue. When the engine falls behind,
the OLDEST queued frame is dropped and `dropped` counts it; `Frame.index` is the arrival number,
so dropped frames show as gaps.

How a stream stops (FFmpeg cannot tell a clean end of a network stream from a connection that
died: both are a prompt end of data; UDP and RTP have no end at all, the sender just stops), the
rule is:

- the data ends promptly (EOF, connection closed, sender killed): `stopped_reason = "ended"`;
- no frame for `stall_timeout_s` after frames were delivered (a UDP/RTP sender stopped, or it
  hangs): `stopped_reason = "quiet"`;
- either way the frames still queued are yielded, then iteration ends normally for a URL
  (`on_end="stop"`), with `end_reason` saying why, and raises StreamError for a device index
  (`on_end="raise"`: a camera never ends cleanly; "stream stalled" after the timeout). Pass
  `on_end="raise"` for a URL that must never end;
- the stream opens but never delivers a frame (within `stall_timeout_s` of the first
  iteration), or cannot be opened: StreamError naming it;
- `close()` stops the thread: `stopped_reason = "closed"`.
Frames yielded before any of these are kept by the caller. A frame was captured at
`clock_origin + frame.timestamp` on the `time.monotonic()` clock (for capture-to-pose latency).
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Iterator

from engine.errors import InputError, StreamError
from engine.types import CameraModel, Frame, StereoRig
from frontends.sources.video import check_layout_size, split_stereo

log = logging.getLogger(__name__)

URL_SCHEMES = ("http://", "https://", "rtsp://", "rtsps://", "udp://", "rtp://", "tcp://", "srt://")


def parse_device(source: str | int) -> int | None:
    """The V4L2 device index of a source, or None for a URL.

    Args:
        source: an int, an int-like string ("0") or a URL.

    Returns:
        The device index or None.
    """
    if isinstance(source, int):
        return source
    s = str(source).strip()
    return int(s) if s.isdigit() else None


class LiveSource:
    """Frames from a live device or stream URL via a bounded, drop-oldest queue."""

    # A live run takes the workers' results when ready (less latency) and drops frames when
    # behind: its outputs depend on the machine's load (Engine.deterministic, run.json).
    live = True

    def __init__(
        self,
        source: str | int,
        queue_size: int = 4,
        stall_timeout_s: float = 5.0,
        calibration: StereoRig | CameraModel | None = None,
        layout: str | None = None,
        open_timeout_s: float = 10.0,
        on_end: str | None = None,
    ):
        """Open the device or stream (the reader thread starts with the first iteration).

        Args:
            source: V4L2 device index (int or "0") or a URL (http, rtsp, udp, rtp, tcp ...).
            queue_size: frames kept while the engine is busy; older ones are dropped.
            stall_timeout_s: seconds without a frame before StreamError "stream stalled".
            calibration: the camera model or stereo rig, if known.
            layout: "side-by-side" or "top-bottom" for packed stereo input (mode "stereo").
            open_timeout_s: how long opening a URL may take.
            on_end: "stop" (end iteration) or "raise" (StreamError) when the data ends;
                default "stop" for URLs, "raise" for devices.

        Raises:
            StreamError: when the device or URL cannot be opened.
        """
        import cv2

        if queue_size < 1:
            raise InputError(f"queue_size must be at least 1, got {queue_size}")
        self.url = str(source)
        self.device = parse_device(source)
        self.queue_size = queue_size
        self.stall_timeout_s = float(stall_timeout_s)
        self.calibration = calibration
        self.layout = layout
        self.mode = "stereo" if layout else "mono"
        self.on_end = on_end or ("raise" if self.device is not None else "stop")
        if self.on_end not in ("stop", "raise"):
            raise InputError(f"on_end must be 'stop' or 'raise', got {self.on_end!r}")
        self.dropped = 0
        self.received = 0
        self.stopped_reason: str | None = None
        self.end_reason: str | None = None  # why iteration ended normally, for the user
        self._queue: deque[Frame] = deque()
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._error: str | None = None
        # Open the capture: V4L2 for a device index, FFmpeg for a URL (with open/read timeouts;
        # the read timeout lets a stalled reader thread notice close()).
        if self.device is not None:
            cap = cv2.VideoCapture(self.device, cv2.CAP_V4L2)
        else:
            read_ms = int(1000 * (self.stall_timeout_s + 0.5))
            params = [
                cv2.CAP_PROP_OPEN_TIMEOUT_MSEC,
                int(1000 * open_timeout_s),
                cv2.CAP_PROP_READ_TIMEOUT_MSEC,
                read_ms,
            ]
            cap = cv2.VideoCapture(self.url, cv2.CAP_FFMPEG, params)
        if not cap.isOpened():
            cap.release()
            what = "device" if self.device is not None else "stream"
            raise StreamError(f"cannot open live {what}", path=self.url)
        self._cap = cap
        w, h = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        self._size = (w, h) if w > 0 and h > 0 else None
        if self._size is not None and layout is not None:
            self._size = check_layout_size(w, h, layout, self.url)
        self._t0 = self.clock_origin = time.monotonic()

    def __len__(self) -> int:
        return 0

    def frame_size(self) -> tuple[int, int] | None:
        """(width, height) of each view as the stream reports it, or None when unknown."""
        return self._size

    def ground_truth(self) -> None:
        return None

    @property
    def queued(self) -> int:
        """Frames waiting in the queue now."""
        with self._cond:
            return len(self._queue)

    def _reader(self) -> None:
        """Thread body: read frames and push them, dropping the oldest when the queue is full."""
        cap = self._cap
        try:
            while not self._stop.is_set():
                # Read one frame; time a failure to tell a prompt end from a read timeout.
                t_call = time.monotonic()
                ok, image = cap.read()
                now = time.monotonic()
                if not ok or image is None:
                    timed_out = now - t_call >= self.stall_timeout_s
                    reason = "stalled" if timed_out else "ended"
                    self._finish(reason)
                    return
                right = None
                if self.layout is not None:
                    image, right = split_stereo(image, self.layout)
                frame = Frame(
                    index=self.received, timestamp=now - self._t0, image=image, right=right
                )
                # Enqueue; drop the oldest when the engine has fallen behind.
                with self._cond:
                    if len(self._queue) >= self.queue_size:
                        self._queue.popleft()
                        self.dropped += 1
                    self._queue.append(frame)
                    self.received += 1
                    self._cond.notify_all()
            self._finish("closed")
        except Exception as e:  # any reader failure ends the stream as an error
            self._error = f"{type(e).__name__}: {e}"
            self._finish("error")
        finally:
            cap.release()

    def _finish(self, reason: str) -> None:
        with self._cond:
            if self.stopped_reason is None:
                self.stopped_reason = reason
            self._cond.notify_all()

    def __iter__(self) -> Iterator[Frame]:
        if self._stop.is_set():
            return
        if self._thread is None:
            self._thread = threading.Thread(target=self._reader, name="LiveSource", daemon=True)
            self._thread.start()
        try:
            while True:
                with self._cond:
                    # Wait for a frame or the end, at most the stall timeout.
                    deadline = time.monotonic() + self.stall_timeout_s
                    while not self._queue and self.stopped_reason is None:
                        left = deadline - time.monotonic()
                        if left <= 0:
                            break
                        self._cond.wait(left)
                    frame = self._queue.popleft() if self._queue else None
                    reason = self.stopped_reason
                if frame is not None:
                    yield frame
                    continue
                # No frame: a stall, an end of data or an error.
                self._raise_or_end(reason)
                return
        finally:
            self.close()

    def _raise_or_end(self, reason: str | None) -> None:
        """Apply the documented stop rule when the queue is empty."""
        if reason == "error":
            raise StreamError(f"stream reader failed: {self._error}", path=self.url)
        counts = f"{self.received} frames received, {self.dropped} dropped"
        if reason in (None, "stalled"):
            self._stop.set()
            if self.received == 0:
                self._finish("stalled")
                raise StreamError(
                    f"stream opened but delivered no frame in {self.stall_timeout_s:g} s",
                    path=self.url,
                )
            if self.on_end == "raise":
                self._finish("stalled")
                raise StreamError(
                    f"stream stalled: no frame for {self.stall_timeout_s:g} s ({counts})",
                    path=self.url,
                )
            # Quiet after it delivered frames: the sender stopped (UDP/RTP never say so).
            with self._cond:
                self.stopped_reason = "quiet"
            self.end_reason = (
                f"the stream went quiet: no frame for {self.stall_timeout_s:g} s ({counts})"
            )
            log.info("%s: %s", self.url, self.end_reason)
            return
        if reason == "ended":
            if self.received == 0:
                raise StreamError("stream opened but delivered no frame", path=self.url)
            msg = f"stream ended after {self.received} frames ({self.dropped} dropped)"
            if self.on_end == "raise":
                raise StreamError(msg + "; a live source is not expected to end", path=self.url)
            self.end_reason = msg
            log.info("%s: %s", self.url, msg)

    def close(self, timeout_s: float = 2.0) -> None:
        """Stop the reader thread (it exits at its next frame or read timeout).

        Args:
            timeout_s: how long to wait for the thread to finish.
        """
        self._stop.set()
        self._finish("closed")
        if self._thread is None:
            self._cap.release()  # never iterated: the reader thread would have released it
        elif self._thread is not threading.current_thread():
            self._thread.join(timeout_s)

    def __enter__(self) -> LiveSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        stop = getattr(self, "_stop", None)
        if stop is not None:
            stop.set()
