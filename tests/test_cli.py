"""`simulus fit` through the CLI class on tiny configs (issue: the Lightning framework)."""

from pathlib import Path

import pytest
import torch

from simulus.cli import SimulusCLI


def _assert_all_phases_ran(cli, epochs=2, steps_per_epoch=40):
    agent, dm, trainer = cli.model, cli.datamodule, cli.trainer
    assert len(dm.buffer) == epochs * steps_per_epoch
    assert dm.env_steps == epochs * steps_per_epoch
    assert len(trainer.optimizers) == len(agent.active_phases)
    for phase, opt in zip(agent.active_phases, trainer.optimizers):
        steps = [int(s["step"]) for s in opt.state.values() if "step" in s]
        assert steps and min(steps) == epochs * 2, f"{phase} optimizer did not step on every batch"
    assert (Path(trainer.default_root_dir) / "checkpoints" / "last.ckpt").exists()


@pytest.mark.parametrize("env_id", ["CartPole-v1", "Pendulum-v1", "simulus/MultiModalSmoke-v0", "Breakout", "walker-run",
                                    "Craftax-Symbolic-v1"])
def test_fit_runs_all_phases(fit_tiny, env_id):
    if env_id.startswith("Craftax"):
        pytest.importorskip("craftax", reason="needs the craftax extra: pip install 'simulus[craftax]'")
    cli = fit_tiny("--data.env.id", env_id)
    _assert_all_phases_ran(cli)
    if env_id == "Breakout":
        assert cli.model.active_phases == ("tokenizer", "world_model", "controller")
        assert cli.datamodule.buffer.data["obs/image"].dtype.name == "uint8"
    if env_id == "simulus/MultiModalSmoke-v0":
        assert cli.datamodule.obs_spec.kinds == ("vector", "categorical", "grid")
    if env_id == "Pendulum-v1":
        assert cli.datamodule.action_spec.kind == "continuous"


def test_resume_continues_buffer_and_counters(tmp_path, fit_tiny):
    first = fit_tiny("--trainer.max_epochs", "2", "--model.schedule.collection_epochs", "4")
    ckpts = sorted(p.name for p in (tmp_path / "run" / "checkpoints").iterdir())
    assert ckpts == ["epoch=1-step=8.ckpt", "last.ckpt"]  # one checkpoint kept, last.ckpt links to it
    assert len(first.datamodule.buffer) == 80
    saved_obs = first.datamodule.buffer.data["obs/vector"][:80].copy()
    resumed = fit_tiny("--trainer.max_epochs", "3", "--model.schedule.collection_epochs", "4",
                  "--ckpt_path", "last")
    dm = resumed.datamodule
    assert resumed.trainer.current_epoch == 3
    assert len(dm.buffer) == 120 and dm.env_steps == 120
    # the restored part of the buffer is the saved one, and the open episode goes on
    # (CartPole's state is saved with the run: tests/test_exact_resume.py)
    assert (dm.buffer.data["obs/vector"][:80] == saved_obs).all()
    assert dm.buffer.data["episode_start"][80] == dm.buffer.data["episode_start"][79]


def test_unknown_config_key_names_it(fit_tiny, capsys):
    with pytest.raises(SystemExit):
        fit_tiny("--model.schedule.no_such_key", "3")
    assert "no_such_key" in capsys.readouterr().err


def test_unknown_environment_names_it(fit_tiny):
    with pytest.raises(ValueError, match="NoSuchEnv-v9.*pprint_registry"):
        fit_tiny("--data.env.id", "NoSuchEnv-v9")


def test_inconsistent_schedule_fails_before_training(tmp_path, fit_tiny):
    with pytest.raises(ValueError, match="world_model batch of 500 is larger"):
        fit_tiny("--model.schedule.world_model.batch_size", "500")
    assert not (tmp_path / "run" / "checkpoints" / "last.ckpt").exists()


def test_short_run_warns_that_a_phase_never_starts(fit_tiny):
    with pytest.warns(UserWarning, match="controller starts after epoch 5 but training ends at epoch 2"):
        cli = fit_tiny("--model.schedule.controller.start_after", "5")
    assert cli.trainer.current_epoch == 2 and cli.datamodule.env_steps == 80


def test_print_config_reproduces_the_run(fit_tiny, capsys):
    with pytest.raises(SystemExit):
        fit_tiny("--print_config")
    out = capsys.readouterr().out
    assert "env_steps_per_epoch: 40" in out and "class_path" not in out.split("model:")[1].split("\n")[0]


