"""Fixtures shared by the test modules. What module-level code needs too (constants in
parametrize lists, module-scoped fixtures, subprocess command lines) is importable from
``helpers.tiny``; these fixtures are the same for test functions."""

from __future__ import annotations

from pathlib import Path

import pytest

from helpers import tiny


@pytest.fixture
def repo_root() -> Path:
    """The repository (``configs/``, ``notebooks/``, ``src/``)."""
    return tiny.ROOT


@pytest.fixture
def tiny_config() -> str:
    """The path of ``configs/tiny.yaml``, as ``--config`` takes it."""
    return tiny.TINY


@pytest.fixture
def fit_tiny(tmp_path):
    """``fit_tiny(*extra, run="run")``: ``simulus fit`` of the tiny config with ``extra`` flags into
    ``tmp_path / run``, in this process; returns the ``SimulusCLI``."""

    def fit(*extra: str, run: str = "run"):
        return tiny.fit(tmp_path, *extra, run=run)

    return fit
