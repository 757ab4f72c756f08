"""Shared pytest helpers for the lepex_ros test suite.

The package is installed in editable mode into .venv (see the Makefile), so
tests import ``lepex_ros`` directly; no sys.path manipulation is needed.
"""

from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope='session')
def repo_root() -> Path:
    """Absolute path of the repository root (the directory holding package.xml)."""
    return REPO_ROOT
