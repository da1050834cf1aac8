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


_NO_DECAY = (nn.Embedding, nn.LayerNorm, nn.GroupNorm, nn.BatchNorm1d, nn.BatchNorm2d)


def param_groups(module: nn.Module, cfg: OptimConfig) -> list[dict]:
    if not cfg.decay_matrices_only:
        return [{"params": [p for p in module.parameters() if p.requires_grad], "weight_decay": cfg.weight_decay}]
    decay, no_decay = [], []
    for mod in module.modules():
        for name, p in mod.named_parameters(recurse=False):
            if not p.requires_grad:
                continue
            is_matrix = isinstance(mod, (nn.Linear, nn.Conv1d, nn.Conv2d)) and name == "weight"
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
