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
from .optim import OptimConfig, activation_budget_bytes, balanced_micro_batch, param_groups, saved_activation_bytes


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
        return self.net(*self.inputs(batch))

    def backward_step(self, batch: dict, backward: Callable[[torch.Tensor], None]) -> StepOutput:
        """The batch's losses, with ``backward`` called on them: in micro-batches of
        ``optim.micro_batch`` segments (0: as many as fit the activation budget) when
        that is fewer than the batch, else on the whole batch (:meth:`WorldModel.accumulate`)."""
        inputs = self.inputs(batch)
        micro = self.micro_batch_for(inputs)
        if micro >= inputs[-2].shape[0]:
            out = self.net(*inputs)
            backward(out.loss)
            return out
        return self.net.accumulate(*inputs, micro, backward)

    def upgrade_optimizer_state(self, state: dict) -> dict:
        """An AdamW state dict written when the ensemble had one module per member (before
        its heads were stacked, 43dedf0) -> the same state for the stacked layout: each
        member's moments stacked as its weights are (AdamW is elementwise, so the update
        goes on as it would have). Raises ValueError when the state does not have the
        per-member layout's parameter counts."""
        ens = self.net.ensemble
        names = {id(p): n for n, p in self.net.named_parameters()}
        groups = [[names[id(p)] for p in g["params"]] for g in param_groups(self.net, self.optim)]
        if len(state["param_groups"]) != len(groups):
            raise ValueError(f"the checkpoint's world-model optimizer has {len(state['param_groups'])} parameter "
                             f"groups, this model's {len(groups)}")

        def legacy_group(suffix: str) -> int:  # decay on the linear weights only, when in two groups
            return 0 if len(groups) == 1 or suffix in ("0.weight", "3.weight") else 1

        new_state, new_groups, index = {}, [], 0
        for gi, (names_now, saved) in enumerate(zip(groups, state["param_groups"])):
            kept = [n for n in names_now if not n.startswith("ensemble.")]
            legacy = [n for n in ens.legacy_names() if legacy_group(".".join(n.split(".")[-2:])) == gi]
            if len(saved["params"]) != len(kept) + len(legacy):
                raise ValueError(f"the checkpoint's world-model optimizer group {gi} has {len(saved['params'])} "
                                 f"parameters, not the {len(kept) + len(legacy)} of the per-member ensemble layout")
            # the ensemble is the world model's last module: its parameters end every group
            where = dict(zip(kept + [f"ensemble.{n}" for n in legacy], saved["params"]))
            ids = []
            for n in names_now:
                if not n.startswith("ensemble."):
                    entry = state["state"].get(where[n])
                else:  # ensemble.weights.<kind>.<name>: stack the members' entries
                    _, _, kind, name = n.split(".")
                    suffix = ens.LEGACY[name][0]
                    members = [state["state"].get(where[f"ensemble.{m}.heads.{kind}.{suffix}"]) for m in range(len(ens))]
                    entry = None if any(e is None for e in members) else {
                        k: (members[0][k] if k == "step" else ens.stack_legacy(name, [e[k] for e in members]))
                        for k in members[0]}
                if entry is not None:
                    new_state[index] = entry
                ids.append(index)
                index += 1
            new_groups.append({**saved, "params": ids})
        return {"state": new_state, "param_groups": new_groups}

    def inputs(self, batch: dict) -> tuple:
        """The world model's arguments for a replay batch (:meth:`ReplayBuffer.segments`):
        (obs tokens, action tokens, rewards, terminated, mask, codebook)."""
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
