"""Why do a run's test episodes end? Plays a checkpoint's policy as the evaluation does and
records the last step of every episode.

    python benchmarks/episode_ends.py --config runs/suite/cartpole/seed_2/config.yaml \\
        --checkpoint runs/suite/cartpole/seed_2/checkpoints/last.ckpt --episodes 20

Any environment: each episode ends by ``terminated`` or by its time limit (``truncated``).
On CartPole (an unwrapped env with ``x_threshold`` and ``theta_threshold_radians``; from the
state vector or from pixels) a terminated episode is further told apart by what ended it:
``angle`` (the pole passed its limit), ``position`` (the cart left the track) or ``both``,
with the cart's position and the pole's angle at that step. A policy that loses the pole
and one that balances it while drifting off the track score alike and need different
fixes: the first is short of what its observations (or world model) show of the pole,
the second of long-horizon credit (the drift takes hundreds of steps).

Prints one line per episode, then as the LAST line one JSON object: ``episodes``,
``temperature``, ``mean_return``, ``causes`` (counts), and per episode ``returns``,
``ends`` (the cause), ``x`` and ``angle_deg`` (CartPole; else null).
"""

from __future__ import annotations

import json
import math

import gymnasium as gym
import numpy as np

from _probe import load_probed_run, probe_parser

from simulus.evaluation.evaluator import run_episodes


def end_cause(unwrapped, terminated: bool, truncated: bool) -> tuple[str, float | None, float | None]:
    """(cause, cart x, pole angle in degrees) of an episode's last step. CartPole-like envs
    (``x_threshold``, ``theta_threshold_radians`` and a ``state`` of x, x', theta, theta')
    get ``angle`` / ``position`` / ``both``; other envs ``terminated``; a time limit ``time limit``."""
    x = angle = None
    cartpole = all(hasattr(unwrapped, a) for a in ("x_threshold", "theta_threshold_radians", "state"))
    if cartpole:
        state = np.asarray(unwrapped.state, dtype=np.float64)
        x, theta = float(state[0]), float(state[2])
        angle = math.degrees(theta)
    if not terminated:  # "open": called on a step that ended nothing
        return "time limit" if truncated else "open", x, angle
    if not cartpole:
        return "terminated", x, angle
    off_track = abs(x) > unwrapped.x_threshold
    fallen = abs(theta) > unwrapped.theta_threshold_radians  # the env's own test, in radians
    return ("both" if off_track and fallen else "position" if off_track else "angle" if fallen else "terminated"), x, angle


class RecordEnd(gym.Wrapper):
    """Appends ``(cause, x, angle)`` to ``ends`` when an episode ends."""

    def __init__(self, env: gym.Env, ends: list):
        super().__init__(env)
        self.ends = ends

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        if terminated or truncated:
            self.ends.append(end_cause(self.env.unwrapped, bool(terminated), bool(truncated)))
        return obs, reward, terminated, truncated, info


def main(argv: list[str] | None = None) -> dict:
    p = probe_parser(__doc__)
    p.add_argument("--episodes", type=int, default=20, help="test episodes (default 20)")
    p.add_argument("--temperature", type=float, default=0.5, help="the policy's temperature (default 0.5, the evaluation's)")
    p.add_argument("--num-envs", type=int, default=10)
    args, overrides = p.parse_known_args(argv)
    agent, dm = load_probed_run("episode_ends", args, overrides)
    # one list for every environment: run_episodes steps them in turn and records an
    # episode's return right after the step that ends it, so the two lists share an order
    ends: list = []
    returns = run_episodes(agent, lambda seed: RecordEnd(dm.make_env(train=False, seed=seed), ends), args.episodes,
                           args.num_envs, temperature=args.temperature, seed=args.seed)
    if len(ends) != len(returns):
        raise SystemExit(f"episode_ends: {len(returns) - len(ends)} of {len(returns)} episodes were stopped by the "
                         "evaluation's step cap, not by the environment: give the env a time limit")
    for k, (ret, (cause, x, angle)) in enumerate(zip(returns, ends)):
        where = "" if x is None else f"  cart x {x:+.2f}, pole {angle:+.1f} deg"
        print(f"episode {k:3d}: return {ret:7.1f}, ends by {cause}{where}")
    causes: dict[str, int] = {}
    for cause, _, _ in ends:
        causes[cause] = causes.get(cause, 0) + 1
    result = dict(episodes=len(returns), temperature=args.temperature, mean_return=round(float(np.mean(returns)), 3),
                  causes=causes, returns=[float(r) for r in returns], ends=[e[0] for e in ends],
                  x=[None if e[1] is None else round(e[1], 3) for e in ends],
                  angle_deg=[None if e[2] is None else round(e[2], 2) for e in ends])
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
