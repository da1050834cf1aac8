"""TokenizerModule: trains the trainable tokenizers (the image VQ-VAE) on frames."""

from __future__ import annotations

import torch

from ..nn.outputs import StepOutput
from ..nn.tokenizers.multimodal import MultiModalTokenizer
from .base import PhaseModule
from .optim import OptimConfig


class TokenizerModule(PhaseModule):

    phase = "tokenizer"

    def __init__(self, net: MultiModalTokenizer, optim: OptimConfig):
        super().__init__()
        self.net = net
        self.optim = optim
        # Tokenizer updates so far: the version of the replay buffer's cached image tokens.
        self.register_buffer("version", torch.zeros((), dtype=torch.long))

    def compute_loss(self, batch: dict) -> StepOutput:
        return self.net.loss(batch["obs"])
