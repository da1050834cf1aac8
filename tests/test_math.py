"""SPEC 2, 4, 6, 7: quantiser grid, HL-Gauss, JSD, lambda-returns."""

import math

import pytest
import torch

from simulus.nn.hl_gauss import HLGauss, SymlogMSE, symexp, symlog
from simulus.nn.returns import lambda_returns
from simulus.nn.tokenizers.actions import ActionTokenizer
from simulus.nn.tokenizers.categorical import CategoricalTokenizer, GridTokenizer
from simulus.nn.tokenizers.vector import INNER_EDGE, VectorTokenizer, vector_levels
from simulus.nn.world_model import ensemble_jsd
from simulus.spec import ActionSpec


# ---------------------------------------------------------------- SPEC 6 HL-Gauss
def test_spec6_sigma_is_075_bin_width():
    assert HLGauss(128, -15, 15).sigma == pytest.approx(0.1758, abs=1e-4)


@pytest.mark.parametrize("mag", [1e-3, 1e-2, 0.1, 1, 10, 100, 1e3, 1e4, 1e5])
def test_spec6_targets_sum_to_one_and_recover_y(mag):
    hl = HLGauss()
    y = torch.tensor([mag, -mag, 0.5 * mag])
    p = hl.target_probs(y)
    torch.testing.assert_close(p.sum(-1), torch.ones(3))
    z = (p * hl.centers).sum(-1)  # expectation in symlog space
    assert torch.all((z - symlog(y)).abs() <= hl.bin_width / 2 + 1e-6)
    # the loss is minimised by the target logits
    logits = p.clamp_min(1e-30).log()
    assert torch.all(hl.loss(logits, y) <= hl.loss(torch.zeros(3, 128), y))
    rel = (hl.predict(logits) - y).abs() / y.abs().clamp_min(1)
    assert torch.all(rel < 0.15)


def test_spec6_symlog_roundtrip_and_mse_ablation():
    x = torch.tensor([-1e4, -3.0, 0.0, 2.5, 1e5])
    torch.testing.assert_close(symexp(symlog(x)), x, rtol=1e-5, atol=1e-5)
    mse = SymlogMSE()
    assert mse.loss(symlog(x).unsqueeze(-1), x).abs().max() < 1e-6
    torch.testing.assert_close(mse.predict(symlog(x).unsqueeze(-1)), x, rtol=1e-4, atol=1e-4)


# ------------------------------------------------------------ SPEC 2 quantisers
def test_spec2_vector_grid():
    lv = vector_levels()
    assert lv.numel() == 125
    torch.testing.assert_close(lv, -lv.flip(0))
    assert lv[0].item() == pytest.approx(-6) and lv[-1].item() == pytest.approx(6)
    inner = lv[(lv >= -INNER_EDGE - 1e-6) & (lv <= INNER_EDGE + 1e-6)]
    assert inner.numel() == 63
    steps = inner.diff()
    torch.testing.assert_close(steps, torch.full_like(steps, 2 * INNER_EDGE / 62))
    outer = lv[lv >= INNER_EDGE - 1e-6].diff()
    assert outer.numel() == 31
    torch.testing.assert_close(outer, torch.full_like(outer, (6 - INNER_EDGE) / 31))


def test_spec2_vector_roundtrip_within_half_local_step():
    tok = VectorTokenizer(5)
    x = symexp(torch.linspace(-6, 6, 5000)).view(-1, 5)
    t = tok.encode(x)
    assert t.min() >= 0 and t.max() < 125
    err = (tok.symlog_values(t) - symlog(x)).abs()
    lv = tok.levels
    local = torch.maximum(lv[(t + 1).clamp(max=124)] - lv[t], lv[t] - lv[(t - 1).clamp(min=0)])
    assert torch.all(err <= local / 2 + 1e-6)
    # nearest level: no other level is closer
    d_all = (symlog(x).unsqueeze(-1) - lv).abs()
    torch.testing.assert_close(d_all.min(-1).values, err, atol=1e-6, rtol=0)


def test_spec2_categorical_and_grid_tokens():
    cat = CategoricalTokenizer((3, 5))
    x = torch.tensor([[2, 4], [0, 0]])
    t = cat.encode(x)
    assert t.tolist() == [[2, 7], [0, 3]] and cat.vocab_sizes == (8,)
    torch.testing.assert_close(cat.decode(t), x)
    with pytest.raises(ValueError):
        cat.encode(torch.tensor([[3, 0]]))
    grid = GridTokenizer((2, 3), (4, 2))
    g = torch.randint(0, 2, (7, 2, 3, 2))
    tg = grid.encode(g)
    assert tg.shape == (7, 6, 2) and grid.tokens_per_obs == 6
    torch.testing.assert_close(grid.decode(tg), g)


