"""Do a pixel run's image tokens carry what balancing CartPole needs?

    python benchmarks/pole_action_probe.py --config <run>/config.yaml \\
        --checkpoint <run>/checkpoints/last.ckpt
    python benchmarks/pole_action_probe.py --tokenizer <file from vq_pole_study.py --save>

CartPole needs the pole's angular velocity: pushing towards the lean alone lasts about
42 steps, angle plus angular velocity balances for 500
(``cartpole_state_policies.py``). From frames, the velocity is the difference between
two consecutive frames. This probe asks whether a run's image tokenizer (or one that
``vq_pole_study.py --save`` wrote) keeps that difference, without the world model or the
controller: it records ``--episodes`` CartPole-v1 episodes played by the state solution
``push towards sign(angle + 0.5 * angular velocity)`` with ``--epsilon`` random
actions, renders and resizes their frames as the pixel env does, and trains one small
classifier per input to predict the solution's action from two frames ``--gap`` steps apart (the
pole turns a fraction of a degree a step near upright, so the later frame alone, or
two adjacent ones, hardly show the turn). Spatial inputs go through a small CNN (for
the token grid: two 3x3 convolutions of 32 and 16 channels, as the controller's image
encoder), the others through an MLP of 128 hidden units:

* ``pixels``: the two frames' grey levels (what any tokenizer starts from; a CNN);
* ``cart-pixels``: the grey levels of a 16-column window of the pole's rows around the
  cart (placed by the true cart position), so that a small classifier need not learn to
  find the cart: how much the pixels tell of the pole;
* ``encoder``: the run's image encoder outputs before quantisation (a grid CNN);
* ``tokens``: the codebook vectors of the two frames' image tokens, the controller's
  image input (a grid CNN; the world model sees the same tokens);
* ``angles``: the true pole angles of the two frames (the ceiling: their difference is
  the velocity);
* ``lean``: the true pole angle of the later frame alone (the floor: no velocity).

Each classifier is scored on held-out episodes (accuracy) and then plays
``--test-episodes`` episodes greedily on its input (return): a classifier that cannot
read the velocity off its input plays at the angle-only level, far below the pixel
task's 200. Reading the rows top to bottom shows where the velocity is lost.

Prints a table, then as its LAST line one JSON object ``{"gap", "samples", "test_samples",
"inputs": {name: {"accuracy", "return", "return_std"}}}``.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch
from _probe import load_probed_run
from torch import nn


def solution(state: np.ndarray) -> int:
    """The state solution's action: push towards sign(angle + 0.5 angular velocity)."""
    return int(state[2] + 0.5 * state[3] > 0)


def record(size: int, episodes: int, epsilon: float, seed: int) -> dict[str, np.ndarray]:
    """Frames (N, size, size, 3) uint8, states (N, 4), the solution's actions (N,) and
    episode starts (N,) bool of ``episodes`` episodes played with ``epsilon`` random actions."""
    from simulus.envs.pixels import make_pixel_env

    env = make_pixel_env("CartPole-v1", {"size": size})
    rng = np.random.default_rng(seed)
    frames, states, labels, starts = [], [], [], []
    for i in range(episodes):
        frame, _ = env.reset(seed=seed * 100_000 + i)
        done, first = False, True
        while not done:
            state = np.array(env.unwrapped.state, dtype=np.float32)
            frames.append(frame), states.append(state), labels.append(solution(state)), starts.append(first)
            action = labels[-1] if rng.random() >= epsilon else int(rng.integers(2))
            frame, _, terminated, truncated, _ = env.step(action)
            done, first = terminated or truncated, False
    env.close()
    return {"frames": np.stack(frames), "states": np.stack(states), "labels": np.array(labels),
            "starts": np.array(starts)}


