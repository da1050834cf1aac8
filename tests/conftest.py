"""Fixtures shared by the test modules. What module-level code needs too (constants in
parametrize lists, module-scoped fixtures, subprocess command lines) is importable from
``helpers.tiny``; these fixtures are the same for test functions."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

from helpers import tiny

# One intra-op thread for the tests' tiny models, in this process and the subprocesses it
# starts (unless OMP_NUM_THREADS is set): a second thread only adds synchronisation to ops
# this small, and when the other core is busy it costs far more (2026-12-17, with a training
# run on the other vCPU of a 2-vCPU machine: tests/test_cli.py + test_exact_resume.py took
# 707 s at 2 threads, 94 s at 1).
os.environ.setdefault("OMP_NUM_THREADS", "1")
torch.set_num_threads(int(os.environ["OMP_NUM_THREADS"]))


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
