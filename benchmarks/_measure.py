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
so they are counted, not timed. On a GPU only those whose input lives on the GPU count
(a CPU tensor's ``.item()``, such as a non-fused optimiser's step count, waits for nothing).

Live tensor bytes are the bytes of tensor storages the step creates and still
holds, tracked per storage; their peak excludes what existed before the step
(parameters, gradients and optimizer state, reported separately as
``resident_state_gb``). Peak RSS minus that figure is allocator slack and the
process's other memory.

On a GPU (``--device cuda``, :func:`add_device_argument`): every clock is read after
``torch.cuda.synchronize`` (:func:`clock`), the peaks are matmuls on that GPU (8192 x 8192;
"fp32" runs as TF32 there, as the steps do: :func:`resolve_device` allows TF32), peak GPU
memory is ``torch.cuda.max_memory_allocated`` over the timed steps, and a copy from the
GPU to the host (``d2h_copy``: ``.cpu()``, ``.numpy()`` of a CUDA tensor) counts as a host
sync beside the ops above. :func:`instrument` also runs the counted step under
``torch.cuda.set_sync_debug_mode("warn")`` and reports the synchronising CUDA calls it warns
about (``cuda_sync_warnings_per_step``): a second count from CUDA itself.

:func:`build_config`, :func:`fill_replay`, :func:`draw` and :func:`train_step` run a
config's real agent (``benchmarks/run_cost.py`` and the step benchmarks' ``--config``):
its modules at its sizes, batches drawn by the phase table from a replay filled with
real collected steps, one update as ``SimulusAgent.training_step`` runs it.
"""

from __future__ import annotations

import time
import warnings
import weakref
from pathlib import Path
from typing import Callable

import torch
from torch.utils import flop_counter
from torch.utils._python_dispatch import TorchDispatchMode

METADATA_ONLY = {"_unsafe_view", "lift_fresh"}  # alias their input, but are not flagged as views

SYNC_OPS = {"_local_scalar_dense", "nonzero", "nonzero_static", "masked_select", "unique", "_unique", "_unique2",
            "unique_consecutive", "unique_dim", "repeat_interleave", "bincount", "histc", "equal", "is_nonzero"}


def matmul_peak_gflops(dtype: torch.dtype, n: int = 4096, reps: int = 3, budget_s: float = 2.0,
                       device: torch.device | str = "cpu") -> float:
    """Best-of-``reps`` GFLOP/s of an ``n x n`` matmul in ``dtype`` on the CPU, or on a CUDA
    ``device`` (:func:`cuda_matmul_peak_gflops`).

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

    if torch.device(device).type == "cuda":
        return cuda_matmul_peak_gflops(dtype, torch.device(device))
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


def cuda_matmul_peak_gflops(dtype: torch.dtype, device: torch.device, n: int = 8192, reps: int = 10) -> float:
    """Best-of-``reps`` GFLOP/s of an ``n x n`` matmul on a GPU, each product timed between
    two ``torch.cuda.synchronize`` (fp32 runs as TF32 when :func:`resolve_device` allowed it)."""
    a, b = torch.randn(n, n, dtype=dtype, device=device), torch.randn(n, n, dtype=dtype, device=device)
    for _ in range(3):  # warm-up: cuBLAS handle, heuristics, clocks
        a @ b
    best = float("inf")
    for _ in range(reps):
        t0 = clock(device)
        a @ b
        best = min(best, clock(device) - t0)
    return 2 * n**3 / best / 1e9


# ------------------------------------------------------------------ devices
def add_device_argument(parser) -> None:
    """``--device {cpu,cuda}``: where the step runs (and where the matmul peak is timed)."""
    parser.add_argument("--device", choices=("cpu", "cuda"), default="cpu",
                        help="where to run and time the step (cuda: synchronised clocks, peak GPU memory)")
    parser.add_argument("--peak-budget", type=float, default=2.0, metavar="SECONDS",
                        help="CPU: the longest one timed matmul of the peak may take (default 2; a smaller budget "
                             "times a smaller product, quicker and lower: for tests, not for figures)")


