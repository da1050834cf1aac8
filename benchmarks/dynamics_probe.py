"""Does a run's world model move the state as the actions do, and does its critic rank
states as their returns do?

    python benchmarks/dynamics_probe.py --config configs/suite/dmc_cartpole_balance.yaml \\
        --checkpoint runs/suite/dmc_cartpole_balance/seed_0/checkpoints/last.ckpt

Loads the checkpoint with its replay (``simulus.visualize.load_run``) and draws
``--segments`` stored segments of ``context + horizon`` steps inside one episode (from the
newer half of the replay: the current policy's states). Three checks, for a run that
observes a continuous vector (its decoded features are compared):

- **open loop**: the world model, primed with ``p`` real steps, rolls out ``horizon`` steps
  under the stored actions; mean absolute error of the decoded features per step, beside
  the error of holding the last real observation (``copy``). A model worse than ``copy``
  does not track the dynamics. Every prime of ``--primes`` (default: the run's context and
  its training segment length) predicts the same real steps, so more real context should
  only help: an error that grows with the prime means the model extrapolates badly past
  the segment length it trains on (imagination feeds ``context + horizon`` blocks).
- **action response**: the same rollouts under forced actions. Continuous: dimension ``d``
  at -1 and at +1 (the others 0); the response is half the difference of the predicted
  first step, per feature, against the slope of a least-squares fit of the stored
  one-step changes on the stored actions. Discrete: the predicted first step under each
  action minus their mean, against the stored mean change after each action minus their
  mean. ``response_cosine`` compares the two (features in units of their stored standard
  deviation; 1: same direction), ``response_gain`` their norms (1: same size). A world
  model that ignores the actions reads about 0 for both.
- **critic**: the controller's value at stored steps (after its burn-in over the stored
  steps before them) against the discounted return of the next ``--mc-steps`` stored
  rewards at the run's gamma (truncated: read the correlation more than the levels).

Prints readable lines, then as the LAST line one JSON object: ``segments``, ``context``,
``horizon``, ``features``, ``open_loop`` {``primes``, ``mae`` (a list per prime), ``copy_mae``}
(one value per step),
``action_response`` {``kind``, ``predicted``, ``real`` (rows: dimensions or actions;
columns: features), ``response_cosine``, ``response_gain``}, ``critic`` {``count``,
``mc_steps``, ``value_mean``, ``value_std``, ``return_mean``, ``return_std``, ``corr``}.
"""

from __future__ import annotations

import json

import numpy as np
import torch

from _probe import load_probed_run, probe_parser
from simulus.nn.imagination import burn_in
from simulus.visualize import open_loop_rollout


