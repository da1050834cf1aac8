"""Time one controller training step in imagination at the Atari size (or, with
``--preset suite-dmc``, at the DMC learning suite's: ``configs/suite/``).

One step = sample-shaped batch of 128 segments of 22 real frames (burn-in 20 +
context 2), tokenize every frame with the VQ-VAE encoder, burn in the LSTM,
prime the world model (10 layers, d=256) with the context, imagine 10 steps
(each: one block through the world model, one POP call predicting the next 64
image tokens, reward, termination and the ensemble's JSD), then the actor-critic
loss, backward and AdamW on the controller. Random weights: the cost does not
depend on them.

    python benchmarks/controller_step.py [--batch 128] [--steps 2] [--threads 2]
    python benchmarks/controller_step.py --preset suite-dmc   # batch 64, burn-in 5, horizon 20

``suite-dmc``: a 5-feature vector observation and one continuous action dimension (51
levels), the suite's world model (2 layers, d=64, 2 heads) and controller (LSTM 128,
fuser [128], separate critic core), context 1: the step that takes three quarters of a
DMC cartpole-balance epoch of the learning suite.

Prints readable lines and, as the LAST line, one JSON object with
``fp32_s_per_step``, ``bf16_s_per_step``, ``peak_rss_gb``, the share of the
step spent tokenizing and imagining, and the fraction of the machine the step
uses (``_measure.py``): ``flops_per_step``, ``matmul_peak_*_gflops``, ``mfu_fp32`` /
``mfu_bf16``, ``aten_ops_per_step`` (``kernel_ops_per_step`` of them not views), ``sync_ops_per_step``, ``peak_live_tensor_gb``.
``--precision fp32`` times fp32 only, for a CPU without bf16 units (it emulates bf16
tens of times slower); what is not timed is ``null`` in the JSON.

    python benchmarks/controller_step.py --config suite/cartpole        # a config's real controller step
    python benchmarks/controller_step.py --config atari --device cuda

``--config NAME`` (a shipped config's name or a YAML file; further ``--a.b c`` arguments
override it) times that config's real controller update as ``simulus fit`` runs it: its
modules (``simulus.visualize.build_agent``), its batch (``model.schedule.controller.batch_size``),
burn-in and imagination horizon (``model.imagination``; ``--horizon`` / ``--burn-in`` /
``--batch`` override them), burn-in segments drawn by the phase table from a replay filled
with ``--collect`` real steps, image tokens from the replay's cache (``_measure.train_step``).

``--device cuda`` runs it on the GPU (synchronised clocks, matmul peaks on that GPU with fp32
as TF32, ``peak_gpu_memory_gb``, device-to-host copies counted as host syncs); the
tokenize / imagine shares are measured on the CPU only (timing the parts on a GPU would need
a synchronisation inside the step) and read ``null`` there. ``--profile`` adds ``profile_top10``.
"""

from __future__ import annotations

import argparse
import json
import resource
import time
from contextlib import contextmanager

import torch
from _measure import (PRECISIONS, add_config_arguments, add_device_argument, add_precision_argument, autocast, build_config,
                      clock, device_facts, draw, fill_replay, instrument, machine_fraction, memory_fields, min_collect,
                      optimizers_of, peak_memory_gb, peaks, percent, profile_top10, reset_peak_memory, resolve_device,
                      rounded, timed_train_step)

from simulus.modules.controller import ControllerModule, ImaginationConfig
from simulus.modules.optim import OptimConfig, make_optimizer
from simulus.nn import imagination
from simulus.nn.controller import ControllerConfig
from simulus.nn.factory import build_networks
from simulus.nn.retnet import RetNetConfig
from simulus.nn.tokenizers.multimodal import TokenizerConfig
from simulus.nn.world_model import WorldModelConfig
from simulus.spec import ActionSpec, ModalitySpec, ObsSpec


PRESETS = {
    "atari": dict(
        obs=ObsSpec((ModalitySpec("image", (64, 64, 3)),)), action=ActionSpec("discrete", 6),
        world_model=dict(retnet=RetNetConfig(d_model=256, num_layers=10, num_heads=4, decay_blocks=(4, 16))),
        controller={}, batch=128, burn_in=20, horizon=10,
        frames=lambda b, L: {"image": torch.randint(0, 256, (b, L, 64, 64, 3), dtype=torch.uint8)}),
    "suite-dmc": dict(  # configs/suite/base.yaml + dmc_cartpole_balance.yaml
        obs=ObsSpec((ModalitySpec("vector", (5,)),)), action=ActionSpec("continuous", 1),
        world_model=dict(retnet=RetNetConfig(d_model=64, num_layers=2, num_heads=2, decay_blocks=(4, 16)), context=1),
        controller=dict(lstm_dim=128, fuser=(128,), shared_backbone=False, gamma=0.997), batch=64, burn_in=5, horizon=20,
        frames=lambda b, L: {"vector": torch.randn(b, L, 5)}),
}


