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
"""

from __future__ import annotations

import argparse
import contextlib
import json
import platform
import resource
import sys
import time

import torch
from _measure import PRECISIONS, add_precision_argument, instrument, machine_fraction, peaks, percent

from simulus.nn.perceptual import LPIPS
from simulus.nn.tokenizers.image import ImageTokenizer, ImageTokenizerConfig


def _peak_rss_gb() -> float:
    kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB on Linux, bytes on macOS
    scale = 1.0 if sys.platform == "darwin" else 1024.0
    return kb * scale / 1024**3


def time_variant(
    batch: int, steps: int, perceptual: bool, bf16: bool, fused: bool = True, seed: int = 0, counted: dict | None = None
) -> tuple[float, list[float], float]:
    """Seconds per step (mean over ``steps`` after one warm-up), per-step times, last loss;
    ``counted`` (a dict) receives the instrumented counts of one more step."""
    torch.manual_seed(seed)
    cfg = ImageTokenizerConfig(perceptual_weight=1.0 if perceptual else 0.0, fused_upsample=fused)
    model = ImageTokenizer(cfg, perceptual=LPIPS.random_init(seed) if perceptual else None)
    model.train()
    params = model.trainable_parameters()
    opt = torch.optim.AdamW(params, lr=1e-4, betas=(0.9, 0.999), weight_decay=0.01)
    frames = torch.randint(0, 256, (batch, cfg.image_size, cfg.image_size, 3), dtype=torch.uint8)

    def step() -> float:
        ctx = torch.autocast("cpu", dtype=torch.bfloat16) if bf16 else contextlib.nullcontext()
        opt.zero_grad(set_to_none=True)
        with ctx:
            out = model.loss(frames)
        out.loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 10.0)
        opt.step()
        return float(out.loss.detach())

    step()  # warm-up: allocator, oneDNN primitive caches, optimizer state
    if counted is not None:
        counted.update(instrument(step))
    times = []
    loss = float("nan")
    for _ in range(steps):
        t0 = time.perf_counter()
        loss = step()
        times.append(time.perf_counter() - t0)
    return sum(times) / len(times), times, loss


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--batch", type=int, default=128, help="frames per step (default 128)")
    parser.add_argument("--steps", type=int, default=3, help="timed steps per variant after one warm-up (default 3)")
    parser.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's choice)")
    parser.add_argument("--skip-perceptual", action="store_true", help="only time the variants without LPIPS")
    parser.add_argument(
        "--unfused",
        action="store_true",
        help="run the decoder's upsample + conv literally instead of as one folded transposed conv",
    )
    add_precision_argument(parser)
    args = parser.parse_args(argv)
    if args.threads is not None:
        torch.set_num_threads(args.threads)

    print(
        f"tokenizer step benchmark: batch {args.batch}, {args.steps} timed steps, "
        f"{torch.get_num_threads()} threads, torch {torch.__version__}, {platform.processor() or platform.machine()}, "
        f"{'literal' if args.unfused else 'fused'} upsample conv"
    )
    result: dict[str, object] = {}
    peak = peaks()
    print(f"  matmul peak: {peak['fp32']:.0f} GFLOP/s fp32, {peak['bf16']:.0f} GFLOP/s bf16")
    counted: dict = {}
    timed = PRECISIONS[args.precision]
    variants = [(p, False, p == "bf16") for p in timed]
    if not args.skip_perceptual:
        variants += [(f"{p}_perceptual", True, p == "bf16") for p in timed]
    for name, perceptual, bf16 in variants:
        mean, times, loss = time_variant(args.batch, args.steps, perceptual, bf16, fused=not args.unfused,
                                         counted=counted if name == timed[0] else None)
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
    )
    print(f"  peak RSS {result['peak_rss_gb']} GB")
    print(json.dumps(result))


if __name__ == "__main__":
    main()
