"""ReplayDataModule: the environment, the collector and the replay buffer, and
the per-epoch iterator of phase-tagged batches that Lightning trains on."""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Iterator, Protocol

import lightning.pytorch as pl
from lightning.pytorch.utilities import rank_zero_warn
from lightning.pytorch.utilities.exceptions import SIGTERMException
import numpy as np
import torch
from torch.utils.data import DataLoader, IterableDataset

from ..checkpointing import atomic_torch_save
from ..entry import SIGTERM_EXIT
from ..envs.registry import EnvConfig, benchmark_of, env_specs, make_env
from ..envs.spaces import check_step
from ..envs.state import capture_env_state, decode_plain, encode_plain, restore_env_state, state_support
from ..rng import capture_rng, restore_rng
from ..phases import PHASES
from ..schedule import EpochPlan, PlanStep, Schedule, SegmentLengths
from ..spec import ActionSpec, ObsSpec
from .buffer import PriorityConfig, ReplayBuffer



class Policy(Protocol):
    def reset(self) -> None: ...

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray | int: ...

    # optional, for exact resume: ``state_dict()`` / ``load_state_dict(state)``


@dataclass
class Collected:
    """What one call of :meth:`Collector.collect` finished, as ``(return, length)`` pairs.

    ``episodes`` are the learning episodes (on Atari in training, one per life);
    ``games`` are whole games with their raw returns. An env that reports no
    ``game_return`` in its ``info`` plays one game per episode."""

    episodes: list[tuple[float, int]] = field(default_factory=list)
    games: list[tuple[float, int]] = field(default_factory=list)


class Collector:
    """Steps one training environment with a policy and stores every step."""

    def __init__(self, env, buffer: ReplayBuffer, seed: int):
        self.env = env
        self.buffer = buffer
        self.seed = seed
        self._obs = None
        self._return = 0.0
        self._length = 0
        self._resets = 0

    def _reset(self, policy: Policy, out: Collected) -> None:
        self._obs, info = self.env.reset(seed=self.seed if self._resets == 0 else None)
        check_step(self.env, self._obs, 0.0, 0)
        if "game_return" in info:  # the game ended inside the reset (Atari's soft reset)
            out.games.append((float(info["game_return"]), int(info["game_length"])))
        self._resets += 1
        self._return, self._length = 0.0, 0
        policy.reset()

    def state_dict(self) -> dict:
        """The open episode and the environment's state, so that a resume continues the
        episode exactly; ``env`` is None when the environment cannot be saved."""
        env = capture_env_state(self.env)
        return {"env": env, "obs": encode_plain(self._obs) if env is not None else None, "return": self._return,
                "length": self._length, "resets": self._resets}

    def load_state_dict(self, state: dict) -> str | None:
        """Continue the saved open episode; returns why it was cut instead, if it was."""
        self._resets = int(state["resets"])
        if state.get("env") is None:
            self._obs = None
            self.buffer.end_episode()
            return state_support(self.env) or "the checkpoint holds no environment state"
        restore_env_state(self.env, state["env"])
        self._obs = decode_plain(state["obs"])
        self._return, self._length = float(state["return"]), int(state["length"])
        return None

    def collect(self, policy: Policy, steps: int, should_stop=None) -> Collected:
        """Run ``steps`` environment steps; returns the episodes and games they finished.
        ``should_stop()`` true (a SIGTERM arrived) ends collection at once with
        ``SIGTERMException``: the epoch is lost, the last checkpoint is intact."""
        out = Collected()
        for _ in range(steps):
            if should_stop is not None and should_stop():
                raise SIGTERMException(SIGTERM_EXIT)
            if self._obs is None:
                self._reset(policy, out)
            action = policy.act(self._obs)
            next_obs, reward, terminated, truncated, info = self.env.step(action)
            check_step(self.env, next_obs, reward, self._length + 1)
            self.buffer.add(self._obs, action, float(reward), bool(terminated), bool(truncated))
            self._return += float(info.get("raw_reward", reward))
            self._length += 1
            if "game_return" in info:
                out.games.append((float(info["game_return"]), int(info["game_length"])))
            if terminated or truncated:
                out.episodes.append((self._return, self._length))
                if "game_return" not in info and "game_step" not in info:
                    out.games.append((self._return, self._length))
                self._obs = None
            else:
                self._obs = next_obs
        return out


