"""Shared fixtures: the default cell config."""

from __future__ import annotations

import pytest

from gateway.config import CellConfig, load_config


@pytest.fixture(scope="session")
def cfg() -> CellConfig:
    """The project's default cell (config/cell.yaml)."""
    return load_config()
