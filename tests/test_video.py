"""Videos (issue 14, part 5): evaluation episodes and imagined rollouts in TensorBoard and
as files, ``simulus test --video DIR``, no disturbance of training, the ``video`` extra."""

import logging
import sys

import numpy as np
import pytest
import torch

from helpers.tiny import fit_into, run_tiny

from simulus.cli import expand_video_args

VIDEO = "simulus.evaluation.video.VideoCallback"
BREAKOUT = ["--data.env.id", "Breakout"]

iio = pytest.importorskip("imageio.v3", reason="needs the video extra: pip install 'simulus[video]'")
pytest.importorskip("imageio_ffmpeg", reason="needs the video extra: pip install 'simulus[video]'")


def _images(run_dir) -> dict:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    ea = EventAccumulator(str(run_dir), size_guidance={"images": 0})
    ea.Reload()
    return {tag: ea.Images(tag) for tag in ea.Tags()["images"]}


def _metrics(cli) -> dict:
    return {k: float(v) for k, v in cli.trainer.callback_metrics.items() if "/" in k}


@pytest.fixture(scope="module")
def breakout_runs(tmp_path_factory):
    """Two tiny Breakout runs, one with a video every epoch, one without."""
    root = tmp_path_factory.mktemp("video")
    with_video = fit_into(root / "with", *BREAKOUT, f"--trainer.callbacks+={VIDEO}", "--trainer.callbacks.every_n_epochs=1",
                      "--trainer.callbacks.max_steps=20", "--trainer.callbacks.imagined_steps=4",
                      f"--trainer.callbacks.dir={root / 'videos'}")
    without = fit_into(root / "without", *BREAKOUT)
    return root, with_video, without


def test_videos_of_episodes_and_imagined_rollouts_in_tensorboard_and_files(breakout_runs):
    root, cli, _ = breakout_runs
    images = _images(root / "with")
    for tag in ("video/episode", "video/imagined"):
        assert [e.step for e in images[tag]] == [40, 80], tag  # at the env-step count
    # TensorBoard's are GIFs (Pillow merges identical consecutive frames: at most one per step)
    gif = iio.imread(images["video/episode"][0].encoded_image_string, extension=".gif", index=None)
    assert 2 <= gif.shape[0] <= 21 and gif.shape[1:3] == (128, 128)  # the 64x64 observations, enlarged twice
    imagined_gif = iio.imread(images["video/imagined"][0].encoded_image_string, extension=".gif", index=None)
    assert imagined_gif.shape[1:3] == (14 + 128, 2 * 128 + 2)  # real | imagined side by side, labels above
    names = sorted(p.name for p in (root / "videos").iterdir())
    assert names == ["epoch0001_episode.mp4", "epoch0001_imagined.mp4", "epoch0002_episode.mp4",
                     "epoch0002_imagined.mp4"]
    episode = iio.imread(root / "videos" / "epoch0001_episode.mp4", plugin="FFMPEG", index=None)
    assert episode.shape == (21, 128, 128, 3)  # every step of the 20-step cap, and where it left the game
    assert np.abs(episode[0].astype(int) - gif[0, ..., :3].astype(int)).mean() < 12  # the same frame (lossy codecs)
    imagined = iio.imread(root / "videos" / "epoch0001_imagined.mp4", plugin="FFMPEG", index=None).astype(int)
    assert imagined.shape == (6, 14 + 128, 2 * 128 + 2, 3)  # context (2) + 4 imagined steps
    # the context is the real frame on both sides, then the world model's own frames
    left, right = imagined[:, 14:, :128], imagined[:, 14:, 130:]
    assert np.abs(left[0] - right[0]).mean() < 8 and np.abs(left[-1] - right[-1]).mean() > 8
    assert np.abs(left - episode[:6]).mean() < 8  # the left side is the episode


def test_the_video_callback_leaves_training_as_it_would_be_without_it(breakout_runs):
    """It plays, samples actions and imagines between epochs: every RNG it touches is
    restored, so the runs with and without it compute the same losses, returns and weights
    (and so resume alike: tests/test_exact_resume.py)."""
    _, with_video, without = breakout_runs
    assert _metrics(with_video) == _metrics(without)
    assert with_video.datamodule.buffer.data["action"][:80].tolist() == without.datamodule.buffer.data["action"][:80].tolist()
    for (name, x), (_, y) in zip(with_video.model.state_dict().items(), without.model.state_dict().items()):
        torch.testing.assert_close(x, y, rtol=0, atol=0, msg=name)


