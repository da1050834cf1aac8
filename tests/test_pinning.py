"""Tests that pin behaviour an outside mutation check found unguarded (issue 15):
each fails on its mutation.

* the agent's priority write-back: the loss of sample i lands at index i (a
  ``per_sample_loss.flip(0)`` or freshly drawn indices fail here);
* imagination from the world-model side: the WM context ends with the step that is
  the controller's first observation (SPEC 7);
* retention against an independent token-by-token reference written from SPEC 3a
  alone (rotary positions, keys scaled by 1/sqrt(d_head), per-head decay)."""

from __future__ import annotations

import copy

import lightning.pytorch as pl
import pytest
import torch

from helpers.tiny import TINY

from simulus.cli import SimulusCLI


class _PriorityProbe(pl.Callback):
    """Before each world-model step, keep the batch and the WM's weights; after it,
    recompute each sample's loss alone and compare with the buffer's priority."""

    def __init__(self):
        self.checked = 0

    def on_train_batch_start(self, trainer, agent, batch, batch_idx):
        self.batch = copy.deepcopy(batch) if batch.get("phase") == "world_model" else None
        if self.batch is not None:
            self.weights = copy.deepcopy(agent.world_model.net.state_dict())

    def on_train_batch_end(self, trainer, agent, outputs, batch, batch_idx):
        if self.batch is None:
            return
        wm = agent.world_model
        current = copy.deepcopy(wm.net.state_dict())
        wm.net.load_state_dict(self.weights)
        priority = trainer.datamodule.buffer.data["priority"]
        indices = self.batch["indices"].cpu().numpy()
        try:
            with torch.no_grad():
                for i in range(len(indices)):
                    one = {k: (v[i:i + 1] if torch.is_tensor(v) and v.dim() and v.shape[0] == len(indices) else v)
                           for k, v in self.batch.items()}
                    one["obs"] = {k: v[i:i + 1] for k, v in self.batch["obs"].items()}
                    alone = float(wm.compute_loss(one).per_sample_loss[0])
                    assert priority[indices[i]] == pytest.approx(alone, rel=1e-4, abs=1e-5), (i, indices[i])
                    self.checked += 1
        finally:
            wm.net.load_state_dict(current)


def test_agent_writes_each_samples_loss_to_its_own_index(tmp_path):
    probe = _PriorityProbe()
    cli = SimulusCLI(args=["--config", TINY, "--trainer.default_root_dir", str(tmp_path),
                           "--trainer.logger", "false", "--model.schedule.world_model.batch_size", "6",
                           "--model.schedule.controller.steps", "0"], run=False)
    cli.trainer.callbacks.append(probe)
    distinct = set()
    original = cli.datamodule.sample

    def sample(step):
        out = original(step)
        if step.phase == "world_model":
            distinct.add(len(set(out["indices"].tolist())))
        return out

    cli.datamodule.sample = sample
    cli.trainer.fit(cli.model, datamodule=cli.datamodule)
    assert probe.checked >= 6 * 2 and max(distinct) > 1


def test_spec7_imagination_context_ends_at_the_controllers_first_observation():
    """From the world model's side: the blocks it observes before the rollout are the
    real steps L-context .. L-2, and its first prediction is made from o_0 = step L-1."""
    from simulus.nn.factory import build_networks
    from simulus.nn.imagination import TokenWorld, imagine
    from simulus.spec import ActionSpec, ModalitySpec, ObsSpec

    obs_spec = ObsSpec((ModalitySpec("categorical", (2,), (7, 7)),))
    action_spec = ActionSpec("discrete", 3)
    cli = SimulusCLI(args=["--config", TINY], run=False)
    nets = build_networks(obs_spec, action_spec, cli.model.tokenizer_cfg, cli.model.world_model_cfg,
                          cli.model.controller_cfg)
    wm, ctrl, act_tok = nets.world_model.eval(), nets.controller.eval(), nets.action_tokenizer
    context = 3
    B, L = 2, 6
    obs = {"categorical": torch.arange(L).repeat(B, 1).unsqueeze(-1).repeat(1, 1, 2) % 7}  # step t has tokens t
    actions = torch.arange(L).repeat(B, 1) % 3
    seen = []
    real_observe, real_step = wm.observe, wm.step

    def observe(state, obs_tokens, action_tokens, codebook=None):
        seen.append(("observe", obs_tokens["categorical"][0, :, 0].tolist()))
        return real_observe(state, obs_tokens, action_tokens, codebook)

    def step(state, obs_tokens, action_tokens, codebook=None, temperature=1.0):
        seen.append(("step", obs_tokens["categorical"][0, 0].item(), state.position))
        return real_step(state, obs_tokens, action_tokens, codebook, temperature)

    wm.observe, wm.step = observe, step
    with torch.no_grad():
        imagine(TokenWorld(wm, act_tok), ctrl, obs, actions, torch.ones(B, L, dtype=torch.bool), horizon=2,
                context=context)
    # the WM saw real steps L-3 .. L-2 as full blocks, then its first step feeds o_0 = real step L-1
    assert seen[0] == ("observe", [L - context, L - 2])
    assert seen[1] == ("step", L - 1, (context - 1) * wm.layout.tokens_per_block)


