"""``kill -9`` at the worst moments (issue 12): during collection, during a world-model
step, halfway through a checkpoint write, and under DDP between the replay shards and
the checkpoint. After each, ``--ckpt_path last`` resumes from the newest complete
checkpoint: at most the killed epoch is lost, the run never restarts from scratch,
and the replay buffer holds exactly the environment steps counted."""

from __future__ import annotations

import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from helpers.tiny import HELPERS, fit_command, quiet_env, tiny_args

KILLER = str(HELPERS / "killer.py")
STEPS = 40  # env steps per epoch in the tiny config
COMMON = ["--model.schedule.collection_epochs", "4", "--trainer.max_epochs", "4"]


def _fit_killed(run: Path, moment: str, n: int, *extra, group: bool = False) -> subprocess.CompletedProcess:
    cmd = [sys.executable, KILLER, *(["--group"] if group else []), moment, str(n), "--",
           *tiny_args("fit", run, *COMMON, *extra)]
    # its own session: a group kill takes every DDP rank and nothing else
    proc = subprocess.run(cmd, env=quiet_env(), capture_output=True, text=True, timeout=600, start_new_session=True)
    assert proc.returncode == -signal.SIGKILL, f"not killed ({proc.returncode}):\n{proc.stderr[-3000:]}"
    return proc


def _resume(run: Path, *extra) -> subprocess.CompletedProcess:
    cmd = fit_command(run, *COMMON, "--ckpt_path", "last", *extra)
    proc = subprocess.run(cmd, env=quiet_env(), capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, f"resume failed ({proc.returncode}):\n{proc.stderr[-3000:]}"
    return proc


def _saved(run: Path) -> dict:
    return torch.load(run / "checkpoints" / "last.ckpt", weights_only=True, map_location="cpu")["ReplayDataModule"]


@pytest.mark.parametrize("moment, n, epochs_done", [
    ("collect", 2 * STEPS + 17, 2),  # inside epoch 3's collection
    ("wm_step", 5, 2),  # epoch 3's first world-model step (2 per epoch)
    ("ckpt_write", 3, 2),  # halfway through epoch 3's checkpoint
])
def test_a_kill_loses_at_most_the_current_epoch(tmp_path, moment, n, epochs_done):
    run = tmp_path / "run"
    _fit_killed(run, moment, n)
    before = _saved(run)
    assert before["env_steps"] == epochs_done * STEPS  # the last complete checkpoint: nothing newer, nothing lost
    leftovers = [p.name for p in (run / "checkpoints").iterdir() if p.name.startswith(".")]
    proc = _resume(run)
    assert "resuming from" in proc.stderr
    after = _saved(run)
    assert after["planned_epochs"] == 4 and after["env_steps"] == 4 * STEPS
    assert after["buffer"]["size"] == after["env_steps"]  # the buffer holds exactly the steps counted
    assert not [p for p in (run / "checkpoints").iterdir() if p.name.startswith(".")]  # orphans removed
    if moment == "ckpt_write":
        assert leftovers, "the half-written temporary checkpoint should have been left by the kill"


def test_a_ddp_kill_between_shards_and_checkpoint_resumes_consistently(tmp_path):
    run = tmp_path / "ddp"
    ddp = ["--trainer.accelerator", "cpu", "--trainer.devices", "2", "--trainer.strategy", "ddp"]
    _fit_killed(run, "after_shards", 3, *ddp, group=True)  # epoch 3's shards are written, its checkpoint is not
    before = _saved(run)
    assert before["env_steps"] == 2 * STEPS and before["shards"] == ["replay/rank0-epoch000002.pt",
                                                                   "replay/rank1-epoch000002.pt"]
    assert (run / "replay" / "rank0-epoch000003.pt").exists()  # the newer shard that no checkpoint names
    _resume(run, *ddp)
    after = _saved(run)
    assert after["env_steps"] == 4 * STEPS
    sizes = [torch.load(run / shard, weights_only=True)["buffer"]["size"] for shard in after["shards"]]
    assert sum(sizes) == after["env_steps"] and sizes == [2 * STEPS, 2 * STEPS]
