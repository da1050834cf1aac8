"""Multi-process training: 2 CPU processes (gloo) with Lightning's DDP, run in a
subprocess so the pytest process stays clean."""

import json
import os
import subprocess
from pathlib import Path

import pytest

from helpers.tiny import HELPERS, fit_command, quiet_env


def run_fit(run_dir: Path, *extra, devices=2, check=True):
    probe = run_dir / "probe"
    cmd = fit_command(run_dir, "--trainer.accelerator", "cpu", "--trainer.devices", str(devices),
                      "--trainer.callbacks+=ddp_probe.DDPProbe", f"--trainer.callbacks.out_dir={probe}", *extra)
    if devices > 1:
        cmd += ["--trainer.strategy", "ddp"]
    env = quiet_env(PYTHONPATH=os.pathsep.join([str(HELPERS), os.environ.get("PYTHONPATH", "")]))
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    if check and proc.returncode:
        raise AssertionError(f"simulus fit failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
    probes = sorted(probe.glob("probe_rank*.json")) if probe.exists() else []
    return proc, [json.loads(p.read_text()) for p in probes]


@pytest.fixture(scope="module")
def two_ranks(tmp_path_factory):
    root = tmp_path_factory.mktemp("ddp")
    _, probes = run_fit(root / "ddp", "--model.schedule.collection_epochs", "4")
    return root, probes


def test_ddp_ranks_agree_and_share_the_budget(two_ranks):
    _, probes = two_ranks
    assert [p["rank"] for p in probes] == [0, 1] and all(p["world_size"] == 2 for p in probes)
    # gradients are all-reduced: the same parameters on both ranks
    assert probes[0]["params"] == probes[1]["params"]
    # each rank collected half of the global 2 x 40 steps, in its own environment (seed + rank)
    assert [p["local_env_steps"] for p in probes] == [40, 40] and [p["buffer"] for p in probes] == [40, 40]
    assert probes[0]["first_obs"] != probes[1]["first_obs"]
    # the global counter is the single-process run's
    assert all(p["env_steps"] == 80 for p in probes)
    # the return-percentile scale is computed from all ranks' returns
    assert probes[0]["return_scale"] == probes[1]["return_scale"] and len(probes[0]["return_scale"]) == 4


def test_ddp_resume_restores_each_rank_shard(two_ranks):
    root, before = two_ranks
    run = root / "ddp"
    # per rank, its append-only replay steps, and the small shards of the last two checkpoints
    # (after epochs 1 and 2: priorities, episode ends, RNGs and the env's state)
    assert (run / "replay" / "rank0" / "obs.vector.bin").exists() and (run / "replay" / "rank1").is_dir()
    assert sorted(p.name for p in (run / "replay").glob("*.pt")) == [
        "rank0-epoch000001.pt", "rank0-epoch000002.pt", "rank1-epoch000001.pt", "rank1-epoch000002.pt"]
    _, after = run_fit(run, "--model.schedule.collection_epochs", "4", "--trainer.max_epochs", "3", "--ckpt_path", "last")
    assert [p["buffer"] for p in after] == [60, 60] and all(p["env_steps"] == 120 for p in after)
    # each rank got its own shard back (its first stored observation is unchanged)
    assert [p["first_obs"] for p in after] == [p["first_obs"] for p in before]
    assert after[0]["params"] == after[1]["params"]
    # the newest shard and the one before it are kept per rank (the last checkpoint names one of them)
    assert sorted(p.name for p in (run / "replay").glob("*.pt")) == [
        "rank0-epoch000002.pt", "rank0-epoch000003.pt", "rank1-epoch000002.pt", "rank1-epoch000003.pt"]


def test_resuming_with_another_world_size_is_a_clear_error(two_ranks):
    root, _ = two_ranks
    proc, _ = run_fit(root / "ddp", "--model.schedule.collection_epochs", "4", "--trainer.max_epochs", "4",
                      "--ckpt_path", "last", devices=1, check=False)
    assert proc.returncode != 0
    assert "written by 2 process(es)" in proc.stderr


def test_a_copied_run_resumes_from_its_own_shards(two_ranks, tmp_path):
    import shutil

    root, _ = two_ranks
    copy = tmp_path / "copy"
    shutil.copytree(root / "ddp", copy, symlinks=True)
    original = root / "ddp" / "replay"
    hidden = root / "replay-hidden"
    original.rename(hidden)  # the original run's shards are gone: only the copy's remain
    try:
        _, after = run_fit(copy, "--model.schedule.collection_epochs", "5", "--trainer.max_epochs", "4",
                           "--ckpt_path", "last")
    finally:
        hidden.rename(original)
    assert all(p["env_steps"] == 160 for p in after) and [p["buffer"] for p in after] == [80, 80]
