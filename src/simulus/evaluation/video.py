"""Videos of the agent: evaluation episodes in the real environment, and the world
model's open-loop imagination beside the real frames.

:class:`VideoCallback` plays its own test-time episodes with the acting policy (the
evaluation's temperature, no exploration), every ``every_n_epochs`` during ``fit`` and
once at the end of ``simulus test`` / ``validate``, and

- logs them to TensorBoard as animated images (``video/episode``, ``video/imagined``;
  ``video/test_*`` under ``simulus test``), at the env-step count: the GIF summary that
  ``SummaryWriter.add_video`` writes, encoded here with imageio (no moviepy);
- writes them to ``dir`` when it is set (``simulus test ... --video DIR``): one file per
  episode, mp4 through imageio-ffmpeg (``format: gif`` writes GIFs).

Frames are the observation when it is an image (Atari, ``data.env.pixels``), else the
environment's ``render()`` in ``rgb_array`` mode where it has one; otherwise the callback
says once that it has no frames and does nothing. The imagined video takes the episode's
first ``world_model.context`` real observations, then lets the world model predict the
next ``imagined_steps`` from the episode's own actions, open loop; it needs image
observations.

Encoding needs the ``video`` extra (``pip install 'simulus[video]'``: imageio,
imageio-ffmpeg); without it the callback stops the run before anything trains, naming
the extra. The callback never disturbs training: every RNG it touches is restored and
its episodes have their own seeds, so a run with it trains, and resumes, as one without.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import lightning.pytorch as pl
import numpy as np
import torch
from lightning.pytorch.utilities import rank_zero_info

from ..logger import stage_time

EXTRA = "pip install 'simulus[video]'"
FORMATS = ("mp4", "gif")


def require_encoder(mp4: bool = True):
    """imageio's v3 API (and imageio-ffmpeg for mp4), or an ImportError naming the extra."""
    try:
        import imageio.v3 as iio
    except ImportError as err:
        raise ImportError(f"videos need imageio (and imageio-ffmpeg for mp4): {EXTRA}") from err
    if mp4:
        try:
            import imageio_ffmpeg  # noqa: F401
        except ImportError as err:
            raise ImportError(f"mp4 videos need imageio-ffmpeg: {EXTRA} (or the callback's format: gif)") from err
    return iio


def encode_gif(frames: np.ndarray, fps: float) -> bytes:
    """(T, H, W, 3) uint8 -> an animated GIF that loops."""
    return require_encoder(mp4=False).imwrite("<bytes>", frames, extension=".gif", duration=1000.0 / fps, loop=0)


def _free(path: Path) -> Path:
    """``path``, or ``path`` with ``-1``, ``-2``, ... before its suffix: a video never replaces another."""
    n, candidate = 0, path
    while candidate.exists():
        n += 1
        candidate = path.with_name(f"{path.stem}-{n}{path.suffix}")
    return candidate


def write_video(path: str | Path, frames: np.ndarray, fps: float) -> Path:
    """Write (T, H, W, 3) uint8 frames to ``path`` (``.mp4``: H.264 through imageio-ffmpeg;
    ``.gif``); returns the path written (another name when ``path`` exists)."""
    path = _free(Path(path))
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix == ".gif":
        path.write_bytes(encode_gif(frames, fps))
        return path
    iio = require_encoder(mp4=True)
    frames = np.pad(frames, ((0, 0), (0, frames.shape[1] % 2), (0, frames.shape[2] % 2), (0, 0)))  # yuv420p: even sizes
    iio.imwrite(path, frames, plugin="FFMPEG", fps=fps, codec="libx264", macro_block_size=1, pixelformat="yuv420p")
    return path


def add_video_summary(experiment, tag: str, frames: np.ndarray, step: int, fps: float) -> None:
    """An animated image in TensorBoard's Images tab: what ``SummaryWriter.add_video`` writes."""
    from tensorboard.compat.proto.summary_pb2 import Summary

    _, h, w, c = frames.shape
    image = Summary.Image(height=h, width=w, colorspace=c, encoded_image_string=encode_gif(frames, fps))
    experiment._get_file_writer().add_summary(Summary(value=[Summary.Value(tag=tag, image=image)]), step)


def upscale(frames: np.ndarray, scale: int) -> np.ndarray:
    """Nearest-neighbour enlargement by an integer factor (Atari's 64x64 frames are small)."""
    return frames if scale <= 1 else frames.repeat(scale, axis=1).repeat(scale, axis=2)


