"""The learning suite: does every observation and action path learn a real task?

    python benchmarks/learning_suite.py --seeds 0 1 2
    python benchmarks/learning_suite.py --tasks cartpole minigrid_empty_6x6 --seeds 0
    python benchmarks/learning_suite.py --collect            # table + PNG from runs already made
    python benchmarks/learning_suite.py --tasks cartpole --seeds 0 -- --trainer.max_epochs 10

Each task is one config, ``configs/suite/<task>.yaml`` (all extend
``configs/suite/base.yaml``), trained by ``simulus fit`` in its own process
(arguments after ``--`` pass through) under ``--root/<task>/seed_<s>``. The run's
``results.json`` gives the final evaluation (100 episodes at the eval temperature).
A run whose ``results.json`` already exists is not trained again unless
``--force`` (it is then moved aside, never overwritten); so seeds and tasks may
run in separate invocations, and ``--collect`` only gathers.

Prints a table, writes one PNG with every task's curves (all seeds found under
``--root``), and prints as its LAST line one JSON list of ``{task, seed,
env_steps, final_mean_return, goal, met, wall_s, curve}``, with ``curve`` as
``[[env_steps, mean_eval_return], ...]``. ``env_steps`` count environment steps
as the task's field does: DMC counts physics-control steps (2 per agent step with
action repeat 2).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import textwrap
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class Task:
    name: str
    proves: str
    goal: float  # final mean return to reach
    budget_env_steps: int
    budget_minutes: int  # on the project's 2-core machine
    steps_per_agent_step: int = 1  # env steps the field counts per agent step

    @property
    def config(self) -> Path:
        return ROOT / "configs" / "suite" / f"{self.name}.yaml"


TASKS = {t.name: t for t in (
    Task("cartpole", "vector obs, discrete actions", 400.0, 20_000, 20),
    Task("dmc_cartpole_balance", "vector obs, continuous actions, the DMC wrapper", 700.0, 100_000, 45,
         steps_per_agent_step=2),
    Task("minigrid_empty_6x6", "2D categorical grid + categorical, discrete actions", 0.85, 20_000, 20),
    Task("cartpole_pixels", "images: VQ-VAE, image tokens, WM and controller on them", 200.0, 50_000, 60),
)}


def run_dir(root: Path, task: str, seed: int) -> Path:
    return root / task / f"seed_{seed}"


def train(task: Task, seed: int, root: Path, passthrough: list[str], threads: int | None, force: bool) -> float | None:
    """Train one task and seed unless its result exists; returns the wall time, or None if skipped."""
    out = run_dir(root, task.name, seed)
    if (out / "results.json").exists():
        if not force:
            return None
        aside = out.with_name(f"{out.name}.old-{time.strftime('%Y%m%d-%H%M%S')}")
        out.rename(aside)
        print(f"{task.name} seed {seed}: moved the previous run to {aside}", flush=True)
    cmd = [sys.executable, "-m", "simulus.cli", "fit", "--config", str(task.config), "--seed_everything", str(seed),
           "--trainer.default_root_dir", str(out), "--trainer.enable_progress_bar", "false", *passthrough]
    env = {**os.environ, "PYTHONWARNINGS": "ignore", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "disabled"),
           "SDL_VIDEODRIVER": os.environ.get("SDL_VIDEODRIVER", "dummy")}
    if threads:
        env.update(OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads))
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    with open(out / "fit.log", "a") as log:
        proc = subprocess.run(cmd, env=env, stdout=log, stderr=subprocess.STDOUT, cwd=ROOT)
    wall = time.time() - t0
    (out / "wall_s.txt").write_text(f"{wall:.1f}\n")
    if proc.returncode:
        tail = (out / "fit.log").read_text()[-3000:]
        raise SystemExit(f"{task.name} seed {seed}: simulus fit failed with exit code {proc.returncode}; "
                         f"log {out / 'fit.log'}:\n{tail}")
    return wall


def row_of(task: Task, seed: int, root: Path) -> dict | None:
    out = run_dir(root, task.name, seed)
    path = out / "results.json"
    if not path.exists():
        return None
    result = json.loads(path.read_text())
    scale = task.steps_per_agent_step
    wall = out / "wall_s.txt"
    final = float(result["final_mean_return"])
    return {"task": task.name, "seed": seed, "env_steps": int(result["env_steps"]) * scale,
            "final_mean_return": round(final, 3), "goal": task.goal, "met": final >= task.goal,
            "wall_s": float(wall.read_text()) if wall.exists() else round(float(result.get("wall_time_s", 0.0)), 1),
            "curve": [[int(e["env_steps"]) * scale, round(float(e["mean_return"]), 3)] for e in result["eval_curve"]],
            # for the figure only (not printed): where each evaluation and the final one fall in epochs
            "_eval_epochs": [int(e.get("epoch", 0)) for e in result["eval_curve"]],
            "_max_epochs": (result.get("config") or {}).get("trainer", {}).get("max_epochs")}


def found_seeds(root: Path, task: str) -> list[int]:
    base = root / task
    if not base.is_dir():
        return []
    return sorted(int(p.name.split("_", 1)[1]) for p in base.glob("seed_*")
                  if p.name.split("_", 1)[1].isdigit() and (p / "results.json").exists())


def plot_points(row: dict) -> tuple[list[float], list[float], int]:
    """A row's curve and final evaluation as plot coordinates, and how many evaluations came
    after collection ended.

    A task that trains on after its last collection (``trainer.max_epochs`` above
    ``collection_epochs``, as the Atari config does) evaluates at the same env step count
    several times. Every point is placed at its epoch times the env steps an epoch collects,
    which is its env step count while collection runs and continues the axis after it; the
    figure shades that stretch as "no new env steps".
    """
    xs = [float(p[0]) for p in row["curve"]]
    ys = [float(p[1]) for p in row["curve"]] + [float(row["final_mean_return"])]
    end = float(row["env_steps"])
    epochs, last = row.get("_eval_epochs"), row.get("_max_epochs")
    if not xs or not epochs or not last or not epochs[0]:
        return xs + [end], ys, 0
    per_epoch = xs[0] / epochs[0]
    xs = [e * per_epoch if x >= end else x for x, e in zip(xs, epochs)]
    extra = sum(x > end for x in xs)
    return xs + [max(end, last * per_epoch)], ys, extra


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [t for t in TASKS if any(r["task"] == t for r in rows)]
    if not names:
        return
    fig, axes = plt.subplots(1, len(names), figsize=(4.2 * len(names), 3.4), squeeze=False)
    for ax, name in zip(axes[0], names):
        task = TASKS[name]
        after = 0  # evaluations made while training on after collection, at most across seeds
        for r in (r for r in rows if r["task"] == name):
            xs, ys, extra = plot_points(r)
            after = max(after, extra)
            (line,) = ax.plot(xs[:-1], ys[:-1], marker="o", ms=3, label=f"seed {r['seed']}")
            ax.scatter(xs[-1:], ys[-1:], marker="*", s=90, zorder=3, color=line.get_color(), clip_on=False)
        if after:
            end = max(r["env_steps"] for r in rows if r["task"] == name)
            ax.axvspan(end, ax.get_xlim()[1], color="0.9", zorder=0)
            ax.text(end, ax.get_ylim()[1], " training on,\n no new env steps", fontsize=6, va="top", ha="left")
        ax.axhline(task.goal, color="k", ls="--", lw=1, label=f"goal {task.goal:g}")
        # wrapped to the panel's width: a one-task figure otherwise cuts the description off
        ax.set_title(name + "\n" + "\n".join(textwrap.wrap(f"({task.proves})", 48)), fontsize=9)
        ax.set_xlabel("env steps" + (" (shaded: epochs after collection, spaced as before)" if after else ""),
                      fontsize=10 if not after else 7)
        ax.set_ylabel("mean eval return")
        ax.margins(x=0.04, y=0.08)
        ax.legend(fontsize=7)
    fig.suptitle("Simulus learning suite (stars: final 100-episode evaluation)", fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.png")
    fig.savefig(tmp, dpi=110)
    os.replace(tmp, path)
    plt.close(fig)


def main() -> None:
    argv = sys.argv[1:]
    passthrough: list[str] = []
    if "--" in argv:
        i = argv.index("--")
        argv, passthrough = argv[:i], argv[i + 1:]
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tasks", nargs="+", default=list(TASKS), choices=list(TASKS), metavar="TASK",
                   help=f"tasks to run (default: all): {', '.join(TASKS)}")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--root", default="runs/suite", help="where the runs live (default runs/suite)")
    p.add_argument("--png", default="benchmarks/results/learning_suite.png", help="the curves figure")
    p.add_argument("--jobs", type=int, default=1, help="runs trained at the same time (default 1)")
    p.add_argument("--threads", type=int, default=None,
                   help="torch threads per run (OMP_NUM_THREADS; default: torch's own for one job, the CPUs "
                        "shared out among the runs for --jobs > 1, at least 1)")
    p.add_argument("--collect", action="store_true", help="train nothing: gather the runs under --root")
    p.add_argument("--force", action="store_true", help="retrain runs that have a result (moved aside first)")
    args = p.parse_args(argv)
    if args.threads is None and args.jobs > 1:
        # runs that share the cores each at torch's default (all of them) oversubscribe them: on a
        # 2-vCPU machine a second busy process made 2-thread tiny fits 7x slower than 1-thread ones
        args.threads = max(1, (os.cpu_count() or 1) // args.jobs)
        print(f"{args.jobs} runs at a time: {args.threads} torch thread(s) each (--threads sets it)", flush=True)
    root = Path(args.root)
    tasks = [TASKS[t] for t in args.tasks]
    if not args.collect:
        jobs = [(task, seed) for task in tasks for seed in args.seeds]
        for task in tasks:
            if not task.config.is_file():
                raise SystemExit(f"task {task.name}: config {task.config} is missing")
        with ThreadPoolExecutor(max(1, args.jobs)) as pool:
            walls = list(pool.map(lambda js: train(*js, root, passthrough, args.threads, args.force), jobs))
        for (task, seed), wall in zip(jobs, walls):
            if wall is None:
                print(f"{task.name} seed {seed}: result exists under {run_dir(root, task.name, seed)} "
                      "(not retrained; --force retrains)", flush=True)
    # the table covers the requested tasks and seeds; the figure every seed found for those tasks
    rows = [r for task in tasks for seed in args.seeds if (r := row_of(task, seed, root)) is not None]
    all_rows = [r for task in tasks for seed in found_seeds(root, task.name) if (r := row_of(task, seed, root))]
    print(f"{'task':<22} {'seed':>4} {'env steps':>10} {'final':>9} {'goal':>7} {'met':>4} {'wall s':>8}")
    for r in rows:
        print(f"{r['task']:<22} {r['seed']:>4} {r['env_steps']:>10} {r['final_mean_return']:>9.3f} "
              f"{r['goal']:>7g} {'yes' if r['met'] else 'no':>4} {r['wall_s']:>8.0f}")
    for task in tasks:
        mine = [r for r in rows if r["task"] == task.name]
        if mine:
            print(f"{task.name}: goal met on {sum(r['met'] for r in mine)} of {len(mine)} seeds "
                  f"(needs 2 of 3)")
    if all_rows:
        plot(all_rows, Path(args.png))
        print(f"curves: {args.png}")
    print(json.dumps([{k: v for k, v in r.items() if not k.startswith("_")} for r in rows]))


if __name__ == "__main__":
    main()
