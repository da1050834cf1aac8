"""ControllerModule: trains the actor-critic in imagination (SPEC 7)."""

from __future__ import annotations

from dataclasses import dataclass

import lightning.pytorch as pl
import torch

from ..nn.controller import Controller, ControllerOutput
from ..nn.imagination import Rollout, imagine
from ..nn.tokenizers.actions import ActionTokenizer
from ..nn.tokenizers.multimodal import MultiModalTokenizer
from ..nn.world_model import WorldModel
from .optim import OptimConfig, make_optimizer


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


class ControllerModule(pl.LightningModule):
    """``tokenizer``, ``world_model`` and ``action_tokenizer`` are used, not owned."""

    def __init__(self, net: Controller, optim: OptimConfig, imagination: ImaginationConfig,
                 tokenizer: MultiModalTokenizer, world_model: WorldModel, action_tokenizer: ActionTokenizer):
        super().__init__()
        self.net = net
        self.optim = optim
        self.imagination = imagination
        self._refs = (tokenizer, world_model, action_tokenizer)

    def rollout(self, batch: dict) -> Rollout:
        tokenizer, world_model, action_tokenizer = self._refs
        obs_tokens = tokenizer.encode(batch["obs"], batch.get("obs_tokens"))
        actions = batch["actions"]
        was_training = world_model.training
        world_model.eval()
        try:
            return imagine(world_model, self.net, obs_tokens, action_tokenizer.encode(actions), actions, batch["mask"],
                           action_tokenizer, self.imagination.horizon, world_model.cfg.context, tokenizer.codebook())
        finally:
            world_model.train(was_training)

    def compute_loss(self, batch: dict, critic_only: bool = False) -> tuple[ControllerOutput, Rollout]:
        ro = self.rollout(batch)
        w_int = self.imagination.reward_intrinsic if self.imagination.intrinsic else 0.0
        rewards = ro.rewards(self.imagination.reward_extrinsic, w_int)
        out = self.net.loss(ro.logits, ro.actions, ro.value_logits, rewards, ro.dones, critic_only=critic_only,
                            gather=self.gather_returns)
        out.logs.update(intrinsic_reward=ro.intrinsic.mean(), extrinsic_reward=ro.extrinsic.mean(),
                        done_prob=ro.done_prob.mean())
        return out, ro

    def gather_returns(self, returns: torch.Tensor) -> torch.Tensor:
        """All ranks' lambda-returns, so the return-percentile scale is the same everywhere."""
        trainer = self._trainer
        if trainer is None or trainer.world_size == 1:
            return returns
        return self.all_gather(returns.detach()).flatten(0, 1)

    def training_step(self, batch: dict, batch_idx: int = 0):
        out, _ = self.compute_loss(batch)
        self.log_dict({f"controller/{k}": v for k, v in out.logs.items()}, on_epoch=True, on_step=False)
        return out.loss

    def configure_optimizers(self):
        return make_optimizer(self.net, self.optim)
