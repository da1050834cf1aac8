"""SPEC 3 / 3a: retention algebra, POP, decays."""

import pytest
import torch

from simulus.nn.retnet import (
    RetNet,
    RetNetConfig,
    block_states,
    causal_decay_matrix,
    retention_chunkwise,
    retention_decays,
    retention_recurrent,
)



@pytest.fixture(autouse=True)
def _float64():
    """Exactness tests run in float64; the default dtype is restored afterwards."""
    old = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(old)


def _qkv(b=2, h=3, n=23, d=4, seed=0):
    g = torch.Generator().manual_seed(seed)
    return [torch.randn(b, h, n, d, generator=g) for _ in range(3)]


def test_spec3_decays_atari_values():
    eta = retention_decays(65, (4, 16), 4)
    assert eta[0].item() == pytest.approx(0.99615, abs=1e-5)
    assert eta[-1].item() == pytest.approx(0.99904, abs=1e-5)
    assert torch.all(eta[1:] > eta[:-1])


@pytest.mark.parametrize("chunk", [1, 4, 5, 7, 23, 40])
def test_spec3a_chunkwise_equals_naive_and_recurrent(chunk):
    q, k, v = _qkv()
    log_eta = retention_decays(5, (1, 3), 3).log()
    naive = (q @ k.transpose(-1, -2) * causal_decay_matrix(log_eta, q.shape[2])) @ v
    rec, s_rec = retention_recurrent(q, k, v, log_eta)
    chk, s_chk = retention_chunkwise(q, k, v, log_eta, chunk)
    torch.testing.assert_close(rec, naive, atol=1e-10, rtol=1e-10)
    torch.testing.assert_close(chk, naive, atol=1e-10, rtol=1e-10)
    torch.testing.assert_close(s_chk, s_rec, atol=1e-10, rtol=1e-10)


@pytest.mark.parametrize("chunk", [3, 6, 10])
def test_spec3a_chunkwise_with_carried_state(chunk):
    q, k, v = _qkv(n=12)
    log_eta = retention_decays(4, (1, 2), 3).log()
    s0 = torch.randn(2, 3, 4, 4)
    rec, s_rec = retention_recurrent(q, k, v, log_eta, s0)
    chk, s_chk = retention_chunkwise(q, k, v, log_eta, chunk, s0)
    torch.testing.assert_close(chk, rec, atol=1e-10, rtol=1e-10)
    torch.testing.assert_close(s_chk, s_rec, atol=1e-10, rtol=1e-10)


def test_spec3a_block_states_match_recurrent_prefixes():
    q, k, v = _qkv(n=20)
    log_eta = retention_decays(5, (1, 2), 3).log()
    s0 = torch.randn(2, 3, 4, 4)
    states = block_states(k, v, log_eta, 5, s0)
    torch.testing.assert_close(states[:, :, 0], s0)
    for t in range(1, 5):
        _, s = retention_recurrent(q[:, :, : 5 * t], k[:, :, : 5 * t], v[:, :, : 5 * t], log_eta, s0)
        torch.testing.assert_close(states[:, :, t], s, atol=1e-10, rtol=1e-10)


def _net(K=5, K_obs=3, layers=2, d=16, heads=2, chunk_blocks=2):
    torch.manual_seed(0)
    cfg = RetNetConfig(d_model=d, num_layers=layers, num_heads=heads, dropout=0.0, decay_blocks=(1, 4), chunk_blocks=chunk_blocks)
    return RetNet(cfg, K, K_obs).eval()


@pytest.mark.parametrize("chunk_tokens", [3, 5, 7, 10, 35])
def test_spec3_pop_parallel_equals_step_by_step(chunk_tokens):
    """Training form (real and prediction tokens) == token-by-token recurrence, for
    chunk boundaries inside and between blocks."""
    K, K_obs, T = 5, 3, 7
    net = _net(K, K_obs)
    x = torch.randn(2, T * K, 16)
    par = net(x, pop="blocks", chunk_tokens=chunk_tokens)
    rec = net(x, pop="none", recurrent=True)
    torch.testing.assert_close(par.hidden, rec.hidden, atol=1e-5, rtol=1e-5)
    for a, b in zip(par.states, rec.states):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)
    pred_in = net.prediction_tokens.expand(2, -1, -1)
    for t in range(T + 1):
        states = None
        if t:
            states = net(x[:, : t * K], pop="none", recurrent=True).states
        ref = net(pred_in, states, start=t * K, pop="none", recurrent=True).hidden
        torch.testing.assert_close(par.pop[:, t], ref, atol=1e-5, rtol=1e-5)


