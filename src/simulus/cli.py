"""``simulus``: the command line.

    simulus fit --config configs/atari.yaml --data.env.id Breakout --seed_everything 1
    simulus fit --config configs/atari.yaml --data.env.id Breakout --ckpt_path last    # resume
    simulus test --config configs/atari.yaml --ckpt_path path/to.ckpt                  # final evaluation
    simulus report runs/ --benchmark atari                                             # rliable tables + plots

``fit``/``validate``/``test`` are LightningCLI subcommands (``--print_config``
reproduces a run's config). A run writes to ``trainer.default_root_dir``
(default ``runs/<env kind>/<env id>/seed_<seed>``): TensorBoard logs, the
config, and ``checkpoints/last.ckpt``, which ``--ckpt_path last`` resumes.
"""

from __future__ import annotations

import logging
import os
import re
import sys
import time
import warnings
from pathlib import Path

import torch
from lightning.pytorch.callbacks import TQDMProgressBar
from lightning.pytorch.utilities import rank_zero_info, rank_zero_warn
from lightning.pytorch.utilities.exceptions import SIGTERMException
from jsonargparse import Namespace, set_parsing_settings
from lightning.pytorch.cli import LightningCLI

from .agent import SimulusAgent
from .checkpointing import RunCheckpoint, resolve_last, verify_checkpoint
from .data.datamodule import ReplayDataModule
from .entry import BASE_KEY, DESCRIPTION, LIGHT_COMMANDS, SIGTERM_EXIT, load_config_file, resolve_config
from .envs.registry import canonical_env_id, env_kind
from .nn.perceptual import PerceptualWeightsNotFoundError

# --help shows each config field's attribute docstring (the string literal under the field)
set_parsing_settings(docstring_parse_attribute_docstrings=True)


class PhaseProgressBar(TQDMProgressBar):
    """One bar per epoch with the epoch's known number of steps (its plan: collection,
    then each phase's updates), and in the bar the phase, the env steps toward the
    budget with the run's ETA, and the latest training and evaluation returns."""

    def on_train_start(self, trainer, pl_module) -> None:
        super().on_train_start(trainer, pl_module)
        self._t0, self._epoch0 = time.monotonic(), trainer.current_epoch

    def on_train_epoch_start(self, trainer, pl_module) -> None:
        super().on_train_epoch_start(trainer, pl_module)
        dm = getattr(trainer, "datamodule", None)
        if dm is not None and hasattr(dm, "epoch_plan"):
            self.train_progress_bar.reset(len(dm.epoch_plan()))
        if trainer.max_epochs and trainer.max_epochs > 0:
            self.train_progress_bar.set_description(f"Epoch {trainer.current_epoch + 1}/{trainer.max_epochs}")

    def eta(self, trainer) -> str | None:
        done = trainer.current_epoch - getattr(self, "_epoch0", 0)
        if done <= 0 or not trainer.max_epochs or trainer.max_epochs < 0:
            return None
        left = (time.monotonic() - self._t0) / done * (trainer.max_epochs - trainer.current_epoch)
        return time.strftime("%H:%M:%S", time.gmtime(left)) if left < 86_400 else f"{left / 86_400:.1f} days"

    def get_metrics(self, trainer, pl_module):
        metrics = super().get_metrics(trainer, pl_module)
        metrics.pop("v_num", None)
        shown = {"phase": getattr(pl_module, "current_phase", "")}
        dm = getattr(trainer, "datamodule", None)
        if dm is not None:
            budget = getattr(getattr(pl_module, "schedule", None), "total_env_steps", None)
            shown["env_steps"] = f"{dm.env_steps:,}" + (f"/{budget:,}" if budget else "")
        eta = self.eta(trainer)
        if eta:
            shown["ETA"] = eta
        for key, name in (("train/episode_return", "train_return"), ("eval/mean_return", "eval_return")):
            value = trainer.callback_metrics.get(key)
            if value is not None:
                shown[name] = f"{float(value):.4g}"
        return {**shown, **{k: v for k, v in metrics.items() if "/" not in k}}


