"""Run ``simulus fit`` in this process with a ``kill -9`` armed at one moment (kill tests).

    python killer.py MOMENT ARG -- <simulus fit arguments>

MOMENT is where the process SIGKILLs itself (or, with ``--group``, its whole
process group: every DDP rank):

* ``collect N``: when the replay buffer is about to store its N-th step;
* ``wm_step N``: inside the N-th world-model training step (after the forward pass);
* ``ckpt_write N``: halfway through writing the N-th checkpoint file (the temporary file);
* ``after_shards N``: under DDP, after every rank wrote its replay shard for the N-th
  checkpoint and before rank 0 writes the checkpoint itself.
"""

import os
import signal
import sys


def die(group: bool) -> None:
    sys.stdout.flush()
    sys.stderr.flush()
    if group:
        os.killpg(os.getpgid(0), signal.SIGKILL)
    os.kill(os.getpid(), signal.SIGKILL)


def arm(moment: str, n: int, group: bool) -> None:
    if moment == "collect":
        from simulus.data.buffer import ReplayBuffer

        add = ReplayBuffer.add

        def add_then_maybe_die(self, *args, **kwargs):
            if self.size + 1 == n:
                die(group)
            return add(self, *args, **kwargs)

        ReplayBuffer.add = add_then_maybe_die
    elif moment == "wm_step":
        from simulus.modules.world_model import WorldModelModule

        compute = WorldModelModule.backward_step  # the loss and its gradients, before the optimiser step
        calls = [0]

        def compute_then_maybe_die(self, *args, **kwargs):
            out = compute(self, *args, **kwargs)
            calls[0] += 1
            if calls[0] == n:
                die(group)
            return out

        WorldModelModule.backward_step = compute_then_maybe_die
    elif moment == "ckpt_write":
        import torch

        from simulus import checkpointing

        save = torch.save
        calls = [0]

        def half_save(obj, f, *args, **kwargs):
            if hasattr(f, "write") and checkpointing.TMP_MARK in getattr(f, "name", ""):
                calls[0] += 1
                if calls[0] == n:
                    save(obj, f, *args, **kwargs)
                    f.flush()
                    f.truncate(f.tell() // 2)  # half of it on disk
                    die(group)
            return save(obj, f, *args, **kwargs)

        torch.save = half_save
    elif moment == "after_shards":
        from simulus.checkpointing import AtomicCheckpointIO

        write = AtomicCheckpointIO.save_checkpoint
        calls = [0]

        def maybe_die_then_write(self, checkpoint, path, *args, **kwargs):
            calls[0] += 1
            if calls[0] == n:  # rank 0: every rank's shard is on disk (the state was gathered)
                die(group)
            return write(self, checkpoint, path, *args, **kwargs)

        AtomicCheckpointIO.save_checkpoint = maybe_die_then_write
    else:
        raise SystemExit(f"unknown moment {moment!r}")


if __name__ == "__main__":
    args = sys.argv[1:]
    group = args[0] == "--group"
    if group:
        args = args[1:]
    moment, n, sep, fit_args = args[0], int(args[1]), args[2], args[3:]
    assert sep == "--"
    arm(moment, n, group)
    from simulus.cli import main

    main(fit_args)
