"""SIGTERM (a scheduler's preemption): the run stops soon, even inside a long
evaluation, exits 143 (not 0), and leaves an intact checkpoint to resume from."""

from __future__ import annotations

import signal
import subprocess
import time
from pathlib import Path

import pytest
import torch

from helpers.tiny import fit_command, quiet_env


def _start(run: Path, *extra) -> subprocess.Popen:
    return subprocess.Popen(fit_command(run, *extra), env=quiet_env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True)


def _wait_for(path: Path, proc: subprocess.Popen, timeout: float = 240) -> None:
    t0 = time.time()
    while not path.exists():
        if proc.poll() is not None:
            pytest.fail(f"fit ended ({proc.returncode}) before {path} appeared:\n{proc.stderr.read()[-2000:]}")
        if time.time() - t0 > timeout:
            proc.kill()
            pytest.fail(f"{path} did not appear in {timeout} s")
        time.sleep(0.2)


def _terminate(proc: subprocess.Popen, timeout: float = 60, sig=signal.SIGTERM) -> tuple[int, float, str]:
    t0 = time.time()
    proc.send_signal(sig)
    try:
        _, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        pytest.fail(f"SIGTERM did not stop the run within {timeout} s")
    return proc.returncode, time.time() - t0, err


def test_sigterm_in_the_final_evaluation_stops_it_and_exits_143(tmp_path):
    run = tmp_path / "run"
    # a final evaluation of many episodes: it starts right after the last checkpoint
    proc = _start(run, "--trainer.max_epochs", "1", "--model.schedule.collection_epochs", "1",
                  "--trainer.callbacks", "[{class_path: simulus.evaluation.callback.EvaluationCallback, init_args: "
                  "{every_n_epochs: 0, final_episodes: 100000, num_envs: 2}}]")
    _wait_for(run / "checkpoints" / "last.ckpt", proc)
    time.sleep(2.0)
    code, took, err = _terminate(proc)
    assert code == 143 and "stopped by SIGTERM" in err
    assert took < 30
    assert not (run / "results.json").exists()  # no partial evaluation passes for a result


def test_sigterm_during_training_exits_143_with_a_checkpoint_to_resume(tmp_path):
    run = tmp_path / "run"
    proc = _start(run, "--trainer.max_epochs", "200", "--model.schedule.collection_epochs", "200")
    _wait_for(run / "checkpoints" / "last.ckpt", proc)
    code, _, err = _terminate(proc)
    assert code == 143 and "resume with --ckpt_path last" in err
    state = torch.load(run / "checkpoints" / "last.ckpt", weights_only=True)
    assert state["ReplayDataModule"]["env_steps"] >= 40


def test_sigusr1_stops_like_sigterm_and_the_run_resumes(tmp_path):
    run = tmp_path / "run"
    proc = _start(run, "--trainer.max_epochs", "200", "--model.schedule.collection_epochs", "200")
    _wait_for(run / "checkpoints" / "last.ckpt", proc)
    code, took, err = _terminate(proc, sig=signal.SIGUSR1)
    assert code == 143 and "resume with --ckpt_path last" in err and took < 30
    saved = torch.load(run / "checkpoints" / "last.ckpt", weights_only=True)["ReplayDataModule"]["env_steps"]
    assert saved >= 40 and not list(run.glob("hpc_ckpt*"))
