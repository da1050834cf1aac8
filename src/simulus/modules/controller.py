"""ControllerModule: trains the actor-critic in imagination (SPEC 7)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch

from ..nn.controller import Controller
from ..nn.imagination import Rollout, TokenWorld, imagine
from ..nn.outputs import StepOutput
from ..nn.returns import alive_mask
from ..nn.tokenizers.actions import ActionTokenizer
from ..nn.tokenizers.multimodal import MultiModalTokenizer
from ..nn.world_model import WorldModel
from .base import PhaseModule
from .optim import OptimConfig


@dataclass
class ImaginationConfig:
    """How the controller's training data is imagined (SPEC 1, 4, 7)."""

    horizon: int = 10
    """Imagined steps per rollout, H (SPEC 1: Atari 10, DMC 20, Craftax 20)."""
    burn_in: int = 20
    """Real steps the controller's LSTM is burnt in on before a rollout (SPEC 1: 20)."""
    reward_extrinsic: float = 1.0
    """Weight of the predicted reward in the controller's reward (Atari 1, DMC 1, Craftax 100)."""
    reward_intrinsic: float = 1.0
    """Weight of the ensemble-disagreement (JSD) reward (Atari 1, DMC 10, Craftax 1)."""
    intrinsic: bool = True
    """False: the "no intrinsic reward" ablation."""


class ControllerModule(PhaseModule):
    """Trains the controller on rollouts imagined in ``world`` (the tokenizer, the world
    model and the action tokenizer: used, not owned). ``gather`` collects the
    lambda-returns of all ranks (the agent's all-gather under DDP; default: none)."""

    phase = "controller"

    def __init__(self, net: Controller, optim: OptimConfig, imagination: ImaginationConfig,
                 tokenizer: MultiModalTokenizer, world_model: WorldModel, action_tokenizer: ActionTokenizer,
                 gather: Callable[[torch.Tensor], torch.Tensor] | None = None):
        super().__init__()
        self.net = net
        self.optim = optim
        self.imagination = imagination
        self.world = TokenWorld(world_model, action_tokenizer, tokenizer)
        self.gather = gather

    def rollout(self, batch: dict) -> Rollout:
        world_model = self.world.world_model
        obs_tokens = self.world.encode(batch["obs"], batch.get("obs_tokens"))
        was_training = world_model.training
        world_model.eval()
        try:
            return imagine(self.world, self.net, obs_tokens, batch["actions"], batch["mask"], self.imagination.horizon)
        finally:
            world_model.train(was_training)

    def compute_loss(self, batch: dict) -> StepOutput:
        """The actor-critic loss on a rollout imagined from the batch's segments;
        ``batch["critic_only"]``: the critic's loss alone (the warm-up epochs)."""
        ro = self.rollout(batch)
        w_int = self.imagination.reward_intrinsic if self.imagination.intrinsic else 0.0
        rewards = ro.rewards(self.imagination.reward_extrinsic, w_int)
        out = self.net.loss(ro.logits, ro.actions, ro.value_logits, rewards, ro.dones,
                            critic_only=bool(batch.get("critic_only", False)), gather=self.gather)
        # done_prob: over every imagined step, the ones after a sampled termination too (they keep
        # rolling, and read high where the model imagines a lost episode); done_prob_alive: over the
        # steps the loss counts, the imagined episodes' own termination rate
        alive = alive_mask(ro.dones)
        out.logs.update(intrinsic_reward=ro.intrinsic.mean(), extrinsic_reward=ro.extrinsic.mean(),
                        done_prob=ro.done_prob.mean(),
                        done_prob_alive=(ro.done_prob * alive).sum() / alive.sum().clamp_min(1.0))
        return out
