"""``simulus``: the command line.

    simulus fit --config configs/atari.yaml --data.env.id Breakout --seed_everything 1
    simulus fit --config configs/atari.yaml --data.env.id Breakout --ckpt_path last    # resume
    simulus test --config configs/atari.yaml --ckpt_path path/to.ckpt                  # final evaluation
    simulus report runs/ --benchmark atari                                             # rliable tables + plots

``fit``/``validate``/``test`` are LightningCLI subcommands (``--print_config``
reproduces a run's config). A run writes to ``trainer.default_root_dir``
(default ``runs/<benchmark>/<env id>/seed_<seed>``): TensorBoard logs, the
config, and ``checkpoints/last.ckpt``, which ``--ckpt_path last`` resumes.
"""

from __future__ import annotations

import os
import sys
import zipfile

from lightning.pytorch.callbacks import ModelCheckpoint, TQDMProgressBar
from jsonargparse import Namespace
from lightning.pytorch.cli import LightningCLI

from .agent import SimulusAgent
from .data.datamodule import ReplayDataModule
from .envs.registry import benchmark_of


class PhaseProgressBar(TQDMProgressBar):
    """Shows the current phase and the environment-step count."""

    def get_metrics(self, trainer, pl_module):
        metrics = super().get_metrics(trainer, pl_module)
        metrics.pop("v_num", None)
        metrics["phase"] = getattr(pl_module, "current_phase", "")
        dm = getattr(trainer, "datamodule", None)
        if dm is not None:
            metrics["env_steps"] = dm.env_steps
        return metrics


def default_run_dir(env_id: str, seed) -> str:
    return os.path.join("runs", benchmark_of(env_id), env_id, f"seed_{seed}")


_UNUSED_OK = {"ddp": "ddp_find_unused_parameters_true", "ddp_spawn": "ddp_spawn_find_unused_parameters_true"}


def _maybe_several(devices) -> bool:
    """Whether Lightning's ``devices`` value may mean more than one device
    (``"auto"`` / ``-1`` may, on a machine with several GPUs)."""
    if devices in ("auto", -1, "-1"):
        return True
    if isinstance(devices, str):
        return "," in devices or int(devices) > 1
    return len(devices) > 1 if isinstance(devices, (list, tuple)) else int(devices) > 1


def ddp_strategy(strategy, devices, num_nodes):
    """Each phase trains one of three modules, so under DDP the other two modules'
    parameters are unused in that step: plain ``ddp`` would fail at the first step.
    ``ddp``/``ddp_spawn`` (and ``auto`` on several devices) become their
    find-unused-parameters variants."""
    if isinstance(strategy, str) and strategy in _UNUSED_OK:
        return _UNUSED_OK[strategy]
    if strategy in (None, "auto") and ((num_nodes or 1) > 1 or _maybe_several(devices)):
        return "ddp_find_unused_parameters_true"
    return strategy


def check_checkpoint(path) -> None:
    """Fail before anything runs when ``--ckpt_path`` names a file that is no checkpoint."""
    if path in (None, "last", "best", "hpc", "registry") or not isinstance(path, (str, os.PathLike)):
        return
    if not os.path.exists(path):
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    if os.path.isfile(path) and not zipfile.is_zipfile(path):
        raise ValueError(f"checkpoint {path} is corrupt or not a PyTorch checkpoint (not a torch.save zip archive); "
                         "use the checkpoints/last.ckpt of a run, or --ckpt_path last to resume")


class SimulusCLI(LightningCLI):
    def __init__(self, *args, **kwargs):
        kwargs.setdefault("save_config_kwargs", {"overwrite": True})
        kwargs.setdefault("seed_everything_default", 0)
        # each module has its own optimiser settings (model.optim); no --optimizer
        kwargs.setdefault("auto_configure_optimizers", False)
        defaults = kwargs.setdefault("trainer_defaults", {})
        # Every epoch: the newest checkpoint (model, optimisers, replay buffer, counters)
        # replaces the previous one, and checkpoints/last.ckpt links to it.
        defaults.setdefault("callbacks", [ModelCheckpoint(save_last="link", save_top_k=1, every_n_epochs=1)])
        defaults.setdefault("num_sanity_val_steps", 0)
        super().__init__(SimulusAgent, ReplayDataModule, *args, **kwargs)

    def add_arguments_to_parser(self, parser) -> None:
        parser.link_arguments("seed_everything", "data.seed")

    def parse_arguments(self, parser, args) -> None:
        super().parse_arguments(parser, args)
        sub = self.config.get("subcommand")
        # before LightningCLI reads the checkpoint's hyperparameters
        check_checkpoint((self.config[sub] if sub else self.config).get("ckpt_path"))

    def before_instantiate_classes(self) -> None:
        """Give every run a stable directory so that ``--ckpt_path last`` finds its checkpoint."""
        cfg = self.config[self.subcommand] if self.subcommand else self.config
        trainer = cfg["trainer"]
        if trainer.get("default_root_dir") in (None, "", "."):
            trainer["default_root_dir"] = default_run_dir(cfg["data"]["env"]["id"], cfg["seed_everything"])
        trainer["strategy"] = ddp_strategy(trainer.get("strategy"), trainer.get("devices"), trainer.get("num_nodes"))
        if trainer.get("enable_progress_bar") is not False:
            callbacks = list(trainer.get("callbacks") or [])
            if not any("ProgressBar" in str(getattr(c, "class_path", "")) for c in callbacks):
                callbacks.append(Namespace(class_path="simulus.cli.PhaseProgressBar", init_args=Namespace()))
            trainer["callbacks"] = callbacks
        if trainer.get("logger") in (None, True):
            trainer["logger"] = {"class_path": "lightning.pytorch.loggers.TensorBoardLogger",
                                 "init_args": {"save_dir": trainer["default_root_dir"], "name": "", "version": ""}}


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv and argv[0] == "report":
        from .evaluation.report import main as report_main

        raise SystemExit(report_main(argv[1:]))
    SimulusCLI(args=argv)


if __name__ == "__main__":
    main()