def starts_inside_episodes(buffer, n: int, before: int, after: int, rng: np.random.Generator) -> np.ndarray:
    """Up to ``n`` stored steps of the replay's newer half with at least ``before`` earlier and
    ``after`` later steps in their episode, drawn without replacement."""
    valid = buffer.steps_with_history(before)
    valid = valid[(buffer.episode_end(valid) - valid >= after) & (valid >= len(buffer) // 2)]
    if valid.size == 0:
        raise SystemExit(f"dynamics_probe: no stored step of the replay's newer half has {before} earlier and "
                         f"{after} later steps in its episode; lower --horizon / --mc-steps or probe a longer run")
    return rng.choice(valid, min(n, valid.size), replace=False)


def real_response(obs: np.ndarray, actions: np.ndarray, continuous: bool, n_actions: int) -> np.ndarray:
    """The stored one-step response of the features to the action, from consecutive stored
    steps ``obs`` (N, T, F) and ``actions`` (N, T, dims) or (N, T): continuous, the slope
    (dims, F) of the least-squares fit of o_(t+1) - o_t on a_t (with an intercept);
    discrete, the mean change after each action minus the mean of those means (actions
    never taken: NaN rows, left out of the mean)."""
    delta = (obs[:, 1:] - obs[:, :-1]).reshape(-1, obs.shape[-1]).astype(np.float64)
    a = actions[:, :-1]
    if continuous:
        x = a.reshape(delta.shape[0], -1).astype(np.float64)
        design = np.concatenate([x, np.ones((x.shape[0], 1))], 1)
        return np.linalg.lstsq(design, delta, rcond=None)[0][:-1]
    a = a.reshape(-1)
    means = np.full((n_actions, delta.shape[1]), np.nan)
    for k in range(n_actions):
        if (a == k).any():
            means[k] = delta[a == k].mean(0)
    return means - np.nanmean(means, 0)


def compare(predicted: np.ndarray, real: np.ndarray, scale: np.ndarray) -> tuple[float, float]:
    """(cosine, norm ratio) of two responses (rows x features), features divided by
    ``scale``; rows with a NaN in ``real`` are left out."""
    keep = ~np.isnan(real).any(1)
    p, r = (predicted[keep] / scale).ravel(), (real[keep] / scale).ravel()
    norm_p, norm_r = np.linalg.norm(p), np.linalg.norm(r)
    if norm_r == 0 or norm_p == 0:
        return 0.0, float(norm_p / norm_r) if norm_r else float("nan")
    return float(p @ r / (norm_p * norm_r)), float(norm_p / norm_r)


def forced_actions(spec, batch: int) -> tuple[list[torch.Tensor], str]:
    """The forced actions of the response check, as the buffer stores actions ((B, n) or
    (B,)): per continuous dimension -1 then +1 (the others 0), or each discrete action; and
    the action kind."""
    if spec.kind == "continuous":
        out = []
        for d in range(spec.n):
            for value in (-1.0, 1.0):
                a = torch.zeros(batch, spec.n)
                a[:, d] = value
                out.append(a)
        return out, "continuous"
    return [torch.full((batch,), k) for k in range(spec.n)], "discrete"


def main(argv: list[str] | None = None) -> dict:
    p = probe_parser(__doc__)
    p.add_argument("--segments", type=int, default=128, help="stored segments probed (default 128)")
    p.add_argument("--horizon", type=int, default=10, help="open-loop steps after the context (default 10)")
    p.add_argument("--primes", type=int, nargs="+", default=None,
                   help="real steps that prime the open loop (default: the run's context and its segment length)")
    p.add_argument("--mc-steps", type=int, default=100, help="stored rewards in the critic's return (default 100)")
    args, overrides = p.parse_known_args(argv)  # the rest: the run's config overrides, e.g. --model.x 1
    agent, dm = load_probed_run("dynamics_probe", args, overrides)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    buffer = dm.buffer
    world = agent.controller.world
    if "vector" not in world.tokenizer.kinds:
        raise SystemExit(f"dynamics_probe: the run observes {list(world.tokenizer.kinds)}, no continuous vector; "
                         "the open-loop and response checks compare decoded vector features")
    context, horizon = world.world_model.cfg.context, args.horizon
    out: dict = {"context": context, "horizon": horizon}

    # open loop under the stored actions, primed with each of the primes (the same real steps
    # predicted by each), then the forced actions from the run's own context
    primes = sorted(set(args.primes or [context, world.world_model.cfg.segment_blocks]))
    if primes[0] < 1:
        raise SystemExit(f"dynamics_probe: --primes must be >= 1 real steps, got {primes}")
    longest = primes[-1]
    starts = starts_inside_episodes(buffer, args.segments, 0, longest + horizon - 1, rng)
    seg = buffer.segments(starts, longest + horizon)
    real = seg["obs"]["vector"].float()
    out["segments"], out["features"] = len(starts), real.shape[-1]
    target = real[:, longest:]
    maes = []
    for prime in primes:
        late = lambda x: x[:, longest - prime:]
        predicted = open_loop_rollout(agent, {k: late(v) for k, v in seg["obs"].items()}, late(seg["actions"]), prime)
        maes.append((predicted["vector"].float() - target).abs().mean((0, 2)).tolist())
    out["open_loop"] = {"primes": primes, "mae": maes,
                        "copy_mae": (real[:, longest - 1: longest] - target).abs().mean((0, 2)).tolist()}
    # the first predicted step from the run's own context, the last context step's action forced
    window = lambda x: x[:, longest - context: longest + 1]
    obs = {k: window(v) for k, v in seg["obs"].items()}
    forced, kind = forced_actions(world.action_tokenizer.spec, len(starts))
    first = []
    for action in forced:
        actions = window(seg["actions"]).clone()
        actions[:, context - 1] = action
        first.append(open_loop_rollout(agent, obs, actions, context)["vector"][:, 0].float().mean(0))
    first = torch.stack(first)
    if kind == "continuous":
        response = ((first[1::2] - first[0::2]) / 2).numpy()  # (+1 - -1) / 2 per dimension
    else:
        response = (first - first.mean(0)).numpy()
    stored = real_response(real.numpy(), seg["actions"].numpy(), kind == "continuous", world.action_tokenizer.spec.n)
    scale = real.reshape(-1, real.shape[-1]).std(0).clamp_min(1e-6).numpy()
    cosine, gain = compare(response, stored, scale)
    out["action_response"] = {"kind": kind, "predicted": response.round(5).tolist(),
                              "real": np.where(np.isnan(stored), None, stored.round(5)).tolist(),
                              "response_cosine": round(cosine, 4), "response_gain": round(gain, 4)}

    # critic against the stored discounted returns
    net = agent.controller.net
    warm = agent.controller.imagination.burn_in
    ends = starts_inside_episodes(buffer, args.segments, warm, args.mc_steps - 1, rng)
    seg = buffer.segments(ends - warm, warm + 1)
    tokens = world.encode(seg["obs"])
    codebook = world.current_codebook()
    with torch.no_grad():
        state = burn_in(net, {k: v[:, :warm] for k, v in tokens.items()}, seg["actions"][:, :warm],
                        seg["mask"][:, :warm], codebook)
        value = net.value(net.observe(state, {k: v[:, warm] for k, v in tokens.items()}, codebook)).numpy()
    rewards = buffer.data["reward"][: len(buffer)].astype(np.float64)
    discounts = net.cfg.gamma ** np.arange(args.mc_steps)
    returns = np.array([rewards[i: i + args.mc_steps] @ discounts for i in ends])
    corr = float(np.corrcoef(value, returns)[0, 1]) if value.std() > 0 and returns.std() > 0 else float("nan")
    out["critic"] = {"count": len(ends), "mc_steps": args.mc_steps, "value_mean": round(float(value.mean()), 4),
                     "value_std": round(float(value.std()), 4), "return_mean": round(float(returns.mean()), 4),
                     "return_std": round(float(returns.std()), 4), "corr": None if np.isnan(corr) else round(corr, 4)}

    print(f"open loop ({out['segments']} segments; the world model's context {context}), MAE per imagined step:")
    for prime, mae in zip(primes, maes):
        print(f"  primed with {prime:>3} real steps: " + " ".join(f"{m:.3f}" for m in mae))
    print("  holding the last real step:  " + " ".join(f"{m:.3f}" for m in out["open_loop"]["copy_mae"]))
    print(f"action response ({kind}): cosine {cosine:.3f}, gain {gain:.3f} (1 and 1: the stored dynamics)")
    for i, (pr, re) in enumerate(zip(response, stored)):
        print(f"  {'dimension' if kind == 'continuous' else 'action'} {i}: predicted {np.round(pr, 4)}  stored {np.round(re, 4)}")
    c = out["critic"]
    print(f"critic ({c['count']} steps): value {c['value_mean']:.2f} +- {c['value_std']:.2f}, "
          f"{args.mc_steps}-step return {c['return_mean']:.2f} +- {c['return_std']:.2f}, correlation {c['corr']}")
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