def resolve_device(name: str) -> torch.device:
    """``name`` as a device; ``cuda`` without a GPU is refused (nothing measured on the CPU
    may be reported for a GPU). On CUDA, fp32 matmuls and convolutions run as TF32 (what
    ``torch.set_float32_matmul_precision('high')`` gives a training run)."""
    device = torch.device(name)
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise SystemExit("--device cuda: torch sees no CUDA device here (torch.cuda.is_available() is False); "
                             "run on a GPU machine or with --device cpu")
        torch.backends.cuda.matmul.allow_tf32 = True
        torch.backends.cudnn.allow_tf32 = True
        torch.set_float32_matmul_precision("high")
    return device


def synchronize(device: torch.device | str) -> None:
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize(device)


def clock(device: torch.device | str = "cpu") -> float:
    """``time.perf_counter()`` once the device has finished what was queued."""
    synchronize(device)
    return time.perf_counter()


def autocast(device: torch.device | str, bf16: bool):
    """bf16 autocast on ``device``'s type (a no-op context when ``bf16`` is false)."""
    return torch.autocast(torch.device(device).type, dtype=torch.bfloat16, enabled=bf16)


def reset_peak_memory(device: torch.device | str) -> None:
    if torch.device(device).type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)


def peak_memory_gb(device: torch.device | str) -> float | None:
    """``torch.cuda.max_memory_allocated`` since the last :func:`reset_peak_memory`, in GiB;
    ``None`` on the CPU (peak RSS is reported there)."""
    if torch.device(device).type != "cuda":
        return None
    return round(torch.cuda.max_memory_allocated(device) / 2**30, 3)


def device_facts(device: torch.device | str) -> dict:
    """The device fields of every step benchmark's JSON."""
    device = torch.device(device)
    facts = {"device": device.type, "device_name": None, "fp32_matmul": "fp32"}
    if device.type == "cuda":
        facts.update(device_name=torch.cuda.get_device_name(device), fp32_matmul="tf32", cuda=torch.version.cuda)
    return facts


class OpCounter(TorchDispatchMode):
    """Counts aten ops and host-sync ops, and tracks the peak of live tensor bytes."""

    def __init__(self, device: torch.device | str = "cpu"):
        super().__init__()
        self.cpu = torch.device(device).type == "cpu"  # on a GPU, a CPU tensor's .item() waits for nothing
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
        if (name in SYNC_OPS and (self.cpu or _on_device(args))) or (name in COPY_OPS and _to_host(args, out)):
            name = name if name in SYNC_OPS else "d2h_copy"
            self.sync_ops += 1
            self.sync_names[name] = self.sync_names.get(name, 0) + 1
        for t in out if isinstance(out, (tuple, list)) else (out,):
            if isinstance(t, torch.Tensor) and t.device.type != "meta":
                self._track(t)
        return out


COPY_OPS = {"_to_copy", "copy_", "_copy_from", "_copy_from_and_resize"}


def _on_device(args: tuple) -> bool:
    """The op's first tensor argument is on an accelerator (its value must come back from it)."""
    src = next((a for a in args if isinstance(a, torch.Tensor)), None)
    return src is not None and src.device.type not in ("cpu", "meta")


def _to_host(args: tuple, out) -> bool:
    """A copy from an accelerator to the CPU (``.cpu()``, ``.numpy()``, ``.tolist()`` of a CUDA
    tensor, ``cpu_tensor.copy_(cuda_tensor)``): the host waits for the device."""
    if not any(isinstance(a, torch.Tensor) and a.device.type not in ("cpu", "meta") for a in args):
        return False
    results = out if isinstance(out, (tuple, list)) else (out,)
    return any(isinstance(r, torch.Tensor) and r.device.type == "cpu" for r in results)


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