@contextmanager
def timed(acc: dict, key: str):
    t0 = time.perf_counter()
    yield
    acc[key] = acc.get(key, 0.0) + time.perf_counter() - t0


def patch_shares(tokenizer, world_model, parts: dict) -> None:
    """Time the step's tokenization (encoder) and world-model imagination steps into ``parts``
    (instance attributes over the nets' methods; the ControllerModule calls them)."""
    enc, step = tokenizer.encode, world_model.step

    def encode(obs, cached=None):
        with timed(parts, "tokenize"):
            return enc(obs, cached)

    def wm_step(*a, **k):
        with timed(parts, "imagine_wm"):
            return step(*a, **k)

    tokenizer.encode, world_model.step = encode, wm_step


def time_precisions(args, device, one, parts: dict, shares: bool) -> dict:
    """``one(bf16) -> seconds`` per precision (one warm-up, then ``--steps``), with each precision's
    peak GPU memory (``memory``) and tokenize / imagine shares (``{name}_share``, CPU only)."""
    results, memory = {}, {}
    for name in PRECISIONS[args.precision]:
        bf16 = name == "bf16"
        one(bf16)  # warm-up
        parts.clear()
        reset_peak_memory(device)
        times = [one(bf16) for _ in range(args.steps)]
        memory[name] = peak_memory_gb(device)
        results[name] = sum(times) / len(times)
        share = {k: round(v / sum(times), 3) for k, v in parts.items()} if shares else None
        results[f"{name}_share"] = share
        shown = (f" (tokenize {share.get('tokenize', 0):.0%}, world-model imagination {share.get('imagine_wm', 0):.0%})"
                 if shares else "") + (f", peak GPU memory {memory[name]:.2f} GB" if memory[name] is not None else "")
        print(f"{name}: {results[name]:.3f} s/step{shown}")
    results["memory"] = memory
    return results


def report(args, results: dict, counts: dict, peak: dict, device, fields: dict, profiled) -> None:
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2
    fraction = machine_fraction(counts, results.get("fp32"), results.get("bf16"), peak)
    print(f"{counts['flops_per_step'] / 1e9:.1f} GFLOP/step: MFU {percent(fraction['mfu_fp32'])} fp32, "
          f"{percent(fraction['mfu_bf16'])} bf16; {counts['aten_ops_per_step']:,} aten ops ("
          f"{counts['kernel_ops_per_step']:,} not views), "
          f"{counts['sync_ops_per_step']} host syncs {counts['sync_ops']}; live tensors peak "
          f"{counts['peak_live_tensor_gb']:.2f} GB")
    out = {**fraction, "benchmark": "controller_step", **fields, **device_facts(device),
           **memory_fields(results["memory"]), "threads": torch.get_num_threads(),
           **{f"{name}_s_per_step": rounded(results.get(name)) for name in ("fp32", "bf16")},
           **{f"{name}_share": results.get(f"{name}_share") for name in ("fp32", "bf16")},
           "peak_rss_gb": round(rss, 3)}
    if args.profile:
        out["profile_top10"] = profile_top10(profiled, device)
    print(json.dumps(out))


