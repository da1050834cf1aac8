"""Multi-process training: 2 CPU processes (gloo) with Lightning's DDP, run in a
subprocess so the pytest process stays clean."""

import json
import os
import subprocess
import sys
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


CODEBOOK_RESTARTS_ON_TWO_RANKS = r'''
import json, sys, torch, torch.distributed as dist, torch.multiprocessing as mp
from simulus.modules.optim import OptimConfig
from simulus.modules.tokenizer import TokenizerModule
from simulus.nn.tokenizers.image import ImageTokenizer, ImageTokenizerConfig

def work(rank, folder):
    dist.init_process_group("gloo", init_method=f"file://{folder}/rendezvous", rank=rank, world_size=2)
    torch.manual_seed(0)
    image = ImageTokenizer(ImageTokenizerConfig(base_channels=16, channel_mult=(1, 2, 4, 4, 4), embed_dim=16,
                                                codebook_size=64, perceptual_weight=0.0,
                                                restart_unused_codes=1.0, usage_decay=0.5))
    alone = ImageTokenizer(image.config)
    alone.load_state_dict(image.state_dict())

    class Net(torch.nn.Module):  # what TokenizerModule reads of a MultiModalTokenizer
        def __init__(self):
            super().__init__()
            self.image = image

    module = TokenizerModule(Net(), OptimConfig())
    torch.manual_seed(100 + rank)  # each rank its own frames and its own draws
    x = torch.randint(0, 256, (4, 64, 64, 3), dtype=torch.uint8)
    out = image.loss(x)
    module.after_update(out)
    alone.loss(x)
    alone.restart_unused_codes()  # what this rank alone would have restarted
    shared = [torch.zeros_like(image.codebook.weight) for _ in range(2)]
    own = [torch.zeros_like(alone.codebook.weight) for _ in range(2)]
    dist.all_gather(shared, image.codebook.weight.detach().contiguous())
    dist.all_gather(own, alone.codebook.weight.detach().contiguous())
    if rank == 0:
        print(json.dumps({"shared_equal": bool(torch.equal(shared[0], shared[1])),
                          "alone_equal": bool(torch.equal(own[0], own[1])),
                          "restarted": float(out.logs["codes_restarted"])}))
    dist.destroy_process_group()

if __name__ == "__main__":
    mp.spawn(work, args=(sys.argv[1],), nprocs=2)
'''


def test_codebook_restarts_keep_the_codebook_equal_on_every_rank(tmp_path):
    """Each rank restarts unused entries from its own batch; rank 0's codebook is then
    broadcast (TokenizerModule.after_update), so the ranks' parameters stay the same."""
    script = tmp_path / "restarts.py"
    script.write_text(CODEBOOK_RESTARTS_ON_TWO_RANKS)
    proc = subprocess.run([sys.executable, str(script), str(tmp_path)], env=quiet_env(),
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert result["restarted"] > 0
    assert not result["alone_equal"]  # without the broadcast the ranks would part
    assert result["shared_equal"]
