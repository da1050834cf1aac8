"""Where a config's epoch goes: K real epochs of ``simulus fit``, timed per phase.

    python benchmarks/epoch_profile.py --config suite/cartpole --epochs 3
    python benchmarks/epoch_profile.py --config suite/minigrid_empty_6x6 --epochs 3 --threads 2
    python benchmarks/epoch_profile.py --config tiny --epochs 2 --no-profile -- --data.env.id Acrobot-v1

Runs ``--warmup`` + ``--epochs`` real epochs of the config (collection, every training
phase, periodic evaluation and checkpoint, as ``simulus fit`` runs them), then one more
epoch under ``torch.profiler`` (not timed: the profiler slows it). The phase times are
the run's own ``time/*_s`` scalars (``simulus.logger.PhaseTimer``: collection includes env
steps, policy inference and replay writes).

By default (``--steady``) every phase runs from the first epoch (``start_after 0``, no
critic warm-up) and every epoch runs a periodic evaluation, so each timed epoch shows
the whole epoch. The run-average epoch (``run_epoch_s``) weighs each phase by the share of
the config's own epochs it runs in (``model.schedule``: ``start_after``, ``stop_after``,
``collection_epochs``) and the evaluation by its own interval (``every_n_epochs``);
the final evaluation is left out (``time/final_eval_s`` of a real run has it).
``--as-configured`` times the config's first epochs as they are instead.

Prints a table and, as the LAST line, one JSON object: ``epoch_s`` (mean of the timed
epochs), ``phases`` (seconds per epoch, and per update or env step), ``run_epoch_s``,
``top_ops`` (the profiled epoch's top-15 aten ops by self CPU time) and the settings.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import lightning.pytorch as pl
import torch

PHASES = ("collect", "tokenizer", "world_model", "controller", "eval", "checkpoint", "video", "other")
TOP_OPS = 15


class ProfileLastEpoch(pl.Callback):
    """``torch.profiler`` over one epoch (0-based ``epoch``): its top ops by self CPU time."""

    def __init__(self, epoch: int):
        self.epoch = epoch
        self.profiler: torch.profiler.profile | None = None
        self.top: list[dict] = []

    def on_train_epoch_start(self, trainer, pl_module) -> None:
        if trainer.current_epoch == self.epoch:
            self.profiler = torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU])
            self.profiler.__enter__()

    def on_train_epoch_end(self, trainer, pl_module) -> None:
        if self.profiler is None or trainer.current_epoch != self.epoch:
            return
        self.profiler.__exit__(None, None, None)
        events = [e for e in self.profiler.key_averages() if e.key.startswith("aten::")]
        total = sum(e.self_cpu_time_total for e in events) or 1.0
        events.sort(key=lambda e: e.self_cpu_time_total, reverse=True)
        self.top = [{"op": e.key, "self_s": round(e.self_cpu_time_total / 1e6, 4), "calls": int(e.count),
                     "share": round(e.self_cpu_time_total / total, 4)} for e in events[:TOP_OPS]]
        self.profiler = None


def _scalars(run_dir: Path) -> dict[str, list[float]]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    ea = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    ea.Reload()
    return {tag: [e.value for e in ea.Scalars(tag)] for tag in ea.Tags()["scalars"]}


def _epoch_shares(schedule, max_epochs: int) -> dict[str, float]:
    """The share of a run's epochs in which each phase runs (collection: its epochs)."""
    shares = {"collect": min(schedule.collection_epochs, max_epochs) / max_epochs}
    for name in ("tokenizer", "world_model", "controller"):
        cfg = getattr(schedule, name)
        shares[name] = sum(cfg.runs_in(n) for n in range(1, max_epochs + 1)) / max_epochs
    return shares


