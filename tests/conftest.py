"""Shared fixtures: the bundled networks and the third-party data folder (skipped when absent)."""

from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
NETWORKS = ROOT / "networks"
SHARED_DATA = ROOT.parent / "shared" / "data"


@pytest.fixture
def grid_cfg() -> Path:
    """The smallest bundled scenario (3x3 signalised grid)."""
    return NETWORKS / "grid" / "grid.sumocfg"


@pytest.fixture
def shared_data() -> Path:
    if not SHARED_DATA.is_dir():
        pytest.skip(f"third-party data not present at {SHARED_DATA}")
    return SHARED_DATA
