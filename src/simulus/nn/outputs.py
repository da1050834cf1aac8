"""What every training step of the three networks returns (issue 15: one result type)."""

from __future__ import annotations

from dataclasses import dataclass, field

import torch


@dataclass
class StepOutput:
    """The loss to minimise, the scalars to log, and, where a phase needs them, the
    per-sample losses (the world model's, written back as replay priorities, SPEC 5)."""

    loss: torch.Tensor
    logs: dict[str, torch.Tensor] = field(default_factory=dict)
    per_sample_loss: torch.Tensor | None = None  # (B,), detached
