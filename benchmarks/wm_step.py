"""Time one world-model training step (forward, backward, AdamW) at paper size.

    python benchmarks/wm_step.py                       # Atari: 10 layers, d=256, batch 32 x 10 blocks x 65 tokens
    python benchmarks/wm_step.py --benchmark dmc       # walker-run: batch 16, 20 blocks of 24 + 6 tokens
    python benchmarks/wm_step.py --benchmark craftax   # batch 8, 20 blocks of 148 tokens, 5 layers

Prints readable lines, then as the LAST line one JSON object with
``fp32_s_per_step``, ``bf16_s_per_step``, ``peak_rss_gb`` and the fraction of the
machine the step uses (see ``_measure.py``): ``flops_per_step``,
``matmul_peak_fp32_gflops`` / ``matmul_peak_bf16_gflops`` (measured in this process
right before the step), ``mfu_fp32`` / ``mfu_bf16``, ``aten_ops_per_step`` (``kernel_ops_per_step`` of them not views),
``sync_ops_per_step``, ``peak_live_tensor_gb`` (tensors the step creates) and
``resident_state_gb`` (parameters, gradients, AdamW state).
``--precision fp32`` times fp32 only, for a CPU without bf16 units (it emulates bf16
tens of times slower); what is not timed is ``null`` in the JSON.

    python benchmarks/wm_step.py --config suite/cartpole          # a config's real world model
    python benchmarks/wm_step.py --config atari --device cuda     # on a GPU (tf32 and bf16)

``--config NAME`` (a shipped config's name or a YAML file; further ``--a.b c`` arguments
override it) times that config's real world-model update as ``simulus fit`` runs it: its
modules (``simulus.visualize.build_agent``), its batch (``model.schedule.world_model.batch_size``)
of ``world_model.segment_blocks``-block segments drawn by the phase table from a replay
filled with ``--collect`` real steps of its environment, its micro-batching, the cached
image tokens, clipping, AdamW and the priority write-back (``_measure.train_step``).

``--device cuda`` runs it on the GPU: clocks read after ``torch.cuda.synchronize``, the
matmul peaks timed on that GPU (fp32 as TF32), ``peak_gpu_memory_gb``
(``torch.cuda.max_memory_allocated`` over the timed steps) and device-to-host copies
counted as host syncs. ``--profile`` adds ``profile_top10``: the ten ops with the most
device time in one step (``torch.profiler``).
"""

from __future__ import annotations

import argparse
import json
import resource

import torch
from _measure import (add_config_arguments, add_device_argument, add_precision_argument, autocast, build_config,
                      device_facts, draw, fill_replay, instrument, machine_fraction, memory_fields, min_collect,
                      optimizers_of, peaks, percent, profile_top10, resolve_device, rounded, state_bytes, timed_mean,
                      timed_precisions, train_step)

from simulus.modules.optim import OptimConfig, activation_budget_bytes, balanced_micro_batch, make_optimizer
from simulus.modules.world_model import segment_activation_bytes
from simulus.nn.retnet import RetNetConfig
from simulus.phases import PHASES
from simulus.nn.world_model import TokenLayout, WorldModel, WorldModelConfig

PRESETS = {
    # layout kwargs, retnet kwargs, batch, blocks
    "atari": (dict(obs_tokens={"image": 64}, obs_vocab={"image": (512,)}, action_tokens=1, action_vocab=6),
              dict(d_model=256, num_layers=10, num_heads=4, decay_blocks=(4, 16)), 32, 10),
    "dmc": (dict(obs_tokens={"vector": 24}, obs_vocab={"vector": (125,)}, action_tokens=6, action_vocab=6 * 51),
            dict(d_model=192, num_layers=10, num_heads=3, decay_blocks=(2, 2)), 16, 20),
    "craftax": (dict(obs_tokens={"vector": 47, "categorical": 1, "grid": 99},
                     obs_vocab={"vector": (125,), "categorical": (4,), "grid": (37, 5, 40, 20)},
                     action_tokens=1, action_vocab=43),
                dict(d_model=256, num_layers=5, num_heads=4, decay_blocks=(8, 40)), 8, 20),
}


