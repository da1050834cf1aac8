"""The tiny config (``configs/tiny.yaml``: 40 env steps and 2 steps of each phase per epoch,
2 epochs) and the ways the tests run it: in this process through ``SimulusCLI``, or as a
``python -m simulus.cli`` subprocess. ``tests/conftest.py`` offers the same as fixtures."""

from __future__ import annotations

import os
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]  # the repository
CONFIGS = ROOT / "configs"
TINY = str(CONFIGS / "tiny.yaml")
HELPERS = Path(__file__).resolve().parent  # tests/helpers: ddp_probe.py, killer.py


def tiny_args(command: str, root_dir, *extra: str) -> list[str]:
    """``simulus COMMAND`` arguments: the tiny config, writing into ``root_dir``, then ``extra``."""
    return [command, "--config", TINY, "--trainer.default_root_dir", str(root_dir), *extra]


def run_tiny(command: str, root_dir, *extra: str):
    """``simulus COMMAND`` (fit, validate, test) on the tiny config in this process; the ``SimulusCLI``."""
    from simulus.cli import SimulusCLI

    return SimulusCLI(args=tiny_args(command, root_dir, *extra))


def fit_into(root_dir, *extra: str):
    """``simulus fit`` of the tiny config into the run directory ``root_dir``."""
    return run_tiny("fit", root_dir, *extra)


def fit(tmp_path, *extra: str, run: str = "run"):
    """``simulus fit`` of the tiny config into ``tmp_path / run``."""
    return fit_into(Path(tmp_path) / run, *extra)


def fit_command(root_dir, *extra: str) -> list[str]:
    """The command line of a ``simulus fit`` subprocess of the tiny config into ``root_dir``."""
    return [sys.executable, "-m", "simulus.cli", *tiny_args("fit", root_dir, *extra)]


def quiet_env(**extra: str) -> dict[str, str]:
    """The environment of a ``simulus`` subprocess: no warnings, one OpenMP thread (2-core runners), ``extra``."""
    return {**os.environ, "PYTHONWARNINGS": "ignore", "OMP_NUM_THREADS": "1", **extra}
