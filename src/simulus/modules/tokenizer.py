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
        # The buffer is what checkpoints keep; ``host_version`` is the same count as a Python
        # int, which the agent reads every step (reading the buffer on a GPU waits for it).
        self.register_buffer("version", torch.zeros((), dtype=torch.long))
        self.host_version = 0

    def bump_version(self) -> None:
        """One more tokenizer update: every cached image token is stale. The one way to
        change the version (it keeps the buffer and ``host_version`` equal)."""
        self.version += 1
        self.host_version += 1

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs) -> None:
        """A checkpoint holds the buffer only (older ones too): ``host_version`` follows it."""
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)
        self.host_version = int(self.version)

    def compute_loss(self, batch: dict) -> StepOutput:
        return self.net.loss(batch["obs"])

    def after_update(self, out: StepOutput) -> None:
        """After the optimiser step: the image codebook's entry restarts, when configured
        (``restart_unused_codes``; the paper has none). Under DDP every rank restarts from
        its own batch, then rank 0's codebook and usage means are broadcast, so the
        parameters stay the same on every rank. Logs ``codes_restarted``."""
        image = self.net.image
        restart = getattr(image, "restart_unused_codes", None)
        dead = restart() if callable(restart) else None
        if dead is None:
            return
        dist = torch.distributed
        if dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1:
            dead = dead.float()
            for tensor in (image.codebook.weight.data, image.code_usage, dead):
                dist.broadcast(tensor, 0)
        out.logs["codes_restarted"] = dead.sum().float()
