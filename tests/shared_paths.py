"""Paths the tests share: the repository, its specs, the measured data beside it."""

from __future__ import annotations

import os
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SPECS = REPO / "specs"
CONFIGS = SPECS / "configs"
SCENARIOS = SPECS / "scenarios"


def shared_data_dir() -> Path:
    """../shared/data beside the repository, or $LOOPWATCH_DATA."""
    env = os.environ.get("LOOPWATCH_DATA")
    return Path(env) if env else REPO.parent / "shared" / "data"
