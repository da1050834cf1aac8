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
from typing import Callable, Iterator

import torch

from .controller import Controller, ControllerState
from .tokenizers.actions import ActionTokenizer
from .tokenizers.multimodal import MultiModalTokenizer
from .world_model import WorldModel, WorldModelState, WorldModelStep


class TokenWorld:
    """The world model as an environment of tokens, for imagination, visualisation and
    the modules that train on tokens: the observation tokenizer, the action tokenizer
    and the world model, and the codebook they share (image tokens' embeddings).

    :meth:`reset` binds the tokenizer's current codebook and primes the world model
    with real blocks; :meth:`step` feeds one block and predicts the next observation;
    :meth:`rollout` is the one loop of imagined steps."""

    def __init__(self, world_model: WorldModel, action_tokenizer: ActionTokenizer,
                 tokenizer: MultiModalTokenizer | None = None):
        self.world_model = world_model
        self.action_tokenizer = action_tokenizer
        self.tokenizer = tokenizer
        self.codebook: torch.Tensor | None = None
        self.state: WorldModelState | None = None

    def current_codebook(self) -> torch.Tensor | None:
        return self.tokenizer.codebook() if self.tokenizer is not None else None

    def encode(self, obs: dict[str, torch.Tensor], cached: dict[str, torch.Tensor] | None = None):
        """Observations (B, T, ...) -> tokens (``cached``: tokens already known, e.g. images)."""
        return self.tokenizer.encode(obs, cached)

    def decode(self, tokens: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        return self.tokenizer.decode(tokens)

    def action_tokens(self, actions: torch.Tensor) -> torch.Tensor:
        return self.action_tokenizer.encode(actions)

    def reset(self, obs_tokens: dict[str, torch.Tensor] | None = None,
              action_tokens: torch.Tensor | None = None) -> None:
        """Start a sequence: bind the current codebook, and feed the real blocks
        ``(obs_tokens, action_tokens)`` (B, C, ...), if any, as context."""
        self.codebook = self.current_codebook()
        self.state = None
        if action_tokens is not None and action_tokens.shape[1] > 0:
            self.state = self.world_model.observe(None, obs_tokens, action_tokens, self.codebook)

    def start(self, obs_tokens: dict[str, torch.Tensor], action_tokens: torch.Tensor, context: int,
              at: int | None = None) -> dict[str, torch.Tensor]:
        """Start a sequence from the ``context`` real steps ending at step ``at`` (default: the
        last) of (B, T, ...) tokens: :meth:`reset` with steps ``at - context + 1 .. at - 1``
        (observation and action) as context; returns o_at (B, ...), the observation a
        :meth:`rollout` starts from."""
        at = action_tokens.shape[1] - 1 if at is None else at
        if not 1 <= context <= at + 1:
            raise ValueError(f"a context of {context} steps ending at step {at} does not fit a sequence")
        ctx = slice(at - context + 1, at)
        self.reset({k: v[:, ctx] for k, v in obs_tokens.items()}, action_tokens[:, ctx])
        return {k: v[:, at] for k, v in obs_tokens.items()}

    def step(self, obs_tokens: dict[str, torch.Tensor], action_tokens: torch.Tensor,
             temperature: float = 1.0) -> WorldModelStep:
        """Feed the block (o_t, a_t) (B, ...); predict o_(t+1), r_t, d_t and the disagreement."""
        out = self.world_model.step(self.state, obs_tokens, action_tokens, self.codebook, temperature)
        self.state = out.state
        return out

    def rollout(self, obs_tokens: dict[str, torch.Tensor], act: Callable[[int, dict[str, torch.Tensor]], torch.Tensor],
                horizon: int) -> Iterator[WorldModelStep]:
        """``horizon`` imagined steps from ``obs_tokens``: at step ``t`` the action tokens are
        ``act(t, o_t)``, and each step's prediction is the next step's observation."""
        for t in range(horizon):
            out = self.step(obs_tokens, act(t, obs_tokens))
            yield out
            obs_tokens = out.obs_tokens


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


def imagine(world: TokenWorld, controller: Controller, obs_tokens: dict[str, torch.Tensor], actions: torch.Tensor,
            mask: torch.Tensor, horizon: int, context: int | None = None, temperature: float = 1.0) -> Rollout:
    """obs_tokens (B, L, ...), actions (B, L, ...) as the controller takes them (indices
    for discrete, values for continuous), mask (B, L); ``context``: the world model's
    (default: its config's)."""
    context = world.world_model.cfg.context if context is None else context
    L = mask.shape[1]
    if L < context:
        raise ValueError(f"a segment of {L} steps cannot hold {context} context blocks")
    # Checked on CPU tensors only, and through NumPy, so that no aten op reads a value back
    # (on a GPU the check would stop the host; the buffer's sampler guarantees it there).
    if mask.device.type == "cpu" and not mask[:, L - context:].detach().numpy().all():
        raise ValueError("the world-model context steps of every segment must be real (mask 1)")
    action_tokens = world.action_tokens(actions)
    with torch.no_grad():
        obs = world.start(obs_tokens, action_tokens, context)
        state = burn_in(controller, {k: v[:, : L - 1] for k, v in obs_tokens.items()}, actions[:, : L - 1],
                        mask[:, : L - 1], world.codebook)
    seq_obs, seq_act, seq_logits, seq_vlogits, ext, intr, dprob, dones = ([] for _ in range(8))

    def act(t: int, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        nonlocal state
        state = controller.observe(state, obs, world.codebook)
        logits = controller.policy_logits(state)
        index = controller.sample(logits, temperature)
        seq_obs.append(obs)
        seq_logits.append(logits)
        seq_vlogits.append(controller.value_logits(state))
        seq_act.append(index)
        state = controller.feed_action(state, controller.index_to_action(index))
        return world.action_tokenizer.index_to_tokens(index)

    for step in world.rollout(obs, act, horizon):
        ext.append(step.reward)
        intr.append(step.jsd)
        dprob.append(step.done_prob)
        dones.append(torch.bernoulli(step.done_prob))
        obs = step.obs_tokens
    state = controller.observe(state, obs, world.codebook)
    seq_obs.append(obs)
    seq_vlogits.append(controller.value_logits(state))
    stack = lambda xs: torch.stack(xs, 1)
    return Rollout({k: stack([o[k] for o in seq_obs]) for k in seq_obs[0]}, stack(seq_act), stack(seq_logits),
                   stack(seq_vlogits), stack(ext), stack(intr), stack(dprob), stack(dones))
