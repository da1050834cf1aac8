"""WorldModelModule: trains the world model on tokenized replay segments."""

from __future__ import annotations

import lightning.pytorch as pl
import torch

from ..nn.tokenizers.actions import ActionTokenizer
from ..nn.tokenizers.multimodal import MultiModalTokenizer
from ..nn.imagination import TokenWorld
from ..nn.outputs import StepOutput
from ..nn.world_model import WorldModel
from .optim import OptimConfig, make_optimizer


class WorldModelModule(pl.LightningModule):
    """Trains the world model on tokenized segments; the tokenizers are used, not owned."""

    def __init__(self, net: WorldModel, optim: OptimConfig, tokenizer: MultiModalTokenizer,
                 action_tokenizer: ActionTokenizer):
        super().__init__()
        self.net = net
        self.optim = optim
        self.world = TokenWorld(net, action_tokenizer, tokenizer)

    def compute_loss(self, batch: dict) -> StepOutput:
        """Losses on a batch of segments; ``per_sample_loss`` is each segment's priority (SPEC 5)."""
        obs_tokens = self.world.encode(batch["obs"], batch.get("obs_tokens"))
        return self.net(obs_tokens, self.world.action_tokens(batch["actions"]), batch["rewards"], batch["terminated"],
                        batch["mask"], self.world.current_codebook())

    def training_step(self, batch: dict, batch_idx: int = 0):
        out = self.compute_loss(batch)
        self.log_dict({f"world_model/{k}": v for k, v in out.logs.items()}, on_epoch=True, on_step=False)
        return out.loss

    def configure_optimizers(self):
        return make_optimizer(self.net, self.optim)
