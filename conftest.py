"""Fixtures shared by every test folder (tests/ and services/*/tests/)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent


def shared_data_dir() -> Path:
    """The third-party data sets: $TELEPICK_DATA, else ../shared/data beside the checkout."""
    return Path(os.environ.get("TELEPICK_DATA", REPO.parent / "shared" / "data"))


@pytest.fixture(scope="session")
def shared_data() -> Path:
    path = shared_data_dir()
    if not path.is_dir():
        pytest.fail(f"reference data not found at {path} (set TELEPICK_DATA)")
    return path
