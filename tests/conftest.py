"""Shared fixtures. Tests mirror the package tree: tests/tracking/test_stereo.py tests tracking/stereo.py."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
TEST_DATA = REPO / "tests" / "data"


def _shared_data_dir() -> Path:
    env = os.environ.get("BREASTNAV_SHARED_DATA")
    return Path(env) if env else REPO.parent / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """`../shared/data` (or $BREASTNAV_SHARED_DATA); tests using it skip with the reason where it is absent."""
    path = _shared_data_dir()
    if not path.is_dir():
        pytest.skip(f"shared data folder {path} is absent (set BREASTNAV_SHARED_DATA to use it)")
    return path


@pytest.fixture(scope="session")
def test_data() -> Path:
    """Small real-data fixtures copied into the repo (always present): tests/data."""
    return TEST_DATA
