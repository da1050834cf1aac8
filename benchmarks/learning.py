"""Does the agent learn? Train a config for several seeds and report final scores.

    python benchmarks/learning.py --config configs/quickstart.yaml --seeds 0 1 2
    python benchmarks/learning.py --config configs/quickstart.yaml --seeds 0 -- --trainer.max_epochs 10

Each seed runs ``simulus fit`` in its own process (arguments after ``--`` pass
through) under ``--root/seed_<s>``; its ``results.json`` (written by the
EvaluationCallback) gives the final evaluation. Prints one line per seed and, as
the LAST line, a JSON list with ``seed``, ``env_steps``, ``final_mean_return``
(mean of the final evaluation episodes, 100 in the shipped configs),
``final_episodes``, ``eval_curve`` (env steps, mean return) and ``wall_s``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path


def main() -> None:
    argv = sys.argv[1:]
    passthrough = []
    if "--" in argv:
        i = argv.index("--")
        argv, passthrough = argv[:i], argv[i + 1:]
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default="configs/quickstart.yaml")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--root", default="runs/learning")
    args = p.parse_args(argv)
    simulus = [sys.executable, "-m", "simulus.cli"]
    rows = []
    for seed in args.seeds:
        run_dir = Path(args.root) / Path(args.config).stem / f"seed_{seed}"
        if run_dir.exists():  # an earlier run of this benchmark: keep it, train anew
            aside = run_dir.with_name(f"{run_dir.name}.old-{time.strftime('%Y%m%d-%H%M%S')}")
            run_dir.rename(aside)
            print(f"seed {seed}: moved the previous run to {aside}", flush=True)
        cmd = [*simulus, "fit", "--config", args.config, "--seed_everything", str(seed),
               "--trainer.default_root_dir", str(run_dir), "--trainer.enable_progress_bar", "false", *passthrough]
        t0 = time.time()
        proc = subprocess.run(cmd, env={**os.environ, "PYTHONWARNINGS": "ignore"}, capture_output=True, text=True)
        wall = time.time() - t0
        if proc.returncode:
            sys.stderr.write(proc.stderr[-4000:])
            raise SystemExit(f"seed {seed}: simulus fit failed with exit code {proc.returncode}")
        result = json.loads((run_dir / "results.json").read_text())
        row = {"seed": seed, "env_steps": result["env_steps"], "final_mean_return": result["final_mean_return"],
               "final_episodes": len(result["final_returns"]),
               "eval_curve": [[e["env_steps"], round(e["mean_return"], 1)] for e in result["eval_curve"]],
               "wall_s": round(wall, 1)}
        print(f"seed {seed}: {row['final_mean_return']:.1f} mean return over {row['final_episodes']} episodes "
              f"after {row['env_steps']} env steps, {wall:.0f} s; curve {row['eval_curve']}", flush=True)
        rows.append(row)
    print(json.dumps(rows))


if __name__ == "__main__":
    main()
