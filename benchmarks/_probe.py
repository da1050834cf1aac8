"""What the run probes share (reward_probe.py, dynamics_probe.py): their common options,
and loading a finished or running run's checkpoint with its replay."""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from simulus.visualize import load_run


def probe_parser(doc: str) -> argparse.ArgumentParser:
    """A parser with the options every probe takes: ``--config``, ``--checkpoint``, ``--seed``."""
    p = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", required=True, help="the run's config (its task file, or <run>/config.yaml)")
    p.add_argument("--checkpoint", required=True, help="<run>/checkpoints/<file>.ckpt; the replay is read from <run>/replay")
    p.add_argument("--seed", type=int, default=0)
    return p


def load_probed_run(name: str, args: argparse.Namespace, overrides: list[str], with_state: bool = False):
    """(agent, datamodule) of ``args.checkpoint`` (``simulus.visualize.load_run``) at one
    thread; ``overrides``: the run's config overrides (e.g. ``--model.x 1``); ``with_state``:
    (agent, datamodule, the checkpoint's dict)."""
    if not Path(args.checkpoint).is_file():
        raise SystemExit(f"{name}: no checkpoint at {args.checkpoint}")
    torch.set_num_threads(1)
    return load_run(args.config, args.checkpoint, *overrides, with_state=with_state)
