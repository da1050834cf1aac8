"""Categorical and 2D categorical-grid tokenizers (SPEC 2).

Categorical: each variable is one token. Variable ``i`` with ``k_i`` values is
offset by ``sum_(j < i) k_j`` so that one embedding table of ``sum k_i`` rows
distinguishes variables; the world-model head masks each token's logits to its
variable's range.

Grid: an ``m x n`` map of ``C`` channels becomes ``m * n`` tokens, each carrying
``C`` indices (one per channel, no offsets): the embedding is the mean of the
per-channel embeddings and the head predicts ``C`` distributions per token.
"""

from __future__ import annotations

import torch

from .base import ModalityTokenizer


def _checked_here(x: torch.Tensor) -> bool:
    """Whether ``encode`` checks the values of ``x``: on the CPU only, where the check is
    cheap. On an accelerator reading its result would stop the host every step; there the
    values were already checked on the host: ``CanonicalObservation`` (envs/spaces.py)
    checks every integer value of a gymnasium env against its vocabulary, and the Craftax
    maker builds its ids by argmax / clip inside their ranges. The replay holds only
    those observations."""
    return x.device.type == "cpu"


class CategoricalTokenizer(ModalityTokenizer):
    kind = "categorical"

    def __init__(self, vocab: tuple[int, ...]):
        super().__init__()
        self.vocab = tuple(int(v) for v in vocab)
        self.tokens_per_obs = len(self.vocab)
        self.vocab_sizes = (sum(self.vocab),)
        offsets = torch.tensor([0, *self.vocab[:-1]]).cumsum(0)
        self.register_buffer("offsets", offsets, persistent=False)
        # valid[i, v]: token v belongs to variable i
        ids = torch.arange(sum(self.vocab))
        valid = (ids >= offsets[:, None]) & (ids < (offsets + torch.tensor(self.vocab))[:, None])
        self.register_buffer("valid", valid, persistent=False)

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        x = x.long()
        if _checked_here(x):  # (new_tensor on a GPU would be a blocking upload too)
            limits = self.offsets.new_tensor(self.vocab)
            if torch.any(x < 0) or torch.any(x >= limits):
                raise ValueError(f"categorical observation outside its vocabularies {self.vocab}")
        return x + self.offsets

    def decode(self, tokens: torch.Tensor) -> torch.Tensor:
        return tokens - self.offsets


class GridTokenizer(ModalityTokenizer):
    kind = "grid"

    def __init__(self, shape: tuple[int, int], vocab: tuple[int, ...]):
        super().__init__()
        self.shape = tuple(shape)
        self.vocab_sizes = tuple(int(v) for v in vocab)
        self.tokens_per_obs = self.shape[0] * self.shape[1]
        self.register_buffer("limits", torch.tensor(self.vocab_sizes), persistent=False)

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        x = x.long()
        if _checked_here(x) and (torch.any(x < 0) or torch.any(x >= self.limits)):
            raise ValueError(f"grid observation outside its channel vocabularies {self.vocab_sizes}")
        return x.flatten(-3, -2)  # (..., m, n, C) -> (..., m * n, C)

    def decode(self, tokens: torch.Tensor) -> torch.Tensor:
        return tokens.unflatten(-2, self.shape)
