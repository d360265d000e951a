"""Rewrite the golden files from the code as it is and print what changed:

    python -m tests.golden.regenerate        (from the repository root)

the same as ``python -m pytest tests/golden --update-golden -p no:cacheprovider``."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

if __name__ == "__main__":
    here = Path(__file__).resolve().parent
    sys.exit(pytest.main([str(here), "--update-golden", "-q", "-p", "no:cacheprovider",
                          "--rootdir", str(here.parents[1]), *sys.argv[1:]]))
