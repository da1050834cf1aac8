"""Reconstructions and open-loop rollouts from a checkpoint (the notebook's and
TensorBoard's code path), on a tiny Atari run."""

import json

import pytest
import torch

from helpers.tiny import ROOT, TINY, fit_into

from simulus.visualize import frame_grid, load_run, open_loop_rollout, reconstruct


def test_checkpoint_reconstructions_and_open_loop_rollout(tmp_path):
    fit_into(tmp_path, "--data.env.id", "Breakout", "--trainer.callbacks+=simulus.visualize.ImageLoggingCallback",
             "--trainer.callbacks.every_n_epochs=1", "--trainer.callbacks.rollout_steps=3")
    agent, dm = load_run(TINY, str(tmp_path / "checkpoints" / "last.ckpt"), "--data.env.id", "Breakout")
    assert len(dm.buffer) == 80 and not agent.training
    frames = dm.buffer.sample_frames(3)["image"]
    rec = reconstruct(agent, frames)
    assert rec.shape == (3, 64, 64, 3) and 0 <= rec.min() and rec.max() <= 1
    seg = dm.buffer.sample_segments(2, 5, prioritized=False)
    pred = open_loop_rollout(agent, seg["obs"], seg["actions"], context=2)["image"]
    assert pred.shape == (2, 3, 64, 64, 3)
    assert frame_grid([frames, rec]).shape == (3, 128, 192)
    # the TensorBoard images were written
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    ea = EventAccumulator(str(next(tmp_path.glob("events*"))), size_guidance={"images": 0})
    ea.Reload()
    assert {"tokenizer/reconstructions", "world_model/open_loop_rollout"} <= set(ea.Tags()["images"])
    recon = ea.Images("tokenizer/reconstructions")
    assert [e.step for e in recon] == [40, 80]  # at the env-step count
    # labelled rows: a label column left of the 8 frames (2 rows); 2 rollouts x (real, imagined) of 2 + 3 frames
    assert recon[0].height == 128 and recon[0].width > 8 * 64
    rollout = ea.Images("world_model/open_loop_rollout")[0]
    assert rollout.height == 4 * 64 and rollout.width > 5 * 64


def test_frame_grid_labels_rows_and_marks_the_end_of_the_context():
    frames = torch.zeros(3, 8, 8, 3, dtype=torch.uint8)
    plain = frame_grid([frames, frames])
    assert plain.shape == (3, 16, 24) and plain.max() == 0
    grid = frame_grid([frames, frames], labels=["real", "imagined"], divider=1)
    label = grid.shape[2] - 24
    assert grid.shape[:2] == (3, 16) and label > 20  # a column wide enough for "imagined"
    assert grid[:, :, :label].max() > 0.5  # the labels' text
    assert (grid[:, :, label + 7] == torch.tensor([1.0, 0, 0])[:, None]).all()  # the red line before column 1
    assert grid[:, :, label + 9:].max() == 0
    with pytest.raises(ValueError, match="2 labels for 1 rows"):
        frame_grid([frames], labels=["a", "b"])


def test_image_callback_leaves_every_generator_as_it_was(tmp_path):
    """The images' samples come from the callback's own draws: the buffer's sampler and
    the global RNGs are where they were, so training goes on as without the callback."""
    from types import SimpleNamespace

    from simulus.rng import capture_rng
    from simulus.visualize import ImageLoggingCallback

    fit_into(tmp_path, "--data.env.id", "Breakout", "--trainer.max_epochs", "1")
    agent, dm = load_run(TINY, str(tmp_path / "checkpoints" / "last.ckpt"), "--data.env.id", "Breakout")
    images = []
    experiment = SimpleNamespace(add_image=lambda tag, image, step: images.append((tag, tuple(image.shape), step)))
    trainer = SimpleNamespace(current_epoch=0, datamodule=dm, is_global_zero=True, global_step=6,
                              logger=SimpleNamespace(experiment=experiment))
    buffer_state, rng = dm.buffer.generator.get_state(), capture_rng()
    ImageLoggingCallback(every_n_epochs=1, frames=2, rollouts=1, rollout_steps=2).on_train_epoch_end(trainer, agent)
    assert [(tag, step) for tag, _, step in images] == [("tokenizer/reconstructions", 40),
                                                        ("world_model/open_loop_rollout", 40)]
    assert torch.equal(dm.buffer.generator.get_state(), buffer_state)
    assert torch.equal(torch.get_rng_state(), rng["torch"])


def test_notebooks_are_valid_json():
    for nb in (ROOT / "notebooks").glob("*.ipynb"):
        data = json.loads(nb.read_text())
        assert data["nbformat"] == 4 and any(c["cell_type"] == "code" for c in data["cells"])


def test_load_run_refuses_a_checkpoint_that_would_run_code(tmp_path):
    """``torch.load(weights_only=True)``: a pickled object that executes on load is refused."""
    import pickle

    from simulus.visualize import load_run

    marker = tmp_path / "ran"

    class Payload:
        def __reduce__(self):
            return (open, (str(marker), "w"))

    bad = tmp_path / "evil.ckpt"
    torch.save({"state_dict": {}, "x": Payload()}, bad, pickle_protocol=pickle.HIGHEST_PROTOCOL)
    with pytest.raises(pickle.UnpicklingError):
        load_run(TINY, str(bad))
    assert not marker.exists()
