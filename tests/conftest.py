"""Shared test fixtures. Tests may use the team's meshes in ../shared/meshes (skipped where absent);
the product itself never needs them."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_MESHES = REPO.parent / "shared" / "meshes"


@pytest.fixture(scope="session")
def shared_meshes() -> Path:
    """The folder with spot/, fish/ and penguin/ (see its README for what each has)."""
    if not SHARED_MESHES.is_dir():
        pytest.skip(f"{SHARED_MESHES} not present on this machine")
    return SHARED_MESHES
