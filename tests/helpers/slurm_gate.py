"""A test-only callback for tests/test_slurm.py: holds chosen runs at the start of their second
epoch (their epoch-0 checkpoint is written) until a signal stops them, so that the test can
preempt a job at a known point of its run.

A run is held when its ``trainer.default_root_dir`` is listed in ``SIMULUS_TEST_GATE``
(``os.pathsep``-separated). It writes ``<run>/at-gate`` when it gets there and waits, at most
``SIMULUS_TEST_GATE_S`` seconds (default 240), for Lightning's SIGTERM flag. A run is held once:
a resumed attempt, which finds ``at-gate``, passes. Waiting changes nothing of what the run
computes, so a held run's results equal an unheld one's.
"""

import os
import time
from pathlib import Path

import lightning.pytorch as pl

GATE_ENV = "SIMULUS_TEST_GATE"
MARKER = "at-gate"


class Gate(pl.Callback):
    def on_train_epoch_start(self, trainer, pl_module):
        if trainer.current_epoch != 1 or not trainer.is_global_zero:
            return
        root = Path(trainer.default_root_dir).absolute()
        held = [Path(p).absolute() for p in os.environ.get(GATE_ENV, "").split(os.pathsep) if p]
        marker = root / MARKER
        if root not in held or marker.exists():
            return
        marker.write_text(f"{os.getpid()} {time.time()}\n")
        deadline = time.monotonic() + float(os.environ.get("SIMULUS_TEST_GATE_S", "240"))
        while not trainer.received_sigterm and time.monotonic() < deadline:
            time.sleep(0.05)


class ClusterProbe(pl.Callback):
    """Each rank writes ``<run>/cluster_rank<r>.json`` at the start of fit: the cluster
    environment Lightning picked and the ranks it gave, beside SLURM's own variables."""

    def on_fit_start(self, trainer, pl_module):
        import json

        env = trainer.strategy.cluster_environment
        info = {"environment": type(env).__name__, "global_rank": trainer.global_rank,
                "local_rank": trainer.local_rank, "world_size": trainer.world_size,
                "SLURM_PROCID": os.environ.get("SLURM_PROCID"), "SLURM_LOCALID": os.environ.get("SLURM_LOCALID"),
                "SLURM_NTASKS": os.environ.get("SLURM_NTASKS"), "SLURM_JOB_NODELIST": os.environ.get("SLURM_JOB_NODELIST"),
                "main_address": getattr(env, "main_address", None), "pid": os.getpid()}
        root = Path(trainer.default_root_dir)
        root.mkdir(parents=True, exist_ok=True)
        (root / f"cluster_rank{trainer.global_rank}.json").write_text(json.dumps(info))
