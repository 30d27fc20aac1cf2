from __future__ import annotations

from pathlib import Path

import pytest

from herd_core.assets import shared_data_dir


@pytest.fixture
def shared_data() -> Path:
    """The third-party reference data (../shared/data); skips the test when absent."""
    root = shared_data_dir()
    if root is None:
        pytest.skip("reference data not found: set HERD_DATA_DIR or place shared/data beside the repo")
    return root
