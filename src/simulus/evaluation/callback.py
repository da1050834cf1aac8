"""EvaluationCallback: periodic test episodes, the final evaluation, and the run's
``results.json`` (read by ``simulus report`` and the RliableCallback)."""

from __future__ import annotations

import contextlib
import signal
import threading
import time
from pathlib import Path

import lightning.pytorch as pl
from lightning.pytorch.utilities import rank_zero_info
import numpy as np
import torch
import yaml

from ..envs.registry import canonical_env_id
from ..logger import stage_time
from .evaluator import run_episodes
from .results import DEFAULT_VARIANT, RESULT_FILENAME, write_result


@contextlib.contextmanager
def _sigterm_flag():
    """Within the block, SIGTERM sets a flag (read by the yielded callable) instead of
    killing the process; the previous handler comes back afterwards."""
    received = []
    if threading.current_thread() is not threading.main_thread():
        yield lambda: False
        return
    previous = signal.signal(signal.SIGTERM, lambda signum, frame: received.append(signum))
    try:
        yield lambda: bool(received)
    finally:
        signal.signal(signal.SIGTERM, previous)


class EvaluationCallback(pl.Callback):
    """Evaluates the agent on test environments every few epochs and at the end of fit (SPEC 1).

    Args:
      every_n_epochs: periodic evaluation interval (0: never).
      episodes: episodes of a periodic evaluation.
      final_episodes: episodes of the final evaluation (the run's score).
      num_envs: test environments run in lockstep.
      temperature: action temperature at test time (the paper: 0.5).
      variant: method name in reports; by default the model's ``variant``.
      max_episode_steps: optional cap per test episode (the environments' own
        limits apply regardless).
    """

    def __init__(self, every_n_epochs: int = 20, episodes: int = 8, final_episodes: int = 100, num_envs: int = 8,
                 temperature: float = 0.5, variant: str | None = None, max_episode_steps: int | None = None):
        self.every_n_epochs = every_n_epochs
        self.episodes = episodes
        self.final_episodes = final_episodes
        self.num_envs = num_envs
        self.temperature = temperature
        self.variant = variant
        self.max_episode_steps = max_episode_steps
        self.curve: list[dict] = []
        self.final_returns: list[float] | None = None
        self._t0 = time.time()
        self._elapsed = 0.0

    # ----------------------------------------------------------- evaluation
    def evaluate(self, trainer: pl.Trainer, agent, episodes: int, seed_offset: int, should_stop=None) -> list[float]:
        """``episodes`` test episodes in all, split over the ranks and gathered (every
        rank gets the full list, in rank order)."""
        dm = trainer.datamodule
        base = 1_000_003 * (dm.seed + 1) + seed_offset + 10_007 * dm.rank
        local = run_episodes(agent, lambda s: dm.make_env(train=False, seed=s), dm.share(episodes), self.num_envs,
                             self.temperature, seed=base, max_steps=self.max_episode_steps,
                             should_stop=should_stop or dm.should_stop)
        if trainer.world_size == 1 or not torch.distributed.is_initialized():
            return local
        gathered: list[list[float]] = [None] * trainer.world_size  # type: ignore[list-item]
        torch.distributed.all_gather_object(gathered, local)
        return [r for part in gathered for r in part]

    def on_fit_start(self, trainer, pl_module) -> None:
        self._t0 = time.time()

    def on_train_epoch_end(self, trainer, pl_module) -> None:
        epoch = trainer.current_epoch + 1
        if not self.every_n_epochs or epoch % self.every_n_epochs or trainer.sanity_checking:
            return
        started = time.perf_counter()
        returns = self.evaluate(trainer, pl_module, self.episodes, seed_offset=epoch)
        stage_time(trainer, "eval", time.perf_counter() - started)
        entry = {"epoch": epoch, "env_steps": int(trainer.datamodule.env_steps), "mean_return": float(np.mean(returns)),
                 "returns": returns}
        self.curve.append(entry)
        pl_module.log("eval/mean_return", entry["mean_return"], on_step=False, on_epoch=True, batch_size=1)

    def final_evaluation(self, trainer, pl_module) -> list[float]:
        # Lightning has put its SIGTERM handler away by on_fit_end: a long final
        # evaluation watches for SIGTERM itself, so that it stays interruptible.
        started = time.perf_counter()
        with _sigterm_flag() as stopped:
            returns = self.evaluate(trainer, pl_module, self.final_episodes, seed_offset=0,
                                    should_stop=lambda: stopped() or trainer.datamodule.should_stop())
        self.final_returns = returns
        if trainer.logger is not None and trainer.is_global_zero:
            trainer.logger.log_metrics({"eval/final_mean_return": float(np.mean(returns)),
                                        "eval/final_episodes": float(len(returns)),
                                        "time/final_eval_s": time.perf_counter() - started}, step=trainer.global_step)
        self.write(trainer, pl_module)
        return returns

    def on_train_start(self, trainer, pl_module) -> None:
        self._start_step = trainer.global_step

    def on_fit_end(self, trainer, pl_module) -> None:
        if not self.final_episodes:
            return
        trained = getattr(self, "_start_step", None) is not None and trainer.global_step > self._start_step
        if not trained and (self.run_dir(trainer) / RESULT_FILENAME).exists():
            # resuming a finished run trains nothing: its final evaluation stands
            rank_zero_info(f"the run in {self.run_dir(trainer)} was already finished: nothing trained, "
                           f"its {RESULT_FILENAME} is kept (simulus test --ckpt_path ... evaluates again)")
            return
        self.final_evaluation(trainer, pl_module)

    # -------------------------------------------------------------- results
    def run_dir(self, trainer) -> Path:
        return Path(trainer.log_dir or trainer.default_root_dir)

    def write(self, trainer, pl_module) -> Path | None:
        run_dir = self.run_dir(trainer)  # every rank: trainer.log_dir is a collective under DDP
        if not trainer.is_global_zero or self.final_returns is None:
            return None
        dm = trainer.datamodule
        config_file = run_dir / "config.yaml"
        config = yaml.safe_load(config_file.read_text()) if config_file.exists() else dict(pl_module.hparams)
        return write_result(run_dir, benchmark=dm.benchmark, env_id=canonical_env_id(dm.env_cfg.id), seed=int(dm.seed),
                            variant=self.variant or getattr(pl_module, "variant", DEFAULT_VARIANT), env_steps=int(dm.env_steps), final_returns=self.final_returns,
                            eval_curve=self.curve, wall_time_s=float(time.time() - self._t0), config=config)

    # ------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict:
        return {"curve": self.curve}

    def load_state_dict(self, state: dict) -> None:
        self.curve = list(state.get("curve", []))