def test_spec3_pop_last_equals_blocks_form_and_does_not_update_state():
    K, K_obs, T = 5, 3, 4
    net = _net(K, K_obs)
    x = torch.randn(2, T * K, 16)
    full = net(x, pop="blocks")
    head = net(x[:, : 3 * K], pop="none")
    last = net(x[:, 3 * K:], head.states, start=3 * K, pop="last")
    torch.testing.assert_close(last.pop[:, 0], full.pop[:, T], atol=1e-8, rtol=1e-8)
    for a, b in zip(last.states, full.states):
        torch.testing.assert_close(a, b, atol=1e-8, rtol=1e-8)


def test_spec3_no_output_depends_on_future_tokens():
    K, K_obs, T = 5, 3, 6
    net = _net(K, K_obs)
    x = torch.randn(1, T * K, 16)
    base = net(x, pop="blocks", chunk_tokens=7)
    cut = 13  # inside block 2
    y = x.clone()
    y[:, cut:] += torch.randn_like(y[:, cut:])
    pert = net(y, pop="blocks", chunk_tokens=7)
    torch.testing.assert_close(pert.hidden[:, :cut], base.hidden[:, :cut], atol=0, rtol=0)
    assert not torch.allclose(pert.hidden[:, cut:], base.hidden[:, cut:])
    # POP call t sees blocks < t only: calls 0..2 (states S_0..S_2) are unchanged.
    torch.testing.assert_close(pert.pop[:, :3], base.pop[:, :3], atol=0, rtol=0)
    assert not torch.allclose(pert.pop[:, 3:], base.pop[:, 3:])


def test_spec3_pop_tokens_are_causal_among_themselves():
    net = _net()
    x = torch.randn(1, 10, 16)
    out = net(x, pop="blocks").pop
    net2 = _net()
    with torch.no_grad():
        net2.prediction_tokens[2] += 1.0
    out2 = net2(x, pop="blocks").pop
    torch.testing.assert_close(out2[..., :2, :], out[..., :2, :], atol=0, rtol=0)


def test_spec3_rotate_turns_each_pair_by_its_angle():
    from simulus.nn.retnet import rotary_tables, rotate

    x = torch.randn(3, 7, 8)
    cos, signed_sin = rotary_tables(torch.arange(5, 12), 8, torch.float64)
    angle = 1.0 / 10000.0 ** torch.linspace(0, 1, 4)
    phase = torch.arange(5, 12)[:, None] * angle  # (N, pairs)
    even, odd = x[..., 0::2], x[..., 1::2]
    want = torch.stack((even * phase.cos() - odd * phase.sin(), odd * phase.cos() + even * phase.sin()), -1).flatten(-2)
    assert torch.allclose(rotate(x, cos, signed_sin), want, atol=1e-12)


def test_spec3_rotate_backward_is_the_rotation_by_minus_the_angle():
    """rotate's own backward (grad cos + swap(grad signed_sin)) is the gradient of the
    rotation: gradcheck in float64, and equal to autograd through the pairwise formula."""
    from simulus.nn.retnet import rotary_tables, rotate

    cos, signed_sin = rotary_tables(torch.arange(3, 9), 6, torch.float64)
    x = torch.randn(2, 6, 6, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda t: rotate(t, cos, signed_sin), (x,))
    grad = torch.randn(2, 6, 6, dtype=torch.float64)
    (mine,) = torch.autograd.grad(rotate(x, cos, signed_sin), x, grad)
    even, odd = x[..., 0::2], x[..., 1::2]
    c, s = cos[..., 0::2], -signed_sin[..., 0::2]
    ref = torch.stack((even * c - odd * s, odd * c + even * s), -1).flatten(-2)
    (want,) = torch.autograd.grad(ref, x, grad)
    torch.testing.assert_close(mine, want, atol=1e-12, rtol=0)
    with pytest.raises(ValueError, match="rotary tables"):
        rotate(x, cos.requires_grad_(), signed_sin)


