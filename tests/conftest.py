import os
from pathlib import Path

import pytest

# Commands run by tests start and end their own farms: a warm farm (coordinator/warm.py) would outlive the
# test that started it. tests/test_warm.py turns it on for itself, in a directory of its own.
os.environ["STACKCAUSE_WARM_FARM"] = "0"

REPO = Path(__file__).resolve().parent.parent


@pytest.fixture
def repo_root() -> Path:
    return REPO


@pytest.fixture
def examples_dir() -> Path:
    return REPO / "examples"
