"""What one epoch's checkpoint costs at the Atari shape: bytes written, seconds, RAM.

Builds the paper-size Atari agent (configs/atari.yaml: VQ-VAE, 10-layer d=256
world model, controller) with AdamW state for every parameter, and a replay
buffer of 100K synthetic 64x64x3 frames (the Atari-100K budget). Then it times
the save of one epoch (200 new steps) in each replay storage:

* ``memory``: the buffer lives in RAM and the checkpoint holds all of it (what
  every epoch's checkpoint cost before incremental replay);
* ``disk``: the default. The buffer's steps are append-only memory-mapped files,
  and the checkpoint holds the model, the optimisers and the small in-place
  fields; the save commits (msyncs) the epoch's new steps.

Each storage runs in its own process, so that the peak-RSS figures are its own.

    python benchmarks/checkpoint_cost.py [--frames 100000] [--epoch-steps 200] [--dir /tmp]

Prints one line per storage and, as the LAST line, one JSON object with
``bytes_written_per_epoch``, ``save_s`` and ``peak_rss_delta_gb`` (the ``disk``
figures), and the same for ``memory`` under ``before``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _status(key: str) -> int:
    """A /proc/self/status field in bytes (VmRSS, VmHWM)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(key + ":"):
            return int(line.split()[1]) * 1024
    raise KeyError(key)


def _write_bytes() -> int:
    for line in Path("/proc/self/io").read_text().splitlines():
        if line.startswith("write_bytes:"):
            return int(line.split()[1])
    return 0


def measure(storage: str, frames: int, epoch_steps: int, directory: Path) -> dict:
    import numpy as np
    import torch

    from simulus.checkpointing import atomic_torch_save
    from simulus.data.buffer import ReplayBuffer
    from simulus.visualize import build_agent

    _, agent, dm = build_agent(str(ROOT / "configs" / "atari.yaml"), "--data.env.id", "Breakout",
                               "--model.tokenizer.image.perceptual_weight", "0")
    optimizers = agent.configure_optimizers()
    for opt in optimizers:  # AdamW state (two moments per parameter), as after training
        for group in opt.param_groups:
            for p in group["params"]:
                p.grad = torch.zeros_like(p)
        opt.step()
    run = directory / f"run-{storage}"
    buffer = ReplayBuffer(dm.obs_spec, dm.action_spec, capacity=frames + epoch_steps,
                          storage=run / "replay" / "rank0" if storage == "disk" else None)
    rng = np.random.default_rng(0)
    frame = rng.integers(0, 256, (64, 64, 3), dtype=np.uint8)
    for t in range(frames):
        buffer.add({"image": np.roll(frame, t, axis=0)}, t % 4, 1.0, t % 500 == 499, False)

    def checkpoint() -> dict:
        return {"state_dict": agent.state_dict(), "optimizer_states": [o.state_dict() for o in optimizers],
                "ReplayDataModule": {"env_steps": len(buffer), "buffer": buffer.state_dict()}}

    path = run / "checkpoints" / "last.ckpt"
    atomic_torch_save(checkpoint(), path)  # the previous epoch's checkpoint: steps so far committed
    for t in range(epoch_steps):  # one epoch of new steps
        buffer.add({"image": np.roll(frame, -t, axis=1)}, t % 4, 0.0, False, False)
    rss, io0 = _status("VmRSS"), _write_bytes()
    Path("/proc/self/clear_refs").write_text("5")  # reset the peak-RSS mark
    t0 = time.perf_counter()
    new_step_bytes = buffer.commit()
    atomic_torch_save(checkpoint(), path)
    save_s = time.perf_counter() - t0
    peak, io1 = _status("VmHWM"), _write_bytes()
    model_bytes = sum(v.numel() * v.element_size() for v in agent.state_dict().values())
    return {"storage": storage, "bytes_written_per_epoch": path.stat().st_size + new_step_bytes,
            "checkpoint_file_bytes": path.stat().st_size, "new_step_bytes": new_step_bytes,
            "device_write_bytes": io1 - io0, "save_s": round(save_s, 3),
            "peak_rss_delta_gb": round((peak - rss) / 2**30, 3), "model_bytes": model_bytes,
            "frames": frames, "epoch_steps": epoch_steps}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--frames", type=int, default=100_000)
    p.add_argument("--epoch-steps", type=int, default=200)
    p.add_argument("--dir", default=None, help="where the synthetic runs are written (a temporary directory)")
    p.add_argument("--storage", choices=("memory", "disk"), help=argparse.SUPPRESS)  # one measurement, in-process
    args = p.parse_args()
    if args.storage:
        print(json.dumps(measure(args.storage, args.frames, args.epoch_steps, Path(args.dir))))
        return
    with tempfile.TemporaryDirectory(dir=args.dir) as tmp:
        out = {}
        for storage in ("memory", "disk"):
            proc = subprocess.run([sys.executable, __file__, "--storage", storage, "--frames", str(args.frames),
                                   "--epoch-steps", str(args.epoch_steps), "--dir", tmp],
                                  capture_output=True, text=True, env={**os.environ, "PYTHONWARNINGS": "ignore"})
            if proc.returncode:
                sys.stderr.write(proc.stderr)
                raise SystemExit(f"the {storage} measurement failed")
            out[storage] = json.loads(proc.stdout.strip().splitlines()[-1])
            r = out[storage]
            print(f"{storage:>6}: {r['bytes_written_per_epoch'] / 1e6:9.1f} MB written per epoch "
                  f"(checkpoint {r['checkpoint_file_bytes'] / 1e6:.1f} MB + new steps {r['new_step_bytes'] / 1e6:.1f}"
                  f" MB), save {r['save_s']:.2f} s, peak RSS +{r['peak_rss_delta_gb']:.2f} GB", flush=True)
    disk = out["disk"]
    print(json.dumps({"bytes_written_per_epoch": disk["bytes_written_per_epoch"], "save_s": disk["save_s"],
                      "peak_rss_delta_gb": disk["peak_rss_delta_gb"], "disk": disk, "before": out["memory"]}))


if __name__ == "__main__":
    main()
