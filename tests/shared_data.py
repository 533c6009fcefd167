"""Where the real reference data of ../shared/data/ lies (read-only; tests only check against it): beside the
project, or where ``CIRCLEPOSE_SHARED_DATA`` says. The benchmarks look it up here too."""

import os
from pathlib import Path

_CANDIDATES = [Path(__file__).resolve().parents[2] / "shared" / "data",
               Path(os.environ.get("CIRCLEPOSE_SHARED_DATA", "/nonexistent"))]


def find_shared(rel: str) -> Path:
    """``rel`` in the first place that has it, else where ../shared/data would hold it (the caller checks)."""
    for base in _CANDIDATES:
        if (base / rel).exists():
            return base / rel
    return _CANDIDATES[0] / rel


def shared_path(rel: str) -> Path:
    """``rel`` (`find_shared`), or the test skipped where no place has it."""
    path = find_shared(rel)
    if not path.exists():
        import pytest

        pytest.skip(f"shared data {rel} not found (set CIRCLEPOSE_SHARED_DATA)")
    return path