def instrument(step: Callable[[], object], device: torch.device | str = "cpu") -> dict:
    """Run ``step()`` once, counted: FLOPs, aten ops, host-sync ops, peak live tensor bytes;
    on CUDA also the synchronising calls ``torch.cuda.set_sync_debug_mode`` warns about."""
    ops = OpCounter(device)
    cuda = torch.device(device).type == "cuda"
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        if cuda:
            synchronize(device)
            torch.cuda.set_sync_debug_mode("warn")
        try:
            with ops:
                step()
        finally:
            if cuda:
                torch.cuda.set_sync_debug_mode("default")
    out = {"flops_per_step": ops.flops, "aten_ops_per_step": ops.ops, "kernel_ops_per_step": ops.ops - ops.view_ops,
           "sync_ops_per_step": ops.sync_ops, "sync_ops": ops.sync_names,
           "peak_live_tensor_gb": round(ops.peak / 2**30, 3)}
    out["cuda_sync_warnings_per_step"] = (sum("synchroniz" in str(w.message) for w in caught) if cuda else None)
    return out


def profile_top10(step: Callable[[], object], device: torch.device | str = "cpu", top: int = 10) -> list[dict]:
    """``torch.profiler`` over one ``step()``: the ``top`` ops by self device time (CUDA time
    on a GPU, CPU time on the CPU), each with its calls and milliseconds."""
    from torch.profiler import ProfilerActivity, profile

    cuda = torch.device(device).type == "cuda"
    activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if cuda else [])
    synchronize(device)
    with profile(activities=activities) as prof:
        step()
        synchronize(device)
    events = prof.key_averages()

    def self_time(e) -> float:  # microseconds
        if not cuda:
            return e.self_cpu_time_total
        return getattr(e, "self_device_time_total", None) or getattr(e, "self_cuda_time_total", 0.0)

    rows = sorted(events, key=self_time, reverse=True)[:top]
    return [{"op": e.key, "calls": e.count, "self_ms": round(self_time(e) / 1e3, 3)} for e in rows]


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


def timed_mean(step, steps: int, device) -> float:
    """Mean seconds of ``steps`` calls of ``step()`` after one warm-up, each between synchronised clocks."""
    times = []
    for i in range(steps + 1):
        t0 = clock(device)
        step()
        if i:  # the first step warms up
            times.append(clock(device) - t0)
    return sum(times) / len(times)


def timed_precisions(precision: str, device, time_one) -> tuple[dict, dict]:
    """``time_one(bf16) -> seconds`` per precision of ``--precision``, with the peak GPU memory of each."""
    seconds, memory = {}, {}
    for name in PRECISIONS[precision]:
        reset_peak_memory(device)
        seconds[name] = time_one(name == "bf16")
        memory[name] = peak_memory_gb(device)
        shown = f", peak GPU memory {memory[name]:.2f} GB" if memory[name] is not None else ""
        print(f"{'fp32' if name == 'fp32' else 'bf16 autocast'}: {seconds[name]:.3f} s/step{shown}")
    return seconds, memory


def memory_fields(memory: dict) -> dict:
    known = [v for v in memory.values() if v is not None]
    return {"peak_gpu_memory_gb": max(known) if known else None,
            **{f"{name}_peak_gpu_memory_gb": memory.get(name) for name in ("fp32", "bf16")}}


def rounded(seconds: float | None, digits: int = 3) -> float | None:
    """A time for the JSON: rounded, or ``None`` for a precision that was not timed."""
    return None if seconds is None else round(seconds, digits)


def percent(fraction: float | None) -> str:
    """An MFU for the readable lines: ``43.7%``, or ``not timed``."""
    return "not timed" if fraction is None else f"{fraction:.1%}"


def peaks(device: torch.device | str = "cpu", budget_s: float = 2.0) -> dict:
    """The fp32 (TF32 on CUDA) and bf16 matmul peaks, timed here, on ``device``."""
    return {"fp32": matmul_peak_gflops(torch.float32, budget_s=budget_s, device=device),
            "bf16": matmul_peak_gflops(torch.bfloat16, budget_s=budget_s, device=device)}


# ------------------------------------------------------- a config's real agent
ROOT = Path(__file__).resolve().parents[1]
DEFAULT_ENV = {"atari": "Breakout", "dmc": "walker-run", "craftax": "Craftax-Symbolic-v1"}


