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
        return tiny.fit(tmp_path, *_device_fit_args(), *extra, run=run)

    return fit


# ------------------------------------------------------------------ tests on a device
# ``SIMULUS_TEST_DEVICE=cuda pytest -m device`` re-runs the tests below on the GPU
# (``scripts/gpu_check.sh`` does, stage 5): a test that builds its own modules runs under
# ``torch.set_default_device``, a ``fit_tiny`` one with ``--trainer.accelerator gpu``. Unset (or
# ``cpu``) they run as always. Every entry must name a collected test
# (``tests/test_gpu_check.py`` checks): agent (every phase, cached image tokens, bf16-mixed),
# world model (teacher forcing = imagination, micro-batches) and resume.
DEVICE_TESTS = (
    "tests/test_world_model.py::test_spec3_teacher_forced_block_predictions_equal_the_imagination_steps",
    "tests/test_world_model.py::test_accumulated_micro_batches_equal_the_whole_batch",
    "tests/test_world_model.py::test_spec7_imagination_shapes_and_context_alignment",
    "tests/test_world_model.py::test_a_bf16_mixed_fit_trains_every_phase",
    "tests/test_cli.py::test_fit_runs_all_phases[CartPole-v1]",
    "tests/test_cli.py::test_fit_runs_all_phases[Breakout]",
    "tests/test_cli.py::test_a_stopped_tokenizer_keeps_its_version_and_the_cached_tokens",
    "tests/test_cli.py::test_resume_continues_buffer_and_counters",
    "tests/test_exact_resume.py::test_resumed_run_equals_uninterrupted_run[Breakout]",
)


def _test_device() -> str:
    """``SIMULUS_TEST_DEVICE`` (``cpu`` when unset)."""
    return os.environ.get("SIMULUS_TEST_DEVICE", "cpu") or "cpu"


@pytest.fixture
def test_device() -> torch.device:
    """The device the ``device``-marked tests run on (``SIMULUS_TEST_DEVICE``, default cpu)."""
    return torch.device(_test_device())


def _device_fit_args() -> tuple[str, ...]:
    """The trainer flags of ``fit_tiny`` on the test device (none on the CPU)."""
    return ("--trainer.accelerator", "gpu", "--trainer.devices", "1") if _test_device() == "cuda" else ()


def pytest_configure(config):
    config.addinivalue_line("markers", "device: re-run on SIMULUS_TEST_DEVICE (cuda) when it is set and there "
                                       "(tests/conftest.py DEVICE_TESTS; scripts/gpu_check.sh stage 5)")


def pytest_collection_modifyitems(config, items):
    chosen = set(DEVICE_TESTS)
    for item in items:
        if item.nodeid in chosen or item.nodeid.split("[")[0] in chosen:
            item.add_marker(pytest.mark.device)


@pytest.fixture(autouse=True)
def _on_test_device(request):
    """A ``device``-marked test on ``SIMULUS_TEST_DEVICE``: skipped when that device is not
    here; one that builds its own modules runs with it as torch's default device."""
    device = _test_device()
    if device == "cpu" or request.node.get_closest_marker("device") is None:
        yield
        return
    if device == "cuda" and not torch.cuda.is_available():
        pytest.skip("SIMULUS_TEST_DEVICE=cuda, but torch sees no CUDA device")
    if "fit_tiny" in request.fixturenames:  # the trainer's accelerator moves it (_device_fit_args)
        yield
        return
    torch.set_default_device(device)
    try:
        yield
    finally:
        torch.set_default_device("cpu")
