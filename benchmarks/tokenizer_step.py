"""Time one image-tokenizer training step on CPU.

One step = forward + loss, backward, AdamW step (lr 1e-4, weight decay 0.01,
gradient clipping at 10, as configured for Atari) on a batch of random uint8
64x64x3 frames. Four variants: without / with the perceptual (LPIPS) loss, each
in fp32 and under ``torch.autocast('cpu', dtype=torch.bfloat16)``. The LPIPS
network is randomly initialised (its cost does not depend on its weights).

Usage::

    python benchmarks/tokenizer_step.py --batch 128 --steps 3 --threads 2

Prints one human-readable line per variant and, as the last line, a JSON object
with ``fp32_s_per_step``, ``bf16_s_per_step``, ``fp32_perceptual_s_per_step``,
``bf16_perceptual_s_per_step`` (seconds, mean over the timed steps after one
warm-up step), the matching ``*_min_s_per_step`` (fastest step: less sensitive
to other processes on a shared machine), ``peak_rss_gb`` and the settings used,
plus the fraction of the machine the step without LPIPS uses (``_measure.py``):
``flops_per_step``, ``matmul_peak_fp32_gflops`` / ``matmul_peak_bf16_gflops``,
``mfu_fp32`` / ``mfu_bf16``, ``aten_ops_per_step`` (``kernel_ops_per_step`` of them not views), ``sync_ops_per_step`` and
``peak_live_tensor_gb``. ``--precision fp32`` times fp32 only (a CPU without bf16
units emulates bf16 tens of times slower); what is not timed is ``null``.

    python benchmarks/tokenizer_step.py --config suite/cartpole_pixels   # a config's real tokenizer step
    python benchmarks/tokenizer_step.py --config atari --device cuda

``--config NAME`` (a shipped config's name or a YAML file; further ``--a.b c`` arguments
override it) times that config's real tokenizer update as ``simulus fit`` runs it: its
tokenizer (``simulus.visualize.build_agent``; an Atari config's perceptual loss off, as
``run_cost.py`` has it), its frame batch (``model.schedule.tokenizer.batch_size``) drawn by
the phase table from a replay filled with ``--collect`` real steps, clipping, AdamW and the
after-step hook (``_measure.train_step``). A config without an image observation trains no
tokenizer: it says so and prints ``{"skipped": true, ...}`` (exit 0).

``--device cuda`` runs it on the GPU (synchronised clocks, matmul peaks on that GPU with fp32
as TF32, ``peak_gpu_memory_gb``, device-to-host copies counted as host syncs).
``--profile`` adds ``profile_top10``.
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import sys

import torch
from _measure import (PRECISIONS, add_config_arguments, add_device_argument, add_precision_argument, autocast, build_config,
                      clock, device_facts, draw, fill_replay, instrument, machine_fraction, memory_fields, min_collect,
                      optimizers_of, peak_memory_gb, peaks, percent, profile_top10, reset_peak_memory, resolve_device,
                      timed_train_step)

from simulus.nn.perceptual import LPIPS
from simulus.nn.tokenizers.image import ImageTokenizer, ImageTokenizerConfig


def _peak_rss_gb() -> float:
    kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB on Linux, bytes on macOS
    scale = 1.0 if sys.platform == "darwin" else 1024.0
    return kb * scale / 1024**3


def time_variant(
    batch: int, steps: int, perceptual: bool, bf16: bool, fused: bool = True, seed: int = 0, counted: dict | None = None,
    device: torch.device | str = "cpu", memory: dict | None = None, profiled: list | None = None,
) -> tuple[float, list[float], float]:
    """Seconds per step (mean over ``steps`` after one warm-up), per-step times, last loss;
    ``counted`` (a dict) receives the instrumented counts of one more step, ``memory["gb"]``
    the peak GPU memory of the timed steps, ``profiled`` (a list) the step itself."""
    torch.manual_seed(seed)
    cfg = ImageTokenizerConfig(perceptual_weight=1.0 if perceptual else 0.0, fused_upsample=fused)
    model = ImageTokenizer(cfg, perceptual=LPIPS.random_init(seed) if perceptual else None).to(device)
    model.train()
    params = model.trainable_parameters()
    opt = torch.optim.AdamW(params, lr=1e-4, betas=(0.9, 0.999), weight_decay=0.01)
    frames = torch.randint(0, 256, (batch, cfg.image_size, cfg.image_size, 3), dtype=torch.uint8).to(device)
    losses = []

    def step() -> None:  # the loss is read after the clock (reading it is a host sync)
        opt.zero_grad(set_to_none=True)
        with autocast(device, bf16):
            out = model.loss(frames)
        out.loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 10.0)
        opt.step()
        losses.append(out.loss.detach())

    step()  # warm-up: allocator, oneDNN primitive caches, optimizer state
    if counted is not None:
        counted.update(instrument(step, device))
    if profiled is not None:
        profiled.append(step)
    times = []
    reset_peak_memory(device)
    for _ in range(steps):
        t0 = clock(device)
        step()
        times.append(clock(device) - t0)
    if memory is not None:
        memory["gb"] = peak_memory_gb(device)
    return sum(times) / len(times), times, float(losses[-1])


def config_main(args, extra: list[str]) -> None:
    """``--config``: the config's real tokenizer update on frames of its own replay, or a
    skipped JSON when the config has no image observation."""
    device = resolve_device(args.device)
    cli, agent, dm, stem = build_config(args.config, args.env, extra)
    if "image" not in agent.obs_spec:
        reason = (f"{stem} ({dm.env_cfg.id}) has no image observation (modalities: "
                  f"{', '.join(agent.obs_spec.kinds)}): it trains no tokenizer, so there is no tokenizer step to time")
        print(f"skipped: {reason}")
        print(json.dumps({"benchmark": "tokenizer_step", "config": stem, "env": dm.env_cfg.id, "skipped": True,
                          "reason": reason, **device_facts(device)}))
        return
    torch.manual_seed(0)
    batch = args.batch or agent.schedule.tokenizer.batch_size
    collect = args.collect or min_collect(agent)
    collect_s, _ = fill_replay(agent, dm, collect, device)
    optimizers = optimizers_of(agent)
    net = agent.tokenizer.net
    n_params = sum(q.numel() for q in net.parameters() if q.requires_grad)
    print(f"{stem} ({dm.env_cfg.id}): tokenizer {n_params:,} trainable parameters, batch {batch} frames; replay of "
          f"{collect} real steps ({collect_s * 1e3:.1f} ms an env step), {torch.get_num_threads()} threads, device {device}")
    peak = peaks(device, args.peak_budget)
    print(f"  matmul peak: {peak['fp32']:.0f} GFLOP/s fp32, {peak['bf16']:.0f} GFLOP/s bf16")

    def one(bf16: bool, data: dict | None = None) -> float:
        return timed_train_step(agent, dm, "tokenizer", batch, optimizers, bf16, data)

    result: dict[str, object] = {}
    memory = {}
    for name in PRECISIONS[args.precision]:
        one(name == "bf16")  # warm-up
        reset_peak_memory(device)
        times = [one(name == "bf16") for _ in range(args.steps)]
        memory[name] = peak_memory_gb(device)
        result[f"{name}_s_per_step"] = round(sum(times) / len(times), 4)
        result[f"{name}_min_s_per_step"] = round(min(times), 4)
        print(f"  {name:16s} {result[f'{name}_s_per_step']:7.3f} s/step", flush=True)
    data = draw(dm, "tokenizer", batch, device)
    counted = instrument(lambda: one(False, data), device)
    for name in ("fp32", "bf16"):
        result.setdefault(f"{name}_s_per_step", None)
    result.update(machine_fraction(counted, result.get("fp32_s_per_step"), result.get("bf16_s_per_step"), peak))
    perceptual = getattr(net, "image", None) is not None and float(net.image.config.perceptual_weight) > 0
    print(f"  {counted['flops_per_step'] / 1e9:.1f} GFLOP/step: MFU {percent(result['mfu_fp32'])} fp32, "
          f"{percent(result['mfu_bf16'])} bf16; {counted['aten_ops_per_step']:,} aten ops ("
          f"{counted['kernel_ops_per_step']:,} not views), {counted['sync_ops_per_step']} host syncs {counted['sync_ops']}")
    result.update(benchmark="tokenizer_step", config=stem, env=dm.env_cfg.id, skipped=False, batch=batch,
                  steps=args.steps, perceptual=perceptual, collected_steps=collect, parameters=n_params,
                  peak_rss_gb=round(_peak_rss_gb(), 3), threads=torch.get_num_threads(), torch=torch.__version__,
                  **device_facts(device), **memory_fields(memory))
    if args.profile:
        result["profile_top10"] = profile_top10(lambda: one(args.precision != "fp32", data), device)
    print(json.dumps(result))


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--batch", type=int, default=None,
                        help="frames per step (default 128; with --config the config's tokenizer batch)")
    parser.add_argument("--steps", type=int, default=3, help="timed steps per variant after one warm-up (default 3)")
    parser.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's choice)")
    parser.add_argument("--skip-perceptual", action="store_true", help="only time the variants without LPIPS")
    parser.add_argument(
        "--unfused",
        action="store_true",
        help="run the decoder's upsample + conv literally instead of as one folded transposed conv",
    )
    parser.add_argument("--profile", action="store_true", help="add profile_top10: torch.profiler's top ops of one step")
    add_precision_argument(parser)
    add_device_argument(parser)
    add_config_arguments(parser)
    args, extra = parser.parse_known_args(argv)
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    if args.config:
        return config_main(args, extra)
    if extra:
        parser.error(f"unrecognized arguments: {' '.join(extra)} (config overrides need --config)")
    device = resolve_device(args.device)
    args.batch = args.batch or 128

    print(
        f"tokenizer step benchmark: batch {args.batch}, {args.steps} timed steps, "
        f"{torch.get_num_threads()} threads, torch {torch.__version__}, {platform.processor() or platform.machine()}, "
        f"{'literal' if args.unfused else 'fused'} upsample conv, device {device}"
    )
    result: dict[str, object] = {}
    peak = peaks(device, args.peak_budget)
    print(f"  matmul peak: {peak['fp32']:.0f} GFLOP/s fp32, {peak['bf16']:.0f} GFLOP/s bf16")
    counted: dict = {}
    timed = PRECISIONS[args.precision]
    variants = [(p, False, p == "bf16") for p in timed]
    if not args.skip_perceptual:
        variants += [(f"{p}_perceptual", True, p == "bf16") for p in timed]
    memory, profiled = {}, []
    for name, perceptual, bf16 in variants:
        used: dict = {}
        mean, times, loss = time_variant(args.batch, args.steps, perceptual, bf16, fused=not args.unfused,
                                         counted=counted if name == timed[0] else None, device=device, memory=used,
                                         profiled=profiled if name == timed[-1] else None)
        memory[name] = used.get("gb")
        result[f"{name}_s_per_step"] = round(mean, 4)
        result[f"{name}_min_s_per_step"] = round(min(times), 4)
        shown = ", ".join(f"{t:.2f}" for t in times)
        print(f"  {name:16s} {mean:7.3f} s/step  (steps: {shown}; loss {loss:.4f})", flush=True)
    for name in ("fp32", "bf16", "fp32_perceptual", "bf16_perceptual"):
        result.setdefault(f"{name}_s_per_step", None)  # not timed (--precision, --skip-perceptual)
    result.update(machine_fraction(counted, result.get("fp32_s_per_step"), result.get("bf16_s_per_step"), peak))
    print(f"  {counted['flops_per_step'] / 1e9:.1f} GFLOP/step: MFU {percent(result['mfu_fp32'])} fp32, "
          f"{percent(result['mfu_bf16'])} bf16; {counted['aten_ops_per_step']:,} aten ops ("
          f"{counted['kernel_ops_per_step']:,} not views), "
          f"{counted['sync_ops_per_step']} host syncs; live tensors peak {counted['peak_live_tensor_gb']:.2f} GB")
    result.update(
        peak_rss_gb=round(_peak_rss_gb(), 3),
        batch=args.batch,
        steps=args.steps,
        threads=torch.get_num_threads(),
        fused_upsample=not args.unfused,
        torch=torch.__version__,
        benchmark="tokenizer_step",
        config=None,
        skipped=False,
        **device_facts(device),
        **memory_fields({k: memory.get(k) for k in ("fp32", "bf16")}),
    )
    if args.profile:
        result["profile_top10"] = profile_top10(profiled[0], device)
    print(f"  peak RSS {result['peak_rss_gb']} GB")
    print(json.dumps(result))


if __name__ == "__main__":
    main()