def test_resume_runs_the_next_epochs_plan(fit_tiny):
    """A resumed run plans the epoch it runs (issue 12.1): no collection past
    collection_epochs, and a phase that starts in that epoch runs."""
    common = ["--model.schedule.collection_epochs", "2", "--model.schedule.controller.start_after", "2"]
    first = fit_tiny("--trainer.max_epochs", "2", *common)
    assert first.datamodule.env_steps == 80
    assert first.model.active_phases == ("world_model", "controller")  # CartPole: no tokenizer to train
    assert first.trainer.global_step == 2 * 2  # world model only
    resumed = fit_tiny("--trainer.max_epochs", "3", *common, "--ckpt_path", "last")
    dm, trainer = resumed.datamodule, resumed.trainer
    assert dm.env_steps == 80 and len(dm.buffer) == 80  # epoch 3 collects nothing
    controller_opt = trainer.optimizers[resumed.model.active_phases.index("controller")]
    steps = [int(s["step"]) for s in controller_opt.state.values() if "step" in s]
    assert steps and min(steps) == 2  # the controller started in epoch 3
    assert trainer.global_step == 2 * 2 + (2 + 2)


@pytest.mark.parametrize("flags, message", [
    (["--model.world_model.segment_blocks", "2"], r"segment_blocks \(2\) must be larger than model.world_model.context"),
    (["--model.imagination.horizon", "0"], r"imagination.horizon \(0\) must be at least 1"),
    (["--model.world_model.context", "0"], r"context \(0\) must be at least 1"),
    (["--model.imagination.burn_in", "-1"], r"burn_in \(-1\) must be non-negative"),
])
def test_untrainable_model_settings_fail_before_training(tmp_path, fit_tiny, flags, message):
    with pytest.raises(ValueError, match=message):
        fit_tiny(*flags)
    assert not (tmp_path / "run" / "checkpoints").exists()


@pytest.mark.parametrize("flags", [["--trainer.max_epochs", "-1", "--trainer.max_steps", "6"],
                                   ["--trainer.max_epochs", "null", "--trainer.max_steps", "6"]])
def test_runs_bounded_by_steps_not_epochs_are_accepted(fit_tiny, flags):
    cli = fit_tiny(*flags)
    assert cli.trainer.global_step == 6


def test_help_describes_simulus_without_predict(capsys):
    from simulus.cli import main

    with pytest.raises(SystemExit):
        main(["--help"])
    out = capsys.readouterr().out
    assert out.startswith("usage: simulus") and "Simulus: a token-based world-model agent" in out
    assert "{fit,validate,test,report,configs,sweep,fetch-weights}" in out
    assert "predict " not in out.replace("prediction", "")


def test_help_answers_without_importing_torch():
    """``simulus --help`` is the light entry point: no torch or Lightning import (issue 14: under 3 s)."""
    import subprocess
    import sys

    code = ("import sys; from simulus.entry import main\ntry: main(['--help'])\nexcept SystemExit: pass\n"
            "assert 'torch' not in sys.modules and 'lightning' not in sys.modules, sorted(sys.modules)")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert "fetch-weights" in proc.stdout


def test_fit_help_still_lists_the_settings(capsys):
    from simulus.cli import main

    with pytest.raises(SystemExit):
        main(["fit", "--help"])
    out = capsys.readouterr().out
    assert "--model.imagination IMAGINATION" in out and "--model.imagination.help" in out


