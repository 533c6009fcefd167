"""Where the real reference data of ../shared/data/ lies (read-only; tests only check against it)."""

import os
from pathlib import Path

import pytest

_CANDIDATES = [Path(__file__).resolve().parents[2] / "shared" / "data",
               Path(os.environ.get("CIRCLEPOSE_SHARED_DATA", "/nonexistent"))]


def shared_path(rel: str) -> Path:
    for base in _CANDIDATES:
        if (base / rel).exists():
            return base / rel
    pytest.skip(f"shared data {rel} not found (set CIRCLEPOSE_SHARED_DATA)")
