"""TokenizerModule: trains the trainable tokenizers (the image VQ-VAE) on frames."""

from __future__ import annotations

import lightning.pytorch as pl
import torch

from ..nn.outputs import StepOutput
from ..nn.tokenizers.multimodal import MultiModalTokenizer
from .optim import OptimConfig, make_optimizer


class TokenizerModule(pl.LightningModule):
    def __init__(self, net: MultiModalTokenizer, optim: OptimConfig):
        super().__init__()
        self.net = net
        self.optim = optim
        # Tokenizer updates so far: the version of the replay buffer's cached image tokens.
        self.register_buffer("version", torch.zeros((), dtype=torch.long))

    def compute_loss(self, batch: dict) -> StepOutput:
        return self.net.loss(batch["obs"])

    def backward_step(self, batch: dict, backward) -> StepOutput:
        """The batch's losses, with ``backward`` called on the total (the whole batch at once)."""
        out = self.compute_loss(batch)
        backward(out.loss)
        return out

    def training_step(self, batch: dict, batch_idx: int = 0):
        """Standalone use (automatic optimisation) on batches of frames ``{"obs": ...}``."""
        out = self.compute_loss(batch)
        self.log_dict({f"tokenizer/{k}": v for k, v in out.logs.items()}, on_epoch=True, on_step=False)
        return out.loss

    def configure_optimizers(self):
        return make_optimizer(self.net, self.optim)
