"""Optimiser settings shared by the three modules (SPEC 1)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn


@dataclass
class OptimConfig:
    """AdamW settings of one module (SPEC 1)."""

    lr: float = 1e-4
    """Learning rate (SPEC 1: tokenizer 1e-4, world model 2e-4, controller 2e-4)."""
    weight_decay: float = 0.01
    """AdamW weight decay (SPEC 1: 0.01, 0.05, 0.01)."""
    betas: tuple[float, float] = (0.9, 0.999)
    """AdamW betas (SPEC 1: 0.9, 0.999)."""
    grad_clip: float = 10.0
    """Maximum global gradient norm per update (SPEC 1: 10, 3, 3)."""
    decay_matrices_only: bool = False
    """Decay weight matrices only, no biases, norms or embeddings (SPEC 1: the world model)."""
    micro_batch: int = 0
    """World model: segments per forward/backward pass inside one update (gradient accumulation: the same
    update up to float rounding, with only one micro-batch's activations in memory). 0: as many as fit
    ``activation_budget_gb``. The other modules take the whole batch at once."""
    activation_budget_gb: float = 0.0
    """Memory for one pass's saved activations when ``micro_batch`` is 0 (0: 1 GB on a CPU, a quarter of
    the device's memory on a GPU). On a CPU, memory traffic is what a step's time goes to:
    at 1 GB the Atari step peaks at 1.7 GB RSS (4.0 GB at 2 GB) in about the same fp32 time."""


_NO_DECAY = (nn.Embedding, nn.LayerNorm, nn.GroupNorm, nn.BatchNorm1d, nn.BatchNorm2d)


def param_groups(module: nn.Module, cfg: OptimConfig) -> list[dict]:
    if not cfg.decay_matrices_only:
        return [{"params": [p for p in module.parameters() if p.requires_grad], "weight_decay": cfg.weight_decay}]
    decay, no_decay = [], []
    for mod in module.modules():
        for name, p in mod.named_parameters(recurse=False):
            if not p.requires_grad:
                continue
            # a module may name its weight matrices itself (stacked ones: EnsembleHeads)
            is_matrix = (isinstance(mod, (nn.Linear, nn.Conv1d, nn.Conv2d)) and name == "weight") or \
                name in getattr(mod, "weight_matrices", ())
            (decay if is_matrix and not isinstance(mod, _NO_DECAY) else no_decay).append(p)
    return [{"params": decay, "weight_decay": cfg.weight_decay}, {"params": no_decay, "weight_decay": 0.0}]


def make_optimizer(module: nn.Module, cfg: OptimConfig) -> torch.optim.Optimizer:
    """AdamW, fused where torch has the fused kernel for the parameters' device (CPU and
    CUDA): one kernel for all parameters and no per-parameter ``step.item()`` (a host sync
    per parameter on a GPU); the same update as the for-each AdamW up to float rounding."""
    groups = param_groups(module, cfg)
    devices = {p.device.type for g in groups for p in g["params"]}
    floating = all(p.is_floating_point() for g in groups for p in g["params"])
    fused = floating and devices <= {"cpu", "cuda"}
    return torch.optim.AdamW(groups, lr=cfg.lr, betas=tuple(cfg.betas), fused=fused or None)


def activation_budget_bytes(cfg: OptimConfig, device: torch.device) -> int:
    """``cfg.activation_budget_gb`` in bytes, or the default for ``device``."""
    if cfg.activation_budget_gb > 0:
        return int(cfg.activation_budget_gb * 2**30)
    if device.type == "cuda":
        return torch.cuda.get_device_properties(device).total_memory // 4
    return 1 * 2**30


def balanced_micro_batch(batch: int, limit: int) -> int:
    """Segments per pass for a ``batch`` in passes of at most ``limit``: as few passes as the
    limit allows, and as even as they can be (16 at most 9 a pass: 8 + 8, not 9 + 7)."""
    passes = -(-batch // max(1, limit))
    return -(-batch // passes)


def saved_activation_bytes(fn, exclude: nn.Module) -> int:
    """Bytes of the tensors autograd saves for backward while ``fn()`` runs (the activations
    a backward pass needs), counting each storage once and leaving out ``exclude``'s
    parameters and buffers (saved too, but not per sample)."""
    skip = {t.untyped_storage().data_ptr() for t in [*exclude.parameters(), *exclude.buffers()]}
    storages: dict[int, torch.UntypedStorage] = {}  # held until counted: no address is reused meanwhile

    def pack(t: torch.Tensor) -> torch.Tensor:
        storage = t.untyped_storage()
        if storage.data_ptr() not in skip:
            storages[storage.data_ptr()] = storage
        return t

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        fn()
    return sum(storage.nbytes() for storage in storages.values())