def cart_window(frames: torch.Tensor, cart_x: torch.Tensor, half_width: int = 8) -> torch.Tensor:
    """Grey levels (N, rows, 2 * half_width) of the pole's rows (the upper 3/8 to 13/16 of the
    frame) in the columns around each frame's cart (CartPole-v1 draws x in [-2.4, 2.4] across
    the full width); white beyond the frame's edge."""
    n, size = frames.shape[0], frames.shape[1]
    grey = torch.nn.functional.pad(frames.float().mean(-1), (half_width, half_width), value=255.0)
    centre = (size / 2 + cart_x * size / 4.8).round().long().clamp(0, size - 1) + half_width
    cols = centre[:, None] + torch.arange(-half_width, half_width)[None]
    rows = slice(size * 3 // 8, size * 13 // 16)
    return grey[:, rows].gather(2, cols[:, None, :].expand(n, grey[:, rows].shape[1], -1))


class Inputs:
    """What each classifier reads from two consecutive frames (earlier, later)."""

    def __init__(self, image_tokenizer):
        self.tok = image_tokenizer

    @torch.no_grad()
    def per_frame(self, name: str, frames: torch.Tensor, states: torch.Tensor) -> torch.Tensor:
        """Features of each frame alone, (N, F) or spatial (N, C, H, W); a pair concatenates
        two frames' along dimension 1."""
        if name == "pixels":
            return frames.float().mean(-1)[:, None] / 255  # (N, 1, H, W)
        if name == "cart-pixels":
            return cart_window(frames, states[:, 0]).flatten(1) / 255
        if name in ("angles", "lean"):
            return states[:, 2:3] / 0.21  # radians -> about [-1, 1] at the 12-degree end
        chunks = frames.split(512)
        if name == "encoder":
            return torch.cat([self.tok.encoder_features(c) for c in chunks])  # (N, D, g, g)
        if name == "tokens":
            return torch.cat([self.tok.latents(self.tok.encode(c)) for c in chunks])  # (N, D, g, g)
        raise ValueError(name)

    @staticmethod
    def pairs(per_frame: torch.Tensor, starts: torch.Tensor, name: str, gap: int) -> torch.Tensor:
        """Each frame's features after those of the frame ``gap`` steps earlier (the episode's
        first frame where the episode is younger)."""
        if name == "lean":
            return per_frame
        index = torch.arange(per_frame.shape[0])
        first = torch.cummax(torch.where(starts, index, torch.zeros_like(index)), 0).values
        earlier = torch.maximum(index - gap, first)
        return torch.cat([per_frame[earlier], per_frame], 1)


def classifier(shape: tuple[int, ...]) -> nn.Module:
    """An MLP for (F,) features; for (C, H, W) ones, stride-2 4x4 convolutions down to at
    most 8x8, then two 3x3 convolutions (32, 16 channels) and the MLP."""
    if len(shape) == 1:
        return nn.Sequential(nn.Linear(shape[0], 128), nn.ReLU(), nn.Linear(128, 1))
    channels, size = shape[0], shape[1]
    layers: list[nn.Module] = []
    while size > 8:
        layers += [nn.Conv2d(channels, 16 if channels < 16 else 32, 4, stride=2, padding=1), nn.SiLU()]
        channels, size = layers[-2].out_channels, size // 2
    layers += [nn.Conv2d(channels, 32, 3, padding=1), nn.SiLU(), nn.Conv2d(32, 16, 3, padding=1), nn.SiLU(),
               nn.Flatten(), nn.Linear(16 * size * size, 128), nn.ReLU(), nn.Linear(128, 1)]
    return nn.Sequential(*layers)


def train_classifier(x: torch.Tensor, y: torch.Tensor, seed: int, epochs: int = 30) -> nn.Module:
    torch.manual_seed(seed)
    mean, std = x.mean(0), x.std(0).clamp_min(1e-3)
    net = classifier(tuple(x.shape[1:]))
    model = nn.Sequential(_Standardize(mean, std), net)
    opt = torch.optim.AdamW(net.parameters(), lr=1e-3, weight_decay=1e-2)
    for _ in range(epochs):
        for idx in torch.randperm(x.shape[0]).split(256):
            loss = nn.functional.binary_cross_entropy_with_logits(model(x[idx]).squeeze(1), y[idx].float())
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
    return model.eval()


class _Standardize(nn.Module):
    def __init__(self, mean: torch.Tensor, std: torch.Tensor):
        super().__init__()
        self.register_buffer("mean", mean)
        self.register_buffer("std", std)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) / self.std