# --------------------------------------------------------------------------- SPEC 3a reference


def _reference_msr(msr, x, start=0):
    """Multi-scale retention of ``x`` (N, d), token by token, written from SPEC 3 / 3a alone:
    q, k, v from the fused projection; RetNet's rotary "theta shift" at absolute index n
    (pair i turns by n / 10000^(i / (d_head/2 - 1))); k scaled by 1/sqrt(d_head);
    S_n = eta_h S_(n-1) + k_n^T v_n and o_n = q_n S_n per head; GroupNorm per head;
    swish gate; output projection."""
    H, dh = msr.num_heads, msr.head_dim
    n_tok, d = x.shape
    eta = msr.log_eta.exp()
    proj = x @ msr.qkv_proj.weight.T + msr.qkv_proj.bias  # (N, 3 d): [q | k | v], each head-major
    q, k, v = proj[:, :d], proj[:, d:2 * d], proj[:, 2 * d:]
    theta = 1.0 / 10000.0 ** (torch.arange(dh // 2, dtype=x.dtype) / (dh // 2 - 1))
    heads = []
    for h in range(H):
        cols = slice(h * dh, (h + 1) * dh)
        state = torch.zeros(dh, dh, dtype=x.dtype)
        outs = []
        for n in range(n_tok):
            cos, sin = torch.cos((start + n) * theta), torch.sin((start + n) * theta)

            def rot(vec):
                even, odd = vec[0::2], vec[1::2]
                return torch.stack([even * cos - odd * sin, even * sin + odd * cos], -1).flatten()

            qn, kn = rot(q[n, cols]), rot(k[n, cols]) / dh ** 0.5
            state = eta[h] * state + torch.outer(kn, v[n, cols])
            o = qn @ state
            o = (o - o.mean()) / torch.sqrt(o.var(unbiased=False) + msr.head_norm.eps)
            outs.append(o * msr.head_norm.weight[h, 0] + msr.head_norm.bias[h, 0])
        heads.append(torch.stack(outs))
    o = torch.cat(heads, -1)  # (N, d)
    gate = torch.nn.functional.silu(x @ msr.g_proj.weight.T)
    return (gate * o) @ msr.out_proj.weight.T


@pytest.mark.parametrize("form", ["chunkwise", "recurrent"])
def test_spec3a_retention_matches_an_independent_token_by_token_reference(form):
    from simulus.nn.retnet import MultiScaleRetention, retention_decays, rotary_tables

    torch.manual_seed(0)
    d, heads, n_tok, start = 12, 3, 7, 5
    msr = MultiScaleRetention(d, heads, retention_decays(3, (1.0, 4.0), heads).log()).double()
    with torch.no_grad():
        for param in msr.head_norm.parameters():  # non-trivial norm affine
            param.add_(torch.randn_like(param) * 0.3)
    x = torch.randn(1, n_tok, d, dtype=torch.float64)
    rot = rotary_tables(torch.arange(start, start + n_tok), msr.head_dim, torch.float64)
    with torch.no_grad():
        out, _ = msr(x, rot, chunk=3, recurrent=form == "recurrent")
        expected = _reference_msr(msr, x[0], start)
    torch.testing.assert_close(out[0], expected, rtol=1e-10, atol=1e-10)
