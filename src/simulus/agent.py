"""SimulusAgent: the LightningModule that owns the tokenizer, world-model and
controller modules and runs the epoch's plan (ARCHITECTURE.md).

One Lightning epoch is one Simulus epoch. The ReplayDataModule yields the steps of
the schedule's plan (:meth:`simulus.schedule.Schedule.plan`) in order and draws each
step's batch (``collect``: the epoch's real steps with the acting policy); the phase
table (:data:`simulus.phases.PHASES`) says how. :meth:`SimulusAgent.training_step`
runs each step on its module, with manual optimisation: one optimiser per module.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import lightning.pytorch as pl
import numpy as np
import torch
from torchmetrics import MeanMetric

from .envs.state import decode_plain, encode_plain
from .modules.controller import ControllerModule, ImaginationConfig
from .modules.optim import OptimConfig
from .modules.tokenizer import TokenizerModule
from .modules.world_model import WorldModelModule
from .nn.controller import Controller, ControllerConfig, ControllerState
from .nn.factory import build_networks
from .nn.tokenizers.multimodal import MultiModalTokenizer, TokenizerConfig
from .nn.world_model import WorldModelConfig
from .logger import PhaseTimer
from .nn.outputs import StepOutput
from .phases import PHASES, TRAINING_PHASES, Phase, Replay
from .schedule import Schedule
from .spec import ActionSpec, ObsSpec


@dataclass
class OptimizersConfig:
    """AdamW settings per module (SPEC 1)."""

    tokenizer: OptimConfig = field(default_factory=lambda: OptimConfig(1e-4, 0.01, (0.9, 0.999), 10.0))
    """Tokenizer optimiser (SPEC 1: lr 1e-4, weight decay 0.01, grad clip 10)."""
    world_model: OptimConfig = field(default_factory=lambda: OptimConfig(2e-4, 0.05, (0.9, 0.999), 3.0, True))
    """World-model optimiser (SPEC 1: lr 2e-4, weight decay 0.05 on weight matrices only, grad clip 3)."""
    controller: OptimConfig = field(default_factory=lambda: OptimConfig(2e-4, 0.01, (0.9, 0.999), 3.0))
    """Controller optimiser (SPEC 1: lr 2e-4, weight decay 0.01, grad clip 3)."""


def _upload(array: np.ndarray | torch.Tensor, device: torch.device) -> torch.Tensor:
    """A host array on ``device``, the host not waiting for the copy: on CUDA it is copied
    into pinned memory first (the caching host allocator keeps that block until the copy
    is done, so the caller may reuse ``array`` at once); on the CPU it is the array itself
    (shared, as ``torch.as_tensor`` shares it)."""
    tensor = torch.as_tensor(array)
    if device.type == "cpu":
        return tensor
    if device.type == "cuda":
        tensor = tensor.pin_memory()
    return tensor.to(device, non_blocking=True)


class ActingPolicy:
    """The controller acting in ``n`` real environments at once: observations in,
    actions out, built from the tokenizer and the controller alone.

    Keeps one LSTM state per environment (observation step, then the chosen action
    fed back as its own step, as in burn-in and imagination). With probability
    ``epsilon`` an environment gets a uniformly random action instead."""

    def __init__(self, tokenizer: MultiModalTokenizer, controller: Controller, temperature: float = 1.0,
                 epsilon: float = 0.0, seed: int = 0):
        self.tokenizer = tokenizer
        self.controller = controller
        self.temperature = temperature
        self.epsilon = epsilon
        self.rng = np.random.default_rng(seed)
        self.state: ControllerState | None = None

    @property
    def device(self) -> torch.device:
        return next(self.controller.parameters()).device

    def reset(self, index: int | None = None) -> None:
        """Forget the state of environment ``index`` (all environments when None)."""
        if index is None or self.state is None:
            self.state = None
            return
        keep = torch.ones(self.state.cores[0][0].shape[0], device=self.device)
        keep[index] = 0
        self.state = self.state.masked(keep)

    def keep_rows(self, rows) -> None:
        """Keep the states of environments ``rows`` only, in that order (the others stopped)."""
        if self.state is not None:
            self.state = self.state.select(np.asarray(rows))

    @torch.no_grad()
    def act_batch(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """Actions of ``n`` environments. On an accelerator the one wait for the device is
        the read-back of the actions the envs need: the exploration draws are decided on
        the host (numpy), and the observations and draws go up without the host waiting
        (:func:`_upload`)."""
        ctrl = self.controller
        device = self.device
        batch = {k: _upload(np.asarray(v), device) for k, v in obs.items()}
        n = next(iter(batch.values())).shape[0]
        if self.state is None:
            self.state = ctrl.initial_state(n, device)
        self.state = ctrl.observe(self.state, self.tokenizer.encode(batch), self.tokenizer.codebook())
        index = ctrl.sample(ctrl.policy_logits(self.state), self.temperature)
        if self.epsilon:
            explore = self.rng.random(n) < self.epsilon  # on the host: no read of a device value
            if explore.any():
                high = ctrl.cfg.continuous_levels if ctrl.continuous else ctrl.action_spec.n
                random = _upload(self.rng.integers(0, high, tuple(index.shape)), device)
                mask = _upload(explore, device).view(-1, *([1] * (index.dim() - 1)))
                index = torch.where(mask, random, index)
        action = ctrl.index_to_action(index)
        self.state = ctrl.feed_action(self.state, action)
        action = action.cpu().numpy()  # the read-back the envs need (the step's one host sync)
        return action.astype(np.float32) if ctrl.continuous else action.astype(np.int64)

    def state_dict(self) -> dict:
        """The generator and the recurrent state (exact resume)."""
        cores = None if self.state is None else [(h.cpu(), c.cpu()) for h, c in self.state.cores]
        return {"rng": encode_plain(self.rng), "cores": cores}

    def load_state_dict(self, state: dict) -> None:
        self.rng = decode_plain(state["rng"])
        cores = state["cores"]
        device = self.device
        self.state = None if cores is None else ControllerState([(h.to(device), c.to(device)) for h, c in cores])

    def act(self, obs: dict[str, np.ndarray]):
        """One environment: an observation without batch dimension -> one action."""
        action = self.act_batch({k: np.asarray(v)[None] for k, v in obs.items()})[0]
        return action if self.controller.continuous else int(action)


class SimulusAgent(pl.LightningModule):
    """The whole agent: the tokenizer, world-model and controller modules, built in
    ``__init__`` from the environment's observation and action specs (``simulus fit``
    links them from the DataModule, :meth:`ReplayDataModule.env_specs`).

    Args:
      schedule: the epoch loop: collection, then tokenizer, world-model and controller
        updates (SPEC 1).
      tokenizer: the per-modality observation tokenizers (SPEC 2).
      world_model: the RetNet world model and its heads (SPEC 3, 4).
      controller: the LSTM actor-critic on tokens (SPEC 7).
      imagination: the rollouts in the world model that train the controller (SPEC 7).
      optim: AdamW settings per module (SPEC 1).
      variant: the name of this configuration in reports (ablations set their own).
      specs: the environment's ``(ObsSpec, ActionSpec)``, linked from the DataModule, not configured.
    """

    PHASES = TRAINING_PHASES

    def __init__(self, schedule: Schedule | None = None, tokenizer: TokenizerConfig | None = None,
                 world_model: WorldModelConfig | None = None, controller: ControllerConfig | None = None,
                 imagination: ImaginationConfig | None = None, optim: OptimizersConfig | None = None,
                 variant: str = "Simulus (this repo)", specs: tuple | None = None):
        """``variant`` names this configuration in reports (ablations set their own)."""
        super().__init__()
        self.save_hyperparameters(ignore=["specs"])
        self.schedule = schedule or Schedule()
        self.tokenizer_cfg = tokenizer or TokenizerConfig()
        self.world_model_cfg = world_model or WorldModelConfig()
        self.controller_cfg = controller or ControllerConfig()
        self.imagination = imagination or ImaginationConfig()
        self.optim_cfg = optim or OptimizersConfig()
        self.variant = variant
        self.automatic_optimization = False
        self.current_phase = "setup"
        # episode statistics of the collected steps, reduced over all ranks when logged
        self.episode_return = MeanMetric()
        self.episode_length = MeanMetric()
        self.game_return = MeanMetric()
        self.game_length = MeanMetric()
        self.validate_settings()
        if specs is None:
            raise ValueError("SimulusAgent needs the environment's (obs_spec, action_spec): `simulus fit` links them "
                             "from the DataModule (ReplayDataModule.env_specs()); pass specs= when building it by hand")
        self.obs_spec, self.action_spec = specs
        nets = build_networks(self.obs_spec, self.action_spec, self.tokenizer_cfg, self.world_model_cfg,
                              self.controller_cfg)
        self.action_tokenizer = nets.action_tokenizer
        self.tokenizer = TokenizerModule(nets.tokenizer, self.optim_cfg.tokenizer)
        self.world_model = WorldModelModule(nets.world_model, self.optim_cfg.world_model, nets.tokenizer,
                                            nets.action_tokenizer)
        self.controller = ControllerModule(nets.controller, self.optim_cfg.controller, self.imagination,
                                           nets.tokenizer, nets.world_model, nets.action_tokenizer,
                                           gather=self._gather_returns)
        self.replay: Replay | None = None  # the DataModule's buffer (setup)
        self.acting: ActingPolicy | None = None  # the policy that collects (setup)

    def validate_settings(self) -> None:
        """Raise ValueError before training for model settings that cannot train."""
        problems = []
        ctx, seg = self.world_model_cfg.context, self.world_model_cfg.segment_blocks
        if ctx < 1:
            problems.append(f"model.world_model.context ({ctx}) must be at least 1")
        if seg <= ctx:
            problems.append(f"model.world_model.segment_blocks ({seg}) must be larger than model.world_model.context "
                            f"({ctx}): the world model learns from the blocks after the context, so there would be none")
        if self.imagination.horizon < 1:
            problems.append(f"model.imagination.horizon ({self.imagination.horizon}) must be at least 1 step")
        if self.imagination.burn_in < 0:
            problems.append(f"model.imagination.burn_in ({self.imagination.burn_in}) must be non-negative")
        if problems:
            raise ValueError("inconsistent model settings: " + "; ".join(problems))

    def setup(self, stage: str) -> None:
        """Connect to the DataModule (Lightning has set it up): the replay buffer's narrow
        API for the phase hooks, and the acting policy that collects."""
        dm = self.trainer.datamodule
        if dm is None:
            raise RuntimeError("SimulusAgent needs a ReplayDataModule (trainer.fit(agent, datamodule=...))")
        if stage == "fit":
            self.schedule.validate(self.trainer.max_epochs, self.tokenizer.net.trainable)
        self.connect(dm)

    def connect(self, dm) -> None:
        """Use ``dm``'s replay buffer (a set-up ReplayDataModule) and collect with this
        agent's acting policy there (``setup`` does this; so can tools without a trainer)."""
        self.replay = dm.buffer
        self.acting = self.policy(dm.temperature, dm.epsilon, seed=dm.seed + dm.rank)
        dm.attach_policy(self.acting)

    # ------------------------------------------------------------ checkpoints
    def _spec_record(self) -> dict:
        env_id = getattr(getattr(self.trainer, "datamodule", None), "env_cfg", None)
        return {"env_id": getattr(env_id, "id", "?"), "obs_spec": repr(self.obs_spec),
                "action_spec": repr(self.action_spec)}

    def on_save_checkpoint(self, checkpoint: dict) -> None:
        checkpoint["simulus"] = self._spec_record()

    def on_load_checkpoint(self, checkpoint: dict) -> None:
        """A checkpoint of another environment or model size is refused, naming both sides."""
        saved = checkpoint.get("simulus")
        if saved is not None:
            mine = self._spec_record()
            for key in ("obs_spec", "action_spec"):
                if saved[key] != mine[key]:
                    raise ValueError(f"this checkpoint was written for environment {saved['env_id']} with "
                                     f"{key} {saved[key]}, but this run's environment {mine['env_id']} has "
                                     f"{mine[key]}; use a checkpoint of this environment (--data.env.id)")
        legacy = any(".ensemble.0.heads." in k for k in checkpoint.get("state_dict", {}))
        if legacy and checkpoint.get("optimizer_states") and "world_model" in self.active_phases:
            # written with one ensemble module per member: its weights are stacked when they load
            # (EnsembleHeads' pre-hook), and the world model's AdamW state is stacked here
            i = self.active_phases.index("world_model")
            checkpoint["optimizer_states"][i] = self.world_model.upgrade_optimizer_state(checkpoint["optimizer_states"][i])
        own = self.state_dict()
        wrong = [(k, tuple(v.shape), tuple(own[k].shape)) for k, v in checkpoint.get("state_dict", {}).items()
                 if k in own and hasattr(v, "shape") and tuple(v.shape) != tuple(own[k].shape)]
        if wrong:
            shown = "; ".join(f"{k}: checkpoint {a}, this model {b}" for k, a, b in wrong[:5])
            raise ValueError(f"this checkpoint holds a model of another size ({len(wrong)} tensors differ: {shown}"
                             f"{' ...' if len(wrong) > 5 else ''}); resume it with the model settings it was "
                             "trained with (its config.yaml), or start a new run")

    @property
    def active_phases(self) -> tuple[str, ...]:
        return tuple(p for p in self.PHASES if p != "tokenizer" or self.tokenizer.net.trainable)

    def configure_optimizers(self):
        return [getattr(self, p).configure_optimizers() for p in self.active_phases]

    def policy(self, temperature: float = 1.0, epsilon: float = 0.0, seed: int = 0) -> ActingPolicy:
        return ActingPolicy(self.tokenizer.net, self.controller.net, temperature, epsilon, seed)

    def _gather_returns(self, returns: torch.Tensor) -> torch.Tensor:
        """All ranks' lambda-returns, so the return-percentile scale is the same everywhere."""
        if self._trainer is None or self.trainer.world_size == 1:
            return returns
        return self.all_gather(returns.detach()).flatten(0, 1)

    # ------------------------------------------------------------ the epoch
    def training_step(self, batch: dict, batch_idx: int) -> None:
        """One step of the epoch's plan (:data:`simulus.phases.PHASES`): a collection, or
        one phase's loss, optimiser step and after-step hook."""
        phase = PHASES[batch["phase"]]
        self.current_phase = phase.name
        if getattr(self, "_phase_timer", None) is None:  # a step run without Lightning's epoch hooks
            self._phase_timer = PhaseTimer()
        if phase.module is None:  # collect: the DataModule has just run it
            self._log_collection(batch)
            self._stage_phase_time(phase.name, batch["steps"])
            return
        module = getattr(self, phase.module)
        self.add_cached_tokens(phase, batch)
        opts = self.optimizers()
        opt = (opts if isinstance(opts, list) else [opts])[self.active_phases.index(phase.name)]
        opt.zero_grad(set_to_none=True)
        out = module.backward_step(batch, self.manual_backward)  # the loss, its gradients (micro-batched or not)
        grad_norm = self._clip_gradients(opt, module.optim.grad_clip)  # the norm before clipping
        opt.step()
        if phase.after_step is not None:
            phase.after_step(self, batch, out)
        self._log_step(phase.name, out, grad_norm, opt)
        self._stage_phase_time(phase.name, 1)

    def add_cached_tokens(self, phase: Phase, batch: dict) -> None:
        """A phase that takes image observations as tokens gets them from the replay buffer's
        cache (``batch["obs_tokens"]``), encoding only frames stale for this tokenizer version."""
        if phase.image_tokens and "image" in self.obs_spec:
            # host indices and the version as a Python int: nothing here waits for the device
            host = batch["host"]["frame_indices"] if "host" in batch else batch["frame_indices"].cpu().numpy()
            net = self.tokenizer.net
            batch["obs_tokens"] = {"image": self.replay.cached_tokens(
                host, self.tokenizer.host_version, lambda frames: net.encode_images(_upload(frames, self.device)),
                vocab=net.vocab_sizes["image"][0]).to(self.device)}

    def _log_collection(self, batch: dict) -> None:
        finished = batch["collected"]
        for ret, length in finished.episodes:
            self.episode_return.update(ret)
            self.episode_length.update(length)
        for ret, length in finished.games:
            self.game_return.update(ret)
            self.game_length.update(length)
        # under several processes every rank must log (the metric syncs over all of them)
        several = self.trainer.world_size > 1
        if self.episode_return.update_count or several:
            self.log("train/episode_return", self.episode_return, on_step=False, on_epoch=True)
            self.log("train/episode_length", self.episode_length, on_step=False, on_epoch=True)
        if self.game_return.update_count or several:  # whole games (Atari: all lives, raw score)
            self.log("train/game_return", self.game_return, on_step=False, on_epoch=True)
            self.log("train/game_length", self.game_length, on_step=False, on_epoch=True)
        # env_steps is global (all ranks); the buffer size is this rank's shard
        self.log("env_steps", float(batch["env_steps"]), on_step=False, on_epoch=True, reduce_fx="max", batch_size=1)
        self.log("buffer_size", float(batch["buffer_size"]), on_step=False, on_epoch=True, reduce_fx="sum",
                 batch_size=1, sync_dist=True)

    def _log_step(self, phase: str, out: StepOutput, grad_norm: torch.Tensor, opt) -> None:
        sync = self.trainer.world_size > 1  # epoch means over all ranks, reduced once at epoch end
        self.log(f"{phase}/loss", out.loss.detach(), on_step=False, on_epoch=True, batch_size=1, sync_dist=sync)
        self.log_dict({f"{phase}/{k}": v for k, v in out.logs.items()}, on_step=False, on_epoch=True, batch_size=1,
                      sync_dist=sync)
        self.log(f"{phase}/grad_norm", grad_norm, on_step=False, on_epoch=True, batch_size=1, sync_dist=sync)
        self.log(f"{phase}/lr", float(opt.optimizer.param_groups[0]["lr"]), on_step=False, on_epoch=True, batch_size=1,
                 sync_dist=sync)

    def _clip_gradients(self, opt, max_norm: float) -> torch.Tensor:
        """Clip the optimiser's gradients to a total 2-norm of ``max_norm``; returns the norm
        before clipping. This is ``torch.nn.utils.clip_grad_norm_`` over the optimiser's
        parameters, as Lightning's ``clip_gradients`` does, which refuses fused optimisers
        under any mixed precision although ``bf16-mixed`` has no grad scaler to unscale.
        Under a 16-bit grad scaler, Lightning clips (it unscales first)."""
        scaler = getattr(self.trainer.precision_plugin, "scaler", None)
        if scaler is not None and scaler.is_enabled():
            grads = [p.grad for group in opt.optimizer.param_groups for p in group["params"] if p.grad is not None]
            norm = (torch.nn.utils.get_total_norm(grads, 2.0) / scaler.get_scale() if grads
                    else torch.zeros((), device=self.device))
            self.clip_gradients(opt, gradient_clip_val=max_norm, gradient_clip_algorithm="norm")
            return norm.detach()
        params = [p for group in opt.optimizer.param_groups for p in group["params"]]
        return torch.nn.utils.clip_grad_norm_(params, max_norm).detach()

    def _stage_phase_time(self, phase: str, count: int) -> None:
        """The epoch's wall time per phase, for the loggers that take staged metrics
        (``simulus.logger.SimulusTensorBoardLogger``), never through ``self.log``: timings
        differ between two runs, logged metrics must not (``tests/test_exact_resume.py``)."""
        self._phase_timer.lap(phase, count)
        staged = [lg for lg in self.loggers if hasattr(lg, "stage")]
        if staged:
            metrics = self._phase_timer.metrics()
            for lg in staged:
                lg.stage(metrics)

    def on_train_epoch_start(self) -> None:
        """A new epoch: its phase times start at 0, before Lightning draws its first batch
        (the collection, which the DataModule runs as that batch is drawn)."""
        self._phase_timer = PhaseTimer()

    def on_train_epoch_end(self) -> None:
        self.current_phase = "done"

    # ------------------------------------------------------------- evaluation
    def evaluation_callback(self):
        from .evaluation.callback import EvaluationCallback

        found = [cb for cb in self.trainer.callbacks if isinstance(cb, EvaluationCallback)]
        return found[0] if found else EvaluationCallback()

    def validation_step(self, batch: dict, batch_idx: int) -> None:
        """``simulus validate --ckpt_path ...``: a short evaluation (the callback's
        periodic number of episodes), logged as ``val/mean_return``."""
        self.current_phase = "evaluate"
        cb = self.evaluation_callback()
        returns = cb.evaluate(self.trainer, self, cb.episodes, seed_offset=-1)
        self.log("val/mean_return", float(np.mean(returns)), batch_size=1)

    def test_step(self, batch: dict, batch_idx: int) -> None:
        """``simulus test --ckpt_path ...``: the final evaluation alone, with test-time wrappers."""
        self.current_phase = "evaluate"
        returns = self.evaluation_callback().final_evaluation(self.trainer, self)
        self.log("test/mean_return", float(np.mean(returns)), batch_size=1)
        self.log("test/episodes", float(len(returns)), batch_size=1)
