"""Crash-safe checkpoints (simulus.checkpointing): atomic writes, a last.ckpt that never
dangles, CRC-verified resume, a checkpoint every epoch, and named errors for
checkpoints that do not fit the run."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

from helpers.tiny import fit_into, run_tiny

from simulus.checkpointing import TMP_MARK, atomic_torch_save, clean_orphans, resolve_last, verify_checkpoint


def flip_a_byte(path: Path, where: float = 0.5) -> None:
    data = bytearray(path.read_bytes())
    data[int(len(data) * where)] ^= 0xFF
    path.write_bytes(bytes(data))


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    run = tmp_path_factory.mktemp("ckpt") / "run"
    fit_into(run, "--trainer.max_epochs", "2", "--model.schedule.collection_epochs", "4")
    return run


def test_atomic_save_leaves_only_the_file(tmp_path):
    atomic_torch_save({"x": torch.ones(3)}, tmp_path / "a.ckpt")
    assert [p.name for p in tmp_path.iterdir()] == ["a.ckpt"]
    assert verify_checkpoint(tmp_path / "a.ckpt") is None


def test_orphans_of_a_killed_save_are_removed(tmp_path):
    (tmp_path / f".epoch=3-step=9.ckpt{TMP_MARK}123").write_bytes(b"half a checkpoint")
    (tmp_path / "epoch=2-step=6.ckpt").write_bytes(b"kept")
    assert [p.name for p in clean_orphans(tmp_path)] == [f".epoch=3-step=9.ckpt{TMP_MARK}123"]
    assert [p.name for p in tmp_path.iterdir()] == ["epoch=2-step=6.ckpt"]


def test_a_run_keeps_one_checkpoint_and_a_last_link_to_it(run):
    checkpoints = run / "checkpoints"
    names = sorted(p.name for p in checkpoints.iterdir())
    assert names == ["epoch=1-step=8.ckpt", "last.ckpt"]
    assert (checkpoints / "last.ckpt").resolve() == (checkpoints / "epoch=1-step=8.ckpt").resolve()
    assert resolve_last(run) == checkpoints / "epoch=1-step=8.ckpt"


def test_a_flipped_bit_is_detected(run, tmp_path):
    bad = tmp_path / "bad.ckpt"
    bad.write_bytes((run / "checkpoints" / "epoch=1-step=8.ckpt").read_bytes())
    flip_a_byte(bad)
    assert "CRC" in verify_checkpoint(bad) or "not a complete" in verify_checkpoint(bad)
    with pytest.raises(ValueError, match="corrupt"):
        run_tiny("test", tmp_path / "t", "--ckpt_path", str(bad))


def test_resume_last_takes_the_newest_intact_checkpoint(tmp_path):
    run = tmp_path / "run"
    fit_into(run, "--trainer.max_epochs", "2", "--model.schedule.collection_epochs", "4")
    checkpoints = run / "checkpoints"
    good = checkpoints / "epoch=1-step=8.ckpt"
    # a newer checkpoint that was cut short, and last.ckpt dangling (a kill between delete and relink)
    broken = checkpoints / "epoch=2-step=12.ckpt"
    broken.write_bytes(good.read_bytes()[:1000])
    (checkpoints / "last.ckpt").unlink()
    os.symlink("epoch=9-step=99.ckpt", checkpoints / "last.ckpt")
    with pytest.warns(UserWarning, match="skipped checkpoint .*epoch=2-step=12.ckpt"):
        assert resolve_last(run) == good
    broken.unlink()
    cli = fit_into(run, "--trainer.max_epochs", "3", "--model.schedule.collection_epochs", "4", "--ckpt_path", "last")
    assert cli.datamodule.env_steps == 120  # resumed after epoch 2, not from scratch
    assert (checkpoints / "last.ckpt").resolve().exists()


def test_every_epoch_gets_a_checkpoint_even_without_updates(tmp_path):
    run = tmp_path / "run"
    # nothing trains in epoch 1: collection only
    fit_into(run, "--trainer.max_epochs", "1", "--model.schedule.collection_epochs", "4",
        "--model.schedule.tokenizer.start_after", "1", "--model.schedule.world_model.start_after", "1",
        "--model.schedule.controller.start_after", "1")
    assert (run / "checkpoints" / "epoch=0-step=0.ckpt").exists()
    state = torch.load(run / "checkpoints" / "last.ckpt", weights_only=True)
    assert state["ReplayDataModule"]["env_steps"] == 40


def test_explicit_checkpoint_with_other_flags_says_which_won(run, tmp_path):
    ckpt = run / "checkpoints" / "epoch=1-step=8.ckpt"
    with pytest.warns(UserWarning, match=r"model.imagination.horizon: 2 \(checkpoint: 3\)"):
        cli = run_tiny("validate", tmp_path / "v", "--ckpt_path", str(ckpt), "--model.imagination.horizon", "2")
    assert cli.model.imagination.horizon == 2  # the command line won


def test_a_checkpoint_of_another_environment_is_refused_naming_both(run, tmp_path):
    ckpt = run / "checkpoints" / "epoch=1-step=8.ckpt"
    with pytest.raises(ValueError, match="written for environment CartPole-v1 .* this run's environment Pendulum-v1"):
        run_tiny("validate", tmp_path / "v", "--ckpt_path", str(ckpt), "--data.env.id", "Pendulum-v1")


def test_a_checkpoint_of_another_model_size_is_refused_naming_the_tensors(run, tmp_path):
    ckpt = run / "checkpoints" / "epoch=1-step=8.ckpt"
    with pytest.raises(ValueError, match="model of another size .*checkpoint .*this model"):
        run_tiny("validate", tmp_path / "v", "--ckpt_path", str(ckpt), "--model.controller.lstm_dim", "24")


# ------------------------------------------------------------ incremental replay (issue 12)
def test_checkpoints_hold_no_replay_steps_the_run_directory_does(run):
    state = torch.load(run / "checkpoints" / "last.ckpt", weights_only=True)["ReplayDataModule"]["buffer"]
    assert state["storage"] == "disk" and set(state["data"]) == {"episode_end", "priority"}
    assert state["size"] == 80
    obs = run / "replay" / "rank0" / "obs.vector.bin"
    assert obs.stat().st_size >= 80 * 4 * 4  # CartPole: 4 float32 per step


def test_resuming_another_runs_checkpoint_copies_its_steps_and_leaves_it_alone(run, tmp_path):
    source = run / "replay" / "rank0" / "obs.vector.bin"
    before = source.read_bytes()
    ckpt = run / "checkpoints" / "epoch=1-step=8.ckpt"
    with pytest.warns(UserWarning, match="copied its 80 replay steps"):
        cli = fit_into(tmp_path / "other", "--trainer.max_epochs", "3", "--model.schedule.collection_epochs", "4",
                  "--ckpt_path", str(ckpt))
    assert cli.datamodule.env_steps == len(cli.datamodule.buffer) == 120
    assert source.read_bytes() == before
    assert (tmp_path / "other" / "replay" / "rank0" / "obs.vector.bin").exists()


def test_missing_replay_files_are_named_at_resume(tmp_path):
    run = tmp_path / "run"
    fit_into(run, "--trainer.max_epochs", "1", "--model.schedule.collection_epochs", "4")
    import shutil

    shutil.rmtree(run / "replay")
    with pytest.raises(ValueError, match="replay storage .* holds 0 steps, and the checkpoint needs 40"):
        fit_into(run, "--trainer.max_epochs", "2", "--model.schedule.collection_epochs", "4", "--ckpt_path", "last")


def test_memory_storage_keeps_the_whole_buffer_in_the_checkpoint(tmp_path):
    run = tmp_path / "run"
    fit_into(run, "--trainer.max_epochs", "1", "--data.replay_storage", "memory")
    state = torch.load(run / "checkpoints" / "last.ckpt", weights_only=True)["ReplayDataModule"]["buffer"]
    assert state["storage"] == "memory" and state["data"]["obs/vector"].shape == (40, 4)
    assert not (run / "replay").exists()
