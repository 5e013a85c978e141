"""Fixtures of the data tests: the committed tiny NOCS set (tests/data/make_fixture.sh regenerates it)."""
from pathlib import Path

import pytest

FIXTURE = Path(__file__).parent / "fixtures" / "nocs_tiny"


@pytest.fixture(scope="session")
def nocs_tiny() -> Path:
    """Root of the tiny generated set: 6 train + 4 test images, 160x120, disjoint shapes."""
    assert (FIXTURE / "train_list.txt").exists(), "run tests/data/make_fixture.sh"
    return FIXTURE
