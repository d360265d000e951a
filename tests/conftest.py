"""Shared fixtures: where the measured data lives, the bundled specs, a registry."""

from __future__ import annotations

from pathlib import Path

import pytest

from shared_paths import shared_data_dir


@pytest.fixture
def registry():
    from loopwatch.registry import get_registry

    return get_registry(autoload=False)


@pytest.fixture
def shared_data() -> Path:
    path = shared_data_dir()
    if not path.is_dir():
        pytest.skip(f"measured data not found at {path} (set LOOPWATCH_DATA to its folder)")
    return path