def test_simulus_test_video_dir_writes_episode_videos(breakout_runs, tmp_path):
    root, _, _ = breakout_runs
    ckpt = root / "without" / "checkpoints" / "last.ckpt"
    out = tmp_path / "test-videos"
    run_tiny("test", tmp_path / "run", *BREAKOUT, "--ckpt_path", str(ckpt), "--video", str(out),
             "--trainer.callbacks.max_steps=15", "--trainer.callbacks.imagined_steps=3")
    assert sorted(p.name for p in out.iterdir()) == ["test_episode.mp4", "test_imagined.mp4"]
    frames = iio.imread(out / "test_episode.mp4", plugin="FFMPEG", index=None)
    assert 2 <= frames.shape[0] <= 16 and frames.shape[1:] == (128, 128, 3)
    assert iio.imread(out / "test_imagined.mp4", plugin="FFMPEG", index=None).shape[0] == 5
    assert {"video/test_episode", "video/test_imagined"} <= set(_images(tmp_path / "run"))


def test_rendered_frames_and_envs_without_frames(tmp_path, caplog):
    """A vector env's video is its ``render()``; an env that renders nothing is skipped with
    one message, and the run goes on."""
    cli = fit_into(tmp_path / "cartpole", "--trainer.max_epochs", "1", f"--trainer.callbacks+={VIDEO}",
               "--trainer.callbacks.every_n_epochs=1", "--trainer.callbacks.max_steps=5", "--trainer.callbacks.scale=1",
               "--trainer.callbacks.format=gif", f"--trainer.callbacks.dir={tmp_path / 'v'}")
    assert [p.name for p in (tmp_path / "v").iterdir()] == ["epoch0001_episode.gif"]  # no imagination without images
    frames = iio.imread(tmp_path / "v" / "epoch0001_episode.gif", index=None)
    assert 2 <= frames.shape[0] <= 6 and frames.shape[1:3] == (400, 600)  # CartPole's rgb_array frames
    assert "video/episode" in _images(tmp_path / "cartpole")
    assert cli.trainer.current_epoch == 1
    with caplog.at_level(logging.INFO):
        cli = fit_into(tmp_path / "smoke", "--data.env.id", "simulus/MultiModalSmoke-v0", f"--trainer.callbacks+={VIDEO}",
                   "--trainer.callbacks.every_n_epochs=1", f"--trainer.callbacks.dir={tmp_path / 'none'}")
    said = [r.getMessage() for r in caplog.records if "no videos of" in r.getMessage()]
    assert len(said) == 1 and "simulus/MultiModalSmoke-v0" in said[0] and "render_mode" in said[0]
    assert cli.trainer.current_epoch == 2 and not (tmp_path / "none").exists()


def test_missing_encoder_names_the_video_extra(monkeypatch):
    from simulus.evaluation.video import VideoCallback

    VideoCallback(dir="videos")  # installed: fine
    monkeypatch.setitem(sys.modules, "imageio_ffmpeg", None)
    with pytest.raises(ImportError, match=r"mp4 videos need imageio-ffmpeg: pip install 'simulus\[video\]'"):
        VideoCallback(dir="videos")
    VideoCallback(dir="videos", format="gif")  # GIFs need imageio only
    VideoCallback()  # TensorBoard only: GIFs
    monkeypatch.setitem(sys.modules, "imageio", None)
    monkeypatch.setitem(sys.modules, "imageio.v3", None)
    with pytest.raises(ImportError, match=r"videos need imageio .*pip install 'simulus\[video\]'"):
        VideoCallback()
    with pytest.raises(ValueError, match="format must be one of mp4, gif"):
        VideoCallback(format="avi")


def test_video_flag_expands_to_the_callback_after_the_config():
    add = [f"--trainer.callbacks+={VIDEO}", "--trainer.callbacks.dir=out"]
    assert expand_video_args(["test", "--config", "a.yaml", "--video", "out", "--trainer.callbacks.fps=5"]) == [
        "test", "--config", "a.yaml", *add, "--trainer.callbacks.fps=5"]
    # a config named after --video would replace the callback list: the callback goes behind it
    assert expand_video_args(["test", "--video=out", "--config", "a.yaml", "--ckpt_path", "x"]) == [
        "test", "--config", "a.yaml", *add, "--ckpt_path", "x"]
    assert expand_video_args(["fit", "--config", "a.yaml"]) == ["fit", "--config", "a.yaml"]
    with pytest.raises(ValueError, match="--video needs a directory"):
        expand_video_args(["test", "--video", "--ckpt_path", "x"])
    with pytest.raises(ValueError, match="--video is given twice"):
        expand_video_args(["test", "--video", "a", "--video", "b"])
