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
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_ENV = {"atari": "Breakout", "dmc": "walker-run", "craftax": "Craftax-Symbolic-v1"}


def build(config: str, env_id: str | None, extra: list[str]):
    from simulus.visualize import build_agent

    args = ["--data.replay_storage", "memory"]
    if env_id:
        args += ["--data.env.id", env_id]
    if "atari" in Path(config).stem:
        args += ["--model.tokenizer.image.perceptual_weight", "0"]  # the LPIPS weights may be absent here
    return build_agent(config, *args, *extra)


def phase_step(agent, dm, phase: str, batch_size: int, optimizers: dict) -> float:
    """Seconds of one training step of ``phase``: the agent's training_step without Lightning
    (the phase table's batch, loss, optimiser step and after-step hook)."""
    from simulus.phases import PHASES
    from simulus.schedule import PlanStep

    batch = dm.sample(PlanStep(phase, batch_size=batch_size))
    row, module = PHASES[phase], getattr(agent, phase)
    t0 = time.perf_counter()
    agent.add_cached_tokens(row, batch)
    opt = optimizers[phase]
    opt.zero_grad(set_to_none=True)
    out = module.backward_step(batch, lambda loss: loss.backward())  # micro-batched as in training
    torch.nn.utils.clip_grad_norm_([p for g in opt.param_groups for p in g["params"]], module.optim.grad_clip)
    opt.step()
    if row.after_step is not None:
        row.after_step(agent, batch, out)
    return time.perf_counter() - t0


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default="atari", help="a shipped config's name or a YAML file")
    p.add_argument("--env", default=None, help="env id (default: the benchmark's first task)")
    p.add_argument("--collect", type=int, default=1000, help="env steps collected to time collection and sample from")
    p.add_argument("--steps", type=int, default=1, help="timed steps per phase after one warm-up step")
    p.add_argument("--batch-fraction", type=float, default=1.0)
    p.add_argument("--eval-episode-steps", type=int, default=0)
    p.add_argument("--threads", type=int, default=0)
    args, extra = p.parse_known_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    from simulus.cli import resolve_config

    config = resolve_config(args.config)
    stem = Path(config).stem
    cli, agent, dm = build(config, args.env or DEFAULT_ENV.get(stem), extra)
    sched = agent.schedule
    max_epochs = cli.config.get("trainer", {}).get("max_epochs") or sched.collection_epochs
    print(f"{stem} ({dm.env_cfg.id}): {max_epochs} epochs, {sched.total_env_steps:,} env steps; "
          f"{torch.get_num_threads()} threads")

    agent.connect(dm)  # its replay buffer and acting policy, as in training
    t0 = time.perf_counter()
    finished = dm.collect(args.collect)
    collect_s = (time.perf_counter() - t0) / args.collect
    lengths = [n for _, n in finished.episodes] or [args.collect]
    episode_steps = args.eval_episode_steps or max(100, int(sum(lengths) / len(lengths)))

    optimizers = dict(zip(agent.active_phases, agent.configure_optimizers()))
    per_step, steps_per_run = {"collect": collect_s}, {"collect": sched.total_env_steps}
    for phase in agent.active_phases:
        cfg = getattr(sched, phase)
        batch = max(1, round(cfg.batch_size * args.batch_fraction))
        phase_step(agent, dm, phase, batch, optimizers)  # warm-up
        times = [phase_step(agent, dm, phase, batch, optimizers) for _ in range(args.steps)]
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
                      "device": "cpu"}))


if __name__ == "__main__":
    main()
