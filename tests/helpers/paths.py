"""Where the tests find data: the repository's own ``tests/data`` (always there) and the sibling ``../shared``
folder (real test images and the full metric vectors; tests that need it skip with a message when it is absent)."""

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
SHARED = REPO.parent / "shared"
TEST_DATA = REPO / "tests" / "data"


def shared_path(*parts: str) -> Path:
    """Path under ../shared, or skip the test with a clear message when it is absent."""
    p = SHARED.joinpath(*parts)
    if not p.exists():
        pytest.skip(f"shared test data not found at {p} (tests expect ../shared beside the repo root)")
    return p