def test_spec2_continuous_actions_51_levels():
    tok = ActionTokenizer(ActionSpec("continuous", 3))
    assert tok.tokens_per_action == 3 and tok.vocab_size == 153
    a = torch.tensor([[-1.0, 0.0, 1.0], [0.03, -0.5, 0.99]])
    t = tok.encode(a)
    assert t.tolist()[0] == [0, 51 + 25, 102 + 50]
    assert (tok.decode(t) - a).abs().max() <= 1 / 50 + 1e-6
    d = ActionTokenizer(ActionSpec("discrete", 6))
    assert d.encode(torch.tensor([4])).tolist() == [[4]] and d.vocab_size == 6


# ------------------------------------------------------------------ SPEC 4 JSD
def _members(logits_list):
    return {"vector": [torch.stack(logits_list)]}  # members stacked first, as EnsembleHeads gives them


def test_spec4_jsd_zero_for_identical_members():
    lg = torch.randn(3, 7, 11)
    assert ensemble_jsd(_members([lg] * 4)).abs().max() < 1e-6


def test_spec4_jsd_bounded_and_grows_with_disagreement():
    vocab = 11
    base = torch.randn(2, 5, vocab)
    prev = -1.0
    for scale in [0.0, 0.5, 2.0, 8.0]:
        noise = [scale * torch.randn(2, 5, vocab, generator=torch.Generator().manual_seed(i)) for i in range(4)]
        j = ensemble_jsd(_members([base + n for n in noise])).mean().item()
        assert j >= prev - 1e-6
        prev = j
    # one-hot on different tokens: the maximum for 4 members is log 4 <= log(vocab)
    hot = [torch.full((1, 1, vocab), -1e4).index_fill(-1, torch.tensor([i]), 0.0) for i in range(4)]
    j = ensemble_jsd(_members(hot)).item()
    assert j == pytest.approx(math.log(4), abs=1e-4)
    assert j <= math.log(vocab)


# --------------------------------------------------------- SPEC 7 lambda-returns
def test_spec7_lambda_returns_hand_computed():
    g, lam = 0.9, 0.5
    r = torch.tensor([[1.0, 2.0, 3.0]])
    v = torch.tensor([[10.0, 20.0, 30.0, 40.0]])
    d = torch.tensor([[0.0, 1.0, 0.0]])
    G2 = 3 + g * (0.5 * 40 + 0.5 * 40)  # G_3 = V_3
    G1 = 2 + 0.0  # terminated after a_1
    G0 = 1 + g * (0.5 * 20 + 0.5 * G1)
    torch.testing.assert_close(lambda_returns(r, v, d, g, lam), torch.tensor([[G0, G1, G2]]))


def test_spec7_alive_mask_counts_steps_up_to_the_first_sampled_termination():
    from simulus.nn.returns import alive_mask

    d = torch.tensor([[0.0, 1.0, 0.0, 1.0], [0.0, 0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]])
    torch.testing.assert_close(alive_mask(d), torch.tensor([[1.0, 1.0, 0.0, 0.0], [1.0, 1.0, 1.0, 1.0],
                                                             [1.0, 0.0, 0.0, 0.0]]))


def test_controller_logs_the_termination_rate_of_the_steps_its_loss_counts(monkeypatch):
    """``controller/done_prob`` averages every imagined step, those after a sampled termination
    too; ``done_prob_alive`` only the steps up to each rollout's first sampled termination."""
    from helpers.tiny import TINY

    from simulus.nn.imagination import Rollout
    from simulus.visualize import build_agent

    _, agent, _ = build_agent(TINY)
    module = agent.controller
    B, H, bins = 2, 3, module.net.value_fn.out_features
    p = torch.tensor([[0.1, 0.9, 0.8], [0.2, 0.3, 0.4]])
    dones = torch.tensor([[0.0, 1.0, 0.0], [0.0, 0.0, 0.0]])
    ro = Rollout({}, torch.zeros(B, H, dtype=torch.long), torch.zeros(B, H, module.net.actor.out_features),
                 torch.zeros(B, H + 1, bins), torch.ones(B, H), torch.zeros(B, H), p, dones)
    monkeypatch.setattr(module, "rollout", lambda batch: ro)
    logs = module.compute_loss({}).logs
    assert float(logs["done_prob"]) == pytest.approx(float(p.mean()))
    assert float(logs["done_prob_alive"]) == pytest.approx((0.1 + 0.9 + 0.2 + 0.3 + 0.4) / 5)
