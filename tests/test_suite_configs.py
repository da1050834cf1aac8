"""The learning suite's configs (configs/suite/): ``_base_`` inheritance, one shared
base, and a short smoke fit of each task so that a config that breaks is caught here."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml

from simulus.cli import SimulusCLI, expand_config_args, load_config_file

ROOT = Path(__file__).resolve().parents[1]
SUITE = ROOT / "configs" / "suite"
TASKS = ("cartpole", "dmc_cartpole_balance", "minigrid_empty_6x6", "cartpole_pixels")

# What a task's own file may set: its environment, its budget, and what the paper's
# benchmark configs already vary per benchmark (SPEC 1 table).
PER_TASK = {
    ("trainer", "max_epochs"), ("trainer", "callbacks"), ("data", "env"), ("data", "epsilon"),
    ("model", "schedule", "collection_epochs"), ("model", "schedule", "critic_warmup_epochs"),
    ("model", "world_model", "context"), ("model", "controller", "shared_backbone"),
    ("model", "imagination", "horizon"), ("model", "imagination", "reward_intrinsic"),
    ("model", "imagination", "reward_extrinsic"),
    ("model", "schedule", "tokenizer", "start_after"), ("model", "schedule", "world_model", "start_after"),
    ("model", "schedule", "controller", "start_after"), ("model", "schedule", "world_model", "batch_size"),
    ("model", "schedule", "world_model", "steps"),
    ("model", "world_model", "segment_blocks"),
}


def _leaves(tree: dict, prefix: tuple = ()) -> list[tuple]:
    out = []
    for key, value in tree.items():
        if isinstance(value, dict) and prefix + (key,) not in PER_TASK:
            out += _leaves(value, prefix + (key,))
        else:
            out.append(prefix + (key,))
    return out


def test_base_merges_key_by_key_and_lists_replace(tmp_path):
    (tmp_path / "base.yaml").write_text("a: {b: 1, c: [1, 2]}\nd: 3\n")
    (tmp_path / "mid.yaml").write_text("_base_: base.yaml\na: {c: [9]}\n")
    (tmp_path / "top.yaml").write_text("_base_: mid.yaml\na: {e: 5}\nd: 4\n")
    assert load_config_file(tmp_path / "top.yaml") == {"a": {"b": 1, "c": [9], "e": 5}, "d": 4}
    args = expand_config_args(["fit", "--config", str(tmp_path / "top.yaml"), "--x", "1"])
    assert args[:2] == ["fit", "--config"] and yaml.safe_load(args[2])["d"] == 4 and args[3:] == ["--x", "1"]
    plain = tmp_path / "plain.yaml"
    plain.write_text("d: 1\n")
    assert expand_config_args(["--config", str(plain)]) == ["--config", str(plain)]  # unchanged


def test_base_errors_name_the_file(tmp_path):
    (tmp_path / "loop.yaml").write_text("_base_: loop.yaml\n")
    with pytest.raises(ValueError, match="loops back"):
        load_config_file(tmp_path / "loop.yaml")
    (tmp_path / "missing.yaml").write_text("_base_: nowhere.yaml\n")
    with pytest.raises(FileNotFoundError, match="nowhere.yaml"):
        load_config_file(tmp_path / "missing.yaml")
    (tmp_path / "bad.yaml").write_text("_base_: base.yaml\na: [1\n")
    with pytest.raises(ValueError, match="bad.yaml"):
        load_config_file(tmp_path / "bad.yaml")


@pytest.mark.parametrize("task", TASKS)
def test_task_files_set_only_what_their_environment_dictates(task):
    own = yaml.safe_load((SUITE / f"{task}.yaml").read_text())
    assert own.pop("_base_") == "base.yaml"
    extra = [".".join(leaf) for leaf in _leaves(own) if leaf not in PER_TASK]
    assert not extra, f"{task}.yaml sets {extra}: shared settings belong in configs/suite/base.yaml"


@pytest.mark.parametrize("task", TASKS)
def test_task_configs_parse_and_schedules_are_consistent(task):
    cli = SimulusCLI(args=["--config", str(SUITE / f"{task}.yaml")], run=False)
    cli.model.schedule.validate(cli.trainer.max_epochs)
    # the budget is collected; the image task then trains on its frozen replay for a fifth more epochs,
    # as configs/atari.yaml does (600 epochs, 500 collecting); the others end when collection does
    ratio = 1.2 if task == "cartpole_pixels" else 1.0
    assert cli.trainer.max_epochs == round(ratio * cli.model.schedule.collection_epochs)
    assert cli.model.world_model_cfg.retnet.d_model == 64  # the shared base


@pytest.mark.parametrize("task", TASKS)
def test_suite_task_smoke_fit(task, tmp_path):
    """A few epochs of each task, shrunk the same way for every task."""
    if task == "dmc_cartpole_balance":
        pytest.importorskip("dm_control")
    if task == "minigrid_empty_6x6":
        pytest.importorskip("minigrid")
    if task == "cartpole_pixels":
        pytest.importorskip("pygame")
        pytest.importorskip("cv2")
    epochs = 3
    SimulusCLI(args=[
        "fit", "--config", str(SUITE / f"{task}.yaml"), "--trainer.default_root_dir", str(tmp_path),
        "--trainer.max_epochs", str(epochs), "--trainer.enable_progress_bar", "false",
        "--trainer.logger", "false",
        "--model.schedule.env_steps_per_epoch", "40", "--model.schedule.collection_epochs", str(epochs),
        "--model.schedule.tokenizer", "{steps: 2, batch_size: 8, start_after: 0}",
        "--model.schedule.world_model", "{steps: 2, batch_size: 4, start_after: 1}",
        "--model.schedule.controller", "{steps: 2, batch_size: 4, start_after: 2}",
        "--model.schedule.critic_warmup_epochs", "0",
        "--model.imagination.burn_in", "2", "--model.imagination.horizon", "3",
        "--model.world_model.segment_blocks", "4",
        "--trainer.callbacks", "[{class_path: simulus.evaluation.callback.EvaluationCallback, init_args: "
        "{every_n_epochs: 3, episodes: 2, final_episodes: 2, num_envs: 2, max_episode_steps: 30}}]",
    ])
    result = json.loads((tmp_path / "results.json").read_text())
    assert result["env_steps"] == 40 * epochs and len(result["final_returns"]) == 2
