"""Do a pixel run's image tokens see CartPole's pole angle?

    python benchmarks/pole_token_sweep.py --config configs/suite/cartpole_pixels.yaml \\
        --checkpoint runs/suite/cartpole_pixels/seed_0/checkpoints/last.ckpt

CartPole ends when the pole passes 12 degrees: a pixel or two at the tip in a 64x64
frame. A world model can only predict that end, and a critic only fear it, if the
tokenizer gives a tilted pole other tokens than an upright one. This probe renders
CartPole-v1 with the cart at rest at each ``--cart-x`` and the pole at each angle of
``--degrees`` (default 0, 1, ..., 16), resized as the run's env resizes its frames,
encodes the frames with the checkpoint's image tokenizer, and counts, per cart
position, the distinct token sets over the sweep and the tokens that change from
one angle to the next (a tokenizer blind to the angle reads 1 and zeros), and the
widest span of angles with one and the same tokens (``blind_degrees``).

Then, on ``--pairs`` consecutive frames of one episode from the replay's newer half, how
often a token changes from one frame to the next where its patch's pixels are identical
(``static_change``: changes a world model must predict that the picture does not explain)
and where they differ (``moving_change``), and the distinct tokens each grid position
takes over those frames (``codes_per_position``), as ``vq_pole_study.py`` counts them.

Prints readable lines, then as the LAST line one JSON object: ``degrees``, ``tokens``
(per frame), and per cart position ``distinct``, ``changes`` (per step of the sweep), ``blind_degrees``,
plus ``changes_10_13`` (tokens changed between 10 and 13 degrees, around the end), and
``stored_pairs`` (the counts above; absent with ``--pairs 0``).
"""

from __future__ import annotations

import json

import numpy as np
import torch
from _probe import load_probed_run, probe_parser


def render_sweep(size: int, cart_x: float, degrees: list[float]) -> torch.Tensor:
    """Frames (len(degrees), size, size, 3) uint8 of CartPole-v1 at rest at ``cart_x``."""
    from simulus.envs.pixels import make_pixel_env

    env = make_pixel_env("CartPole-v1", {"size": size})
    env.reset(seed=0)
    frames = []
    for deg in degrees:
        env.unwrapped.state = np.array([cart_x, 0.0, np.deg2rad(deg), 0.0])
        frames.append(env.observation(env.unwrapped.render()))
    env.close()
    return torch.from_numpy(np.stack(frames))


def sweep_stats(tokens: torch.Tensor, degrees: list[float]) -> dict:
    """Tokens (angles, tokens_per_obs) of one sweep -> ``distinct`` token sets, the tokens
    that ``changes`` from each angle to the next, and ``blind_degrees``: the widest span
    of the sweep's angles over which the tokens stay the same (the rounding step of
    ``cartpole_state_policies.py``: above about 3 degrees no policy on such tokens reaches 200)."""
    changes = (tokens[1:] != tokens[:-1]).sum(1).tolist()
    edges = [0] + [i + 1 for i, c in enumerate(changes) if c] + [len(degrees)]
    blind = max(degrees[b - 1] - degrees[a] for a, b in zip(edges[:-1], edges[1:]))
    return {"distinct": len({tuple(t) for t in tokens.tolist()}), "changes": changes, "blind_degrees": blind}


def consecutive_changes(tok, frames: torch.Tensor, starts: torch.Tensor) -> dict:
    """Token changes between consecutive frames of an episode (``frames`` (N, H, W, 3) uint8,
    ``starts`` (N,) bool), split by whether the token's patch has identical pixels in both."""
    with torch.no_grad():
        tokens = torch.cat([tok.encode(chunk) for chunk in frames.split(256)])  # (N, g * g)
    grid = int(round(tokens.shape[1] ** 0.5))
    patch = frames.shape[1] // grid
    pair = ~starts[1:]  # frame i + 1 follows frame i in the same episode
    before, after = frames[:-1][pair].int(), frames[1:][pair].int()
    diff = (before - after).abs().sum(-1).view(-1, grid, patch, grid, patch).amax((2, 4)).reshape(-1, grid * grid)
    static = diff == 0
    changed = tokens[:-1][pair] != tokens[1:][pair]
    share = lambda m: round(float(changed[m].float().mean()), 4) if m.any() else None
    return {"pairs": int(pair.sum()), "static_patches": round(float(static.float().mean()), 4),
            "static_change": share(static), "moving_change": share(~static),
            "codes_per_position": round(float(np.mean([len(set(tokens[:, j].tolist())) for j in range(tokens.shape[1])])), 2)}


def stored_pairs(buffer, n: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Up to ``n`` pairs of consecutive stored frames of one episode from the replay's newer
    half, as :func:`consecutive_changes` takes them: frames (2n, H, W, 3) interleaved (earlier,
    later, ...) and starts (2n,) marking each pair's first frame."""
    later = buffer.steps_with_history(1)
    later = later[later >= len(buffer) // 2]
    if later.size == 0:
        raise SystemExit("pole_token_sweep: the replay's newer half has no two consecutive steps of one episode")
    pick = np.sort(np.random.default_rng(seed).choice(later, min(n, later.size), replace=False))
    idx = np.stack([pick - 1, pick], 1).reshape(-1)
    starts = torch.zeros(idx.size, dtype=torch.bool)
    starts[0::2] = True
    return torch.from_numpy(np.asarray(buffer.data["obs/image"][idx])), starts


def main(argv: list[str] | None = None) -> dict:
    p = probe_parser(__doc__)
    p.add_argument("--degrees", type=float, nargs="+", default=[float(d) for d in range(17)])
    p.add_argument("--cart-x", type=float, nargs="+", default=[0.0, 1.0])
    p.add_argument("--pairs", type=int, default=400,
                   help="consecutive stored frames counted for token changes (0: none; default 400)")
    args, overrides = p.parse_known_args(argv)
    agent, dm = load_probed_run("pole_token_sweep", args, overrides)
    image = agent.tokenizer.net.image
    if image is None or dm.env_cfg.id != "CartPole-v1" or not dm.env_cfg.pixels:
        raise SystemExit("pole_token_sweep: the run must observe CartPole-v1's frames (data.env.pixels)")
    size = image.config.image_size
    out: dict = {"degrees": args.degrees, "sweeps": {}}
    for x in args.cart_x:
        with torch.no_grad():
            tokens = image.encode(render_sweep(size, x, args.degrees))
        sweep = sweep_stats(tokens, args.degrees)
        changes = sweep["changes"]
        between = [i for i, d in enumerate(args.degrees[:-1]) if 10 <= d < 13]
        sweep.update(changes_10_13=int(sum(changes[i] for i in between)), tokens=tokens.tolist())
        out["sweeps"][str(x)] = sweep
        print(f"cart at x={x:+.2f}: {sweep['distinct']} distinct token sets over {len(args.degrees)} angles; "
              f"tokens changed per step {changes} ({sweep['changes_10_13']} between 10 and 13 degrees); "
              f"the widest span of angles with one and the same tokens: {sweep['blind_degrees']:g} degrees")
    if args.pairs > 0:
        out["stored_pairs"] = c = consecutive_changes(image, *stored_pairs(dm.buffer, args.pairs, args.seed))
        print(f"stored frames ({c['pairs']} consecutive pairs, the replay's newer half): a token changes on "
              f"{c['static_change']} of the patches whose pixels are identical ({c['static_patches']} of all) and on "
              f"{c['moving_change']} of the others; {c['codes_per_position']} distinct tokens per grid position")
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
