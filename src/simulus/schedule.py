"""The phase schedule (SPEC 1): which of collect -> tokenizer -> world model ->
controller run in an epoch, for how many steps, at what batch size.

This is the one place the training loop is decided; the benchmark tables are
config values (``model.schedule`` in the YAML files), not constants in code.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field

from .phases import TRAINING_PHASES


@dataclass
class PhaseConfig:
    """When and how much one training phase runs in an epoch (SPEC 1)."""

    steps: int = 0
    """Updates per epoch (0: the phase never runs); Atari: tokenizer 200, world model 200, controller 80."""
    batch_size: int = 1
    """Samples per update (frames for the tokenizer, segments otherwise); Atari: 128, 32, 128."""
    start_after: int = 0
    """The phase runs from epoch start_after + 1 on (1-based epochs); Atari: 5, 25, 50."""
    stop_after: int | None = None
    """The phase's last epoch (1-based); None, as in the paper: to the end of training. A
    tokenizer that stops keeps its version, so the replay's cached tokens stay valid."""

    def runs_in(self, n: int) -> bool:
        """Whether the phase updates in 1-based epoch ``n``."""
        return bool(self.steps) and n > self.start_after and (self.stop_after is None or n <= self.stop_after)


@dataclass
class Schedule:
    """The epoch loop (SPEC 1): collect real steps, then tokenizer, world-model and controller updates."""

    env_steps_per_epoch: int = 200
    """Real environment steps collected per epoch (all ranks together); Atari 200, DMC 500, Craftax 100."""
    collection_epochs: int = 500
    """Collection runs in epochs 1..collection_epochs; later epochs train on a frozen buffer (Atari: 500 of 600)."""
    tokenizer: PhaseConfig = field(default_factory=lambda: PhaseConfig(200, 128, 5))
    """Tokenizer phase, on single frames sampled uniformly (Atari: 200 steps, batch 128, after epoch 5)."""
    world_model: PhaseConfig = field(default_factory=lambda: PhaseConfig(200, 32, 25))
    """World-model phase, on prioritized segments (Atari: 200 steps, batch 32, after epoch 25)."""
    controller: PhaseConfig = field(default_factory=lambda: PhaseConfig(80, 128, 50))
    """Controller phase, in imagination (Atari: 80 steps, batch 128, after epoch 50)."""
    critic_warmup_epochs: int = 0
    """The first N controller epochs train the critic only (DMC 5, otherwise 0)."""

    PHASES = TRAINING_PHASES

    def plan(self, epoch: int, tokenizer_trainable: bool = True) -> "EpochPlan":
        """What epoch ``epoch`` (0-based, as Lightning counts) does, step by step."""
        n = epoch + 1  # the paper counts epochs from 1
        steps = []
        if n <= self.collection_epochs:
            steps.append(PlanStep("collect", env_steps=self.env_steps_per_epoch))
        critic_only = n <= self.controller.start_after + self.critic_warmup_epochs
        for name in self.PHASES:
            cfg: PhaseConfig = getattr(self, name)
            if name == "tokenizer" and not tokenizer_trainable:
                continue
            if cfg.runs_in(n):
                step = PlanStep(name, batch_size=cfg.batch_size, critic_only=critic_only and name == "controller")
                steps.extend([step] * cfg.steps)
        return EpochPlan(epoch, tuple(steps))

    @property
    def total_env_steps(self) -> int:
        return self.env_steps_per_epoch * self.collection_epochs

    def validate(self, max_epochs: int | None, tokenizer_trainable: bool = True) -> None:
        """Raise ValueError before training for values that cannot work; warn about a
        phase that never starts within ``max_epochs`` (None or -1: no epoch limit)."""
        problems = []
        if self.env_steps_per_epoch < 1:
            problems.append("env_steps_per_epoch must be at least 1")
        if self.collection_epochs < 1:
            problems.append(f"collection_epochs ({self.collection_epochs}) must be at least 1")
        for name in self.PHASES:
            cfg: PhaseConfig = getattr(self, name)
            if name == "tokenizer" and not tokenizer_trainable:
                continue
            if cfg.steps < 0 or cfg.batch_size < 1 or cfg.start_after < 0:
                problems.append(f"{name}: steps, batch_size and start_after must be non-negative (batch >= 1)")
                continue
            if cfg.stop_after is not None and cfg.stop_after <= cfg.start_after:
                problems.append(f"{name}: stop_after ({cfg.stop_after}) must be larger than start_after "
                                f"({cfg.start_after}), or null to train to the end")
            if cfg.steps and max_epochs is not None and 0 <= max_epochs <= cfg.start_after:
                # a short run (a smoke test, world-model pre-training) is allowed: say so, don't refuse
                warnings.warn(f"{name} starts after epoch {cfg.start_after} but training ends at epoch {max_epochs}: "
                              f"it will not run in this fit", UserWarning, stacklevel=2)
            available = min(cfg.start_after + 1, self.collection_epochs) * self.env_steps_per_epoch
            if cfg.steps and cfg.batch_size > available:
                problems.append(f"{name} batch of {cfg.batch_size} is larger than the {available} steps the buffer "
                                f"holds when the phase starts (epoch {cfg.start_after + 1})")
        if problems:
            raise ValueError("inconsistent schedule: " + "; ".join(problems))


@dataclass(frozen=True)
class PlanStep:
    """One step of an epoch: a collection of ``env_steps`` real steps (``phase ==
    "collect"``), or one update of a training phase on a batch of ``batch_size``."""

    phase: str
    """``collect`` or a training phase (a row of :data:`simulus.phases.PHASES`)."""
    batch_size: int = 0
    """Samples of one update, all ranks together (training phases)."""
    env_steps: int = 0
    """Real steps to collect, all ranks together (``collect``)."""
    critic_only: bool = False
    """Controller: the critic warm-up (DMC), no actor loss."""


@dataclass(frozen=True)
class EpochPlan:
    """An epoch as the list of its steps, in order (collect first)."""

    epoch: int
    steps: tuple[PlanStep, ...]

    def __len__(self) -> int:
        return len(self.steps)

    @property
    def collect_steps(self) -> int:
        """Real environment steps collected this epoch (0 once collection is over)."""
        return sum(s.env_steps for s in self.steps if s.phase == "collect")

    @property
    def phases(self) -> tuple[tuple[str, int, int], ...]:
        """The training phases that run, as ``(phase, updates, batch size)``, in order."""
        out: list[tuple[str, int, int]] = []
        for s in self.steps:
            if s.phase == "collect":
                continue
            if out and out[-1][0] == s.phase:
                out[-1] = (s.phase, out[-1][1] + 1, s.batch_size)
            else:
                out.append((s.phase, 1, s.batch_size))
        return tuple(out)

    @property
    def critic_only(self) -> bool:
        return any(s.critic_only for s in self.steps)


@dataclass(frozen=True)
class SegmentLengths:
    """Steps per sampled segment, from the model's settings (the DataModule samples them)."""

    world_model: int = 10
    """Blocks per world-model training segment (``model.world_model.segment_blocks``)."""
    controller: int = 22
    """Real steps per controller segment: burn-in plus world-model context
    (``model.imagination.burn_in + model.world_model.context``)."""
    context: int = 2
    """World-model context blocks (``model.world_model.context``)."""


def segment_lengths(world_model, imagination) -> SegmentLengths:
    """The segment lengths of a model's settings (``model.world_model``, ``model.imagination``:
    config objects or the parsed namespaces that ``simulus fit`` links)."""
    return SegmentLengths(world_model.segment_blocks, imagination.burn_in + world_model.context, world_model.context)
