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
run in separate invocations, and ``--collect`` only gathers. A run that was stopped
before its result (a session ended, a SIGTERM) resumes from its last checkpoint
(``--ckpt_path last``, exact resume) when the suite is run again: its ``wall_s`` adds
up the invocations, and its row counts them (``resumed``).

Prints a table, writes one PNG with every task's curves (all seeds found under
``--root``), and prints as its LAST line one JSON list of ``{task, seed,
env_steps, final_mean_return, goal, met, wall_s, curve, resumed}``, with ``curve`` as
``[[env_steps, mean_eval_return], ...]``. ``env_steps`` count environment steps
as the task's field does: DMC counts physics-control steps (2 per agent step with
action repeat 2).

A task with a published baseline (``dmc_cartpole_balance_pixels``: DreamerV3's 10 DMC-vision
seeds, ``dmc_vision/dreamerv3_curves.json`` under ``--baselines``) draws its seeds' curves in
the figure (thin grey), their mean (bold) and range (shaded), on the same env-step axis, and its
rows add ``first_reaches``: for each of the task's marks (DreamerV3's means at 50K and 100K env
steps, 591 and 945) the env steps of the first evaluation, the final one included, whose mean
return reaches it, or null. The table says where DreamerV3's seeds first reach them.

A task that renders MuJoCo frames (``mujoco_gl``) trains under ``MUJOCO_GL=egl`` unless the
environment names another backend than ``disabled``.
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
# where a task's published baseline curves are looked for, first to last (--baselines puts its
# directory first): the package's baselines, then the project's shared copy of the published data
BASELINE_DIRS = (ROOT / "src" / "simulus" / "evaluation" / "baselines", Path("/work/shared/data/baselines"))


@dataclass(frozen=True)
class Baseline:
    """A published method's per-seed curves for one task: ``file`` (relative to a baselines
    directory) maps task -> list of ``{seed, env_steps, score}``, env steps counted as the
    task counts them."""
    method: str
    file: str
    task: str


@dataclass(frozen=True)
class Task:
    name: str
    proves: str
    goal: float  # final mean return to reach
    budget_env_steps: int
    budget_minutes: int  # on the project's 2-core machine
    steps_per_agent_step: int = 1  # env steps the field counts per agent step
    baseline: Baseline | None = None  # drawn beside the task's curves
    marks: tuple[float, ...] = ()  # returns whose first reaching (env steps) the rows report
    mujoco_gl: str | None = None  # the GL backend the task's frames need

    @property
    def config(self) -> Path:
        return ROOT / "configs" / "suite" / f"{self.name}.yaml"


TASKS = {t.name: t for t in (
    Task("cartpole", "vector obs, discrete actions", 400.0, 20_000, 20),
    Task("dmc_cartpole_balance", "vector obs, continuous actions, the DMC wrapper", 700.0, 100_000, 45,
         steps_per_agent_step=2),
    Task("minigrid_empty_6x6", "2D categorical grid + categorical, discrete actions", 0.85, 20_000, 20),
    Task("cartpole_pixels", "images: VQ-VAE, image tokens, WM and controller on them", 200.0, 50_000, 60),
    Task("dmc_cartpole_balance_pixels", "MuJoCo renders only, continuous actions: DreamerV3's DMC-vision protocol",
         700.0, 100_000, 150, steps_per_agent_step=2,
         baseline=Baseline("DreamerV3", "dmc_vision/dreamerv3_curves.json", "cartpole-balance"),
         marks=(591.0, 945.0),  # DreamerV3's 10-seed means at 50K and 100K env steps
         mujoco_gl="egl"),
)}


def mujoco_gl(task: Task, given: str | None) -> str:
    """The MUJOCO_GL a task's run gets: the given one, unless it is unset or disabled for a task
    that renders (then the task's backend); ``disabled`` for the others when unset."""
    off = given is None or given.strip().lower() in ("", "disable", "disabled", "off", "false", "0")
    if task.mujoco_gl and off:
        return task.mujoco_gl
    return "disabled" if given is None else given


def baseline_curves(task: Task, dirs: tuple[Path, ...] = BASELINE_DIRS) -> list[dict] | None:
    """The task's baseline seed curves ``[{seed, env_steps, score}, ...]`` from the first directory
    of ``dirs`` holding its file, or None (no baseline, or its file found nowhere)."""
    if task.baseline is None:
        return None
    for base in dirs:
        path = Path(base) / task.baseline.file
        if path.is_file():
            curves = json.loads(path.read_text())[task.baseline.task]
            return [{"seed": c["seed"], "env_steps": [float(x) for x in c["env_steps"]],
                     "score": [float(y) for y in c["score"]]} for c in curves]
    return None


def first_reaches(points: list[tuple[float, float]], mark: float) -> int | None:
    """The env steps of the first ``(env_steps, return)`` point whose return is at least ``mark``."""
    return next((int(x) for x, y in points if y >= mark), None)


