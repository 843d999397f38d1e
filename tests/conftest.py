"""Shared fixtures. Real-data tests use `shared_data`: they skip with a reason when ../shared/data
is absent and fail instead when ENDOFUSE_REQUIRE_DATA=1 (CI sets it)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("ENDOFUSE_SHARED_DATA", ROOT.parent / "shared" / "data"))
REQUIRE_DATA = os.environ.get("ENDOFUSE_REQUIRE_DATA") == "1"


def require_data(*parts: str) -> Path:
    """Path to a real data set below ../shared/data; skip (or fail under CI) when it is absent."""
    p = SHARED_DATA.joinpath(*parts)
    if not p.exists():
        msg = f"real data not found: {p}"
        if REQUIRE_DATA:
            pytest.fail(msg + " (ENDOFUSE_REQUIRE_DATA=1)")
        pytest.skip(msg)
    return p


@pytest.fixture
def shared_data() -> Path:
    return require_data()


def scan_dots_cli(image, rig, folder: Path) -> tuple[Path, Path]:
    """Write a dot image and its rig to folder and run `endofuse scan dots` on them through the
    CLI: (rig file, points.ply)."""
    import cv2
    from typer.testing import CliRunner

    from frontends.cli_scan import app as scan_app
    from frontends.rig_io import save_rig

    cv2.imwrite(str(folder / "dots.png"), image)
    rig_file = save_rig(folder / "rig.yaml", rig)
    args = ["dots", str(folder / "dots.png"), "--rig", str(rig_file), "--out", str(folder)]
    r = CliRunner().invoke(scan_app, args)
    assert r.exit_code == 0, r.output
    return rig_file, folder / "points.ply"


def endofuse_cli(
    *args: object, check: bool = True, timeout: float = 1800
) -> subprocess.CompletedProcess:
    """Run `endofuse ARGS` as a user does (a subprocess from the project root); with check, a
    non-zero exit fails the test with the command's output."""
    cmd = [sys.executable, "-m", "frontends.cli", *map(str, args)]
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=timeout)
    if check and p.returncode != 0:
        raise AssertionError(f"endofuse {' '.join(map(str, args))} failed:\n{p.stdout}\n{p.stderr}")
    return p
