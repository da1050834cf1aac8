"""Continuous-vector quantizer (SPEC 2): symlog, then one token per feature.

The 125 levels live in symlog space on [-6, 6]. The inner interval
[-ln(1 + pi), ln(1 + pi)] holds 63 uniform levels; each outer interval
[ln(1 + pi), 6] holds 32 uniform points sharing the endpoint ln(1 + pi). Nothing
here is trainable.
"""

from __future__ import annotations

import math

import torch

from .base import ModalityTokenizer
from ..hl_gauss import symexp, symlog

INNER_EDGE = math.log1p(math.pi)


def vector_levels(outer: float = 6.0, points_per_segment: int = 32) -> torch.Tensor:
    """The sorted quantisation grid (in symlog space): 125 levels by default."""
    inner = torch.linspace(0.0, INNER_EDGE, points_per_segment, dtype=torch.float64)
    far = torch.linspace(INNER_EDGE, outer, points_per_segment, dtype=torch.float64)[1:]
    half = torch.cat([inner, far])  # 0 .. outer, 2 * points - 1 values
    return torch.cat([-half[1:].flip(0), half]).float()


class VectorTokenizer(ModalityTokenizer):
    kind = "vector"

    def __init__(self, num_features: int, outer: float = 6.0, points_per_segment: int = 32):
        super().__init__()
        self.tokens_per_obs = num_features
        levels = vector_levels(outer, points_per_segment)
        self.register_buffer("levels", levels, persistent=False)
        self.register_buffer("midpoints", (levels[1:] + levels[:-1]) / 2, persistent=False)
        self.vocab_sizes = (levels.numel(),)

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        # Nearest level: bucketize against the midpoints between neighbouring levels.
        return torch.bucketize(symlog(x.float()).contiguous(), self.midpoints)

    def symlog_values(self, tokens: torch.Tensor) -> torch.Tensor:
        """The quantised value of each token, in symlog space (the controller's input)."""
        return self.levels[tokens]

    def decode(self, tokens: torch.Tensor) -> torch.Tensor:
        return symexp(self.levels[tokens])