@torch.no_grad()
def play(model: nn.Module, inputs: Inputs, name: str, size: int, episodes: int, seed: int,
         gap: int) -> tuple[float, float]:
    """Mean and standard deviation of the return of the greedy classifier on its input."""
    from simulus.envs.pixels import make_pixel_env

    env = make_pixel_env("CartPole-v1", {"size": size})
    returns = []
    for i in range(episodes):
        frame, _ = env.reset(seed=seed * 100_000 + 50_000 + i)
        history, total, done = [], 0.0, False
        while not done:
            state = torch.tensor(np.array(env.unwrapped.state, dtype=np.float32))[None]
            history = (history + [inputs.per_frame(name, torch.from_numpy(frame)[None], state)])[-(gap + 1):]
            x = history[-1] if name == "lean" else torch.cat([history[0], history[-1]], 1)
            frame, reward, terminated, truncated, _ = env.step(int(model(x).item() > 0))
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
    env.close()
    return float(np.mean(returns)), float(np.std(returns))


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", help="a pixel CartPole run's config (its task file, or <run>/config.yaml)")
    p.add_argument("--checkpoint", help="<run>/checkpoints/<file>.ckpt: probe that run's image tokenizer")
    p.add_argument("--tokenizer", help="instead of a run: a tokenizer vq_pole_study.py --save wrote")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--episodes", type=int, default=32, help="recorded episodes (3 of 4 train, 1 of 4 test)")
    p.add_argument("--epsilon", type=float, default=0.3, help="random actions while recording")
    p.add_argument("--test-episodes", type=int, default=10, help="episodes each classifier plays")
    p.add_argument("--gap", type=int, default=4, help="steps between the two frames a classifier reads")
    names = ["pixels", "cart-pixels", "encoder", "tokens", "angles", "lean"]
    p.add_argument("--inputs", nargs="+", default=names, choices=names)
    args, overrides = p.parse_known_args(argv)
    if args.tokenizer:
        if args.config or args.checkpoint:
            raise SystemExit("pole_action_probe: give --tokenizer, or --config and --checkpoint, not both")
        from vq_pole_study import load_tokenizer

        torch.set_num_threads(1)
        image = load_tokenizer(args.tokenizer)
    else:
        if not (args.config and args.checkpoint):
            raise SystemExit("pole_action_probe: give --config and --checkpoint of a pixel run, or --tokenizer")
        agent, dm = load_probed_run("pole_action_probe", args, overrides)
        image = agent.tokenizer.net.image
        if image is None or dm.env_cfg.id != "CartPole-v1" or not dm.env_cfg.pixels:
            raise SystemExit("pole_action_probe: the run must observe CartPole-v1's frames (data.env.pixels)")
        image.eval()
    size = image.config.image_size
    data = record(size, args.episodes, args.epsilon, args.seed)
    frames, states = torch.from_numpy(data["frames"]), torch.from_numpy(data["states"])
    labels, starts = torch.from_numpy(data["labels"]), torch.from_numpy(data["starts"])
    episode = torch.cumsum(starts.long(), 0) - 1
    test = episode % 4 == 3
    inputs = Inputs(image)
    out: dict = {"gap": args.gap, "samples": int((~test).sum()), "test_samples": int(test.sum()), "inputs": {}}
    print(f"{out['samples']} training and {out['test_samples']} held-out frame pairs from {args.episodes} episodes")
    for name in args.inputs:
        t0 = time.time()
        x = Inputs.pairs(inputs.per_frame(name, frames, states), starts, name, args.gap)
        model = train_classifier(x[~test], labels[~test], args.seed)
        with torch.no_grad():
            accuracy = float(((model(x[test]).squeeze(1) > 0).long() == labels[test]).float().mean())
        mean, std = play(model, inputs, name, size, args.test_episodes, args.seed, args.gap)
        out["inputs"][name] = {"accuracy": round(accuracy, 4), "return": mean, "return_std": round(std, 1)}
        print(f"{name:11s} held-out accuracy {accuracy:.3f}; plays {mean:6.1f} +- {std:5.1f} "
              f"(features {tuple(x.shape[1:])}, {time.time() - t0:.0f} s)", flush=True)
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
