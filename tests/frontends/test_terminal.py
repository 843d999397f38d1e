"""One-line errors stay one line: `endofuse run` as a user runs it (a subprocess, stderr not a
terminal) on bad input prints exactly its own error line on stderr, exit 2: no libpng, FFmpeg or
OpenCV message around it, no traceback, no progress bar."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
REC = ROOT / "recordings" / "default"
FFMPEG = shutil.which("ffmpeg")


def endofuse_run(*args: str | Path) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "frontends.cli", "run", *map(str, args)]
    return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)


def one_error_line(p: subprocess.CompletedProcess) -> str:
    """The only stderr line, which must be the product's error (exit 2)."""
    lines = p.stderr.splitlines()
    assert p.returncode == 2, p.stderr
    assert len(lines) == 1, p.stderr
    assert lines[0].startswith("endofuse: error: ")
    return lines[0].removeprefix("endofuse: error: ")


def frames_of(video: Path, n: int) -> list[np.ndarray]:
    cap = cv2.VideoCapture(str(video))
    frames = [cap.read()[1] for _ in range(n)]
    cap.release()
    return frames


def test_nan_in_k_is_one_line_naming_file_and_key(tmp_path: Path) -> None:
    text = (REC / "calib.yaml").read_text()
    assert "data: [ 520., 0., 322.," in text
    calib = tmp_path / "calib.yaml"
    calib.write_text(text.replace("data: [ 520., 0., 322.,", "data: [ .nan, 0., 322.,"))
    msg = one_error_line(endofuse_run("--calib", calib, "--out", tmp_path / "run"))
    assert msg == (
        f"{calib}: K1 is not a finite 3x3 matrix ([[nan, 0.0, 322.0], [0.0, 521.0, 238.0], "
        "[0.0, 0.0, 1.0]]): expected [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] in pixels"
    )
    assert not (tmp_path / "run" / "run.json").exists()  # refused before the run started


def test_wrong_keys_name_the_missing_keys_not_a_python_argument(tmp_path: Path) -> None:
    text = (REC / "calib.yaml").read_text().replace("K1:", "KK1:").replace("D1:", "DD1:")
    text = text.replace("image_width: 640\n", "").replace("image_height: 480\n", "")
    calib = tmp_path / "calib.yaml"
    calib.write_text(text)
    msg = one_error_line(endofuse_run("--calib", calib, "--out", tmp_path / "run"))
    assert msg.startswith(f"{calib}: missing keys K1, D1, image_width, image_height (keys found: ")
    assert "=" not in msg and "(w, h)" not in msg  # no Python argument suggested


def test_all_black_frames_are_one_line(tmp_path: Path) -> None:
    black = np.zeros((480, 640, 3), np.uint8)
    for side in ("left", "right"):
        (tmp_path / "black" / side).mkdir(parents=True)
        for i in range(8):
            cv2.imwrite(str(tmp_path / "black" / side / f"{i:04d}.png"), black)
    out = tmp_path / "run"
    msg = one_error_line(
        endofuse_run(tmp_path / "black", "--calib", REC / "calib.yaml", "--out", out)
    )
    assert msg == (
        f"{tmp_path / 'black'}: none of the 8 frames got a pose: no trackable features in any "
        "(black, blank or textureless images?)"
    )
    import json

    info = json.loads((out / "run.json").read_text())
    assert info["status"] == "error" and info["tracking_losses"] == 8 and info["keyframes"] == 0


def test_corrupt_png_is_one_line_without_libpng(tmp_path: Path) -> None:
    folder = tmp_path / "frames"
    folder.mkdir()
    for i, im in enumerate(frames_of(REC / "left.mp4", 3)):
        cv2.imwrite(str(folder / f"{i:04d}.png"), im)
    data = bytearray((folder / "0001.png").read_bytes())
    data[len(data) // 2 : len(data) // 2 + 400] = bytes(400)  # an IDAT chunk: CRC error
    (folder / "0001.png").write_bytes(bytes(data))
    # libpng does print its error to stderr on this file (checked in a bare process).
    read = f"import cv2; assert cv2.imread({str(folder / '0001.png')!r}) is None"
    probe = subprocess.run(
        [sys.executable, "-c", read],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert probe.returncode == 0 and "libpng error" in probe.stderr
    args = ("--calib", REC / "calib.yaml", "--mode", "mono", "--out", tmp_path / "run")
    msg = one_error_line(endofuse_run(folder, *args))
    assert msg == f"{folder / '0001.png'}: frame 1: cannot decode image (corrupt or not an image)"


@pytest.mark.skipif(FFMPEG is None, reason="ffmpeg not installed")
def test_truncated_video_is_one_line_without_ffmpeg(tmp_path: Path) -> None:
    clip = tmp_path / "clip.mp4"
    cmd = [
        FFMPEG, "-y", "-loglevel", "error", "-i", str(REC / "left.mp4"), "-frames:v", "24",
        "-c:v", "libx264", "-g", "6", "-movflags", "+faststart", str(clip),
    ]  # fmt: skip
    subprocess.run(cmd, check=True, timeout=60)
    data = clip.read_bytes()
    cut = tmp_path / "cut.mp4"
    cut.write_bytes(data[: len(data) // 2])  # the index (moov) first: the frames are cut
    probe = subprocess.run(
        [sys.executable, "-c", f"import cv2; c = cv2.VideoCapture({str(cut)!r})\n"
         "while c.read()[0]: pass"],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert "partial file" in probe.stderr  # FFmpeg does complain on stderr
    args = ("--calib", REC / "calib.yaml", "--mode", "mono", "--out", tmp_path / "run")
    msg = one_error_line(endofuse_run(cut, *args))
    assert msg.startswith(f"{cut}: frame ") and "video stopped decoding after" in msg


def test_an_internal_error_is_one_line_with_the_traceback_in_a_file() -> None:
    """A bug (not bad input) still gives one line, exit 3; the traceback goes to a file."""
    code = (
        "import frontends.cli as cli\n"
        "def boom():\n"
        "    raise ValueError('attempt to get argmin of an empty sequence\\nsecond line')\n"
        "cli.app = boom\n"
        "cli.main()\n"
    )
    p = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120
    )
    lines = p.stderr.splitlines()
    assert p.returncode == 3 and len(lines) == 1, p.stderr
    head = "endofuse: internal error: ValueError: attempt to get argmin of an empty sequence "
    assert lines[0].startswith(head + "(traceback in ") and lines[0].endswith("; please report it)")
    report = Path(lines[0].removeprefix(head + "(traceback in ").split(";")[0])
    try:
        text = report.read_text()
        assert text.startswith("Traceback (most recent call last):")
        assert "in boom" in text and text.rstrip().endswith("second line")
    finally:
        report.unlink()