PROJECT_WARNINGS = (
    # fit takes no validation batches by design (the EvaluationCallback evaluates on its own schedule)
    r".*Total length of `DataLoader` across ranks is zero",
    # each epoch's plan is an iterable of phase tags, of no fixed length
    r".*Your `IterableDataset` has `__len__` defined",
    # a resumed run writes into its own checkpoint directory, by design
    r".*Checkpoint directory .* exists and is not empty",
    # lightning 2.6 on torch 2.13 (the pinned pair): not this project's to fix, and not the user's
    r".*isinstance\(treespec, LeafSpec\)",
)


class _NoTips(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return not str(record.getMessage()).startswith("💡 Tip")


def silence_project_warnings() -> None:
    """Warnings and tips that Simulus's own design causes say nothing to its users."""
    for pattern in PROJECT_WARNINGS:
        warnings.filterwarnings("ignore", message=pattern)
    for name in ("lightning.pytorch.utilities.rank_zero", "lightning.pytorch"):
        logger = logging.getLogger(name)
        if not any(isinstance(f, _NoTips) for f in logger.filters):
            logger.addFilter(_NoTips())


def default_run_dir(env_id: str, seed) -> str:
    """Where the runs of an env and seed live: ``runs/<env kind>/<env id>/seed_<seed>``, one
    ``version_<N>`` directory per ``fit``."""
    return os.path.join("runs", env_kind(env_id), canonical_env_id(env_id).replace("/", "_"), f"seed_{seed}")


RUN_DIR_ENV = "SIMULUS_RUN_DIR"  # "<pid>:<dir>": the run directory a DDP child of process <pid> joins
_VERSION = re.compile(r"version_(\d+)$")


def _versions(base: Path) -> list[tuple[int, Path]]:
    """The run directories under ``base``, oldest first (a run of the older layout, with its
    checkpoints in ``base`` itself, counts as the oldest)."""
    found = [(int(m.group(1)), p) for p in base.glob("version_*") if p.is_dir() and (m := _VERSION.search(p.name))]
    if (base / "checkpoints").is_dir():
        found.append((-1, base))
    return sorted(found)


def choose_run_dir(base: str | os.PathLike, subcommand: str | None, ckpt_path) -> tuple[str, str | None]:
    """The run directory of a command that names none (``trainer.default_root_dir``), and
    what it says about it. ``fit`` starts a new ``version_<N>`` under ``base`` (the next
    number: two runs never share a directory); ``--ckpt_path last`` continues the newest
    run that has a checkpoint; ``test`` / ``validate`` of a run's checkpoint file write into
    that run. Processes that Lightning launches for DDP join their parent's directory.
    Several processes started by torchrun or srun cannot agree on a new number: they all use
    ``base`` (resumable with ``--ckpt_path last`` as before)."""
    joined = os.environ.get(RUN_DIR_ENV, "")
    pid, _, inherited = joined.partition(":")
    if inherited and pid == str(os.getppid()):
        return inherited, None
    base = Path(base)
    if subcommand in ("test", "validate") and ckpt_path is None:
        return str(base), None  # refused right after (check_run_dir): nothing to create
    if int(os.environ.get("WORLD_SIZE", "1")) > 1 or int(os.environ.get("SLURM_NTASKS", "1")) > 1:
        return str(base), None
    versions = _versions(base)
    if ckpt_path == "last":
        for _, run in reversed(versions):
            if resolve_last(run) is not None:
                return str(run), f"continuing the newest run with a checkpoint under {base}: {run}"
    elif subcommand in ("test", "validate") and ckpt_path and Path(ckpt_path).resolve().parent.name == "checkpoints":
        return str(Path(ckpt_path).resolve().parent.parent), None
    number = max((n for n, _ in versions), default=-1) + 1
    while True:  # mkdir is atomic: two runs started at once still get two directories
        run = base / f"version_{number}"
        try:
            run.mkdir(parents=True)
            break
        except FileExistsError:
            number += 1
    return str(run), f"new run directory {run}"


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
    """Fail before anything runs when ``--ckpt_path`` names a file that is no complete,
    intact checkpoint (a truncated write, a flipped bit: every member's CRC is checked)."""
    if path in (None, "last", "best", "hpc", "registry") or not isinstance(path, (str, os.PathLike)):
        return
    if not os.path.exists(path):
        raise FileNotFoundError(f"checkpoint {path} does not exist" + (
            f" (a link to {os.readlink(path)}, which is missing)" if os.path.islink(path) else ""))
    if os.path.isfile(path):
        problem = verify_checkpoint(path)
        if problem is not None:
            raise ValueError(f"checkpoint {path} is corrupt or not a PyTorch checkpoint ({problem}); use another "
                             "checkpoint of the run, or --ckpt_path last to resume from the newest intact one")


def _flat(tree, prefix: str = "") -> dict:
    if isinstance(tree, Namespace):
        tree = tree.as_dict()
    if not isinstance(tree, dict):
        return {prefix: list(tree) if isinstance(tree, tuple) else tree}  # YAML has no tuples
    out = {}
    for key, value in tree.items():
        out.update(_flat(value, f"{prefix}.{key}" if prefix else str(key)))
    return out


def check_run_dir(subcommand: str | None, root, ckpt_path) -> None:
    """Never lose a run's results or checkpoints: ``fit`` without ``--ckpt_path`` into a
    directory that holds a run is refused, and so are ``test`` / ``validate`` without a
    checkpoint (they would score an untrained agent)."""
    root = Path(root)
    if subcommand in ("test", "validate") and ckpt_path is None:
        raise ValueError(f"simulus {subcommand} evaluates a trained agent: pass --ckpt_path "
                         f"(e.g. {root / 'checkpoints' / 'last.ckpt'}, or 'last' for the newest in the run directory)")
    if subcommand == "fit" and ckpt_path is None:
        existing = [p for p in (root / "results.json", root / "checkpoints") if p.exists()
                    and (p.is_file() or any(p.glob("*.ckpt")))]
        if existing:
            raise ValueError(f"run directory {root} already holds a run ({', '.join(p.name for p in existing)}): "
                             "resume it with --ckpt_path last, or start a new run in another directory "
                             "(--trainer.default_root_dir, or another --seed_everything); nothing was overwritten")


def _segments(world_model, imagination) -> dict:
    """``data.segments`` from the parsed ``model.world_model`` and ``model.imagination``."""
    from .schedule import segment_lengths

    def fields(group):  # a parsed dataclass group: its values (under init_args when jsonargparse nests them)
        return getattr(group, "init_args", group)

    return vars(segment_lengths(fields(world_model), fields(imagination)))


def _env_specs(datamodule: ReplayDataModule):
    return datamodule.env_specs()


class SimulusCLI(LightningCLI):
    @staticmethod
    def subcommands() -> dict[str, set[str]]:
        """fit / validate / test (``predict`` means nothing for an RL agent)."""
        return {name: skip for name, skip in LightningCLI.subcommands().items() if name != "predict"}

    def __init__(self, *args, **kwargs):
        silence_project_warnings()
        parser_kwargs = kwargs.setdefault("parser_kwargs", {})
        parser_kwargs.setdefault("description", DESCRIPTION)
        parser_kwargs.setdefault("prog", "simulus")
        kwargs.setdefault("save_config_kwargs", {"overwrite": True})
        kwargs.setdefault("seed_everything_default", 0)
        # each module has its own optimiser settings (model.optim); no --optimizer
        kwargs.setdefault("auto_configure_optimizers", False)
        defaults = kwargs.setdefault("trainer_defaults", {})
        # Every epoch: the newest checkpoint (model, optimisers, replay buffer, counters)
        # replaces the previous one, and checkpoints/last.ckpt links to it; crash-safe
        # writes (see simulus.checkpointing).
        defaults.setdefault("callbacks", [RunCheckpoint()])
        defaults.setdefault("plugins", [{"class_path": "simulus.checkpointing.AtomicCheckpointIO"}])
        defaults.setdefault("num_sanity_val_steps", 0)
        super().__init__(SimulusAgent, ReplayDataModule, *args, **kwargs)

    def add_arguments_to_parser(self, parser) -> None:
        parser.link_arguments("seed_everything", "data.seed")
        # the DataModule plans the epochs and samples the segments the model trains on ...
        parser.link_arguments("model.schedule", "data.schedule")
        parser.link_arguments(("model.world_model", "model.imagination"), "data.segments", compute_fn=_segments)
        # ... and the model is built for the environment's observation and action specs
        parser.link_arguments("data", "model.specs", apply_on="instantiate", compute_fn=_env_specs)

    def _parse_ckpt_path(self) -> None:
        """LightningCLI would replace the config's and the command line's model settings by
        the checkpoint's when ``--ckpt_path`` names a file. Here what the user wrote wins,
        and every setting that differs from the checkpoint's is named."""
        sub = self.config.get("subcommand")
        if not sub:
            return
        cfg = self.config[sub]
        path = cfg.get("ckpt_path")
        if not path or not Path(path).is_file():
            return
        # memory-mapped: only the small hyperparameters are read, not the replay buffer and weights
        hparams = torch.load(path, weights_only=True, map_location="cpu", mmap=True).get("hyper_parameters") or {}
        hparams.pop("_instantiator", None)
        saved, given = _flat(hparams), _flat(cfg.get("model"))
        differ = sorted(k for k in saved.keys() & given.keys() if saved[k] != given[k])
        if differ:
            shown = "; ".join(f"model.{k}: {given[k]!r} (checkpoint: {saved[k]!r})" for k in differ[:12])
            rank_zero_warn(f"{len(differ)} model setting(s) differ from checkpoint {path}; the config and command "
                           f"line win: {shown}" + (" ..." if len(differ) > 12 else ""))

    def parse_arguments(self, parser, args) -> None:
        if args is None or isinstance(args, (list, tuple)):  # configs that extend others (``_base_``)
            given = list(sys.argv[1:] if args is None else args)
            expanded = expand_video_args(expand_config_args(given))
            if args is not None or expanded != given:
                args = expanded
        with warnings.catch_warnings():
            # our own expansion of sys.argv is no mix of two argument sources
            warnings.filterwarnings("ignore", message="LightningCLI's args parameter is intended")
            super().parse_arguments(parser, args)
        sub = self.config.get("subcommand")
        cfg = self.config[sub] if sub else self.config
        if sub and cfg["trainer"].get("default_root_dir") in (None, "", "."):
            base = default_run_dir(cfg["data"]["env"]["id"], cfg["seed_everything"])
            root, said = choose_run_dir(base, sub, cfg.get("ckpt_path"))
            if said:
                rank_zero_info(said)
            cfg["trainer"]["default_root_dir"] = root
            os.environ[RUN_DIR_ENV] = f"{os.getpid()}:{root}"  # for the DDP processes Lightning starts
        if sub in ("fit", "test", "validate") and cfg.get("ckpt_path") == "last":
            # the newest intact checkpoint of this run, not a link that may dangle or be stale
            root = cfg["trainer"]["default_root_dir"]
            found = resolve_last(root)  # CRC-verified already: no second full read of the file
            if found is not None:
                rank_zero_info(f"resuming from {found}")
                cfg["ckpt_path"] = str(found)
            elif sub != "fit":
                raise FileNotFoundError(f"--ckpt_path last: no checkpoint in {root}; name a checkpoint file")
        else:
            # before LightningCLI reads the checkpoint's hyperparameters
            check_checkpoint(cfg.get("ckpt_path"))

    def instantiate_classes(self) -> None:
        """As LightningCLI's; an error in a linked value (the env specs: an unsupported
        observation space, an unknown env id) is raised as itself, not wrapped by the link."""
        try:
            super().instantiate_classes()
        except ValueError as err:
            cause = err.__cause__
            if cause is not None and str(err).startswith("Call to compute_fn of link"):
                raise cause from None
            raise

    def before_instantiate_classes(self) -> None:
        """Checks on the run directory (chosen in :meth:`parse_arguments`), the DDP strategy,
        the progress bar and the logger."""
        cfg = self.config[self.subcommand] if self.subcommand else self.config
        trainer = cfg["trainer"]
        if trainer.get("default_root_dir") in (None, "", "."):  # no subcommand (run=False): inspection only
            trainer["default_root_dir"] = default_run_dir(cfg["data"]["env"]["id"], cfg["seed_everything"])
        check_run_dir(self.subcommand, trainer["default_root_dir"], cfg.get("ckpt_path"))
        trainer["strategy"] = ddp_strategy(trainer.get("strategy"), trainer.get("devices"), trainer.get("num_nodes"))
        if trainer.get("enable_progress_bar") is not False:
            callbacks = list(trainer.get("callbacks") or [])
            if not any("ProgressBar" in str(getattr(c, "class_path", "")) for c in callbacks):
                callbacks.append(Namespace(class_path="simulus.cli.PhaseProgressBar", init_args=Namespace()))
            trainer["callbacks"] = callbacks
        if trainer.get("logger") in (None, True):
            # scalars against env steps, phase timings, hp_metric = the final score (simulus.logger)
            trainer["logger"] = {"class_path": SIMULUS_LOGGER,
                                 "init_args": {"save_dir": trainer["default_root_dir"], "name": "", "version": ""}}
        else:
            logger_follows_run_dir(trainer)


SIMULUS_LOGGER = "simulus.logger.SimulusTensorBoardLogger"


def logger_follows_run_dir(trainer) -> None:
    """The Simulus logger's ``save_dir`` is the run directory (``trainer.default_root_dir``).

    Lightning writes checkpoints, ``config.yaml`` and the scalars into the logger's
    directory. A run's saved ``config.yaml`` names that run's directory there, so a run
    started from it elsewhere (a copy of a run resumed in its new place, a new run from an
    old run's config) would write into, and prune the checkpoints of, the old run. Its
    ``save_dir`` is set to this run's directory instead, and that is said."""
    loggers, root = trainer.get("logger"), str(trainer["default_root_dir"])
    for logger in loggers if isinstance(loggers, list) else [loggers]:
        if not isinstance(logger, (dict, Namespace)) or logger.get("class_path") != SIMULUS_LOGGER:
            continue
        args = logger.get("init_args")
        if args is not None and args.get("save_dir") not in (None, root):
            rank_zero_info(f"trainer.logger's save_dir {args.get('save_dir')} (from the config) is not this run's "
                           f"directory: the run logs and checkpoints into {root} (trainer.default_root_dir)")
            args["save_dir"] = root


def expand_config_args(argv: list[str]) -> list[str]:
    """Give LightningCLI the merged text of every ``--config FILE`` that has a ``_base_``
    (jsonargparse takes a YAML string where it takes a config path); others pass as they are."""
    import yaml

    out, i = [], 0
    while i < len(argv):
        arg = argv[i]
        if arg == "--config" and i + 1 < len(argv):
            value, i = argv[i + 1], i + 2
        elif arg.startswith("--config="):
            value, i = arg.split("=", 1)[1], i + 1
        else:
            out.append(arg)
            i += 1
            continue
        value = resolve_config(value)
        if os.path.isfile(value):
            merged = load_config_file(value)  # a YAML error names the file here (jsonargparse's would not)
            with open(value) as f:
                has_base = any(line.startswith(BASE_KEY) for line in f)
            if has_base:
                value = yaml.safe_dump(merged, sort_keys=False)
        out += ["--config", value]
    return out


VIDEO_CALLBACK = "simulus.evaluation.video.VideoCallback"


def expand_video_args(argv: list[str]) -> list[str]:
    """``--video DIR``: add a :class:`simulus.evaluation.video.VideoCallback` that writes its
    episode videos to DIR (``--trainer.callbacks+=...VideoCallback --trainer.callbacks.dir=DIR``).
    The callback goes after the last ``--config`` (a config's callback list would replace it),
    so ``--trainer.callbacks.<arg>`` right after ``--video DIR`` sets the video callback's own
    arguments."""
    out, video, at, after_config, i = [], None, 0, 0, 0
    while i < len(argv):
        arg = argv[i]
        if arg == "--video" or arg.startswith("--video="):
            if video is not None:
                raise ValueError("--video is given twice: one directory takes all the videos")
            if arg == "--video" and (i + 1 >= len(argv) or argv[i + 1].startswith("--")):
                raise ValueError("--video needs a directory: --video DIR writes the episode videos there")
            value = argv[i + 1] if arg == "--video" else arg.split("=", 1)[1]
            video, at = [f"--trainer.callbacks+={VIDEO_CALLBACK}", f"--trainer.callbacks.dir={value}"], len(out)
            i += 2 if arg == "--video" else 1
            continue
        out.append(arg)
        if arg.startswith("--config"):
            if arg == "--config" and i + 1 < len(argv):
                i += 1
                out.append(argv[i])
            after_config = len(out)
        i += 1
    if video is not None:
        at = max(at, after_config)
        out[at:at] = video
    return out


def final_summary(path: Path) -> str | None:
    """The final evaluation in one line: mean return with its 95% interval (normal
    approximation of the mean) and the number of episodes, or None when there is none."""
    import json
    import math

    if not path.is_file():
        return None
    result = json.loads(path.read_text())
    returns = [float(r) for r in result.get("final_returns") or []]
    if not returns:
        return None
    n = len(returns)
    mean = sum(returns) / n
    sd = math.sqrt(sum((r - mean) ** 2 for r in returns) / (n - 1)) if n > 1 else 0.0
    half = 1.96 * sd / math.sqrt(n)
    return (f"final evaluation of {result.get('env_id')} (seed {result.get('seed')}, {result.get('env_steps'):,} env "
            f"steps): mean return {mean:.2f} +- {half:.2f} (95% CI) over {n} episodes -> {path}")


def _sigusr1_stops_like_sigterm() -> None:
    """SIGUSR1 (SLURM's and submitit's warning before a time limit) stops the run as
    SIGTERM does: at once, with the last epoch's checkpoint intact, exit 143. Installed
    before Lightning's own handlers, it also keeps Lightning's SLURM auto-requeue from
    writing a mid-epoch ``hpc_ckpt``, which a run cannot resume exactly; requeueing is
    the launcher's job (``simulus sweep`` resubmits through submitit)."""
    import signal

    if hasattr(signal, "SIGUSR1"):
        signal.signal(signal.SIGUSR1, lambda signum, frame: os.kill(os.getpid(), signal.SIGTERM))


def main(argv: list[str] | None = None) -> None:
    from_command_line = argv is None
    argv = sys.argv[1:] if argv is None else list(argv)
    if not argv or argv[0] in LIGHT_COMMANDS:
        from .entry import main as entry_main

        entry_main(argv)
        return
    _sigusr1_stops_like_sigterm()
    try:
        cli = SimulusCLI(args=None if from_command_line else argv)
    except PerceptualWeightsNotFoundError as err:  # one paragraph with both ways out, no traceback
        sys.stderr.write(f"simulus: {err}\n")
        raise SystemExit(2) from None
    except SIGTERMException:
        # Lightning exits 0 on SIGTERM; a scheduler must tell a preemption from a finished run
        sys.stderr.write("simulus: stopped by SIGTERM; the last checkpoint is intact: resume with --ckpt_path last\n")
        raise SystemExit(SIGTERM_EXIT) from None
    if cli.subcommand in ("fit", "test") and cli.trainer.is_global_zero:
        summary = final_summary(Path(cli.trainer.default_root_dir) / "results.json")
        if summary:
            print(summary, flush=True)


if __name__ == "__main__":
    main()
