"""Regression as classification with the HL-Gauss loss (SPEC 6).

Scalars (rewards, returns) are regressed in symlog space: the target ``symlog(y)``
is spread over ``num_bins`` uniform bins on ``[low, high]`` as the probability
mass that a Gaussian of width ``sigma`` centred on it puts into each bin; the
head is trained with the cross-entropy to that distribution and predicts
``symexp(sum_i softmax(logits)_i * center_i)``. ``sigma`` is ``sigma_ratio`` bin
widths (0.75 by default: 0.1758 for 128 bins on [-15, 15]).

:class:`SymlogMSE` is the "no RaC" ablation: one output, MSE in symlog space.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn


def symlog(x: torch.Tensor) -> torch.Tensor:
    return torch.sign(x) * torch.log1p(torch.abs(x))


def symexp(x: torch.Tensor) -> torch.Tensor:
    return torch.sign(x) * torch.expm1(torch.abs(x))


@dataclass
class HLGaussConfig:
    """Regression as classification: an HL-Gauss histogram head in symlog space (SPEC 6)."""

    num_bins: int = 128
    """Uniform bins of the histogram (SPEC 6: 128; the authors' code: 129)."""
    low: float = -15.0
    """Lower edge of the bins, in symlog space (SPEC 6: -15)."""
    high: float = 15.0
    """Upper edge of the bins, in symlog space (SPEC 6: 15)."""
    sigma_ratio: float = 0.75
    """Standard deviation of the Gaussian target smoothing, in bin widths (SPEC 6: 0.75)."""
    classification: bool = True
    """False selects the "no RaC" ablation (plain symlog MSE regression)."""


class HLGauss(nn.Module):
    """Histogram loss with Gaussian target smoothing, in symlog space."""

    def __init__(self, num_bins: int = 128, low: float = -15.0, high: float = 15.0, sigma_ratio: float = 0.75):
        super().__init__()
        if num_bins < 2 or not high > low:
            raise ValueError(f"HL-Gauss needs at least 2 bins on a non-empty range, got {num_bins} on [{low}, {high}]")
        self.num_bins = num_bins
        self.bin_width = (high - low) / num_bins
        self.sigma = sigma_ratio * self.bin_width
        self.register_buffer("edges", torch.linspace(low, high, num_bins + 1), persistent=False)
        self.register_buffer("centers", (self.edges[:-1] + self.edges[1:]) / 2, persistent=False)

    @property
    def out_features(self) -> int:
        return self.num_bins

    def target_probs(self, y: torch.Tensor) -> torch.Tensor:
        """Target distribution (..., num_bins) for raw targets ``y`` (...)."""
        z = symlog(y.float()).clamp(self.edges[0], self.edges[-1])
        cdf = torch.special.ndtr((self.edges - z.unsqueeze(-1)) / self.sigma)
        mass = cdf[..., 1:] - cdf[..., :-1]
        return mass / mass.sum(-1, keepdim=True).clamp_min(1e-12)

    def loss(self, logits: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """Per-element cross-entropy (...) between ``logits`` (..., bins) and targets ``y`` (...)."""
        return -(self.target_probs(y) * torch.log_softmax(logits.float(), -1)).sum(-1)

    def predict(self, logits: torch.Tensor) -> torch.Tensor:
        """Expected value, mapped back from symlog space."""
        return symexp((torch.softmax(logits.float(), -1) * self.centers).sum(-1))


class SymlogMSE(nn.Module):
    """The "no RaC" ablation: a single output regressed with MSE in symlog space."""

    out_features = 1

    def loss(self, logits: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        return (logits.float().squeeze(-1) - symlog(y.float())) ** 2

    def predict(self, logits: torch.Tensor) -> torch.Tensor:
        return symexp(logits.float().squeeze(-1))


def make_regression(cfg: HLGaussConfig) -> HLGauss | SymlogMSE:
    if cfg.classification:
        return HLGauss(cfg.num_bins, cfg.low, cfg.high, cfg.sigma_ratio)
    return SymlogMSE()

