"""Shared fixtures. Real data is read from a data root (env PENG_GEO_DATA, default ../shared/data); tests that need
it skip, saying why, when it is absent."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]


def _data_root() -> Path:
    return Path(os.environ.get("PENG_GEO_DATA", REPO_ROOT.parent / "shared" / "data"))


@pytest.fixture(scope="session")
def data_root() -> Path:
    """The real-data root; skips the test when it does not exist."""
    root = _data_root()
    if not root.is_dir():
        pytest.skip(f"real data root {root} is absent (set PENG_GEO_DATA to the folder holding shared/data)")
    return root
