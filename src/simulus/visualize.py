"""Pictures of what the agent learned: reconstructions and world-model rollouts.

Used by :class:`ImageLoggingCallback` (TensorBoard) and the notebook
``notebooks/imagination.ipynb``. Everything works on image observations; the
rollout works for any modality (``decode`` gives the observation back).
"""

from __future__ import annotations

from pathlib import Path

import lightning.pytorch as pl
import torch


def load_run(config: str, checkpoint: str, *overrides: str):
    """The agent and replay DataModule of a checkpoint, ready for inspection:
    networks and replay buffer restored, in eval mode, on the CPU."""
    from .cli import SimulusCLI

    cli = SimulusCLI(args=["--config", config, "--trainer.logger", "false", *overrides], run=False)
    agent, dm = cli.model, cli.datamodule
    dm.setup()
    agent.build(dm.obs_spec, dm.action_spec)
    state = torch.load(checkpoint, map_location="cpu", weights_only=True)  # tensors and plain data only: a checkpoint cannot run code
    agent.load_state_dict(state["state_dict"])
    # the run directory is the checkpoint's (<run>/checkpoints/<file>): its replay steps are read there
    dm.inspect_state(state[type(dm).__qualname__], Path(checkpoint).resolve().parent.parent)
    agent.eval()
    return agent, dm


@torch.no_grad()
def reconstruct(agent, frames: torch.Tensor) -> torch.Tensor:
    """Frames (N, H, W, 3) uint8 -> their tokenizer reconstructions (N, H, W, 3) in [0, 1]."""
    tok = agent.tokenizer.net.image
    return tok.decode(tok.encode(frames.to(agent.device)))


@torch.no_grad()
def open_loop_rollout(agent, obs: dict[str, torch.Tensor], actions: torch.Tensor, context: int) -> dict[str, torch.Tensor]:
    """World-model prediction of a real segment from its first ``context`` steps and
    the real actions: obs (B, T, ...) and actions (B, T, ...) as stored in the buffer.

    Returns the decoded observations of steps ``context .. T-1`` (B, T - context, ...):
    the world model sees real observations only in the context and its own
    predictions afterwards."""
    tokenizer, wm, act_tok = agent.tokenizer.net, agent.world_model.net, agent.action_tokenizer
    was_training = wm.training
    wm.eval()
    try:
        obs = {k: v.to(agent.device) for k, v in obs.items()}
        actions = actions.to(agent.device)
        tokens = tokenizer.encode(obs)
        act_tokens = act_tok.encode(actions)
        codebook = tokenizer.codebook()
        T = actions.shape[1]
        states, pos = None, 0
        if context > 1:
            states, pos = wm.observe(None, 0, {k: v[:, : context - 1] for k, v in tokens.items()},
                                     act_tokens[:, : context - 1], codebook)
        current = {k: v[:, context - 1] for k, v in tokens.items()}
        predicted = []
        for t in range(context - 1, T - 1):
            states, pos, current, _, _, _ = wm.step(states, pos, current, act_tokens[:, t], codebook)
            predicted.append(current)
        stacked = {k: torch.stack([p[k] for p in predicted], 1) for k in tokens}
        return tokenizer.decode(stacked)
    finally:
        wm.train(was_training)


def frame_grid(rows: list[torch.Tensor]) -> torch.Tensor:
    """Rows of frames, each (N, H, W, 3) in [0, 1] or uint8, -> one image (3, rows*H, N*W)."""
    out = []
    for row in rows:
        row = row.float() / 255.0 if row.dtype == torch.uint8 else row.float()
        out.append(torch.cat(list(row.cpu()), dim=1))  # (H, N*W, 3)
    return torch.cat(out, dim=0).permute(2, 0, 1).clamp(0, 1)


class ImageLoggingCallback(pl.Callback):
    """Every ``every_n_epochs``: TensorBoard images of real frames over their
    reconstructions, and real segments over the world model's open-loop
    prediction (real context frames, then decoded predicted frames)."""

    def __init__(self, every_n_epochs: int = 10, frames: int = 8, rollouts: int = 2, rollout_steps: int = 10):
        self.every_n_epochs = every_n_epochs
        self.frames = frames
        self.rollouts = rollouts
        self.rollout_steps = rollout_steps

    def on_train_epoch_end(self, trainer, pl_module) -> None:
        epoch = trainer.current_epoch + 1
        dm = trainer.datamodule
        if (not self.every_n_epochs or epoch % self.every_n_epochs or "image" not in dm.obs_spec
                or not trainer.is_global_zero or len(dm.buffer) == 0):
            return
        experiment = getattr(trainer.logger, "experiment", None)
        if experiment is None or not hasattr(experiment, "add_image"):
            return
        frames = dm.buffer.sample_frames(self.frames)["image"]
        experiment.add_image("tokenizer/reconstructions", frame_grid([frames, reconstruct(pl_module, frames)]),
                             trainer.global_step)
        context = pl_module.world_model_cfg.context
        seg = dm.buffer.sample_segments(self.rollouts, context + self.rollout_steps, prioritized=False)
        predicted = open_loop_rollout(pl_module, seg["obs"], seg["actions"], context)["image"]
        rows = []
        for b in range(self.rollouts):
            real = seg["obs"]["image"][b]
            rows.append(real)
            rows.append(torch.cat([real[:context].float() / 255.0, predicted[b].cpu()], 0))
        experiment.add_image("world_model/open_loop_rollout", frame_grid(rows), trainer.global_step)
