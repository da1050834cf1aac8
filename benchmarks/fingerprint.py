"""Behaviour fingerprint of the training code, for refactors that must change nothing.

    python benchmarks/fingerprint.py before.json     # on the code before the change
    python benchmarks/fingerprint.py after.json      # after it
    cmp before.json after.json && echo SAME

Runs 3-epoch tiny fits (``configs/tiny.yaml``, dropout 0.1) on CartPole (vector),
Breakout (image), walker-run (continuous actions) and the multi-modal smoke env
(vector + categorical + grid), and writes per env every logged epoch metric, a
SHA-256 of all weights and a SHA-256 of the replay priorities. Two runs of the same
code give the same file byte for byte on one machine; extra arguments after the
output path name other env ids.
"""

from __future__ import annotations

import hashlib
import json
import sys
import tempfile
from pathlib import Path

from simulus.cli import SimulusCLI

TINY = str(Path(__file__).resolve().parents[1] / "configs" / "tiny.yaml")
ENVS = ["CartPole-v1", "Breakout", "walker-run", "simulus/MultiModalSmoke-v0"]


def fingerprint(env_id: str) -> dict:
    with tempfile.TemporaryDirectory() as root:
        cli = SimulusCLI(args=["fit", "--config", TINY, "--trainer.default_root_dir", root, "--data.env.id", env_id,
                               "--trainer.max_epochs", "3", "--model.schedule.collection_epochs", "4",
                               "--model.world_model.retnet.dropout", "0.1"])
        weights = hashlib.sha256()
        for name, value in cli.model.state_dict().items():
            weights.update(name.encode())
            weights.update(value.detach().cpu().contiguous().numpy().tobytes())
        buffer = cli.datamodule.buffer
        return {"metrics": {k: float(v) for k, v in cli.trainer.callback_metrics.items() if "/" in k},
                "weights": weights.hexdigest(),
                "priority": hashlib.sha256(buffer.data["priority"][: buffer.size].tobytes()).hexdigest()}


def main() -> None:
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    out = {}
    for env_id in sys.argv[2:] or ENVS:
        out[env_id] = fingerprint(env_id)
        print(env_id, out[env_id]["weights"][:12], out[env_id]["priority"][:12], flush=True)
    Path(sys.argv[1]).write_text(json.dumps(out, indent=1, sort_keys=True))


if __name__ == "__main__":
    main()
