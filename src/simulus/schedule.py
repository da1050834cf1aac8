"""The phase schedule (SPEC 1): which of collect -> tokenizer -> world model ->
controller run in an epoch, for how many steps, at what batch size.

This is the one place the training loop is decided; the benchmark tables are
config values (``model.schedule`` in the YAML files), not constants in code.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field


@dataclass
class PhaseConfig:
    """When and how much one training phase runs in an epoch (SPEC 1)."""

    steps: int = 0
    """Updates per epoch (0: the phase never runs); Atari: tokenizer 200, world model 200, controller 80."""
    batch_size: int = 1
    """Samples per update (frames for the tokenizer, segments otherwise); Atari: 128, 32, 128."""
    start_after: int = 0
    """The phase runs from epoch start_after + 1 on (1-based epochs); Atari: 5, 25, 50."""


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

    PHASES = ("tokenizer", "world_model", "controller")

    def plan(self, epoch: int, tokenizer_trainable: bool = True) -> "EpochPlan":
        """What epoch ``epoch`` (0-based, as Lightning counts) does."""
        n = epoch + 1  # the paper counts epochs from 1
        collect = self.env_steps_per_epoch if n <= self.collection_epochs else 0
        phases = []
        for name in self.PHASES:
            cfg: PhaseConfig = getattr(self, name)
            if name == "tokenizer" and not tokenizer_trainable:
                continue
            if cfg.steps and n > cfg.start_after:
                phases.append((name, cfg.steps, cfg.batch_size))
        critic_only = n <= self.controller.start_after + self.critic_warmup_epochs
        return EpochPlan(epoch, collect, tuple(phases), critic_only)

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
class EpochPlan:
    epoch: int
    collect_steps: int
    phases: tuple[tuple[str, int, int], ...]  # (phase, steps, batch size)
    critic_only: bool = False
