"""WorldModelModule: trains the world model on tokenized replay segments."""

from __future__ import annotations

from typing import Callable

import torch

from ..nn.tokenizers.actions import ActionTokenizer
from ..nn.tokenizers.multimodal import MultiModalTokenizer
from ..nn.imagination import TokenWorld
from ..nn.outputs import StepOutput
from ..nn.world_model import WorldModel
from ..rng import capture_rng, restore_rng
from .base import PhaseModule
from .optim import OptimConfig, activation_budget_bytes, balanced_micro_batch, saved_activation_bytes


class WorldModelModule(PhaseModule):
    """Trains the world model on tokenized segments; the tokenizers are used, not owned."""

    phase = "world_model"

    def __init__(self, net: WorldModel, optim: OptimConfig, tokenizer: MultiModalTokenizer,
                 action_tokenizer: ActionTokenizer):
        super().__init__()
        self.net = net
        self.optim = optim
        self.world = TokenWorld(net, action_tokenizer, tokenizer)
        self._per_segment: dict[tuple, int | None] = {}  # activation bytes one segment saves, per shape

    def compute_loss(self, batch: dict) -> StepOutput:
        """Losses on a batch of segments; ``per_sample_loss`` is each segment's priority (SPEC 5)."""
        return self.net(*self._inputs(batch))

    def backward_step(self, batch: dict, backward: Callable[[torch.Tensor], None]) -> StepOutput:
        """The batch's losses, with ``backward`` called on them: in micro-batches of
        ``optim.micro_batch`` segments (0: as many as fit the activation budget) when
        that is fewer than the batch, else on the whole batch (:meth:`WorldModel.accumulate`)."""
        inputs = self._inputs(batch)
        micro = self.micro_batch_for(inputs)
        if micro >= inputs[-2].shape[0]:
            out = self.net(*inputs)
            backward(out.loss)
            return out
        return self.net.accumulate(*inputs, micro, backward)

    def _inputs(self, batch: dict) -> tuple:
        obs_tokens = self.world.encode(batch["obs"], batch.get("obs_tokens"))
        return (obs_tokens, self.world.action_tokens(batch["actions"]), batch["rewards"], batch["terminated"],
                batch["mask"], self.world.current_codebook())

    def micro_batch_for(self, inputs: tuple) -> int:
        """Segments per pass: ``optim.micro_batch``, or, when 0, the activation budget over the
        activations one segment saves (:func:`segment_activation_bytes`, measured once per
        segment shape), split into passes as even as they can be."""
        if self.optim.micro_batch > 0:
            return self.optim.micro_batch
        mask = inputs[-2]
        key = (tuple(mask.shape[1:]), mask.device.type)
        if self._per_segment.get(key) is None:
            self._per_segment[key] = segment_activation_bytes(self.net, inputs)
        limit = activation_budget_bytes(self.optim, mask.device) // self._per_segment[key]
        return balanced_micro_batch(mask.shape[0], limit)


def segment_activation_bytes(net: WorldModel, inputs: tuple) -> int:
    """What autograd saves for backward in ``net``'s forward on the first segment of
    ``inputs`` (``net``'s arguments: obs tokens, action tokens, rewards, terminations, mask,
    codebook), with every RNG restored afterwards, so the measurement changes no draw."""
    obs, actions, rewards, terminated, mask, codebook = inputs
    one = ({k: v[:1] for k, v in obs.items()}, actions[:1], rewards[:1], terminated[:1], mask[:1], codebook)
    saved = capture_rng()
    try:
        return max(1, saved_activation_bytes(lambda: net(*one), net))
    finally:
        restore_rng(saved)