def test_each_fit_gets_its_own_run_directory_and_last_resumes_the_newest(tmp_path, monkeypatch, caplog, tiny_config):
    """Issue 14: runs never collide; --ckpt_path last continues the newest run and says which."""
    import logging

    monkeypatch.chdir(tmp_path)
    base = tmp_path / "runs" / "gym" / "CartPole-v1" / "seed_0"
    first = SimulusCLI(args=["fit", "--config", tiny_config, "--trainer.max_epochs", "1"])
    second = SimulusCLI(args=["fit", "--config", tiny_config, "--trainer.max_epochs", "1"])
    assert Path(first.trainer.default_root_dir).resolve() == (base / "version_0").resolve()
    assert Path(second.trainer.default_root_dir).resolve() == (base / "version_1").resolve()
    for run in ("version_0", "version_1"):  # each its own logs and checkpoints
        assert len(list((base / run).glob("events.out.tfevents*"))) == 1
        assert (base / run / "checkpoints" / "last.ckpt").resolve().parent == (base / run / "checkpoints").resolve()
    with caplog.at_level(logging.INFO):
        resumed = SimulusCLI(args=["fit", "--config", tiny_config, "--trainer.max_epochs", "2", "--ckpt_path", "last"])
    assert Path(resumed.trainer.default_root_dir).resolve() == (base / "version_1").resolve()
    assert resumed.datamodule.env_steps == 80
    assert "continuing the newest run with a checkpoint" in caplog.text and "version_1" in caplog.text
    # test of a run's checkpoint file writes into that run
    tested = SimulusCLI(args=["test", "--config", tiny_config, "--ckpt_path",
                              str(base / "version_0" / "checkpoints" / "last.ckpt")])
    assert Path(tested.trainer.default_root_dir).resolve() == (base / "version_0").resolve()
    assert sorted(p.name for p in base.iterdir()) == ["version_0", "version_1"]


def test_configs_by_name_from_any_directory(tmp_path, monkeypatch, capsys):
    from simulus.cli import main, resolve_config

    monkeypatch.chdir(tmp_path)
    assert resolve_config("atari").endswith("configs/atari.yaml")
    assert resolve_config("suite/minigrid").endswith("suite/minigrid_empty_6x6.yaml")
    with pytest.raises(FileNotFoundError, match="could be any of suite/cartpole, suite/cartpole_pixels"):
        resolve_config("suite/cart")
    with pytest.raises(SystemExit) as info:
        main(["configs"])
    assert info.value.code == 0 and "suite/dmc_cartpole_balance" in capsys.readouterr().out
    cli = SimulusCLI(args=["fit", "--config", "tiny", "--trainer.max_epochs", "1",
                           "--trainer.default_root_dir", str(tmp_path / "r")])
    assert cli.datamodule.env_steps == 40


def test_a_stopped_tokenizer_keeps_its_version_and_the_cached_tokens(fit_tiny):
    """``model.schedule.tokenizer.stop_after``: the tokenizer updates in epoch 1 only; later
    epochs reuse the replay's cached tokens (the version does not move) while the world
    model and the controller go on."""
    cli = fit_tiny("--data.env.id", "Breakout", "--trainer.max_epochs", "3",
                   "--model.schedule.collection_epochs", "3", "--model.schedule.tokenizer.stop_after", "1")
    agent, trainer = cli.model, cli.trainer
    assert int(agent.tokenizer.version) == 2  # 2 updates, in epoch 1
    steps = {phase: min(int(s["step"]) for s in opt.state.values() if "step" in s)
             for phase, opt in zip(agent.active_phases, trainer.optimizers)}
    assert steps["tokenizer"] == 2 and steps["world_model"] == 3 * 2
    buffer = cli.datamodule.buffer
    cached = buffer._token_version[: len(buffer)]
    assert (cached[cached >= 0] == 2).all() and (cached == 2).any()


def test_a_copied_run_resumed_in_its_new_place_leaves_the_original_alone(tmp_path, fit_tiny):
    """A run's saved config.yaml names its directory as the logger's save_dir; a copy of the run
    resumed with that config writes into the copy, not into (and pruning) the original."""
    import shutil

    from simulus.cli import SimulusCLI

    fit_tiny("--model.schedule.collection_epochs", "3", run="a")
    original = tmp_path / "a"
    before = {p.name: p.stat().st_mtime_ns for p in (original / "checkpoints").iterdir()}
    config_before = (original / "config.yaml").read_bytes()
    copy = tmp_path / "b"
    shutil.copytree(original, copy, symlinks=True)
    SimulusCLI(args=["fit", "--config", str(copy / "config.yaml"), "--trainer.default_root_dir", str(copy),
                     "--ckpt_path", str(copy / "checkpoints" / "last.ckpt"), "--trainer.max_epochs", "3"])
    assert {p.name: p.stat().st_mtime_ns for p in (original / "checkpoints").iterdir()} == before
    assert (original / "config.yaml").read_bytes() == config_before
    assert not list(original.glob("results.*.json"))
    assert (copy / "checkpoints" / "epoch=2-step=12.ckpt").exists()
    assert str(copy) in (copy / "config.yaml").read_text()
