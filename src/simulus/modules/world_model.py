"""WorldModelModule: trains the world model on tokenized replay segments."""

from __future__ import annotations

import lightning.pytorch as pl
import torch

from ..nn.tokenizers.actions import ActionTokenizer
from ..nn.tokenizers.multimodal import MultiModalTokenizer
from ..nn.world_model import WorldModel, WorldModelOutput
from .optim import OptimConfig, make_optimizer


class WorldModelModule(pl.LightningModule):
    """``tokenizer`` and ``action_tokenizer`` are used, not owned (not submodules)."""

    def __init__(self, net: WorldModel, optim: OptimConfig, tokenizer: MultiModalTokenizer,
                 action_tokenizer: ActionTokenizer):
        super().__init__()
        self.net = net
        self.optim = optim
        self._tok = (tokenizer, action_tokenizer)

    def tokens(self, batch: dict) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
        tokenizer, action_tokenizer = self._tok
        return tokenizer.encode(batch["obs"], batch.get("obs_tokens")), action_tokenizer.encode(batch["actions"])

    def compute_loss(self, batch: dict) -> WorldModelOutput:
        obs_tokens, act_tokens = self.tokens(batch)
        return self.net(obs_tokens, act_tokens, batch["rewards"], batch["terminated"], batch["mask"],
                        self._tok[0].codebook())

    def training_step(self, batch: dict, batch_idx: int = 0):
        out = self.compute_loss(batch)
        self.log_dict({f"world_model/{k}": v for k, v in out.logs.items()}, on_epoch=True, on_step=False)
        return out.loss

    def configure_optimizers(self):
        return make_optimizer(self.net, self.optim)
