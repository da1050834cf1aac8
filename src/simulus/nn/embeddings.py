"""The per-modality token modules the modality registry builds (:mod:`simulus.modalities`):
the world model's token embeddings and the controller's token encoders.

Every module is called as ``module(tokens, codebook)``; ``codebook`` is the image
tokenizer's codebook (``None`` without an image), read only by the image modules.
Each subclasses the torch module the per-kind code before the registry used
(``nn.Embedding``, ``nn.ModuleList``, ``nn.Sequential``), so parameters, their
initialisation order and state-dict keys are those of that code.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class TokenEmbedding(nn.Embedding):
    """One table: tokens (..., n) -> (..., n, d); ``flat``: (..., n * d) (controller)."""

    def __init__(self, num_embeddings: int, dim: int, flat: bool = False):
        super().__init__(num_embeddings, dim)
        self.flat = flat

    def forward(self, tokens: torch.Tensor, codebook: torch.Tensor | None = None) -> torch.Tensor:
        out = super().forward(tokens)
        return out.flatten(-2) if self.flat else out


class ChannelMeanEmbedding(nn.ModuleList):
    """One table per channel; a token (..., n, C) is the mean of its channels' embeddings:
    (..., n, d); ``flat``: (..., n * d) (controller)."""

    def __init__(self, vocab: tuple[int, ...], dim: int, flat: bool = False):
        super().__init__(nn.Embedding(v, dim) for v in vocab)
        self.flat = flat

    def forward(self, tokens: torch.Tensor, codebook: torch.Tensor | None = None) -> torch.Tensor:
        out = torch.stack([emb(tokens[..., c]) for c, emb in enumerate(self)]).mean(0)
        return out.flatten(-2) if self.flat else out


class CodebookEmbedding(nn.Module):
    """Image tokens (..., n) -> their codebook vectors (..., n, d); no parameters of its own."""

    def __init__(self, dim: int):
        super().__init__()
        self.dim = dim

    def forward(self, tokens: torch.Tensor, codebook: torch.Tensor | None = None) -> torch.Tensor:
        if codebook is None:
            raise ValueError("image tokens need the tokenizer's codebook as their embedding table")
        if codebook.shape[1] != self.dim:
            raise ValueError(f"codebook vectors are {codebook.shape[1]}-d, the world model is {self.dim}-d")
        return F.embedding(tokens, codebook)


class CodebookConvEncoder(nn.Sequential):
    """Image tokens (B, side * side) -> codebook latents (B, channels, side, side) -> two
    3x3 convolutions with SiLU -> flattened (B, c2 * side * side)."""

    def __init__(self, channels: int, side: int, c1: int, c2: int):
        super().__init__(nn.Conv2d(channels, c1, 3, padding=1), nn.SiLU(), nn.Conv2d(c1, c2, 3, padding=1),
                         nn.SiLU(), nn.Flatten())
        self.side = side

    def forward(self, tokens: torch.Tensor, codebook: torch.Tensor | None = None) -> torch.Tensor:
        lat = F.embedding(tokens, codebook)  # (B, side*side, ch)
        return super().forward(lat.transpose(-1, -2).unflatten(-1, (self.side, self.side)))


class LevelValues(nn.Module):
    """Vector tokens (B, n) -> their quantised symlog values (B, n); no parameters."""

    def __init__(self, levels: torch.Tensor):
        super().__init__()
        self.register_buffer("levels", levels.clone(), persistent=False)

    def forward(self, tokens: torch.Tensor, codebook: torch.Tensor | None = None) -> torch.Tensor:
        return self.levels[tokens]