def test_spec3_decay_tables_are_made_once_per_pass_and_shared_by_every_layer(monkeypatch):
    """Every layer has the same decays: a forward pass builds each decay table once
    (memoised in one DecayTables), whatever the number of layers, a later pass of the
    same shapes builds none, and the result equals retention with tables made per call."""
    from simulus.nn import retnet as rn

    made = []
    original = rn._powers
    monkeypatch.setattr(rn, "_powers", lambda *a: made.append(1) or original(*a))
    counts = {}
    for layers in (1, 4):
        torch.manual_seed(0)
        net = RetNet(RetNetConfig(d_model=16, num_layers=layers, num_heads=2, dropout=0.0), 5, 4).eval()
        made.clear()
        net(torch.randn(2, 15, 16), pop="blocks")
        counts[layers] = len(made)
        made.clear()
        net(torch.randn(2, 15, 16), pop="blocks")  # the same shapes again: kept from the first pass
        assert not made
    assert counts[4] == counts[1] > 0

    q, k, v = _qkv(n=23)
    log_eta = retention_decays(5, (2, 8), 3).log()
    shared = rn.DecayTables(log_eta)
    first = retention_chunkwise(q, k, v, log_eta, 7, tables=shared)
    again = retention_chunkwise(q, k, v, log_eta, 7, tables=shared)  # from the memo
    alone = retention_chunkwise(q, k, v, log_eta, 7)
    for a, b, c in zip(first, again, alone):
        assert torch.equal(a, c) and torch.equal(b, c)


def test_spec3_tables_kept_across_passes_give_the_same_outputs_and_train_after_inference_mode():
    """The rotary and decay tables a RetNet keeps across passes equal freshly made ones
    (a net without its caches), for recurrent steps at growing positions past the
    rotary table's first size; tables first made under inference mode (evaluation)
    serve a training backward afterwards."""
    torch.manual_seed(0)
    cfg = RetNetConfig(d_model=16, num_layers=2, num_heads=2, dropout=0.0)
    net = RetNet(cfg, 5, 4).eval()
    x = torch.randn(2, 5, 16)
    with torch.inference_mode():
        net(x, pop="last")  # caches filled under inference mode
    states, fresh_states = None, None
    for step in range(3):
        start = step * 5 + (1020 if step else 0)  # past the first 1024-position table
        out = net(x, states, start=start, pop="last")
        fresh = RetNet(cfg, 5, 4).eval()
        fresh.load_state_dict(net.state_dict())
        want = fresh(x, fresh_states, start=start, pop="last")
        assert torch.equal(out.pop, want.pop)
        states, fresh_states = out.states, want.states
    net.train()
    net(x, pop="blocks").pop.sum().backward()  # inference-mode tables would refuse to be saved
    assert net.prediction_tokens.grad is not None


@pytest.mark.parametrize("pop", ["blocks", "last", "none"])
def test_spec3_without_hidden_outputs_the_same_predictions_and_states(pop):
    """The world model reads only POP outputs and states: ``hidden=False`` skips the last
    layer's real-token outputs and changes neither."""
    torch.manual_seed(0)
    net = RetNet(RetNetConfig(d_model=16, num_layers=3, num_heads=2, dropout=0.0), 5, 4).eval()
    x = torch.randn(2, 15, 16)
    full, lean = net(x, pop=pop), net(x, pop=pop, hidden=False)
    assert lean.hidden is None and full.hidden.shape == (2, 15, 16)
    if pop == "none":
        assert lean.pop is None
    else:
        torch.testing.assert_close(lean.pop, full.pop, atol=1e-6, rtol=1e-6)
    for a, b in zip(lean.states, full.states):
        torch.testing.assert_close(a, b, atol=1e-6, rtol=1e-6)