def baseline_band(curves: list[dict], up_to: float) -> tuple[list[float], list[float], list[float], list[float]]:
    """The env steps the seeds share up to ``up_to``, and the seeds' mean, min and max there."""
    shared = sorted(set.intersection(*(set(c["env_steps"]) for c in curves)))
    xs = [x for x in shared if x <= up_to]
    at = [dict(zip(c["env_steps"], c["score"])) for c in curves]
    cols = [[a[x] for a in at] for x in xs]
    return xs, [sum(c) / len(c) for c in cols], [min(c) for c in cols], [max(c) for c in cols]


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
    before = float((out / "wall_s.txt").read_text()) if (out / "wall_s.txt").exists() else 0.0
    if any((out / "checkpoints").glob("*.ckpt")):  # stopped before its result: continue it, exactly
        cmd += ["--ckpt_path", "last"]
        with open(out / "resumes.txt", "a") as f:
            f.write(f"{time.strftime('%Y-%m-%dT%H:%M:%S')} after {before:.1f} s\n")
        print(f"{task.name} seed {seed}: resuming from its last checkpoint", flush=True)
    env = {**os.environ, "PYTHONWARNINGS": "ignore", "MUJOCO_GL": mujoco_gl(task, os.environ.get("MUJOCO_GL")),
           "SDL_VIDEODRIVER": os.environ.get("SDL_VIDEODRIVER", "dummy")}
    if threads:
        env.update(OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads))
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    with open(out / "fit.log", "a") as log:
        proc = subprocess.run(cmd, env=env, stdout=log, stderr=subprocess.STDOUT, cwd=ROOT)
    wall = before + time.time() - t0
    (out / "wall_s.txt").write_text(f"{wall:.1f}\n")  # so far: a stopped run resumes and adds to it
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
    row = {"task": task.name, "seed": seed, "env_steps": int(result["env_steps"]) * scale,
           "final_mean_return": round(final, 3), "goal": task.goal, "met": final >= task.goal,
           "wall_s": float(wall.read_text()) if wall.exists() else round(float(result.get("wall_time_s", 0.0)), 1),
           "curve": [[int(e["env_steps"]) * scale, round(float(e["mean_return"]), 3)] for e in result["eval_curve"]],
           "resumed": len((out / "resumes.txt").read_text().splitlines()) if (out / "resumes.txt").exists() else 0,
           # for the figure only (not printed): where each evaluation and the final one fall in epochs
           "_eval_epochs": [int(e.get("epoch", 0)) for e in result["eval_curve"]],
           "_max_epochs": (result.get("config") or {}).get("trainer", {}).get("max_epochs")}
    if task.marks:
        points = [(x, y) for x, y in row["curve"]] + [(row["env_steps"], final)]
        row["first_reaches"] = {f"{m:g}": first_reaches(points, m) for m in task.marks}
    return row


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


def plot(rows: list[dict], path: Path, baseline_dirs: tuple[Path, ...] = BASELINE_DIRS) -> None:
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
        curves = baseline_curves(task, baseline_dirs)
        if curves:  # drawn first, under the task's own seeds
            up_to = max([task.budget_env_steps] + [r["env_steps"] for r in rows if r["task"] == name])
            for c in curves:
                ax.plot([x for x in c["env_steps"] if x <= up_to], [y for x, y in zip(c["env_steps"], c["score"])
                                                                      if x <= up_to],
                        color="0.6", lw=0.6, alpha=0.8, zorder=1)
            bx, mean, low, high = baseline_band(curves, up_to)
            ax.fill_between(bx, low, high, color="0.8", alpha=0.5, zorder=0,
                            label=f"{task.baseline.method} range ({len(curves)} seeds)")
            ax.plot(bx, mean, color="0.25", lw=2.2, zorder=2, label=f"{task.baseline.method} mean")
        for r in (r for r in rows if r["task"] == name):
            xs, ys, extra = plot_points(r)
            after = max(after, extra)
            (line,) = ax.plot(xs[:-1], ys[:-1], marker="o", ms=3, label=f"seed {r['seed']}", zorder=3)
            ax.scatter(xs[-1:], ys[-1:], marker="*", s=90, zorder=4, color=line.get_color(), clip_on=False)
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
    p.add_argument("--baselines", default=None,
                   help="a directory of published curves looked in first (default: "
                        f"{', then '.join(str(d) for d in BASELINE_DIRS)})")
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
    width = max([22] + [len(t.name) for t in tasks])
    print(f"{'task':<{width}} {'seed':>4} {'env steps':>10} {'final':>9} {'goal':>7} {'met':>4} {'wall s':>8}")
    for r in rows:
        print(f"{r['task']:<{width}} {r['seed']:>4} {r['env_steps']:>10} {r['final_mean_return']:>9.3f} "
              f"{r['goal']:>7g} {'yes' if r['met'] else 'no':>4} {r['wall_s']:>8.0f}")
    baseline_dirs = ((Path(args.baselines),) if args.baselines else ()) + BASELINE_DIRS
    for task in tasks:
        mine = [r for r in rows if r["task"] == task.name]
        if mine:
            print(f"{task.name}: goal met on {sum(r['met'] for r in mine)} of {len(mine)} seeds "
                  f"(needs 2 of 3)")
        for mark in task.marks:
            if mine:
                print(f"{task.name}: first reaches {mark:g} at env steps "
                      f"{[r['first_reaches'][f'{mark:g}'] for r in mine]} (seeds {[r['seed'] for r in mine]})")
            curves = baseline_curves(task, baseline_dirs)
            if task.baseline and not curves:
                print(f"  {task.baseline.method}: {task.baseline.file} is in none of "
                      f"{[str(d) for d in baseline_dirs]} (not drawn; --baselines names a directory)")
            if curves:
                reached = [first_reaches(list(zip(c["env_steps"], c["score"])), mark) for c in curves]
                print(f"  {task.baseline.method} ({len(curves)} seeds) first reaches {mark:g} at {reached}")
    if all_rows:
        plot(all_rows, Path(args.png), baseline_dirs)
        print(f"curves: {args.png}")
    print(json.dumps([{k: v for k, v in r.items() if not k.startswith("_")} for r in rows]))


if __name__ == "__main__":
    main()
