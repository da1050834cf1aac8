"""Lambda-returns (SPEC 7)."""

from __future__ import annotations

import torch


def lambda_returns(
    rewards: torch.Tensor,
    values: torch.Tensor,
    dones: torch.Tensor,
    gamma: float = 0.99,
    lam: float = 0.95,
) -> torch.Tensor:
    """``G_t = r_t + gamma (1 - d_t) ((1 - lam) V_(t+1) + lam G_(t+1))``, ``G_H = V_H``.

    Args:
      rewards: (B, H) reward that followed action ``a_t``.
      values: (B, H + 1) critic values ``V_0 .. V_H``.
      dones: (B, H) termination flag (or probability) that followed ``a_t``.
    Returns:
      (B, H) returns ``G_0 .. G_(H-1)``.
    """
    if values.shape[-1] != rewards.shape[-1] + 1:
        raise ValueError(f"values need one more step than rewards: {tuple(values.shape)} vs {tuple(rewards.shape)}")
    horizon = rewards.shape[-1]
    cont = gamma * (1.0 - dones.float())
    out = []
    g = values[..., horizon]
    for t in reversed(range(horizon)):
        g = rewards[..., t] + cont[..., t] * ((1 - lam) * values[..., t + 1] + lam * g)
        out.append(g)
    return torch.stack(out[::-1], -1)


def alive_mask(dones: torch.Tensor) -> torch.Tensor:
    """(B, H) 1 where no termination was sampled before step t (step t itself may end the
    episode): the imagined steps an actor-critic loss counts."""
    dones = dones.float()
    return torch.cat([torch.ones_like(dones[:, :1]), torch.cumprod(1 - dones, 1)[:, :-1]], 1)
