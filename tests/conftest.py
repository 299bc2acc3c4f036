"""Shared fixtures of the openlamp test suite."""

from __future__ import annotations

from pathlib import Path

import pytest

# The repo root is the parent of tests/; the real data lives in its sibling folder ../shared/data.
SHARED_DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """Return the shared real-data folder, or skip the test when it is absent."""
    if not SHARED_DATA.is_dir():
        pytest.skip("../shared/data is absent: real-data tests need the shared data folder")
    return SHARED_DATA
