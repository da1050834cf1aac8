"""Drawing from categorical distributions by inverse transform.

``torch.distributions.Categorical.sample`` (``torch.multinomial``) draws one
exponential variate per category and checks every probability first; on a CPU that
dominates an imagination step (a 128 x 64-token x 512-code draw: 231 ms against 46 ms
here), and the checks are reductions read back by the host. Inverse transform needs
one uniform per draw: the draw is the first category whose cumulative probability
exceeds ``u * total``, ``u ~ U[0, 1)``. The distribution is the same; the random
stream is not (seeded runs differ from ``Categorical.sample``'s).
"""

from __future__ import annotations

import torch


def sample_categorical(logits: torch.Tensor, temperature: float = 1.0,
                       generator: torch.Generator | None = None) -> torch.Tensor:
    """One draw per row of ``softmax(logits / temperature)`` over the last dimension:
    int64 indices of shape ``logits.shape[:-1]``. Categories of probability 0 (logits
    ``-inf``) are never drawn, up to one float rounding of ``u * total`` to ``total``
    itself, which picks the last category."""
    probs = torch.softmax(logits.float() / temperature, -1)
    cumulative = probs.cumsum(-1)
    u = torch.rand(cumulative.shape[:-1] + (1,), dtype=cumulative.dtype, device=cumulative.device,
                   generator=generator)
    # right=True: the first index whose cumulative sum is > the threshold, so an empty
    # interval (a zero-probability category) never holds it
    index = torch.searchsorted(cumulative, u * cumulative[..., -1:], right=True)
    return index.squeeze(-1).clamp_max(logits.shape[-1] - 1)
