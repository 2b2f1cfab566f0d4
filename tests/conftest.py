"""Fixtures shared by the whole suite."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
# Real photos for tests live beside the checkout (../shared/data); CI lays a copy there too.
SHARED_DATA = Path(os.environ.get("BTFCAP_SHARED_DATA", REPO.parent / "shared" / "data"))


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The folder of real photos for tests; the test is skipped (with the reason) without it."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real test photos not found at {SHARED_DATA} (set BTFCAP_SHARED_DATA)")
    return SHARED_DATA
