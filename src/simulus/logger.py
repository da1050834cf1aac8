"""TensorBoard as the field reads it: scalars against environment steps.

:class:`SimulusTensorBoardLogger` is the default logger of ``simulus fit / test``
(``simulus.cli``). It differs from Lightning's ``TensorBoardLogger`` in three ways:

- **x axis**: every scalar is written at the run's global environment-step count
  (``ReplayDataModule.env_steps``, all ranks together) instead of Lightning's step (which
  here counts batches: collection tags and updates); ``trainer/optimizer_steps``
  (``trainer.global_step``) is written beside the epoch's metrics. ``step_axis="lightning"``
  restores Lightning's axis. Epochs after the collection budget (a frozen buffer) all lie
  at the final env-step count.
- **throughput**: the agent stages its per-phase wall times (:class:`PhaseTimer`) and
  the logger writes them with the epoch's metrics, together with the evaluation's,
  the checkpoint's and the videos' wall times (``time/eval_s``, ``time/checkpoint_s``,
  ``time/video_s``: :func:`stage_time`), the epoch's wall time, the time outside all of
  them (``time/other_s``) and the env steps per second of wall time, everything included. They never pass through
  ``LightningModule.log``: timings differ between two runs, logged metrics must not
  (``tests/test_exact_resume.py``).
- **hp_metric**: no ``hp_metric = -1`` placeholder; the hyperparameters are declared
  with ``hp_metric`` as their metric and ``hp_metric`` is the final score
  (``eval/final_mean_return``) when the final evaluation logs it.
"""

from __future__ import annotations

import time
import weakref
from typing import Any, Mapping

from lightning.pytorch.loggers import TensorBoardLogger

FINAL_SCORE = "eval/final_mean_return"
STEP_AXES = ("env_steps", "lightning")


def env_step(trainer) -> int:
    """The x value of anything a callback logs now: the global env-step count, or
    ``trainer.global_step`` without a Simulus DataModule or on Lightning's axis."""
    logger = getattr(trainer, "logger", None)
    if isinstance(logger, SimulusTensorBoardLogger) and logger.step_axis == "lightning":
        return int(trainer.global_step)
    steps = getattr(getattr(trainer, "datamodule", None), "env_steps", None)
    return int(steps) if steps is not None else int(trainer.global_step)


def stage_time(trainer, key: str, seconds: float) -> None:
    """Add ``seconds`` to the staged wall time ``time/<key>_s`` of the epoch being run, on
    every logger that takes staged metrics (evaluation, checkpoints, videos: the work that
    runs after an epoch's last step and before its metrics are written)."""
    for logger in getattr(trainer, "loggers", ()):
        if hasattr(logger, "add_staged"):
            logger.add_staged(f"time/{key}_s", seconds)


class PhaseTimer:
    """Host wall time of each phase in one epoch, and its rate.

    The agent starts one at the start of every epoch (``on_train_epoch_start``, before
    Lightning draws the epoch's first batch). :meth:`lap` closes a step of ``phase``: the
    time since the previous lap (or since the timer started) counts to it, so a batch's
    sampling, which Lightning runs right before its step (the DataModule's
    ``on_before_batch_transfer``: for ``collect`` the env steps, policy inference and
    replay writes), counts to its phase. ``count`` is what the step did: env steps for
    ``collect``, one update otherwise. On a GPU, kernels still running at a phase's end
    count to the next step that waits for them."""

    def __init__(self):
        self.last = time.perf_counter()
        self.seconds: dict[str, float] = {}
        self.counts: dict[str, int] = {}

    def lap(self, phase: str, count: int = 1) -> None:
        now = time.perf_counter()
        self.seconds[phase] = self.seconds.get(phase, 0.0) + now - self.last
        self.counts[phase] = self.counts.get(phase, 0) + int(count)
        self.last = now

    def metrics(self) -> dict[str, float]:
        """``time/<phase>_s`` and ``perf/collect_steps_per_s`` / ``perf/<phase>_updates_per_s``."""
        out = {}
        for phase, seconds in self.seconds.items():
            out[f"time/{phase}_s"] = seconds
            rate = self.counts[phase] / seconds if seconds > 0 else 0.0
            out["perf/collect_steps_per_s" if phase == "collect" else f"perf/{phase}_updates_per_s"] = rate
        return out


