"""What the step benchmarks measure besides seconds: the fraction of the machine a step uses.

* :func:`matmul_peak_gflops`: the machine's achievable peak, a 4096 x 4096 matmul
  in fp32 and in bf16 (smaller where a dtype has no matrix units and one product
  would take seconds), measured in the benchmark's own process right before its step;
* :func:`instrument`: one step run under :class:`OpCounter`: FLOPs of the forward and
  backward (``torch.utils.flop_counter``'s per-op formulas, the ones FlopCounterMode
  uses, without its module tracker, which fails on no-grad calls inside a graded
  step), aten ops, host-sync ops, and the peak of live tensor bytes the step allocates;
* :func:`mfu`: FLOPs / time / peak.

Of the aten ops, the views (``view``, ``t``, ``permute``, ``expand``, ``select``,
``detach``, ... and ``_unsafe_view``: an output that aliases an input) change only
tensor metadata and launch no kernel on a GPU; ``kernel_ops_per_step`` counts the
others, the ones that compute or copy.

A host-sync op is one whose result the host must wait for: a value read back
(``aten._local_scalar_dense``, behind ``.item()`` / ``bool(tensor)``) or an op whose
output shape depends on the data (``nonzero`` and its users). On a GPU each of them
stops the host until the device has caught up; on the CPU they cost nothing extra,
so they are counted, not timed.

Live tensor bytes are the bytes of tensor storages the step creates and still
holds, tracked per storage; their peak excludes what existed before the step
(parameters, gradients and optimizer state, reported separately as
``resident_state_gb``). Peak RSS minus that figure is allocator slack and the
process's other memory.
"""

from __future__ import annotations

import time
import weakref
from typing import Callable

import torch
from torch.utils import flop_counter
from torch.utils._python_dispatch import TorchDispatchMode

METADATA_ONLY = {"_unsafe_view", "lift_fresh"}  # alias their input, but are not flagged as views

SYNC_OPS = {"_local_scalar_dense", "nonzero", "nonzero_static", "masked_select", "unique", "_unique", "_unique2",
            "unique_consecutive", "unique_dim", "repeat_interleave", "bincount", "histc", "equal", "is_nonzero"}


def matmul_peak_gflops(dtype: torch.dtype, n: int = 4096, reps: int = 3, budget_s: float = 2.0) -> float:
    """Best-of-``reps`` GFLOP/s of an ``n x n`` matmul in ``dtype`` on the CPU.

    On a CPU without matrix units for ``dtype`` (bf16 on an AVX2-only machine runs
    emulated, some 80x slower than fp32) one 4096 product can take a minute, so ``n`` is
    halved until a product is estimated to take at most ``budget_s``. The estimate comes
    from a probe product that grows from 256 to 1024 while a doubled probe is estimated
    to take at most ``budget_s / 4``. A dtype whose probe stops below 1024 (emulated) is
    measured at the probe's size, 256 or 512, in about a second; a fast one is probed at
    1024 and measured at the largest ``n`` within ``budget_s``, as before. Another size
    reads another rate (on an AVX2 CPU emulated bf16 reads 1.35 GFLOP/s at 512 and 0.95 at
    1024), so compare peaks measured at the same ``n``."""

    def timed(a, b) -> float:
        t0 = time.perf_counter()
        a @ b
        return time.perf_counter() - t0

    small = 256
    while True:
        a, b = torch.randn(small, small, dtype=dtype), torch.randn(small, small, dtype=dtype)
        a @ b  # warm-up
        small_s = timed(a, b)
        if small >= 1024 or small_s * 8 > budget_s / 4:
            break
        small *= 2
    if small < 1024:  # emulated: measured at the probe's size
        n = small
    while n > small and small_s * (n / small) ** 3 > budget_s:
        n //= 2
    if n != small:
        a, b = torch.randn(n, n, dtype=dtype), torch.randn(n, n, dtype=dtype)
        a @ b  # warm-up
    best = small_s if n == small else float("inf")
    for _ in range(reps):
        best = min(best, timed(a, b))
    return 2 * n**3 / best / 1e9