def make_batch(layout: TokenLayout, batch: int, blocks: int, d: int, device: torch.device | str = "cpu"):
    obs = {}
    for kind, n in layout.obs_tokens.items():
        vocab = layout.obs_vocab[kind]
        if kind == "grid":
            obs[kind] = torch.stack([torch.randint(0, v, (batch, blocks, n)) for v in vocab], -1)
        else:
            obs[kind] = torch.randint(0, vocab[0], (batch, blocks, n))
    acts = torch.randint(0, layout.action_vocab, (batch, blocks, layout.action_tokens))
    codebook = torch.randn(512, d) if "image" in layout.obs_tokens else None
    rest = (torch.randn(batch, blocks), torch.zeros(batch, blocks), torch.ones(batch, blocks), codebook)
    return ({k: v.to(device) for k, v in obs.items()}, acts.to(device), *(t if t is None else t.to(device) for t in rest))


def one_step(model, opt, batch, bf16: bool, micro: int = 0) -> None:
    """One update; ``micro`` < the batch: in micro-batches (WorldModel.accumulate)."""
    opt.zero_grad(set_to_none=True)
    device = batch[-2].device

    def backward(loss):
        with torch.autocast(device.type, enabled=False):
            loss.backward()

    with autocast(device, bf16):
        if 0 < micro < batch[-2].shape[0]:
            model.accumulate(*batch, micro, backward)
            out = None
        else:
            out = model(*batch)
    if out is not None:
        out.loss.backward()
    opt.step()


def auto_micro_batch(model, batch) -> tuple[int, int]:
    """What WorldModelModule chooses with the default settings (optim.micro_batch 0): the
    activation budget over the activations one segment saves. Returns (micro, bytes)."""
    per_segment = segment_activation_bytes(model, batch)
    limit = activation_budget_bytes(OptimConfig(), batch[-2].device) // per_segment
    return balanced_micro_batch(batch[-2].shape[0], limit), per_segment


def time_steps(model, opt, batch, steps: int, bf16: bool, micro: int = 0) -> float:
    return timed_mean(lambda: one_step(model, opt, batch, bf16, micro), steps, batch[-2].device)


def config_main(args, extra: list[str]) -> None:
    """``--config``: the config's real world-model update on batches of its own replay."""
    device = resolve_device(args.device)
    cli, agent, dm, stem = build_config(args.config, args.env, extra)
    torch.manual_seed(0)
    sched = agent.schedule.world_model
    batch = args.batch or sched.batch_size
    collect = args.collect or min_collect(agent)
    collect_s, _ = fill_replay(agent, dm, collect, device)
    optimizers = optimizers_of(agent)
    module, net = agent.world_model, agent.world_model.net
    n_params = sum(q.numel() for q in net.parameters())
    blocks, tokens = agent.world_model_cfg.segment_blocks, net.layout.tokens_per_block
    print(f"{stem} ({dm.env_cfg.id}): world model {n_params:,} parameters, batch {batch} x {blocks} blocks x "
          f"{tokens} tokens; replay of {collect} real steps ({collect_s * 1e3:.1f} ms an env step), "
          f"{torch.get_num_threads()} threads, device {device}")
    peak = peaks(device, args.peak_budget)
    print(f"matmul peak: {peak['fp32']:.0f} GFLOP/s fp32, {peak['bf16']:.0f} GFLOP/s bf16")

    def time_one(bf16: bool) -> float:  # a batch drawn for each step, outside the clock (as Lightning prefetches)
        batches = iter([draw(dm, "world_model", batch, device) for _ in range(args.steps + 1)])
        return timed_mean(lambda: train_step(agent, "world_model", next(batches), optimizers, bf16), args.steps, device)

    seconds, memory = timed_precisions(args.precision, device, time_one)
    data = draw(dm, "world_model", batch, device)
    agent.add_cached_tokens(PHASES["world_model"], data)
    micro = min(module.micro_batch_for(module.inputs(data)), batch)
    counts = instrument(lambda: train_step(agent, "world_model", data, optimizers), device)
    report(args, counts, seconds, memory, peak, device, n_params, {
        "config": stem, "env": dm.env_cfg.id, "batch": batch, "micro_batch": micro, "blocks": blocks,
        "tokens_per_block": tokens, "collected_steps": collect,
        "resident_state_gb": round(state_bytes(net, optimizers=(optimizers["world_model"],)) / 2**30, 3)},
        lambda: train_step(agent, "world_model", data, optimizers, args.precision != "fp32"))


