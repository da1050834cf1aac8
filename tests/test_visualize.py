"""Reconstructions and open-loop rollouts from a checkpoint (the notebook's and
TensorBoard's code path), on a tiny Atari run."""

import json
from pathlib import Path

import pytest
import torch

from simulus.cli import SimulusCLI
from simulus.visualize import frame_grid, load_run, open_loop_rollout, reconstruct

ROOT = Path(__file__).resolve().parents[1]
TINY = str(ROOT / "configs" / "tiny.yaml")


def test_checkpoint_reconstructions_and_open_loop_rollout(tmp_path):
    SimulusCLI(args=["fit", "--config", TINY, "--data.env.id", "Breakout", "--trainer.default_root_dir", str(tmp_path),
                     "--trainer.callbacks+=simulus.visualize.ImageLoggingCallback",
                     "--trainer.callbacks.every_n_epochs=1", "--trainer.callbacks.rollout_steps=3"])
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
        load_run(str(ROOT / "configs" / "tiny.yaml"), str(bad))
    assert not marker.exists()
