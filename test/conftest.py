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


@pytest.fixture(scope='session')
def rig() -> Path:
    """The shipped rig configuration, config/paper_rig.yaml."""
    return REPO_ROOT / 'config' / 'paper_rig.yaml'


@pytest.fixture(scope='session')
def shipped_box() -> Path:
    """The shipped uncertainty box of `lepex campaign`, config/uncertainty_box.yaml."""
    return REPO_ROOT / 'config' / 'uncertainty_box.yaml'


@pytest.fixture(scope='session')
def cfg(repo_root):
    """The paper rig configuration (config/paper_rig.yaml), validated."""
    from lepex_ros.core.params import load_config
    return load_config(repo_root / 'config' / 'paper_rig.yaml')


@pytest.fixture(scope='session')
def c(cfg):
    """Eq. (1) coefficients of the paper rig."""
    from lepex_ros.core.model import coefficients
    return coefficients(cfg.plant)
