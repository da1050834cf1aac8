"""What must a CartPole policy see to reach the pixel task's goal of 200?

    python benchmarks/cartpole_state_policies.py [--episodes 100] [--seed 0]

Hand-written policies on CartPole-v1's true state, no learning: each reads only
part of the state, or the pole angle rounded to a grid of ``--degrees`` steps (as
image tokens that cannot tell angles apart within a step would give it), and pushes
the cart towards where the pole falls. A learned agent's return can then be read
against them: an agent that sees where the pole leans but not how fast it turns
cannot beat "push towards the lean" (about 42), and 200 needs the angular velocity,
which from frames means telling the angle of one frame from the next.

Rows: random actions; the sign of the angle; the sign of the angular velocity; the
sign of angle + 0.5 * angular velocity (the true state's easy solution); then, per
rounding step, the rounded angle alone (a coin flip where it rounds to 0), and the
rounded angle with a memory of the previous step's: push the way the rounded angle
moved if it moved, else towards the lean (the velocity that telling one frame from
the next can give). Prints a table, then as its LAST line one JSON object
``{"episodes", "action_repeat", "policies": {name: [mean, std]}, "rounded": [{"degrees",
"angle_only", "angle_and_difference"}]}``.
"""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Callable

import numpy as np

Policy = Callable[[np.ndarray, np.ndarray, np.random.Generator], int]

def evaluate(policy: Policy, episodes: int, seed: int, repeat: int = 1) -> tuple[float, float]:
    """Mean and standard deviation of the return over ``episodes`` seeded episodes; the policy
    decides every ``repeat`` steps and its action is held in between (an action repeat: the
    previous observation it sees is then ``repeat`` steps old)."""
    import gymnasium as gym

    env = gym.make("CartPole-v1")
    rng = np.random.default_rng(seed)
    returns = []
    for i in range(episodes):
        obs, _ = env.reset(seed=seed * 100_000 + i)
        prev, total, done = obs, 0.0, False
        while not done:
            action = policy(obs, prev, rng)
            prev = obs
            for _ in range(repeat):
                obs, reward, terminated, truncated, _ = env.step(action)
                total += float(reward)
                done = terminated or truncated
                if done:
                    break
        returns.append(total)
    env.close()
    return float(np.mean(returns)), float(np.std(returns))


def rounded(angle: float, step: float) -> float:
    return round(angle / step) * step


def angle_only(step: float) -> Policy:
    """Push towards the rounded lean; a coin flip where the angle rounds to 0."""
    def policy(obs, prev, rng):
        a = rounded(obs[2], step)
        return int(a > 0) if a != 0 else int(rng.integers(2))
    return policy


def angle_and_difference(step: float) -> Policy:
    """Push the way the rounded angle moved since the previous step, else towards the lean."""
    def policy(obs, prev, rng):
        a, b = rounded(obs[2], step), rounded(prev[2], step)
        return int(a > b) if a != b else int(a > 0)
    return policy


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--degrees", type=float, nargs="+", default=[0.5, 1.0, 2.0, 3.0, 4.0, 6.0])
    p.add_argument("--action-repeat", type=int, default=1,
                   help="env steps an action is held for (default 1; DMC's protocol: 2, Atari's frame skip: 4)")
    args = p.parse_args()
    if args.action_repeat < 1:
        p.error(f"--action-repeat must be >= 1, got {args.action_repeat}")

    exact: dict[str, Policy] = {
        "random": lambda o, q, rng: int(rng.integers(2)),
        "sign(angle)": lambda o, q, rng: int(o[2] > 0),
        "sign(angular velocity)": lambda o, q, rng: int(o[3] > 0),
        "sign(angle + 0.5 angular velocity)": lambda o, q, rng: int(o[2] + 0.5 * o[3] > 0),
    }
    policies = {}
    for name, policy in exact.items():
        policies[name] = evaluate(policy, args.episodes, args.seed, args.action_repeat)
        print(f"{name:40s} {policies[name][0]:6.1f} +- {policies[name][1]:5.1f}", flush=True)

    rows = []
    print(f"\n{'rounding step':>14s} {'angle only':>11s} {'angle + difference':>19s}")
    for degrees in args.degrees:
        step = math.radians(degrees)
        alone = evaluate(angle_only(step), args.episodes, args.seed, args.action_repeat)[0]
        moved = evaluate(angle_and_difference(step), args.episodes, args.seed, args.action_repeat)[0]
        rows.append({"degrees": degrees, "angle_only": alone, "angle_and_difference": moved})
        print(f"{degrees:13.1f}° {alone:11.1f} {moved:19.1f}", flush=True)
    print(json.dumps({"episodes": args.episodes, "action_repeat": args.action_repeat, "policies": policies, "rounded": rows}))


if __name__ == "__main__":
    main()
