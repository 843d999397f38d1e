"""Typed project errors. Each names the file, the frame and what was expected."""

from __future__ import annotations


class EndofuseError(Exception):
    """Base of every error the CLI turns into one line and a non-zero exit."""

    def __init__(self, message: str, *, path: object | None = None, frame: int | None = None):
        self.path = None if path is None else str(path)
        self.frame = frame
        where = []
        if self.path is not None:
            where.append(self.path)
        if frame is not None:
            where.append(f"frame {frame}")
        self.message = message
        super().__init__(f"{': '.join(where)}: {message}" if where else message)


class InputError(EndofuseError):
    """A file or folder is missing, empty, unreadable or of the wrong kind."""


class CalibrationError(EndofuseError):
    """A calibration file is malformed or does not match the images."""


class FrameError(EndofuseError):
    """A frame could not be decoded or has the wrong size."""


class StreamError(EndofuseError):
    """A live stream could not be opened, stalled or died."""


class TrackingError(EndofuseError):
    """Tracking could not start (for example no features at all in the first frame)."""
