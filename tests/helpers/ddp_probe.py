"""A callback for the multi-process tests: each rank writes what it holds at the end of fit."""

import hashlib
import json
from pathlib import Path

import lightning.pytorch as pl
import torch


class DDPProbe(pl.Callback):
    def __init__(self, out_dir: str):
        self.out_dir = out_dir

    def on_fit_end(self, trainer, pl_module):
        digest = hashlib.sha256()
        for name, p in sorted(pl_module.state_dict().items()):
            if torch.is_floating_point(p):
                digest.update(name.encode())
                digest.update(p.detach().cpu().contiguous().numpy().tobytes())
        dm = trainer.datamodule
        rs = pl_module.controller.net.return_scale
        info = {"rank": trainer.global_rank, "world_size": trainer.world_size, "params": digest.hexdigest(),
                "local_env_steps": dm.local_env_steps, "env_steps": dm.env_steps, "buffer": len(dm.buffer),
                "return_scale": rs.ranges[: int(rs.count)].tolist(), "first_obs": dm.buffer.data["obs/vector"][0].tolist()}
        Path(self.out_dir).mkdir(parents=True, exist_ok=True)
        (Path(self.out_dir) / f"probe_rank{trainer.global_rank}.json").write_text(json.dumps(info))
