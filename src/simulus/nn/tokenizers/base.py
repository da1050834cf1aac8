"""The interface every per-modality tokenizer implements."""

from __future__ import annotations

import torch
from torch import nn

from ..outputs import StepOutput


class ModalityTokenizer(nn.Module):
    """Maps one modality of an observation to a fixed number of discrete tokens.

    Attributes set by subclasses:
      kind: the modality kind (see :mod:`simulus.spec`).
      tokens_per_obs: tokens this modality contributes to one observation.
      vocab_sizes: one vocabulary size per token channel. Every modality has one
        channel per token except ``grid``, whose tokens carry one index per channel.
      trainable: whether :meth:`loss` exists (only the image VQ-VAE learns).

    ``encode(x)`` takes ``(*batch, *array_shape)`` and returns int64 tokens
    ``(*batch, tokens_per_obs)`` (grid: ``(*batch, tokens_per_obs, C)``);
    ``decode(tokens)`` inverts it as well as the modality allows.
    """

    kind: str
    tokens_per_obs: int
    vocab_sizes: tuple[int, ...]
    trainable: bool = False

    def encode(self, x: torch.Tensor) -> torch.Tensor:  # pragma: no cover - interface
        raise NotImplementedError

    def decode(self, tokens: torch.Tensor) -> torch.Tensor:  # pragma: no cover - interface
        raise NotImplementedError

    def loss(self, x: torch.Tensor) -> StepOutput:
        raise TypeError(f"the {self.kind} tokenizer has nothing to train")
