"""How much of a training run's Atari frames show a game past its first life?

    python benchmarks/atari_lives.py --game Breakout --steps 3000

Steps the *training* env (life loss ends the learning episode; the game goes on)
with uniformly random actions and counts, from raw ALE, the fraction of agent
steps whose HUD shows fewer than the game's full lives. With a full emulator
reset on every life loss (the old behaviour) it was 0%. Last line: JSON.
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from simulus.envs.atari import make_atari_env


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--game", default="Breakout")
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    env = make_atari_env(args.game, train=True, seed=args.seed)
    rng = np.random.default_rng(args.seed)
    _, info = env.reset()
    full = int(info["lives"])
    fewer = episodes = games = soft = 0
    for _ in range(args.steps):
        _, _, terminated, truncated, info = env.step(int(rng.integers(env.action_space.n)))
        fewer += int(env.unwrapped.ale.lives() < full)
        if terminated or truncated:
            episodes += 1
            games += int("game_return" in info)
            _, reset_info = env.reset()
            soft += int(reset_info["soft_reset"])
    env.close()
    row = {"game": args.game, "steps": args.steps, "full_lives": full, "fraction_fewer_lives": round(fewer / args.steps, 4),
           "episodes": episodes, "games": games, "soft_resets": soft}
    print(f"{args.game}: {row['fraction_fewer_lives']:.1%} of {args.steps} training steps show fewer than {full} lives "
          f"({episodes} episodes, {games} games, {soft} soft resets)")
    print(json.dumps(row))


if __name__ == "__main__":
    main()