class SimulusTensorBoardLogger(TensorBoardLogger):
    """Lightning's TensorBoardLogger, against env steps (see the module's docstring); every
    other argument as ``lightning.pytorch.loggers.TensorBoardLogger``.

    Args:
      step_axis: ``env_steps`` (default) or ``lightning`` (Lightning's own step).
    """

    def __init__(self, *args, step_axis: str = "env_steps", **kwargs):
        if step_axis not in STEP_AXES:
            raise ValueError(f"step_axis must be one of {', '.join(STEP_AXES)}, not {step_axis!r}")
        kwargs["default_hp_metric"] = False  # no -1 placeholder: hp_metric is the final score
        super().__init__(*args, **kwargs)
        self.step_axis = step_axis
        self._module = None  # weakref to the LightningModule (given in log_graph, at the start of every run)
        self._staged: dict[str, float] = {}
        self._last_env_step: int | None = None
        self._epoch_mark: tuple[float, int] | None = None  # (wall time, env steps) of the previous epoch's log

    # ------------------------------------------------------------- the x axis
    def log_graph(self, model, input_array=None) -> None:
        """Lightning calls this at the start of fit / validate / test with the module:
        the logger reads the env-step count through its trainer's DataModule."""
        self._module = weakref.ref(model)
        steps = self._env_steps()
        self._epoch_mark = (time.perf_counter(), steps if steps is not None else 0)
        super().log_graph(model, input_array)

    def _trainer(self):
        module = self._module() if self._module is not None else None
        return getattr(module, "_trainer", None)

    def _env_steps(self) -> int | None:
        steps = getattr(getattr(self._trainer(), "datamodule", None), "env_steps", None)
        return int(steps) if steps is not None else None

    def x(self, step: int | None, metrics: Mapping[str, Any] | None = None) -> int | None:
        """Where a log call of optimizer step ``step`` goes on the x axis."""
        if self.step_axis == "lightning":
            return step
        found = self._env_steps()
        if found is None and metrics is not None and "env_steps" in metrics:
            found = int(float(metrics["env_steps"]))
        if found is None:
            found = self._last_env_step
        if found is None:
            return step  # no DataModule seen yet: Lightning's axis
        self._last_env_step = found
        return found

    # ---------------------------------------------------------------- metrics
    def stage(self, metrics: Mapping[str, float]) -> None:
        """Metrics (the agent's phase timings) to write with the next epoch-end log call;
        a later value of the same key replaces an earlier one."""
        self._staged.update(metrics)

    def add_staged(self, key: str, value: float) -> None:
        """Add ``value`` to the staged metric ``key`` (a wall time several calls make up)."""
        self._staged[key] = self._staged.get(key, 0.0) + float(value)

    def log_metrics(self, metrics: Mapping[str, float], step: int | None = None) -> None:
        metrics = dict(metrics)
        x = self.x(step, metrics)
        if "epoch" in metrics:  # Lightning's epoch-end (and step) logs
            metrics.update(self._epoch_metrics(x))
            if self.step_axis == "env_steps":
                trainer = self._trainer()  # Lightning's step here counts batches (collect tags too), not updates
                if trainer is not None:
                    metrics["trainer/optimizer_steps"] = float(trainer.global_step)
        if FINAL_SCORE in metrics:
            metrics["hp_metric"] = metrics[FINAL_SCORE]
        super().log_metrics(metrics, x)

    def _epoch_metrics(self, x: int | None) -> dict[str, float]:
        out, self._staged = self._staged, {}
        now = time.perf_counter()
        if self._epoch_mark is not None and x is not None and self.step_axis == "env_steps":
            then, steps = self._epoch_mark
            wall = now - then
            out["time/epoch_s"] = wall
            phases = sum(v for k, v in out.items() if k.startswith("time/") and k != "time/epoch_s")
            if phases:
                out["time/other_s"] = max(wall - phases, 0.0)  # Lightning and callbacks not timed themselves
            if wall > 0:
                out["perf/env_steps_per_s"] = (x - steps) / wall
            self._epoch_mark = (now, x)
        return out

    def log_hyperparams(self, params, metrics=None, step=None) -> None:
        """The hyperparameters with ``hp_metric`` declared as their metric, but no
        placeholder value: ``hp_metric`` is written with the final score."""
        super().log_hyperparams(params, metrics, step)  # default_hp_metric is off: writes nothing without metrics
        if metrics is not None:
            return
        from lightning.fabric.utilities.logger import _convert_params, _flatten_dict
        from lightning.fabric.utilities.rank_zero import rank_zero_only

        if rank_zero_only.rank != 0:
            return
        try:
            from torch.utils.tensorboard.summary import hparams
        except ImportError:  # tensorboardX's SummaryWriter
            from tensorboardX.summary import hparams

        flat = self._sanitize_params(_flatten_dict(_convert_params(params)))
        writer = self.experiment._get_file_writer()
        for summary in hparams(flat, {"hp_metric": 0.0}):  # the declaration only: no scalar is written here
            writer.add_summary(summary, step)
