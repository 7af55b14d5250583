"""Shared fixtures. Real data: $GPFACTORS_DATA or ../shared/data beside the repository."""

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def shared_data_root() -> Path | None:
    """The real-data root (holds ``cloth/``), or None where it is absent."""
    env = os.environ.get("GPFACTORS_DATA")
    root = Path(env) if env else REPO.parent / "shared" / "data"
    return root if root.is_dir() else None


@pytest.fixture(scope="session")
def cloth_data_dir() -> Path:
    """``<data root>/cloth``; skips the test with a reason where the real data is absent."""
    root = shared_data_root()
    if root is None or not (root / "cloth").is_dir():
        pytest.skip("real cloth data not found: set GPFACTORS_DATA or place it in ../shared/data/cloth")
    return root / "cloth"
