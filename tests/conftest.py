"""Shared fixtures. Real-data tests use `shared_data`: they skip with a reason when ../shared/data
is absent and fail instead when ENDOFUSE_REQUIRE_DATA=1 (CI sets it)."""

from __future__ import annotations

import os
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