class OpCounter(TorchDispatchMode):
    """Counts aten ops and host-sync ops, and tracks the peak of live tensor bytes."""

    def __init__(self):
        super().__init__()
        self.ops = 0
        self.view_ops = 0
        self.flops = 0
        self.sync_ops = 0
        self.sync_names: dict[str, int] = {}
        self.live = 0
        self.peak = 0
        self._refs: dict[int, list] = {}  # storage data_ptr -> [tensor refs, nbytes]

    def _release(self, key: int) -> None:
        entry = self._refs.get(key)
        if entry is None:
            return
        entry[0] -= 1
        if entry[0] == 0:
            self.live -= entry[1]
            del self._refs[key]

    def _track(self, t: torch.Tensor) -> None:
        storage = t.untyped_storage()
        key, nbytes = storage.data_ptr(), storage.nbytes()
        if not nbytes:
            return
        entry = self._refs.get(key)
        if entry is None:
            self._refs[key] = entry = [0, nbytes]
            self.live += nbytes
            self.peak = max(self.peak, self.live)
        entry[0] += 1
        weakref.finalize(t, self._release, key)

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        out = func(*args, **kwargs)
        self.ops += 1
        name = func.__name__.split(".")[0]
        if func.is_view or name in METADATA_ONLY:
            self.view_ops += 1
        count = flop_counter.flop_registry.get(func._overloadpacket)
        if count is not None:
            self.flops += int(count(*args, **kwargs, out_val=out))
        if name in SYNC_OPS:
            self.sync_ops += 1
            self.sync_names[name] = self.sync_names.get(name, 0) + 1
        for t in out if isinstance(out, (tuple, list)) else (out,):
            if isinstance(t, torch.Tensor) and t.device.type != "meta":
                self._track(t)
        return out


def state_bytes(*modules: torch.nn.Module, optimizers: tuple = ()) -> int:
    """Bytes of parameters, gradients and optimizer state."""
    total = 0
    for module in modules:
        for p in module.parameters():
            total += p.numel() * p.element_size()
            if p.grad is not None:
                total += p.grad.numel() * p.grad.element_size()
    for opt in optimizers:
        for state in opt.state.values():
            total += sum(v.numel() * v.element_size() for v in state.values() if torch.is_tensor(v))
    return total


def instrument(step: Callable[[], object]) -> dict:
    """Run ``step()`` once, counted: FLOPs, aten ops, host-sync ops, peak live tensor bytes."""
    ops = OpCounter()
    with ops:
        step()
    return {"flops_per_step": ops.flops, "aten_ops_per_step": ops.ops, "kernel_ops_per_step": ops.ops - ops.view_ops,
            "sync_ops_per_step": ops.sync_ops, "sync_ops": ops.sync_names,
            "peak_live_tensor_gb": round(ops.peak / 2**30, 3)}


def mfu(flops: int, seconds: float, peak_gflops: float) -> float:
    return round(flops / seconds / (peak_gflops * 1e9), 4)


def machine_fraction(counts: dict, fp32_s: float | None, bf16_s: float | None, peaks: dict) -> dict:
    """The JSON fields every step benchmark reports beside its seconds; a precision that
    was not timed (``--precision``) gets ``None``."""
    out = {**counts, **{f"matmul_peak_{k}_gflops": round(v, 1) for k, v in peaks.items()}}
    for name, seconds in (("fp32", fp32_s), ("bf16", bf16_s)):
        out[f"mfu_{name}"] = None if seconds is None else mfu(counts["flops_per_step"], seconds, peaks[name])
    return out


PRECISIONS = {"both": ("fp32", "bf16"), "fp32": ("fp32",), "bf16": ("bf16",)}


def add_precision_argument(parser) -> None:
    """``--precision {both,fp32,bf16}``: which precisions a step benchmark times. On a CPU
    without bf16 matrix units (AVX2 only) bf16 runs emulated, tens of times slower than fp32,
    and a paper-size bf16 step can take many minutes: time fp32 alone there."""
    parser.add_argument("--precision", choices=sorted(PRECISIONS), default="both",
                        help="precisions to time (default both; fp32 on a CPU that emulates bf16)")


def rounded(seconds: float | None, digits: int = 3) -> float | None:
    """A time for the JSON: rounded, or ``None`` for a precision that was not timed."""
    return None if seconds is None else round(seconds, digits)


def percent(fraction: float | None) -> str:
    """An MFU for the readable lines: ``43.7%``, or ``not timed``."""
    return "not timed" if fraction is None else f"{fraction:.1%}"


def peaks() -> dict:
    return {"fp32": matmul_peak_gflops(torch.float32), "bf16": matmul_peak_gflops(torch.bfloat16)}
