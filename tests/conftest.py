"""Shared fixtures. ``shared_dir`` is ``../shared`` beside the clone; tests that need it skip when absent."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    if not (SHARED / "data" / "tracks").is_dir():
        pytest.skip(f"{SHARED} is absent (present in CI, not on a user's machine)")
    return SHARED


@pytest.fixture(scope="session")
def livic_path(shared_dir: Path) -> Path:
    return shared_dir / "data" / "tracks" / "livic_satory.csv"


@pytest.fixture(scope="session")
def scaner_path(shared_dir: Path) -> Path:
    return shared_dir / "data" / "tracks" / "scaner_test_track.csv"
