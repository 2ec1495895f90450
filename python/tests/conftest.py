"""Shared paths for the Python tests (run from the repository root or python/)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
DATA = Path(__file__).resolve().parent / "data"


@pytest.fixture
def root() -> Path:
    return ROOT


@pytest.fixture
def learner() -> Path:
    """The learner binary (CMAPPO_LEARNER, else target/debug/learner)."""
    path = Path(os.environ.get("CMAPPO_LEARNER", ROOT / "target" / "debug" / "learner"))
    if not path.is_file():
        pytest.fail(f"{path}: build the learner first (cargo build -p cmappo-learner)")
    return path
