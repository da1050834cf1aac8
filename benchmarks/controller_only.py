"""Is a run's controller held back by its updates, or by its world model? Train the
controller alone, in imagination, from a checkpoint, and watch its real returns.

    python benchmarks/controller_only.py --config runs/suite/cartpole_pixels/seed_0/config.yaml \\
        --checkpoint runs/suite/cartpole_pixels/seed_0/checkpoints/last.ckpt --updates 400 --every 100

Loads the checkpoint with its replay (``simulus.visualize.load_run``) and the controller's
optimiser state (its AdamW moments and step count, as the run left them; its lr and weight
decay from the config, so ``--model.optim.controller.lr 2e-4`` tries another), freezes the
tokenizer and the world model, and runs ``--updates`` more controller updates exactly as
the controller phase does (its batches from the replay, its rollouts, loss, gradient
clipping and optimiser). Before the first update and after every ``--every``: the mean
real return of ``--episodes`` test episodes (the evaluation's temperature), and the
imagined chance to survive the horizon under the policy (``termination_probe``'s
imagination, ``--rollouts`` rollouts). Nothing is written to the run.

Real returns that climb here, with the same world model, mean the run's controller
needed more updates (or a larger step) than its schedule gave it; flat real returns while
the imagined survival climbs mean the controller learns the world model's mistakes.

Prints one line per measurement, then as the LAST line one JSON object: ``updates``,
``every``, ``batch_size``, ``episodes``, ``curve`` (a list of {``updates``, ``real_mean``,
``real_std``, ``imagined_survival``, ``seconds``}).
"""

from __future__ import annotations

import json
import time

import numpy as np
import torch

from _probe import load_probed_run, probe_parser
from termination_probe import imagination

from simulus.evaluation.evaluator import run_episodes
from simulus.schedule import PlanStep


def controller_optimizer(agent, checkpoint: dict) -> torch.optim.Optimizer:
    """The controller's optimiser with the ``checkpoint``'s state for it (AdamW's moments and
    step count), when the run had one; its hyperparameters (lr, weight decay, betas) are the
    config's, so an override such as ``--model.optim.controller.lr`` applies."""
    opt = agent.controller.configure_optimizers()
    hyper = [{k: v for k, v in g.items() if k != "params"} for g in opt.param_groups]
    states = checkpoint.get("optimizer_states") or []
    phases = list(agent.active_phases)
    if "controller" in phases and len(states) == len(phases):
        opt.load_state_dict(states[phases.index("controller")])
        for group, h in zip(opt.param_groups, hyper):
            group.update(h)
    return opt


def main(argv: list[str] | None = None) -> dict:
    p = probe_parser(__doc__)
    p.add_argument("--updates", type=int, default=400, help="controller updates (default 400)")
    p.add_argument("--every", type=int, default=100, help="updates between measurements (default 100)")
    p.add_argument("--batch-size", type=int, default=None, help="rollouts per update (default: the run's)")
    p.add_argument("--episodes", type=int, default=20, help="real test episodes per measurement (default 20)")
    p.add_argument("--temperature", type=float, default=0.5, help="the test episodes' policy temperature")
    p.add_argument("--rollouts", type=int, default=128, help="imagined rollouts per measurement (default 128)")
    args, overrides = p.parse_known_args(argv)  # the rest: the run's config overrides
    agent, dm, checkpoint = load_probed_run("controller_only", args, overrides, with_state=True)
    torch.manual_seed(args.seed)
    dm.buffer.generator.manual_seed(args.seed)
    module = agent.controller
    batch_size = args.batch_size or dm.schedule.controller.batch_size
    for frozen in (agent.tokenizer, agent.world_model):
        frozen.requires_grad_(False)
    opt = controller_optimizer(agent, checkpoint)
    del checkpoint  # its tensors are in the agent and the optimiser now
    curve, t0 = [], time.perf_counter()

    def measure(done: int) -> None:
        module.net.eval()
        returns = run_episodes(agent, lambda s: dm.make_env(train=False, seed=s), args.episodes, 10,
                               args.temperature, seed=1_000_003 * (args.seed + 7) + done)
        survival = imagination(agent, dm, args.rollouts, fixed=False)["policy"]["survival"]
        module.net.train()
        curve.append({"updates": done, "real_mean": round(float(np.mean(returns)), 3),
                      "real_std": round(float(np.std(returns)), 3), "imagined_survival": survival,
                      "seconds": round(time.perf_counter() - t0, 1)})
        c = curve[-1]
        print(f"after {done:>5} updates: real return {c['real_mean']:.1f} +- {c['real_std']:.1f} "
              f"({args.episodes} episodes), imagined survival {survival:.3f} ({c['seconds']:.0f} s)", flush=True)

    measure(0)
    module.net.train()
    for i in range(1, args.updates + 1):
        batch = dm.sample(PlanStep("controller", batch_size=batch_size))
        opt.zero_grad(set_to_none=True)
        out = module.compute_loss(batch)
        out.loss.backward()
        torch.nn.utils.clip_grad_norm_(module.net.parameters(), module.optim.grad_clip)
        opt.step()
        if i % args.every == 0 or i == args.updates:
            measure(i)
    result = {"updates": args.updates, "every": args.every, "batch_size": batch_size, "episodes": args.episodes,
              "curve": curve}
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