def add_config_arguments(parser, default: str | None = None) -> None:
    """``--config NAME`` (a shipped config's name, ``suite/cartpole``, or a YAML file), ``--env``
    and ``--collect``: the real agent of a config, its replay filled with collected steps.
    Unknown arguments (``--model.x y``) are passed on to the config as overrides."""
    parser.add_argument("--config", default=default,
                        help="a shipped config's name (tiny, atari, suite/cartpole, ...) or a YAML file: time "
                             "that config's modules, batch sizes and horizon (other --a.b c arguments override it)")
    parser.add_argument("--env", default=None, help="env id (default: the config's, or the benchmark's first task)")
    parser.add_argument("--collect", type=int, default=None,
                        help="real env steps collected with the acting policy before sampling batches")


def build_config(config: str, env_id: str | None = None, extra: list[str] | tuple = ()):
    """``(cli, agent, datamodule, stem)`` of a config at its real size (``simulus.visualize.build_agent``),
    replay in memory; an Atari config's perceptual loss off (its LPIPS weights may be absent)."""
    from simulus.cli import resolve_config
    from simulus.visualize import build_agent

    config = resolve_config(config)
    stem = Path(config).stem
    args = ["--data.replay_storage", "memory"]
    env_id = env_id or DEFAULT_ENV.get(stem)
    if env_id:
        args += ["--data.env.id", env_id]
    if "atari" in stem:
        args += ["--model.tokenizer.image.perceptual_weight", "0"]  # the LPIPS weights may be absent here
    cli, agent, dm = build_agent(config, *args, *extra)
    return cli, agent, dm, stem


def min_collect(agent) -> int:
    """Real steps a replay needs before every phase can draw its batches."""
    wm, im = agent.world_model_cfg, agent.imagination
    return max(64, 4 * max(wm.segment_blocks, im.burn_in + wm.context))


def fill_replay(agent, dm, steps: int, device: torch.device | str = "cpu"):
    """The agent on ``device``, connected to ``dm`` as in training (its replay, its acting
    policy), then ``steps`` real env steps collected. Returns (seconds per env step, finished)."""
    agent.to(device)
    agent.connect(dm)
    t0 = clock(device)
    finished = dm.collect(steps)
    return (clock(device) - t0) / steps, finished


def draw(dm, phase: str, batch_size: int, device: torch.device | str = "cpu") -> dict:
    """One batch of ``phase`` as the phase table draws it (``on_before_batch_transfer``), then
    moved to ``device`` as Lightning moves it."""
    from lightning.fabric.utilities.apply_func import move_data_to_device

    from simulus.schedule import PlanStep

    return move_data_to_device(dm.sample(PlanStep(phase, batch_size=batch_size)), torch.device(device))


def optimizers_of(agent) -> dict:
    """The agent's optimiser per active phase, as ``configure_optimizers`` makes them."""
    return dict(zip(agent.active_phases, agent.configure_optimizers()))


def timed_train_step(agent, dm, phase: str, batch_size: int, optimizers: dict, bf16: bool = False,
                     batch: dict | None = None) -> float:
    """Seconds of one :func:`train_step` of ``phase`` on the agent's device: on ``batch``, or on a
    batch of ``batch_size`` drawn (:func:`draw`) before the clock starts."""
    batch = batch if batch is not None else draw(dm, phase, batch_size, agent.device)  # outside the clock
    t0 = clock(agent.device)
    train_step(agent, phase, batch, optimizers, bf16)
    return clock(agent.device) - t0


def train_step(agent, phase: str, batch: dict, optimizers: dict, bf16: bool = False):
    """One training step of ``phase`` on ``batch``: ``SimulusAgent.training_step`` without
    Lightning (the cached image tokens, the loss and its gradients, micro-batched as in
    training, clipping, the optimiser step and the phase's after-step hook); under bf16
    autocast when ``bf16`` (as ``--trainer.precision bf16-mixed`` runs it). Returns the output."""
    from simulus.phases import PHASES

    row, module = PHASES[phase], getattr(agent, phase)
    opt = optimizers[phase]
    with autocast(agent.device, bf16):
        agent.add_cached_tokens(row, batch)
        opt.zero_grad(set_to_none=True)
        out = module.backward_step(batch, lambda loss: loss.backward())
    torch.nn.utils.clip_grad_norm_([p for g in opt.param_groups for p in g["params"]], module.optim.grad_clip)
    opt.step()
    if row.after_step is not None:
        row.after_step(agent, batch, out)
    return out

