"""PhaseModule: what the three modules share (one optimiser each, one loss per batch)."""

from __future__ import annotations

from typing import Callable

import lightning.pytorch as pl
import torch

from ..nn.outputs import StepOutput
from .optim import make_optimizer


class PhaseModule(pl.LightningModule):
    """A module that trains ``self.net`` with its own optimiser settings ``self.optim``
    in the phase ``phase`` (the name its logs take)."""

    phase: str

    def compute_loss(self, batch: dict) -> StepOutput:  # pragma: no cover - interface
        raise NotImplementedError

    def backward_step(self, batch: dict, backward: Callable[[torch.Tensor], None]) -> StepOutput:
        """The batch's losses, with ``backward`` called on the total (the whole batch at once)."""
        out = self.compute_loss(batch)
        backward(out.loss)
        return out

    def training_step(self, batch: dict, batch_idx: int = 0):
        """Standalone use (automatic optimisation): the loss, with its logs under ``<phase>/``."""
        out = self.compute_loss(batch)
        self.log_dict({f"{self.phase}/{k}": v for k, v in out.logs.items()}, on_epoch=True, on_step=False)
        return out.loss

    def configure_optimizers(self):
        return make_optimizer(self.net, self.optim)
