"""Pictures of what the agent learned: reconstructions and world-model rollouts.

Used by :class:`ImageLoggingCallback` (TensorBoard) and the notebook
``notebooks/imagination.ipynb``. Everything works on image observations; the
rollout works for any modality (``decode`` gives the observation back).
"""

from __future__ import annotations

from pathlib import Path

import lightning.pytorch as pl
import numpy as np
import torch


def build_agent(config: str, *overrides: str):
    """``(cli, agent, datamodule)`` of a config without a trainer: the environment set up
    and the networks built (random weights), for inspection and benchmarks."""
    from .cli import SimulusCLI

    cli = SimulusCLI(args=["--config", _without_fit_arguments(config), "--trainer.logger", "false", *overrides],
                     run=False)
    agent, dm = cli.model, cli.datamodule  # the networks are built for the DataModule's env specs
    dm.setup()
    return cli, agent, dm


def _without_fit_arguments(config: str) -> str:
    """A run's saved ``config.yaml`` also holds ``fit``'s own arguments (``ckpt_path``,
    ``weights_only``), which a parser without a subcommand refuses: such a file is passed on
    as YAML text without them (jsonargparse reads ``--config`` as a path or as the text
    itself). Other configs pass as given."""
    import yaml

    path = Path(config)
    if not path.is_file():
        return config
    data = yaml.safe_load(path.read_text())
    fit_only = ("ckpt_path", "weights_only")
    if not isinstance(data, dict) or not any(k in data for k in fit_only):
        return config
    for key in fit_only:
        data.pop(key, None)
    return yaml.safe_dump(data, sort_keys=False)


def load_run(config: str, checkpoint: str, *overrides: str, with_state: bool = False):
    """The agent and replay DataModule of a checkpoint, ready for inspection:
    networks and replay buffer restored, in eval mode, on the CPU. ``with_state``: also the
    checkpoint's dict as read (its optimiser states, loops), for a probe that needs more of
    it without reading the file again (a live run may replace it in between)."""
    _, agent, dm = build_agent(config, *overrides)
    state = torch.load(checkpoint, map_location="cpu", weights_only=True)  # tensors and plain data only: a checkpoint cannot run code
    agent.load_state_dict(state["state_dict"])
    # the run directory is the checkpoint's (<run>/checkpoints/<file>): its replay steps are read there
    dm.inspect_state(state[type(dm).__qualname__], Path(checkpoint).resolve().parent.parent)
    agent.eval()
    return (agent, dm, state) if with_state else (agent, dm)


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
    world = agent.world_model.world  # the tokenizers and the world model
    wm = world.world_model
    was_training = wm.training
    wm.eval()
    try:
        obs = {k: v.to(agent.device) for k, v in obs.items()}
        tokens = world.encode(obs)
        act_tokens = world.action_tokens(actions.to(agent.device))
        T = act_tokens.shape[1]
        first = world.start(tokens, act_tokens, context, at=context - 1)
        steps = world.rollout(first, lambda t, _obs: act_tokens[:, context - 1 + t], T - context)
        predicted = [step.obs_tokens for step in steps]
        return world.decode({k: torch.stack([p[k] for p in predicted], 1) for k in tokens})
    finally:
        wm.train(was_training)


def text_image(text: str, height: int, width: int | None = None, color=(255, 255, 255)) -> torch.Tensor:
    """``text`` in Pillow's default font on black, (height, width, 3) float in [0, 1]
    (width: the text's own, plus a margin, when None)."""
    from PIL import Image, ImageDraw, ImageFont

    font = ImageFont.load_default()
    left, top, right, bottom = font.getbbox(text)
    width = right - left + 8 if width is None else width
    image = Image.new("RGB", (max(width, 1), height))
    ImageDraw.Draw(image).text((4, max((height - (bottom - top)) // 2 - top, 0)), text, fill=color, font=font)
    return torch.from_numpy(np.asarray(image).copy()).float() / 255.0


def frame_grid(rows: list[torch.Tensor], labels: list[str] | None = None, divider: int | None = None) -> torch.Tensor:
    """Rows of frames, each (N, H, W, 3) in [0, 1] or uint8, -> one image (3, rows*H, N*W).

    ``labels`` (one per row) adds a column on the left naming each row; ``divider`` draws
    a red line before column ``divider`` (where an open-loop rollout's real context ends)."""
    out = []
    for row in rows:
        row = row.float() / 255.0 if row.dtype == torch.uint8 else row.float()
        out.append(torch.cat(list(row.cpu()), dim=1))  # (H, N*W, 3)
    if divider is not None and 0 < divider < rows[0].shape[0]:
        x = divider * rows[0].shape[2]
        for line in out:
            line[:, x - 1: x + 1] = torch.tensor([1.0, 0.0, 0.0])
    if labels is not None:
        if len(labels) != len(rows):
            raise ValueError(f"frame_grid: {len(labels)} labels for {len(rows)} rows")
        from PIL import ImageFont

        font = ImageFont.load_default()
        width = max(font.getbbox(text)[2] for text in labels) + 8
        out = [torch.cat([text_image(text, line.shape[0], width), line], dim=1) for text, line in zip(labels, out)]
    return torch.cat(out, dim=0).permute(2, 0, 1).clamp(0, 1)


class ImageLoggingCallback(pl.Callback):
    """Every ``every_n_epochs``: TensorBoard images (at the env-step count) of real frames
    over their reconstructions, and real segments over the world model's open-loop
    prediction (real context frames, a red line, then decoded predicted frames), each row
    labelled. Draws its samples with its own generator and restores every RNG it touches,
    so training goes on as it would without it.

    Args:
      every_n_epochs: logging interval, in epochs (0: never).
      frames: real frames shown over their reconstructions.
      rollouts: real segments shown over the world model's open-loop predictions.
      rollout_steps: predicted steps per open-loop rollout, after the world model's context.
    """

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
        from .logger import env_step
        from .rng import capture_rng, restore_rng

        step = env_step(trainer)
        generator = torch.Generator().manual_seed(epoch)  # this callback's own draws, reproducible per epoch
        saved = capture_rng()  # the open-loop rollout samples with the global generator
        try:
            frames = dm.buffer.sample_frames(self.frames, generator=generator)["image"]
            experiment.add_image("tokenizer/reconstructions",
                                 frame_grid([frames, reconstruct(pl_module, frames)], labels=["real", "reconstructed"]),
                                 step)
            context = pl_module.world_model_cfg.context
            seg = dm.buffer.sample_segments(self.rollouts, context + self.rollout_steps, prioritized=False,
                                            generator=generator)
            predicted = open_loop_rollout(pl_module, seg["obs"], seg["actions"], context)["image"]
        finally:
            restore_rng(saved)
        rows, labels = [], []
        for b in range(self.rollouts):
            real = seg["obs"]["image"][b]
            rows += [real, torch.cat([real[:context].float() / 255.0, predicted[b].cpu()], 0)]
            labels += [f"real {b + 1}", f"imagined {b + 1}"]
        experiment.add_image("world_model/open_loop_rollout", frame_grid(rows, labels=labels, divider=context), step)
