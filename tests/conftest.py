"""Shared test helpers.

``shared_dir``: the real ground-motion records in ../shared/ground_motions beside the repository.
They are not shipped with the project, so tests that need them skip where the folder is absent.
"""

from __future__ import annotations

from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_GROUND_MOTIONS = REPO_ROOT.parent / "shared" / "ground_motions"
SHARED_SKIP_REASON = "needs ../shared/ground_motions (real records are not shipped with the project)"


def require_shared_dir() -> Path:
    """The records folder, or skip the calling test with the stated reason."""
    if not SHARED_GROUND_MOTIONS.is_dir():
        pytest.skip(SHARED_SKIP_REASON)
    return SHARED_GROUND_MOTIONS


@pytest.fixture
def shared_dir() -> Path:
    return require_shared_dir()
