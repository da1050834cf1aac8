"""Does a VQ-VAE, trained alone on CartPole frames, give the pole's angle its own tokens?

    python benchmarks/vq_pole_study.py                                    # the suite base's VQ-VAE
    python benchmarks/vq_pole_study.py --codebook-size 512                # the base until 2026-12-21
    python benchmarks/vq_pole_study.py --codebook-size 64 --restart 0     # the base before that
    python benchmarks/vq_pole_study.py --channel-mult 1 2 4 4 --restart 0 # 8x8 tokens
    python benchmarks/vq_pole_study.py --patch-local                      # each patch encoded alone
    python benchmarks/vq_pole_study.py --patch-local --foreground-weight 10  # the pole's pixels weigh more

Collects ``--frames`` random-policy CartPole-v1 frames through the project's pixel wrapper
(64x64 RGB), trains an image tokenizer of the learning suite's shape on them for
``--updates`` AdamW steps of ``--batch`` frames (restarting unused codebook entries after
each step when ``--restart`` > 0, as the tokenizer phase does), then renders the pole at
each of ``--degrees`` (0..16) with the cart at rest at each ``--cart-x`` (``pole_token_sweep.render_sweep``)
and reports, per cart position, the distinct token sets over the sweep, the tokens changed
per degree, and the reconstruction's mean L1 error (summed over RGB) on the pixels the pole
sweeps (``pole_err``) and on the whole frame (``all_err``). Then, on ``--pairs`` consecutive
frames of other random-policy episodes: how often a token changes from one frame to the next
where its patch's pixels are identical (``static_change``: tokens a world model must predict
that the picture does not explain) and where they differ (``moving_change``), and the
distinct tokens each grid position takes over those frames (``codes_per_position``, mean).

Prints progress, then as the LAST line one JSON object with the settings, the final
``recon`` / ``perplexity`` / ``usage``, ``sweeps`` and ``consecutive``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch
from pole_token_sweep import consecutive_changes, render_sweep, sweep_stats


def random_frames(n: int, seed: int, with_starts: bool = False):
    """``n`` random-policy frames (N, 64, 64, 3) uint8, and with ``with_starts`` a bool (N,)
    marking each episode's first frame."""
    from simulus.envs.pixels import make_pixel_env

    env = make_pixel_env("CartPole-v1", {"size": 64})
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    frames, starts, first = [], [], True
    while len(frames) < n:
        frames.append(obs)
        starts.append(first)
        obs, _, term, trunc, _ = env.step(int(rng.integers(2)))
        first = term or trunc
        if first:
            obs, _ = env.reset()
    env.close()
    frames = torch.from_numpy(np.stack(frames))
    return (frames, torch.tensor(starts)) if with_starts else frames


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--channel-mult", type=int, nargs="+", default=[1, 2, 4, 4, 4])
    p.add_argument("--codebook-size", type=int, default=128, help="entries (default 128, the suite base's; the paper's: 512)")
    p.add_argument("--restart", type=float, default=1.0, help="restart_unused_codes (0: none, the paper's VQ-VAE)")
    p.add_argument("--restart-draw", choices=["uniform", "error"], default="uniform",
                   help="restart_draw: where restarted entries land (error: where the codebook fits worst)")
    p.add_argument("--patch-local", action="store_true", help="patch_local: encode each token's patch alone")
    p.add_argument("--foreground-weight", type=float, default=0.0,
                   help="foreground_weight: weigh the reconstruction error of pixels away from the batch's median frame")
    p.add_argument("--frames", type=int, default=8000)
    p.add_argument("--updates", type=int, default=1000)
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--cart-x", type=float, nargs="+", default=[0.0, 1.0])
    p.add_argument("--degrees", type=float, nargs="+", default=[float(d) for d in range(17)])
    p.add_argument("--pairs", type=int, default=1000, help="held-out frames for the consecutive-frame check")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--save", default=None,
                   help="write the trained tokenizer here ({config, state_dict}; refuses to overwrite), "
                        "for pole_action_probe.py --tokenizer")
    args = p.parse_args(argv)
    if args.save and Path(args.save).exists():
        raise SystemExit(f"vq_pole_study: {args.save} exists; name a new file for --save")
    from simulus.nn.tokenizers.image import ImageTokenizer, ImageTokenizerConfig

    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    frames = random_frames(args.frames, args.seed)
    tok = ImageTokenizer(ImageTokenizerConfig(base_channels=16, channel_mult=args.channel_mult, embed_dim=64,
                                              codebook_size=args.codebook_size, perceptual_weight=0.0,
                                              restart_unused_codes=args.restart, restart_draw=args.restart_draw,
                                              patch_local=args.patch_local, foreground_weight=args.foreground_weight))
    opt = torch.optim.AdamW(tok.trainable_parameters(), lr=3e-4, weight_decay=0.01)
    t0, logs = time.perf_counter(), {}
    for i in range(args.updates):
        out = tok.loss(frames[torch.randint(len(frames), (args.batch,))])
        opt.zero_grad(set_to_none=True)
        out.loss.backward()
        torch.nn.utils.clip_grad_norm_(tok.trainable_parameters(), 10.0)
        opt.step()
        tok.restart_unused_codes()
        logs = {k: float(v) for k, v in out.logs.items()}
        if i % 200 == 0 or i == args.updates - 1:
            print(f"update {i}: recon {logs['recon']:.5f}, perplexity {logs['codebook_perplexity']:.1f}, "
                  f"usage {logs['codebook_usage']:.3f} ({time.perf_counter() - t0:.0f} s)", flush=True)
    tok.eval()
    result: dict = {"channel_mult": args.channel_mult, "codebook_size": args.codebook_size, "restart": args.restart, "restart_draw": args.restart_draw,
                    "patch_local": args.patch_local, "foreground_weight": args.foreground_weight,
                    "updates": args.updates, "recon": logs.get("recon"), "perplexity": logs.get("codebook_perplexity"),
                    "usage": logs.get("codebook_usage"), "sweeps": {}}
    degrees = args.degrees
    for x in args.cart_x:
        shots = render_sweep(64, x, degrees)
        with torch.no_grad():
            tokens = tok.encode(shots)
            recon = tok.decode(tokens)
        f = shots.float() / 255
        moved = ((f[1:] - f[:-1]).abs().sum(-1) > 0.1).any(0)
        err = (recon - f).abs().sum(-1)
        sweep = {**sweep_stats(tokens, degrees),
                 "pole_err": round(float(err[:, moved].mean()), 4), "all_err": round(float(err.mean()), 4)}
        result["sweeps"][str(x)] = sweep
        print(f"cart at x={x:+.2f}: {sweep['distinct']} distinct token sets over {len(degrees)} angles "
              f"(widest span of one set {sweep['blind_degrees']:g} degrees), "
              f"pole-pixel error {sweep['pole_err']}, frame error {sweep['all_err']}")
    held_out, starts = random_frames(args.pairs, args.seed + 1, with_starts=True)
    result["consecutive"] = c = consecutive_changes(tok, held_out, starts)
    print(f"consecutive frames ({c['pairs']} pairs): a token changes on {c['static_change']} of the patches whose "
          f"pixels are identical ({c['static_patches']} of all) and on {c['moving_change']} of the others; "
          f"{c['codes_per_position']} distinct tokens per grid position")
    if args.save:
        save_tokenizer(tok, args.save)
        result["saved"] = args.save
        print(f"tokenizer written to {args.save}")
    print(json.dumps(result))
    return result


def save_tokenizer(tok, path: str) -> None:
    """``{"config": the ImageTokenizerConfig's fields, "state_dict"}``, written atomically."""
    import dataclasses

    from simulus.atomic import atomic_write

    with atomic_write(path, "wb") as f:
        torch.save({"config": dataclasses.asdict(tok.config), "state_dict": tok.state_dict()}, f)


def load_tokenizer(path: str):
    """The image tokenizer :func:`save_tokenizer` wrote, in eval mode."""
    from simulus.nn.tokenizers.image import ImageTokenizer, ImageTokenizerConfig

    saved = torch.load(path, map_location="cpu", weights_only=True)
    tok = ImageTokenizer(ImageTokenizerConfig(**saved["config"]))
    tok.load_state_dict(saved["state_dict"])
    return tok.eval()


if __name__ == "__main__":
    main()
