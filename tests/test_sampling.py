"""Inverse-transform categorical draws (nn/sampling.py): the distribution is softmax(logits / T)."""

import math

import pytest
import torch

from simulus.nn.sampling import sample_categorical


def _chi_square(counts: torch.Tensor, probs: torch.Tensor) -> float:
    expected = probs * counts.sum()
    keep = expected > 0
    return float(((counts[keep] - expected[keep]) ** 2 / expected[keep]).sum())


@pytest.mark.parametrize("temperature", [1.0, 0.5, 2.0])
def test_draws_follow_softmax_of_logits_over_temperature(temperature):
    logits = torch.tensor([0.3, -1.2, 2.0, 0.0, float("-inf"), -0.4])
    n = 200_000
    g = torch.Generator().manual_seed(0)
    draws = sample_categorical(logits.expand(n, -1), temperature, generator=g)
    assert draws.shape == (n,) and draws.dtype == torch.int64
    counts = torch.bincount(draws, minlength=6).double()
    probs = torch.softmax(logits.double() / temperature, -1)
    assert counts[4] == 0, "a zero-probability category was drawn"
    # 4 degrees of freedom (5 categories with mass): the 99.99% quantile is 23.5
    assert _chi_square(counts, probs) < 23.5


def test_rows_are_independent_distributions_and_shapes_are_kept():
    # (rows, tokens, categories): each row/token has its own distribution (one-hot-like)
    logits = torch.full((3, 4, 5), -30.0)
    target = torch.arange(12).view(3, 4) % 5
    logits.scatter_(-1, target.unsqueeze(-1), 30.0)
    draws = sample_categorical(logits, generator=torch.Generator().manual_seed(1))
    assert draws.shape == (3, 4)
    assert torch.equal(draws, target)


def test_the_last_category_and_a_dominant_first_category_are_drawn_at_their_rates():
    # the edges of the cumulative sum: the first and the last category
    p = torch.tensor([0.9, 0.0, 0.0, 0.1])
    logits = p.log()
    n = 100_000
    draws = sample_categorical(logits.expand(n, -1), generator=torch.Generator().manual_seed(2))
    counts = torch.bincount(draws, minlength=4).double()
    assert counts[1] == 0 and counts[2] == 0
    assert abs(counts[3] / n - 0.1) < 5 * math.sqrt(0.09 / n)