class PhaseBatches(IterableDataset):
    """One epoch's plan, step by step: ``collect`` first (while the schedule
    collects), then each phase's updates.

    The iterator yields only tags (``{"plan_step": ...}``): the DataModule turns a
    tag into its batch (:data:`simulus.phases.PHASES`' ``sample``) in
    :meth:`ReplayDataModule.on_before_batch_transfer`, which Lightning calls right
    before the training step, after the previous step has finished. So Lightning's
    one-batch prefetch never samples a batch before the steps just collected are
    stored or before the previous world-model step has written its priorities back."""

    def __init__(self, dm: "ReplayDataModule"):
        self.dm = dm

    def __iter__(self) -> Iterator[dict]:
        # Lightning starts this iterator before it advances ``current_epoch`` when it
        # resumes from a checkpoint, so the epoch comes from the DataModule's own
        # count of finished plans (saved in every checkpoint), not from the trainer.
        plan = self.dm.epoch_plan()
        for step in plan.steps:
            yield {"plan_step": asdict(step)}  # plain data: Lightning's batch handling copies it
        # every tag handed out: Lightning's prefetch gets here during the epoch's last
        # step, before the epoch-end checkpoint, which so records the next epoch
        self.dm.planned_epochs = plan.epoch + 1


class ReplayDataModule(pl.LightningDataModule):
    """Owns the training environment, the collector and the replay buffer.

    Args:
      env: which environment (``--data.env.id Breakout``).
      priority: prioritized world-model replay (SPEC 5).
      epsilon: probability of a uniformly random action while collecting.
      temperature: action-sampling temperature while collecting.
      temperature_overrides: per environment id, a collection temperature that
        replaces ``temperature`` (the paper: Freeway 0.01).
      seed: environment and sampler seed (rank ``r`` uses ``seed + r``).
      replay_storage: ``disk`` (default): while training, the buffer's steps are
        append-only memory-mapped files in ``<run>/replay/rank<r>/``, and each
        checkpoint commits only the steps collected since the previous one.
        ``memory``: the buffer lives in RAM and every checkpoint holds all of it.
      schedule: the model's schedule (``simulus fit`` links ``model.schedule`` here).
      segments: the segment lengths the model trains on (linked from
        ``model.world_model`` and ``model.imagination``).
    """

    def __init__(self, env: EnvConfig | None = None, priority: PriorityConfig | None = None, epsilon: float = 0.01,
                 temperature: float = 1.0, temperature_overrides: dict[str, float] | None = None, seed: int = 0,
                 replay_storage: str = "disk", schedule: Schedule | None = None,
                 segments: SegmentLengths | None = None):
        super().__init__()
        if replay_storage not in ("disk", "memory"):
            raise ValueError(f"data.replay_storage must be 'disk' or 'memory', not {replay_storage!r}")
        self.replay_storage = replay_storage
        self.env_cfg = env or EnvConfig()
        self.priority = priority or PriorityConfig()
        self.epsilon = epsilon
        self.temperature = (temperature_overrides or {}).get(self.env_cfg.id, temperature)
        self.seed = seed
        self.schedule = schedule or Schedule()
        self.segments = segments or SegmentLengths()
        self.env = None
        self._specs: tuple[ObsSpec, ActionSpec] | None = None
        self._probe_env = None  # the env that gave the specs: rank 0's training env
        self.buffer: ReplayBuffer | None = None
        self.planned_epochs = 0  # epochs whose plan was handed out in full: the next epoch to plan (0-based)
        self.env_steps = 0  # global: all ranks together (the budget the schedule counts)
        self.local_env_steps = 0  # this rank's share
        self.episodes = 0
        self._policy: Policy | None = None  # the acting policy (attach_policy)
        self._policy_state: dict | None = None  # a resumed acting policy's state, applied at the next collection

    @property
    def benchmark(self) -> str:
        return benchmark_of(self.env_cfg.id)

    @property
    def rank(self) -> int:
        return self.trainer.global_rank if self.trainer is not None else 0

    @property
    def world_size(self) -> int:
        return self.trainer.world_size if self.trainer is not None else 1

    def share(self, total: int, rank: int | None = None) -> int:
        """This rank's share of a global quantity (env steps, batch size, episodes):
        ``total // world_size``, the remainder going to the first ranks."""
        rank = self.rank if rank is None else rank
        return total // self.world_size + int(rank < total % self.world_size)

    def should_stop(self) -> bool:
        """Whether Lightning received a SIGTERM (long collection and evaluation check it)."""
        return bool(getattr(self.trainer, "received_sigterm", False))

    def make_env(self, train: bool = True, seed: int | None = None):
        return make_env(self.env_cfg, train=train, seed=seed)

    def env_specs(self) -> tuple[ObsSpec, ActionSpec]:
        """The training environment's observation and action specs. ``simulus fit`` links
        them to the model when it builds it, before the trainer runs ``setup``: the env
        built here becomes rank 0's training env; other ranks build their own."""
        if self._specs is None:
            if self.env is not None:
                self._specs = env_specs(self.env)
            else:
                self._probe_env = self.make_env(train=True, seed=self.seed)
                self._specs = env_specs(self._probe_env)
        return self._specs

    @property
    def obs_spec(self) -> ObsSpec:
        return self.env_specs()[0]

    @property
    def action_spec(self) -> ActionSpec:
        return self.env_specs()[1]

    def setup(self, stage: str | None = None) -> None:
        if self.env is not None:
            return
        seed = self.seed + self.rank
        probe, self._probe_env = self._probe_env, None
        if probe is not None and seed == self.seed:
            self.env = probe
        else:
            if probe is not None:
                probe.close()
            self.env = self.make_env(train=True, seed=seed)
        self._specs = env_specs(self.env)
        self.buffer = ReplayBuffer(self.obs_spec, self.action_spec, self.priority, capacity=4096, seed=seed,
                                   storage=self.storage_dir())
        self.collector = Collector(self.env, self.buffer, seed)

    def teardown(self, stage: str | None = None) -> None:
        if self.env is not None:
            self.env.close()

    # --------------------------------------------------------------- the loop
    def attach_policy(self, policy: Policy) -> None:
        """The policy that collects the training steps (the agent's, given in its ``setup``)."""
        self._policy = policy

    def local_batch(self, step: PlanStep) -> int:
        """This rank's share of a step's global batch size (at least 1)."""
        return max(1, self.share(step.batch_size))

    def collect(self, steps: int, policy: Policy | None = None) -> Collected:
        """Collect this rank's share of ``steps`` (a global count) with the attached policy
        (or ``policy``)."""
        policy = self._policy if policy is None else policy
        if policy is None:
            raise RuntimeError("no policy to collect with: attach_policy(policy) first (the agent does in its setup)")
        local = self.share(steps)
        if self._policy_state is not None and hasattr(policy, "load_state_dict"):
            policy.load_state_dict(self._policy_state)
        self._policy, self._policy_state = policy, None
        finished = self.collector.collect(policy, local, should_stop=self.should_stop)
        self.env_steps += steps
        self.local_env_steps += local
        self.episodes += len(finished.episodes)
        return finished

    @property
    def tokenizer_trains(self) -> bool:
        """Whether an observation modality has a learned tokenizer (images: the VQ-VAE)."""
        return "image" in self.obs_spec

    def epoch_plan(self, epoch: int | None = None) -> EpochPlan:
        """The plan of epoch ``epoch`` (default: the next one, 0-based ``planned_epochs``)."""
        return self.schedule.plan(self.planned_epochs if epoch is None else epoch, self.tokenizer_trains)

    def on_before_batch_transfer(self, batch: dict, dataloader_idx: int) -> dict:
        if "plan_step" in batch:  # a step of the plan: its batch, drawn now (the schedule's sizes are global)
            return self.sample(PlanStep(**batch["plan_step"]))
        return batch

    def sample(self, step: PlanStep) -> dict:
        """The batch of one plan step, as the training step gets it."""
        return {"phase": step.phase, **PHASES[step.phase].sample(self, step)}

    def train_dataloader(self) -> DataLoader:
        return DataLoader(PhaseBatches(self), batch_size=None, num_workers=0)

    def test_dataloader(self) -> DataLoader:
        """One tag: the test step runs the whole final evaluation."""
        return DataLoader([{"phase": "evaluate"}], batch_size=None)

    def val_dataloader(self) -> DataLoader:
        """``simulus validate``: one tag for a short evaluation. During ``fit`` the
        EvaluationCallback evaluates on its own schedule, so fit gets no batches."""
        fitting = self.trainer is not None and self.trainer.state.fn == "fit"
        return DataLoader([] if fitting else [{"phase": "evaluate"}], batch_size=None)

    # ------------------------------------------------------------ checkpoints
    SHARDS_KEPT = 2  # per rank: the newest shard, and the one the last committed checkpoint may still name

    def run_root(self) -> Path:
        return Path(self.trainer.default_root_dir) if self.trainer is not None else Path(".")

    def _fitting(self) -> bool:
        return self.trainer is not None and self.trainer.state.fn == "fit"

    def storage_dir(self, rank: int | None = None, root: Path | None = None) -> Path | None:
        """Where rank ``rank`` keeps its replay steps (disk storage, while fitting), else None.
        ``test`` / ``validate`` never touch a run's replay files."""
        if self.replay_storage != "disk" or not self._fitting():
            return None
        return (self.run_root() if root is None else root) / "replay" / f"rank{self.rank if rank is None else rank}"

    def shard_path(self, rank: int | None = None, epoch: int | None = None) -> Path:
        """Where rank ``rank`` keeps the replay-buffer shard of the checkpoint written after
        epoch ``epoch`` (0-based count of planned epochs) under multi-process training."""
        rank = self.rank if rank is None else rank
        epoch = self.planned_epochs if epoch is None else epoch
        return self.run_root() / "replay" / f"rank{rank}-epoch{epoch:06d}.pt"

    def _local_state(self) -> dict:
        """This rank's state: the buffer, the open episode with the env's state, the acting
        policy's recurrent state and generator, and every RNG of the process (exact resume)."""
        policy = self._policy
        policy_state = policy.state_dict() if hasattr(policy, "state_dict") else self._policy_state
        return {"buffer": self.buffer.state_dict(), "local_env_steps": self.local_env_steps, "episodes": self.episodes,
                "collector": self.collector.state_dict(), "policy": policy_state, "rng": capture_rng()}

    def state_dict(self) -> dict:
        """Saved in every checkpoint. One process: the buffer is inside the checkpoint.
        Several: Lightning writes the checkpoint from rank 0 only, so each rank writes
        its own shard next to it (``<run>/replay/rank<r>-epoch<e>.pt``) and the
        checkpoint records their paths, relative to the run directory."""
        state = {"env_steps": self.env_steps, "world_size": self.world_size, "planned_epochs": self.planned_epochs}
        if self.world_size == 1:
            return {**state, **self._local_state()}
        path = self.shard_path()
        atomic_torch_save(self._local_state(), path)
        # A kill between this write and the checkpoint's leaves the previous checkpoint
        # naming the previous shard, which is kept: older ones go.
        for old in sorted(path.parent.glob(f"rank{self.rank}-epoch*.pt"))[:-self.SHARDS_KEPT]:
            old.unlink(missing_ok=True)
        # relative to the run directory, so a moved or copied run loads its own shards
        root = self.run_root()
        return {**state, "shards": [str(self.shard_path(r).relative_to(root)) for r in range(self.world_size)]}

    def _saved_epoch_fallback(self) -> int:
        trainer = self.trainer
        return int(trainer.fit_loop.epoch_progress.current.completed) + 1 if trainer is not None else 0

    def _saved_run_root(self) -> Path:
        """The run directory of the checkpoint being loaded (its replay files live there)."""
        ckpt = getattr(self.trainer, "ckpt_path", None) if self.trainer is not None else None
        return Path(ckpt).resolve().parent.parent if ckpt else self.run_root()

    def _adopt_storage(self, local: dict) -> None:
        """Resuming another run directory's checkpoint: copy its committed replay steps into this
        run's storage, so that this run never writes into the other run's files."""
        if local["buffer"].get("storage") != "disk" or self.buffer.storage is None:
            return
        source = self.storage_dir(root=self._saved_run_root())
        if source.resolve() == self.buffer.storage.resolve():
            return
        size = int(local["buffer"]["size"])
        if not (source / "layout.json").exists():
            raise FileNotFoundError(f"the checkpoint's replay steps should be in {source}, which does not exist; "
                                    "resume from the run directory the checkpoint belongs to")
        self.buffer.copy_steps_from(source, size)
        rank_zero_warn(f"resuming a checkpoint of another run directory: copied its {size} replay steps from "
                       f"{source} to {self.buffer.storage}")

    def _local_of(self, state: dict, root: Path, rank: int) -> dict:
        """Rank ``rank``'s part of a saved state: the state itself (one process), or its shard,
        named relative to the run directory ``root`` (several processes)."""
        if "shards" not in state:
            return state
        saved = Path(state["shards"][rank])
        # older checkpoints stored absolute paths: use the file name
        path = root / (saved if not saved.is_absolute() else Path("replay") / saved.name)
        if not path.exists():
            raise FileNotFoundError(f"replay-buffer shard {path} of rank {rank} is missing; it is written next "
                                    "to the checkpoint at every save and is needed to resume")
        return torch.load(path, weights_only=True)

    def _restore_counters(self, state: dict, local: dict) -> None:
        self.env_steps = int(state["env_steps"])
        # checkpoints from before this counter: the epoch after the saved one
        self.planned_epochs = int(state.get("planned_epochs", self._saved_epoch_fallback()))
        self.local_env_steps = int(local.get("local_env_steps", self.env_steps))
        self.episodes = int(local["episodes"])

    def inspect_state(self, state: dict, run_dir: str | os.PathLike) -> None:
        """Load a checkpoint's DataModule state outside training (notebooks, ``visualize.load_run``):
        the buffer in memory, its steps read from ``run_dir``'s replay files, which stay untouched."""
        self.setup()
        run_dir = Path(run_dir)
        local = self._local_of(state, run_dir, 0)
        self._restore_counters(state, local)
        self.buffer.load_state_dict(local["buffer"], source=run_dir / "replay" / "rank0")

    def load_state_dict(self, state: dict) -> None:
        self.setup()
        saved_world = int(state.get("world_size", 1))
        if saved_world != self.world_size:
            raise RuntimeError(
                f"this checkpoint was written by {saved_world} process(es), each with its own replay-buffer shard; "
                f"resume it with the same number of processes (--trainer.devices x --trainer.num_nodes = {saved_world}), "
                f"not {self.world_size}")
        # the checkpoint's own run directory holds its shards
        local = self._local_of(state, self._saved_run_root(), self.rank)
        self._restore_counters(state, local)
        if not self._fitting():  # test / validate: the agent's weights and counters, not its replay steps
            return
        self._adopt_storage(local)
        self.buffer.load_state_dict(local["buffer"])
        cut = self.collector.load_state_dict(local["collector"]) if "collector" in local else "an older checkpoint"
        if cut is not None:
            # the stored open episode ends here, and the environment starts a new one
            rank_zero_warn(f"resume is not exact: the open training episode was cut, because {cut}")
        self._policy_state = local.get("policy")
        if "rng" in local:
            restore_rng(local["rng"])