def report(args, counts, seconds, memory, peak, device, n_params, fields, profiled) -> None:
    """The readable summary and the last-line JSON (both modes)."""
    fp32, bf16 = seconds.get("fp32"), seconds.get("bf16")
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2
    fraction = machine_fraction(counts, fp32, bf16, peak)
    state = fields.get("resident_state_gb", 0.0)
    print(f"{counts['flops_per_step'] / 1e9:.1f} GFLOP/step: MFU {percent(fraction['mfu_fp32'])} fp32, "
          f"{percent(fraction['mfu_bf16'])} bf16; {counts['aten_ops_per_step']:,} aten ops ("
          f"{counts['kernel_ops_per_step']:,} not views), "
          f"{counts['sync_ops_per_step']} host syncs {counts['sync_ops']}; live tensors peak "
          f"{counts['peak_live_tensor_gb']:.2f} GB + {state:.2f} GB state, peak RSS {rss:.2f} GB")
    out = {**fraction, **fields, **device_facts(device), **memory_fields(memory), "parameters": n_params,
           "threads": torch.get_num_threads(), "fp32_s_per_step": rounded(fp32), "bf16_s_per_step": rounded(bf16),
           "peak_rss_gb": round(rss, 3)}
    if args.profile:
        out["profile_top10"] = profile_top10(profiled, device)
    print(json.dumps(out))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--benchmark", choices=sorted(PRESETS), default="atari",
                   help="a preset of the paper's shapes (synthetic tokens); ignored with --config")
    p.add_argument("--steps", type=int, default=2)
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    p.add_argument("--chunk-blocks", type=int, default=1)
    p.add_argument("--batch", type=int, default=0, help="override the preset batch size")
    p.add_argument("--micro-batch", type=int, default=0,
                   help="segments per forward/backward pass (gradient accumulation); 0: the default settings' "
                        "automatic choice (1 GB of saved activations on a CPU); -1: the whole batch at once")
    p.add_argument("--checkpointing", action="store_true",
                   help="activation checkpointing per layer (recompute in backward: less memory, more compute)")
    p.add_argument("--profile", action="store_true", help="add profile_top10: torch.profiler's top ops of one step")
    add_precision_argument(p)
    add_device_argument(p)
    add_config_arguments(p)
    args, extra = p.parse_known_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.config:
        return config_main(args, extra)
    if extra:
        p.error(f"unrecognized arguments: {' '.join(extra)} (config overrides need --config)")
    device = resolve_device(args.device)
    layout_kw, net_kw, batch, blocks = PRESETS[args.benchmark]
    batch = args.batch or batch
    layout = TokenLayout(**layout_kw)
    torch.manual_seed(0)
    model = WorldModel(layout, WorldModelConfig(retnet=RetNetConfig(
        chunk_blocks=args.chunk_blocks, activation_checkpointing=args.checkpointing, **net_kw))).to(device)
    n_params = sum(p.numel() for p in model.parameters())
    # the project's world-model optimiser (fused AdamW, weight decay on matrices only, SPEC 1)
    opt = make_optimizer(model, OptimConfig(lr=2e-4, weight_decay=0.05, grad_clip=3.0, decay_matrices_only=True))
    data = make_batch(layout, batch, blocks, net_kw["d_model"], device)
    tokens = layout.tokens_per_block
    micro, per_segment = auto_micro_batch(model, data) if args.micro_batch == 0 else (args.micro_batch, 0)
    micro = batch if micro < 0 else min(micro, batch)
    print(f"micro-batch {micro} of {batch}" + (f" (automatic: {per_segment / 2**20:.0f} MB of saved activations "
                                              f"per segment)" if per_segment else ""))
    print(f"{args.benchmark}: {n_params:,} parameters, batch {batch} x {blocks} blocks x {tokens} tokens, "
          f"{torch.get_num_threads()} threads, chunk {args.chunk_blocks} blocks, "
          f"activation checkpointing {'on' if args.checkpointing else 'off'}, device {device}")
    peak = peaks(device, args.peak_budget)
    print(f"matmul peak: {peak['fp32']:.0f} GFLOP/s fp32, {peak['bf16']:.0f} GFLOP/s bf16")
    seconds, memory = timed_precisions(
        args.precision, device, lambda bf16: time_steps(model, opt, data, args.steps, bf16=bf16, micro=micro))
    counts = instrument(lambda: one_step(model, opt, data, bf16=False, micro=micro), device)
    report(args, counts, seconds, memory, peak, device, n_params, {
        "benchmark": args.benchmark, "config": None, "batch": batch, "micro_batch": micro, "blocks": blocks,
        "tokens_per_block": tokens, "chunk_blocks": args.chunk_blocks, "activation_checkpointing": args.checkpointing,
        "resident_state_gb": round(state_bytes(model, optimizers=(opt,)) / 2**30, 3)},
        lambda: one_step(model, opt, data, bf16=args.precision != "fp32", micro=micro))


if __name__ == "__main__":
    main()
