"""The user's terminal belongs to the product: native libraries' stderr is kept off it.

libpng ("libpng error: IDAT: CRC error"), FFmpeg ("[h264 @ 0x...] Invalid NAL unit size"),
OpenCV's own logging ("[ WARN:0@1.2] global loadsave.cpp ...") and Rerun's Rust logger write
straight to file descriptor 2, from any thread, around the product's own one-line error.
`keep_native_stderr_off_terminal` moves fd 2 onto a pipe whose lines are logged at DEBUG
(logger "endofuse.native", shown with a DEBUG log level), and points Python's sys.stderr (logging,
typer, tqdm, tracebacks) at a duplicate of the original terminal descriptor.
"""

from __future__ import annotations

import logging
import os
import sys
import threading

log = logging.getLogger("endofuse.native")

_installed = False


def silence_opencv() -> None:
    """OpenCV's logging off, and FFmpeg's below every level (before the first capture opens)."""
    os.environ.setdefault("OPENCV_LOG_LEVEL", "SILENT")
    os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")  # AV_LOG_QUIET
    import cv2

    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)


def keep_native_stderr_off_terminal() -> None:
    """Send what native code writes to fd 2 to DEBUG logging; Python's stderr stays the terminal.

    Call once, early (before logging is configured, so its handler writes to the new
    sys.stderr). Later calls do nothing.
    """
    global _installed
    if _installed:
        return
    _installed = True
    sys.stderr.flush()
    # Python's stderr: a duplicate of the terminal's descriptor, line buffered as before.
    terminal = os.dup(2)
    sys.stderr = os.fdopen(terminal, "w", buffering=1, encoding=sys.stderr.encoding or "utf-8")
    # fd 2 (what C/C++/Rust code writes to): a pipe drained by a daemon thread.
    r, w = os.pipe()
    os.dup2(w, 2)
    os.close(w)
    threading.Thread(target=_drain, args=(r,), name="native-stderr", daemon=True).start()


def _drain(fd: int) -> None:
    with os.fdopen(fd, "r", encoding="utf-8", errors="replace") as pipe:
        for line in pipe:
            if line.strip():
                log.debug("%s", line.rstrip())


def crash_line(exc: BaseException) -> str:
    """Write an unexpected exception's traceback to a file; the one line that tells the user.

    Args:
        exc: the exception being handled (a bug: bad input raises an EndofuseError instead).

    Returns:
        "TypeName: first line of the message (traceback in FILE; please report it)".
    """
    import tempfile
    import traceback

    fd, path = tempfile.mkstemp(prefix="endofuse-crash-", suffix=".txt")
    with os.fdopen(fd, "w") as f:
        f.write("".join(traceback.format_exception(exc)))
    first = (str(exc).strip().splitlines() or [""])[0]
    return f"{type(exc).__name__}: {first} (traceback in {path}; please report it)"