def config_main(args, extra: list[str]) -> None:
    """``--config``: the config's real controller update on burn-in segments of its own replay."""
    device = resolve_device(args.device)
    if args.horizon is not None:
        extra = [*extra, "--model.imagination.horizon", str(args.horizon)]
    if args.burn_in is not None:
        extra = [*extra, "--model.imagination.burn_in", str(args.burn_in)]
    cli, agent, dm, stem = build_config(args.config, args.env, extra)
    torch.manual_seed(0)
    batch = args.batch or agent.schedule.controller.batch_size
    collect = args.collect or min_collect(agent)
    collect_s, _ = fill_replay(agent, dm, collect, device)
    optimizers = optimizers_of(agent)
    im, net = agent.imagination, agent.controller.net
    L = im.burn_in + agent.world_model_cfg.context
    n_params = sum(q.numel() for q in net.parameters())
    print(f"{stem} ({dm.env_cfg.id}): controller {n_params:,} parameters; batch {batch} x {L} frames, horizon "
          f"{im.horizon}; replay of {collect} real steps ({collect_s * 1e3:.1f} ms an env step), "
          f"{torch.get_num_threads()} threads, device {device}")
    parts: dict[str, float] = {}
    shares = device.type == "cpu"
    if shares:
        patch_shares(agent.tokenizer.net, agent.world_model.net, parts)
    peak = peaks(device, args.peak_budget)
    print(f"matmul peak: {peak['fp32']:.0f} GFLOP/s fp32, {peak['bf16']:.0f} GFLOP/s bf16")

    def one(bf16: bool, data: dict | None = None) -> float:
        return timed_train_step(agent, dm, "controller", batch, optimizers, bf16, data)

    results = time_precisions(args, device, one, parts, shares)
    data = draw(dm, "controller", batch, device)
    counts = instrument(lambda: one(False, data), device)
    report(args, results, counts, peak, device, {
        "preset": None, "config": stem, "env": dm.env_cfg.id, "cached_tokens": "image" in agent.obs_spec,
        "batch": batch, "frames_per_segment": L, "horizon": im.horizon, "burn_in": im.burn_in,
        "parameters": n_params, "collected_steps": collect},
        lambda: one(args.precision != "fp32", data))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", choices=list(PRESETS), default="atari",
                   help="a preset of the paper's (or the suite's) shapes, random frames; ignored with --config")
    p.add_argument("--batch", type=int, default=None, help="segments per step (default: the preset's)")
    p.add_argument("--burn-in", type=int, default=None)
    p.add_argument("--horizon", type=int, default=None)
    p.add_argument("--steps", type=int, default=2, help="timed steps per precision after one warm-up")
    p.add_argument("--threads", type=int, default=0)
    p.add_argument("--cached-tokens", action="store_true",
                   help="frames already tokenized (the replay buffer's token cache in steady state: a frame is "
                        "encoded once per tokenizer version, not once per sample)")
    p.add_argument("--profile", action="store_true", help="add profile_top10: torch.profiler's top ops of one step")
    add_precision_argument(p)
    add_device_argument(p)
    add_config_arguments(p)
    args, extra = p.parse_known_args()
    if args.config:
        if args.threads:
            torch.set_num_threads(args.threads)
        return config_main(args, extra)
    if extra:
        p.error(f"unrecognized arguments: {' '.join(extra)} (config overrides need --config)")
    device = resolve_device(args.device)
    preset = PRESETS[args.preset]
    for key in ("batch", "burn_in", "horizon"):
        if getattr(args, key) is None:
            setattr(args, key, preset[key])
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    nets = build_networks(preset["obs"], preset["action"], TokenizerConfig(image={"perceptual_weight": 0.0}),
                          WorldModelConfig(**preset["world_model"]), ControllerConfig(**preset["controller"]))
    module = ControllerModule(nets.controller, None, ImaginationConfig(horizon=args.horizon, burn_in=args.burn_in),
                              nets.tokenizer, nets.world_model, nets.action_tokenizer).to(device)
    opt = make_optimizer(nets.controller, OptimConfig(lr=2e-4, weight_decay=0.01, grad_clip=3.0))  # the project's (fused)
    L = args.burn_in + nets.world_model.cfg.context
    batch = {"obs": preset["frames"](args.batch, L), "mask": torch.ones(args.batch, L),
             "actions": (torch.randint(0, preset["action"].n, (args.batch, L)) if preset["action"].kind == "discrete"
                         else torch.rand(args.batch, L, preset["action"].n) * 2 - 1)}
    batch = {k: ({kk: vv.to(device) for kk, vv in v.items()} if isinstance(v, dict) else v.to(device))
             for k, v in batch.items()}

    if args.cached_tokens:
        batch["obs_tokens"] = nets.tokenizer.encode(batch["obs"])

    # split the time: tokenization (encoder) vs. world-model imagination steps (CPU only)
    parts: dict[str, float] = {}
    shares = device.type == "cpu"
    if shares:
        patch_shares(nets.tokenizer, nets.world_model, parts)

    def one(bf16: bool) -> float:
        t0 = clock(device)
        with autocast(device, bf16):
            out = module.compute_loss(batch)
        opt.zero_grad(set_to_none=True)
        out.loss.backward()
        torch.nn.utils.clip_grad_norm_(nets.controller.parameters(), 3.0)
        opt.step()
        return clock(device) - t0

    n_params = sum(q.numel() for q in nets.controller.parameters())
    print(f"controller {n_params:,} parameters; batch {args.batch} x {L} frames, horizon {args.horizon}, "
          f"{torch.get_num_threads()} threads, device {device}")
    peak = peaks(device, args.peak_budget)
    print(f"matmul peak: {peak['fp32']:.0f} GFLOP/s fp32, {peak['bf16']:.0f} GFLOP/s bf16")
    results = time_precisions(args, device, one, parts, shares)
    counts = instrument(lambda: one(False), device)
    report(args, results, counts, peak, device, {
        "preset": args.preset, "config": None, "cached_tokens": args.cached_tokens, "batch": args.batch,
        "frames_per_segment": L, "horizon": args.horizon, "burn_in": args.burn_in, "parameters": n_params},
        lambda: one(args.precision != "fp32"))


if __name__ == "__main__":
    main()
