"""The phase table: every step an epoch can take, defined once (SPEC 1).

Each :class:`Phase` says how its batch is drawn (``sample``: by the DataModule,
from the replay buffer, or by collecting real steps), which of the agent's
modules trains on it (``module``; None for collection), whether its batch uses
the replay buffer's cached image tokens, and what follows its optimiser step
(``after_step``). :meth:`simulus.schedule.Schedule.plan` decides which steps an
epoch takes; :meth:`simulus.agent.SimulusAgent.training_step` runs one of them:

    phase = PHASES[step.phase]
    zero_grad; out = module.backward_step(batch, backward)   # a StepOutput
    clip, optimiser step
    phase.after_step(agent, batch, out)

A new phase is one new row here, a ``PhaseConfig`` in the schedule, and the
module that trains on it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Callable, Protocol

if TYPE_CHECKING:  # annotations only: this module imports neither the agent nor the data layer
    import numpy as np
    import torch

    from .nn.outputs import StepOutput
    from .schedule import PlanStep


class Replay(Protocol):
    """What the agent may do with the replay buffer (the DataModule owns it)."""

    def write_priorities(self, indices: np.ndarray, losses: torch.Tensor) -> None:
        """Each sampled segment's world-model loss becomes its start's priority (SPEC 5);
        ``indices`` are the host copy the batch carries (``batch["host"]["indices"]``)."""

    def priority_stats(self) -> dict[str, torch.Tensor]:
        """Summary statistics of the stored priorities, for logging."""

    def cached_tokens(self, frame_indices: np.ndarray, version: int,
                      encode: Callable[[torch.Tensor], torch.Tensor], vocab: int | None = None) -> torch.Tensor:
        """Image tokens of stored frames (host indices, ``batch["host"]["frame_indices"]``),
        encoded once per tokenizer version, on the device ``encode`` returns them on."""


def _sample_frames(dm: Any, step: "PlanStep") -> dict:
    return {"obs": dm.buffer.sample_frames(dm.local_batch(step))}


def _sample_segments(dm: Any, step: "PlanStep") -> dict:
    return dict(dm.buffer.sample_segments(dm.local_batch(step), dm.segments.world_model))


def _sample_burn_in(dm: Any, step: "PlanStep") -> dict:
    return {**dm.buffer.sample_burn_in(dm.local_batch(step), dm.segments.controller, dm.segments.context),
            "critic_only": step.critic_only}


def _collect(dm: Any, step: "PlanStep") -> dict:
    collected = dm.collect(step.env_steps)
    return {"collected": collected, "steps": step.env_steps, "env_steps": dm.env_steps, "buffer_size": len(dm.buffer)}


def _after_tokenizer_step(agent: Any, batch: dict, out: "StepOutput") -> None:
    agent.tokenizer.after_update(out)  # codebook restarts, if configured
    agent.tokenizer.bump_version()  # every cached image token is stale now


def _write_priorities(agent: Any, batch: dict, out: "StepOutput") -> None:
    # the host copy of the segment starts (batch["indices"] is on the device: reading it waits for it)
    indices = batch["host"]["indices"] if "host" in batch else batch["indices"]
    agent.replay.write_priorities(indices, out.per_sample_loss)
    out.logs["priority_mean"] = agent.replay.priority_stats()["mean"]


@dataclass(frozen=True)
class Phase:
    name: str
    sample: Callable[[Any, "PlanStep"], dict]
    """(DataModule, step) -> the step's batch, drawn right before the step runs."""
    module: str | None = None
    """The agent's module that trains on the batch (None: nothing trains)."""
    image_tokens: bool = False
    """Image observations enter as the replay buffer's cached tokens."""
    after_step: Callable[[Any, dict, "StepOutput"], None] | None = None
    """(agent, batch, output) after the optimiser step."""


PHASES: dict[str, Phase] = {
    "collect": Phase("collect", _collect),
    "tokenizer": Phase("tokenizer", _sample_frames, "tokenizer", after_step=_after_tokenizer_step),
    "world_model": Phase("world_model", _sample_segments, "world_model", image_tokens=True,
                         after_step=_write_priorities),
    "controller": Phase("controller", _sample_burn_in, "controller", image_tokens=True),
}
"""Every phase, in the order an epoch runs them."""

TRAINING_PHASES: tuple[str, ...] = tuple(name for name, p in PHASES.items() if p.module is not None)
