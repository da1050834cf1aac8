"""Imagination: burn in the controller on real steps, prime the world model with
the last ``context`` real blocks, then roll out ``H`` steps (SPEC 7).

A segment of ``L`` real steps (``L = burn_in + context``) is laid out as::

    steps 0 .. L-2            controller burn-in (real observation, real action)
    steps L-context .. L-2    also fed to the world model as full real blocks
    step  L-1                 o_0 of the rollout: the world model's last context
                              observation AND the controller's first observation

so the world-model context and the controller's first observation are the same
time step. Rollout step ``t`` feeds ``(o_t, a_t)`` to the world model, whose POP
call predicts ``o_(t+1)``, ``r_t``, ``d_t`` and the ensemble disagreement.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .controller import Controller, ControllerState
from .tokenizers.actions import ActionTokenizer
from .world_model import WorldModel


@dataclass
class Rollout:
    obs_tokens: dict[str, torch.Tensor]  # (B, H + 1, ...) o_0 .. o_H
    actions: torch.Tensor  # (B, H, ...) sampled action indices a_0 .. a_(H-1)
    logits: torch.Tensor  # (B, H, ...) policy logits at o_0 .. o_(H-1)
    value_logits: torch.Tensor  # (B, H + 1, bins) at o_0 .. o_H
    extrinsic: torch.Tensor  # (B, H) predicted r_t
    intrinsic: torch.Tensor  # (B, H) ensemble JSD for o_(t+1)
    done_prob: torch.Tensor  # (B, H)
    dones: torch.Tensor  # (B, H) sampled terminations

    def rewards(self, w_ext: float, w_int: float) -> torch.Tensor:
        return w_ext * self.extrinsic + w_int * self.intrinsic


def burn_in(controller: Controller, obs_tokens, actions, mask, codebook=None) -> ControllerState:
    """Run the controller over real steps (obs, then action, per step). Padded steps
    (mask 0, only at the start of a segment) keep the state at zero."""
    b, steps = mask.shape
    state = controller.initial_state(b, mask.device)
    for t in range(steps):
        keep = mask[:, t]
        state = controller.observe(state, {k: v[:, t] for k, v in obs_tokens.items()}, codebook).masked(keep)
        state = controller.feed_action(state, actions[:, t]).masked(keep)
    return state


def imagine(world_model: WorldModel, controller: Controller, obs_tokens: dict[str, torch.Tensor],
            action_tokens: torch.Tensor, actions: torch.Tensor, mask: torch.Tensor, action_tokenizer: ActionTokenizer,
            horizon: int, context: int, codebook: torch.Tensor | None = None, temperature: float = 1.0) -> Rollout:
    """obs_tokens (B, L, ...), action_tokens (B, L, K_act), actions (B, L, ...) as the
    controller takes them (indices for discrete, values for continuous), mask (B, L)."""
    L = mask.shape[1]
    if L < context:
        raise ValueError(f"a segment of {L} steps cannot hold {context} context blocks")
    if mask.device.type == "cpu" and not bool(mask[:, L - context:].all()):  # a check that would sync a GPU
        raise ValueError("the world-model context steps of every segment must be real (mask 1)")
    with torch.no_grad():
        state = burn_in(controller, {k: v[:, : L - 1] for k, v in obs_tokens.items()}, actions[:, : L - 1],
                        mask[:, : L - 1], codebook)
        wm_states, pos = None, 0
        if context > 1:
            ctx = slice(L - context, L - 1)
            wm_states, pos = world_model.observe(None, 0, {k: v[:, ctx] for k, v in obs_tokens.items()},
                                                 action_tokens[:, ctx], codebook)
    obs = {k: v[:, L - 1] for k, v in obs_tokens.items()}
    seq_obs, seq_act, seq_logits, seq_vlogits, ext, intr, dprob, dones = ([] for _ in range(8))
    for _ in range(horizon):
        state = controller.observe(state, obs, codebook)
        logits = controller.policy_logits(state)
        index = controller.distribution(logits, temperature).sample()
        seq_obs.append(obs)
        seq_logits.append(logits)
        seq_vlogits.append(controller.value_logits(state))
        seq_act.append(index)
        state = controller.feed_action(state, controller.index_to_action(index))
        wm_states, pos, obs, reward, done_p, jsd = world_model.step(wm_states, pos, obs, action_tokenizer.index_to_tokens(index), codebook)
        ext.append(reward)
        intr.append(jsd)
        dprob.append(done_p)
        dones.append(torch.bernoulli(done_p))
    state = controller.observe(state, obs, codebook)
    seq_obs.append(obs)
    seq_vlogits.append(controller.value_logits(state))
    stack = lambda xs: torch.stack(xs, 1)
    return Rollout({k: stack([o[k] for o in seq_obs]) for k in seq_obs[0]}, stack(seq_act), stack(seq_logits),
                   stack(seq_vlogits), stack(ext), stack(intr), stack(dprob), stack(dones))

