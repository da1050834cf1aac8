"""What one full run of a config costs on this machine, per phase.

    python benchmarks/run_cost.py --config atari                 # Breakout, the paper's Atari 100K run
    python benchmarks/run_cost.py --config dmc --batch-fraction 0.25
    python benchmarks/run_cost.py --config craftax --steps 2

Builds the config's agent at its real size, collects real steps with the acting
policy (seconds per env step, policy inference included), then times full
training steps of each phase (forward, backward, clipping, AdamW) on batches
sampled from that buffer, as ``SimulusAgent.training_step`` runs them, and
multiplies by the schedule: every phase's steps in every epoch it runs
(``model.schedule``), and the evaluation episodes of the EvaluationCallback (their
length is ``--eval-episode-steps``, default the training episodes' mean length seen
while collecting, at least 100).

``--batch-fraction f`` times each phase at ``f`` times its batch and scales the
time by ``1/f`` (an approximation: it overestimates on machines where small
batches use the hardware worse; the JSON says which fraction was used).

Prints a table and, as the LAST line, one JSON object with ``hours`` per phase,
``total_hours``, ``seconds_per_step`` per phase, ``steps_per_run`` per phase and
the settings used.

``--device cuda`` runs the agent on the GPU (the acting policy too, as ``simulus fit
--trainer.accelerator gpu`` does; clocks read after ``torch.cuda.synchronize``) and
``--precision bf16`` times the phases under bf16 autocast (``--trainer.precision
bf16-mixed``). The agent, its replay and the training step are ``_measure``'s
(``build_config``, ``fill_replay``, ``draw``, ``train_step``), shared with the step
benchmarks' ``--config``.
"""

from __future__ import annotations

import argparse
import json

import torch
from _measure import (add_device_argument, build_config, device_facts, fill_replay, optimizers_of, resolve_device,
                      timed_train_step)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default="atari", help="a shipped config's name or a YAML file")
    p.add_argument("--env", default=None, help="env id (default: the benchmark's first task)")
    p.add_argument("--collect", type=int, default=1000, help="env steps collected to time collection and sample from")
    p.add_argument("--steps", type=int, default=1, help="timed steps per phase after one warm-up step")
    p.add_argument("--batch-fraction", type=float, default=1.0)
    p.add_argument("--eval-episode-steps", type=int, default=0)
    p.add_argument("--threads", type=int, default=0)
    p.add_argument("--precision", choices=("fp32", "bf16"), default="fp32",
                   help="time the phases in fp32 (TF32 on CUDA) or under bf16 autocast (bf16-mixed)")
    add_device_argument(p)
    args, extra = p.parse_known_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    device = resolve_device(args.device)
    cli, agent, dm, stem = build_config(args.config, args.env, extra)
    sched = agent.schedule
    max_epochs = cli.config.get("trainer", {}).get("max_epochs") or sched.collection_epochs
    print(f"{stem} ({dm.env_cfg.id}): {max_epochs} epochs, {sched.total_env_steps:,} env steps; "
          f"{torch.get_num_threads()} threads, device {device}, {args.precision}")

    # its replay buffer and acting policy (on the device), as in training
    collect_s, finished = fill_replay(agent, dm, args.collect, device)
    lengths = [n for _, n in finished.episodes] or [args.collect]
    episode_steps = args.eval_episode_steps or max(100, int(sum(lengths) / len(lengths)))

    optimizers = optimizers_of(agent)
    bf16 = args.precision == "bf16"
    per_step, steps_per_run = {"collect": collect_s}, {"collect": sched.total_env_steps}
    for phase in agent.active_phases:
        cfg = getattr(sched, phase)
        batch = max(1, round(cfg.batch_size * args.batch_fraction))
        timed_train_step(agent, dm, phase, batch, optimizers, bf16)  # warm-up
        times = [timed_train_step(agent, dm, phase, batch, optimizers, bf16) for _ in range(args.steps)]
        per_step[phase] = sum(times) / len(times) * cfg.batch_size / batch
        steps_per_run[phase] = sum(cfg.steps for n in range(1, max_epochs + 1) if cfg.runs_in(n))  # start_after, stop_after
        print(f"  {phase:12s} {per_step[phase]:8.2f} s/step (batch {cfg.batch_size}, timed at {batch}), "
              f"{steps_per_run[phase]:,} steps per run", flush=True)

    evals = [cb for cb in (cli.config.get("trainer", {}).get("callbacks") or [])
             if "EvaluationCallback" in str(getattr(cb, "class_path", ""))]
    init = evals[0].init_args if evals else {}
    every = int(init.get("every_n_epochs", 20) or 0)
    episodes = (max_epochs // every) * int(init.get("episodes", 8)) if every else 0
    episodes += int(init.get("final_episodes", 100))
    per_step["evaluation"] = collect_s  # an evaluation step costs a collection step (one env, no exploration)
    steps_per_run["evaluation"] = episodes * episode_steps

    hours = {k: per_step[k] * steps_per_run[k] / 3600 for k in per_step}
    total = sum(hours.values())
    print(f"\n  {'phase':12s} {'s/step':>9s} {'steps/run':>12s} {'hours':>9s}")
    for k in per_step:
        print(f"  {k:12s} {per_step[k]:9.3f} {steps_per_run[k]:12,d} {hours[k]:9.2f}")
    print(f"  {'total':12s} {'':>9s} {'':>12s} {total:9.2f}   (evaluation: {episodes} episodes x {episode_steps} steps)")
    print(json.dumps({"config": stem, "env": dm.env_cfg.id, "hours": {k: round(v, 3) for k, v in hours.items()},
                      "total_hours": round(total, 2), "seconds_per_step": {k: round(v, 4) for k, v in per_step.items()},
                      "steps_per_run": steps_per_run, "batch_fraction": args.batch_fraction,
                      "eval_episode_steps": episode_steps, "threads": torch.get_num_threads(),
                      "precision": args.precision, **device_facts(device)}))


if __name__ == "__main__":
    main()
