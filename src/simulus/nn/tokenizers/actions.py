"""Action tokenizers (SPEC 2): discrete = one token; continuous = 51 uniform
levels on [-1, 1] per dimension, one token per dimension (dimension ``i`` offset
by ``i * levels`` so one embedding table distinguishes dimensions)."""

from __future__ import annotations

import torch
from torch import nn

from ...spec import ActionSpec


class ActionTokenizer(nn.Module):
    def __init__(self, spec: ActionSpec, levels: int = 51):
        super().__init__()
        self.spec = spec
        self.continuous = spec.kind == "continuous"
        self.levels = levels if self.continuous else spec.n
        self.tokens_per_action = spec.n if self.continuous else 1
        self.vocab_size = spec.n * levels if self.continuous else spec.n
        self.register_buffer("grid", torch.linspace(-1.0, 1.0, levels), persistent=False)
        self.register_buffer("offsets", torch.arange(self.tokens_per_action) * self.levels, persistent=False)

    def level_index(self, action: torch.Tensor) -> torch.Tensor:
        """Per-dimension level index (continuous) or the action itself (discrete)."""
        if not self.continuous:
            return action.long()
        step = 2.0 / (self.levels - 1)
        return torch.round((action.float().clamp(-1, 1) + 1.0) / step).long()

    def encode(self, action: torch.Tensor) -> torch.Tensor:
        """(..., ) discrete or (..., n) continuous -> tokens (..., tokens_per_action)."""
        return self.index_to_tokens(self.level_index(action))

    def index_to_tokens(self, index: torch.Tensor) -> torch.Tensor:
        """Level indices (..., n) (continuous) or actions (...,) (discrete) -> tokens."""
        return index.long() + self.offsets if self.continuous else index.long().unsqueeze(-1)

    def index_to_action(self, index: torch.Tensor) -> torch.Tensor:
        """Level indices (..., n) -> action values (continuous); identity for discrete."""
        return self.grid[index] if self.continuous else index

    def decode(self, tokens: torch.Tensor) -> torch.Tensor:
        if not self.continuous:
            return tokens.squeeze(-1)
        return self.grid[tokens - self.offsets]