def _config_facts(config: str, extra: list[str]) -> dict:
    """The config's own schedule, epoch count and evaluation interval (before any override)."""
    from simulus.cli import SimulusCLI
    from simulus.evaluation.callback import EvaluationCallback

    cli = SimulusCLI(args=["--config", config, "--trainer.logger", "false", *extra], run=False)
    every = [cb.every_n_epochs for cb in cli.trainer.callbacks if isinstance(cb, EvaluationCallback)]
    max_epochs = int(cli.trainer.max_epochs or 1)
    image = "image" in cli.datamodule.obs_spec
    return {"schedule": cli.model.schedule, "max_epochs": max_epochs, "every_n_epochs": every[0] if every else 0,
            "image": image}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", required=True, help="a shipped config name (suite/cartpole) or a YAML path")
    ap.add_argument("--epochs", type=int, default=3, help="timed epochs (default 3)")
    ap.add_argument("--warmup", type=int, default=1, help="epochs run first and not timed (default 1)")
    ap.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    ap.add_argument("--root", default=None, help="run directory (default: a temporary one, removed after)")
    ap.add_argument("--profile", action=argparse.BooleanOptionalAction, default=True,
                    help="one more epoch under torch.profiler for the top ops (default on)")
    mode = ap.add_mutually_exclusive_group()
    mode.add_argument("--steady", dest="steady", action="store_true", default=True,
                      help="every phase and an evaluation in every epoch (default)")
    mode.add_argument("--as-configured", dest="steady", action="store_false",
                      help="the config's first epochs as they are")
    ap.add_argument("overrides", nargs="*", help="after --: more simulus fit arguments")
    args = ap.parse_args()
    if args.epochs < 1 or args.warmup < 0:
        ap.error("--epochs must be at least 1 and --warmup non-negative")
    if args.threads:
        torch.set_num_threads(args.threads)

    from simulus.checkpointing import RunCheckpoint
    from simulus.cli import SimulusCLI

    facts = _config_facts(args.config, args.overrides)
    schedule = facts["schedule"]
    epochs = args.warmup + args.epochs + int(args.profile)
    fit = ["--trainer.max_epochs", str(epochs), "--trainer.enable_progress_bar", "false",
           "--trainer.callbacks.final_episodes", "0"]
    if args.steady:
        fit += ["--trainer.callbacks.every_n_epochs", "1", "--model.schedule.critic_warmup_epochs", "0",
                "--model.schedule.collection_epochs", str(max(epochs, schedule.collection_epochs))]
        for name in ("tokenizer", "world_model", "controller"):
            fit += [f"--model.schedule.{name}.start_after", "0", f"--model.schedule.{name}.stop_after", str(epochs)]
    profiler = ProfileLastEpoch(epochs - 1) if args.profile else None
    callbacks = [RunCheckpoint()] + ([profiler] if profiler else [])
    with tempfile.TemporaryDirectory(prefix="epoch_profile-") as tmp:
        root = Path(args.root) if args.root else Path(tmp)
        started = time.perf_counter()
        cli = SimulusCLI(args=["fit", "--config", args.config, "--trainer.default_root_dir", str(root),
                               *args.overrides, *fit], trainer_defaults={"callbacks": callbacks})
        wall = time.perf_counter() - started
        scalars = _scalars(Path(cli.trainer.log_dir or root))
    timed = slice(args.warmup, args.warmup + args.epochs)
    epoch_s = scalars.get("time/epoch_s", [])[timed]
    if len(epoch_s) < args.epochs:
        raise SystemExit(f"the run logged {len(epoch_s)} timed epochs, not {args.epochs}")
    phases: dict[str, dict] = {}
    plan = cli.datamodule.schedule.plan(args.warmup, facts["image"])
    counts = {name: n for name, n, _ in plan.phases}
    counts["collect"] = plan.collect_steps
    for name in PHASES:
        values = scalars.get(f"time/{name}_s", [])[timed]
        if not values:
            continue
        mean = statistics.fmean(values)
        per = mean / counts[name] if counts.get(name) else None
        phases[name] = {"s_per_epoch": round(mean, 4), "count": counts.get(name), "s_per_unit": per and round(per, 6)}
    epoch_mean = statistics.fmean(epoch_s)

    shares = _epoch_shares(schedule, facts["max_epochs"])
    run_epoch = 0.0
    for name, row in phases.items():
        if name in shares:
            weight = shares[name]
        elif name == "eval":
            weight = 1 / facts["every_n_epochs"] if facts["every_n_epochs"] else 0.0
        else:
            weight = 1.0
        run_epoch += row["s_per_epoch"] * weight

    print(f"{args.config}: {args.epochs} timed epochs after {args.warmup} warm-up, torch threads "
          f"{torch.get_num_threads()}, {'steady (every phase, an evaluation each epoch)' if args.steady else 'as configured'}")
    print(f"{'phase':<12} {'s/epoch':>9} {'share':>7} {'count':>7} {'s/unit':>10}")
    for name, row in phases.items():
        unit = f"{row['s_per_unit']:.4f}" if row["s_per_unit"] is not None else "-"
        print(f"{name:<12} {row['s_per_epoch']:>9.3f} {row['s_per_epoch'] / epoch_mean:>7.1%} "
              f"{row['count'] if row['count'] is not None else '-':>7} {unit:>10}")
    print(f"{'epoch':<12} {epoch_mean:>9.3f}   (run average with the config's schedule: {run_epoch:.3f} s; "
          f"{facts['max_epochs']} epochs ~ {run_epoch * facts['max_epochs'] / 3600:.2f} h before the final evaluation)")
    if profiler is not None and profiler.top:
        print(f"\ntop {TOP_OPS} aten ops by self CPU time, profiled epoch {epochs}:")
        for row in profiler.top:
            print(f"  {row['op']:<40} {row['self_s']:>8.3f} s {row['share']:>7.1%} {row['calls']:>9} calls")
    print(json.dumps({"config": args.config, "threads": torch.get_num_threads(), "steady": args.steady,
                      "epochs": args.epochs, "warmup": args.warmup, "epoch_s": round(epoch_mean, 4),
                      "epoch_s_each": [round(v, 4) for v in epoch_s], "phases": phases,
                      "run_epoch_s": round(run_epoch, 4), "run_epochs": facts["max_epochs"],
                      "run_hours_before_final_eval": round(run_epoch * facts["max_epochs"] / 3600, 4),
                      "top_ops": profiler.top if profiler else None, "wall_s": round(wall, 1)}))


if __name__ == "__main__":
    sys.exit(main())
