"""Locate ../shared/data (or $NM_SHARED_DATA); tests that need it skip when absent."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def shared_data() -> Path | None:
    env = os.environ.get("NM_SHARED_DATA")
    for cand in ([Path(env)] if env else []) + [REPO.parent / "shared" / "data"]:
        if cand.is_dir():
            return cand
    return None


def require_shared(*parts: str) -> Path:
    """Path under the shared data folder, or skip the test with the reason."""
    root = shared_data()
    if root is None:
        pytest.skip("third-party data absent: set NM_SHARED_DATA or place it in ../shared/data")
    path = root.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"third-party data absent: {path}")
    return path
