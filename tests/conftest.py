"""Shared pytest fixtures."""

from __future__ import annotations

from pathlib import Path

import pytest
from touched_modules import pytest_configure, pytest_sessionfinish  # noqa: F401 (hooks)

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """``../shared/data`` next to the repository, or skip when it is absent."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"third-party data folder {SHARED_DATA} is absent")
    return SHARED_DATA