def auto_scale(height: int, target: int = 128) -> int:
    return max(1, -(-target // height))


@dataclasses.dataclass
class Episode:
    """One played episode: its frames (T, H, W, 3) uint8, the first observations and actions
    (for the imagined rollout), its raw return and length."""

    frames: np.ndarray
    observations: list[dict]
    actions: list
    episode_return: float
    length: int


class FrameSource:
    """How frames come out of this run's environment: the image observation, or ``render()``
    in ``rgb_array`` mode (an env built with ``render_mode="rgb_array"``)."""

    def __init__(self, dm):
        self.dm = dm
        self.render = "image" not in dm.obs_spec

    def make_env(self, seed: int):
        from ..envs.registry import make_env

        if not self.render:
            return self.dm.make_env(train=False, seed=seed)
        cfg = self.dm.env_cfg
        cfg = dataclasses.replace(cfg, kwargs={**dict(cfg.kwargs or {}), "render_mode": "rgb_array"})
        return make_env(cfg, train=False, seed=seed)

    def frame(self, env, obs) -> np.ndarray:
        if not self.render:
            return np.array(obs["image"], dtype=np.uint8)
        frame = env.render()
        if not isinstance(frame, np.ndarray) or frame.ndim != 3 or frame.shape[-1] != 3:
            raise ValueError(f"render() returned {type(frame).__name__}"
                             + (f" of shape {frame.shape}" if isinstance(frame, np.ndarray) else "")
                             + ", not an (H, W, 3) frame")
        return np.array(frame, dtype=np.uint8)

    def problem(self, seed: int) -> str | None:
        """Why this env gives no frames (None when it does): one reset and one frame."""
        if not self.render:
            return None
        try:
            env = self.make_env(seed)
            try:
                obs, _ = env.reset(seed=seed)
                self.frame(env, obs)
            finally:
                env.close()
        except Exception as err:  # any maker or renderer failure: the run goes on without videos
            return f"{type(err).__name__}: {err}"
        return None


def play_episode(agent, source: FrameSource, seed: int, temperature: float, max_steps: int, keep: int,
                 should_stop=None) -> Episode:
    """One test-time episode with the acting policy (no exploration), its frames, and its
    first ``keep`` observations and actions. Uses the global torch generator (action
    sampling): the caller saves and restores it (:class:`VideoCallback` does)."""
    env = source.make_env(seed)
    was_training = agent.training
    agent.eval()
    policy = agent.policy(temperature=temperature, epsilon=0.0, seed=seed)
    frames, observations, actions, total = [], [], [], 0.0
    try:
        obs, _ = env.reset(seed=seed)
        policy.reset()
        for _ in range(max_steps):
            if should_stop is not None and should_stop():
                from lightning.pytorch.utilities.exceptions import SIGTERMException

                from ..entry import SIGTERM_EXIT

                raise SIGTERMException(SIGTERM_EXIT)
            frames.append(source.frame(env, obs))
            action = policy.act(obs)
            if len(observations) < keep:
                observations.append({k: np.array(v) for k, v in obs.items()})
                actions.append(np.array(action))
            obs, reward, terminated, truncated, info = env.step(action)
            total += float(info.get("raw_reward", reward))
            if terminated or truncated:
                break
        frames.append(source.frame(env, obs))  # where the episode (or the cap) left it
    finally:
        agent.train(was_training)
        env.close()
    return Episode(np.stack(frames), observations, actions, total, len(frames) - 1)


def _label(frame: np.ndarray, text: str) -> np.ndarray:
    """``frame`` with a black strip above it naming it."""
    from ..visualize import text_image

    strip = (text_image(text, 14, frame.shape[1]).numpy() * 255).astype(np.uint8)
    return np.concatenate([strip, frame], 0)


@torch.no_grad()
def imagined_frames(agent, episode: Episode, context: int, scale: int = 1) -> np.ndarray | None:
    """Side by side, per step: the real frame and the world model's (the first ``context``
    steps are real on both sides, then open-loop prediction from the real actions), each
    labelled; None when the episode is shorter than ``context + 1`` steps."""
    from ..visualize import open_loop_rollout

    T = len(episode.observations)
    if T <= context:
        return None
    obs = {k: torch.as_tensor(np.stack([np.asarray(o[k]) for o in episode.observations]))[None]
           for k in episode.observations[0]}
    actions = torch.as_tensor(np.stack([np.asarray(a) for a in episode.actions]))[None]
    was_training = agent.training
    agent.eval()
    try:
        predicted = open_loop_rollout(agent, obs, actions, context)["image"][0]  # (T - context, H, W, 3) in [0, 1]
    finally:
        agent.train(was_training)
    predicted = (predicted.clamp(0, 1) * 255).round().to(torch.uint8).cpu().numpy()
    real = upscale(obs["image"][0].numpy().astype(np.uint8), scale)
    predicted = upscale(predicted, scale)
    out = []
    for t in range(T):
        right = _label(real[t], "context (real)") if t < context else _label(predicted[t - context],
                                                                              f"imagined +{t - context + 1}")
        gap = np.full((right.shape[0], 2, 3), 255, np.uint8)
        out.append(np.concatenate([_label(real[t], "real"), gap, right], 1))
    return np.stack(out)


class VideoCallback(pl.Callback):
    """Videos of evaluation episodes and of imagined rollouts (see the module's docstring).

    Args:
      every_n_epochs: during ``fit``, every this many epochs (0: never; ``simulus test`` and
        ``validate`` always make theirs).
      episodes: episodes per video round.
      fps: frames per second of the videos.
      dir: where to write video files (None: TensorBoard only). ``--video DIR`` sets it.
      format: ``mp4`` (imageio-ffmpeg) or ``gif``, for the files in ``dir``.
      max_steps: frames per episode at most (an Atari game can last 27,000 steps).
      temperature: action temperature (the evaluation's: 0.5).
      imagined_steps: world-model steps of the imagined video (0: none).
      scale: integer enlargement of the frames (0: enough for 128 pixels high).
      tensorboard: log the videos to the run's TensorBoard logger.
    """

    def __init__(self, every_n_epochs: int = 10, episodes: int = 1, fps: float = 15.0, dir: str | None = None,
                 format: str = "mp4", max_steps: int = 1000, temperature: float = 0.5, imagined_steps: int = 32,
                 scale: int = 0, tensorboard: bool = True):
        if format not in FORMATS:
            raise ValueError(f"VideoCallback format must be one of {', '.join(FORMATS)}, not {format!r}")
        if episodes < 1 or max_steps < 1 or fps <= 0:
            raise ValueError(f"VideoCallback needs episodes >= 1, max_steps >= 1 and fps > 0 (got episodes={episodes}, "
                             f"max_steps={max_steps}, fps={fps})")
        require_encoder(mp4=dir is not None and format == "mp4")  # fail before anything trains
        self.every_n_epochs = every_n_epochs
        self.episodes = episodes
        self.fps = fps
        self.dir = dir
        self.format = format
        self.max_steps = max_steps
        self.temperature = temperature
        self.imagined_steps = imagined_steps
        self.scale = scale
        self.tensorboard = tensorboard
        self.written: list[Path] = []
        self._no_frames: str | None = None  # why this run's env gives no frames ("" when it does; None: not probed)

    # ----------------------------------------------------------------- hooks
    def on_train_epoch_end(self, trainer, pl_module) -> None:
        epoch = trainer.current_epoch + 1
        if self.every_n_epochs and epoch % self.every_n_epochs == 0 and not trainer.sanity_checking:
            started = time.perf_counter()
            self.record(trainer, pl_module, prefix="video/", name=f"epoch{epoch:04d}", seed_offset=epoch)
            stage_time(trainer, "video", time.perf_counter() - started)

    def on_test_epoch_end(self, trainer, pl_module) -> None:
        self.record(trainer, pl_module, prefix="video/test_", name="test", seed_offset=-2)

    def on_validation_epoch_end(self, trainer, pl_module) -> None:
        if trainer.state.fn == "validate":
            self.record(trainer, pl_module, prefix="video/validate_", name="validate", seed_offset=-3)

    # --------------------------------------------------------------- videos
    def record(self, trainer, pl_module, prefix: str, name: str, seed_offset: int) -> list[Path]:
        """Play ``episodes`` episodes, log and write their videos; returns the files written.
        Every RNG is as it was afterwards."""
        from ..rng import capture_rng, restore_rng

        if not trainer.is_global_zero:
            return []
        dm = trainer.datamodule
        experiment = getattr(trainer.logger, "experiment", None) if self.tensorboard else None
        if experiment is not None and not hasattr(experiment, "_get_file_writer"):
            experiment = None
        if experiment is None and self.dir is None:
            return []
        saved = capture_rng()
        try:
            return self._record(trainer, pl_module, prefix, name, seed_offset, experiment)
        finally:
            restore_rng(saved)

    def _record(self, trainer, pl_module, prefix, name, seed_offset, experiment) -> list[Path]:
        from ..logger import env_step

        dm = trainer.datamodule
        source = FrameSource(dm)
        if self._no_frames is None:
            problem = source.problem(2_000_003 * (dm.seed + 1))
            self._no_frames = problem or ""
            if problem:
                rank_zero_info(f"VideoCallback: no videos of {dm.env_cfg.id}: its observations are no images and it "
                               f"renders no rgb_array frames ({problem})")
        if self._no_frames:
            return []
        context = pl_module.world_model_cfg.context
        imagine = self.imagined_steps > 0 and "image" in dm.obs_spec
        keep = context + self.imagined_steps if imagine else 0
        step = env_step(trainer)
        written = []
        for i in range(self.episodes):
            seed = 2_000_003 * (dm.seed + 1) + 7_919 * seed_offset + i
            # the policy's action samples: this video's own (the caller restores the RNGs)
            torch.default_generator.manual_seed(seed)
            if pl_module.device.type == "cuda":
                torch.cuda.manual_seed(seed)
            episode = play_episode(pl_module, source, seed, self.temperature, self.max_steps, keep,
                                   should_stop=dm.should_stop)
            scale = self.scale or auto_scale(episode.frames.shape[1])
            tag = "episode" if self.episodes == 1 else f"episode_{i + 1}"
            videos = {tag: upscale(episode.frames, scale)}
            if imagine and i == 0:
                frames = imagined_frames(pl_module, episode, context, scale)
                if frames is not None:
                    videos["imagined"] = frames
            for what, frames in videos.items():
                if experiment is not None:
                    add_video_summary(experiment, prefix + what, frames, step, self.fps)
                if self.dir is not None:
                    written.append(write_video(Path(self.dir) / f"{name}_{what}.{self.format}", frames, self.fps))
        if written:
            rank_zero_info(f"VideoCallback: wrote {', '.join(str(p) for p in written)}")
        self.written += written
        return written
