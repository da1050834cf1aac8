"""TensorBoard (issue 14, part 4): scalars against env steps, throughput and phase wall
times, learning rates, grad norms before clipping, hp_metric = the final score."""

import json
from types import SimpleNamespace

import pytest
import torch

from helpers.tiny import fit_into

from simulus.logger import PhaseTimer, SimulusTensorBoardLogger


def _scalars(run_dir) -> dict[str, list[tuple[int, float]]]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    ea = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    ea.Reload()
    return {tag: [(e.step, e.value) for e in ea.Scalars(tag)] for tag in ea.Tags()["scalars"]}


def test_fit_writes_scalars_against_env_steps_with_rates_times_lrs_and_grad_norms(tmp_path):
    cli = fit_into(tmp_path, "--data.env.id", "CartPole-v1")
    scalars = _scalars(tmp_path)
    # every scalar lies on the env-step axis (40 env steps per epoch), not on Lightning's step
    assert {step for series in scalars.values() for step, _ in series} == {40, 80}
    assert scalars["env_steps"] == [(40, 40.0), (80, 80.0)]
    assert scalars["trainer/optimizer_steps"] == [(40, 4.0), (80, 8.0)] == [(40, 4.0), (80, float(cli.trainer.global_step))]
    for phase in ("collect", "world_model", "controller"):
        assert all(v > 0 for _, v in scalars[f"time/{phase}_s"]), phase
    for tag in ("perf/collect_steps_per_s", "perf/world_model_updates_per_s", "perf/controller_updates_per_s",
                "perf/env_steps_per_s", "time/epoch_s", "time/other_s", "time/eval_s", "time/checkpoint_s"):
        assert [s for s, _ in scalars[tag]] == [40, 80] and all(v > 0 for _, v in scalars[tag]), tag
    # the rates are what the times say: 40 env steps, 2 updates per phase and epoch
    for (_, steps_per_s), (_, seconds) in zip(scalars["perf/collect_steps_per_s"], scalars["time/collect_s"]):
        assert steps_per_s == pytest.approx(40 / seconds, rel=1e-4)
    for (_, updates_per_s), (_, seconds) in zip(scalars["perf/world_model_updates_per_s"], scalars["time/world_model_s"]):
        assert updates_per_s == pytest.approx(2 / seconds, rel=1e-4)
    for (_, epoch), *parts in zip(scalars["time/epoch_s"], scalars["time/other_s"], scalars["time/collect_s"],
                                  scalars["time/world_model_s"], scalars["time/controller_s"], scalars["time/eval_s"],
                                  scalars["time/checkpoint_s"]):
        assert sum(v for _, v in parts) == pytest.approx(epoch, rel=1e-4)
    assert scalars["world_model/lr"] == [(40, pytest.approx(2e-4)), (80, pytest.approx(2e-4))]
    assert scalars["controller/lr"] == [(40, pytest.approx(2e-4)), (80, pytest.approx(2e-4))]
    assert all(v > 0 for _, v in scalars["world_model/grad_norm"] + scalars["controller/grad_norm"])
    # hp_metric: no -1 placeholder, the final score once
    final = json.loads((tmp_path / "results.json").read_text())
    assert scalars["hp_metric"] == [(80, pytest.approx(final["final_mean_return"]))]
    assert scalars["eval/final_mean_return"] == scalars["hp_metric"]
    # timings never reach the logged metrics (they differ between runs: tests/test_exact_resume.py)
    assert not any(k.startswith(("time/", "perf/")) for k in cli.trainer.callback_metrics)


def test_grad_norm_is_the_total_norm_before_clipping_and_leaves_the_update_alone(tmp_path, monkeypatch):
    """Clipping to 1e-3 makes the clipped norm 1e-3: the logged norm must be the one
    ``clip_grad_norm_`` computed before it clipped, and the weights those of a run that
    clips through Lightning's ``clip_gradients`` and logs no norm."""
    clip = ["--trainer.max_epochs", "1", "--model.optim.world_model.grad_clip", "0.001"]
    seen = []
    original = torch.nn.utils.clip_grad_norm_

    def recording(parameters, max_norm, *args, **kwargs):
        norm = original(parameters, max_norm, *args, **kwargs)
        seen.append(float(norm))
        return norm

    monkeypatch.setattr(torch.nn.utils, "clip_grad_norm_", recording)
    cli = fit_into(tmp_path / "a", "--data.env.id", "CartPole-v1", *clip)
    assert len(seen) == 4  # world model x2, then controller x2 (configs/tiny.yaml)
    logged = cli.trainer.callback_metrics
    assert float(logged["world_model/grad_norm"]) == pytest.approx((seen[0] + seen[1]) / 2, rel=1e-5)
    assert float(logged["controller/grad_norm"]) == pytest.approx((seen[2] + seen[3]) / 2, rel=1e-5)
    assert min(seen[:2]) > 0.01  # so the clip did act

    from simulus.agent import SimulusAgent

    def lightning_clip(self, opt, max_norm):
        self.clip_gradients(opt, gradient_clip_val=max_norm, gradient_clip_algorithm="norm")
        return torch.zeros(())

    monkeypatch.setattr(SimulusAgent, "_clip_gradients", lightning_clip)
    plain = fit_into(tmp_path / "b", "--data.env.id", "CartPole-v1", *clip)
    for (name, x), (_, y) in zip(cli.model.state_dict().items(), plain.model.state_dict().items()):
        torch.testing.assert_close(x, y, rtol=0, atol=0, msg=name)


def test_phase_timer_counts_each_lap_to_its_phase(monkeypatch):
    clock = iter([10.0, 10.5, 11.0, 13.0, 14.0])
    monkeypatch.setattr("simulus.logger.time.perf_counter", lambda: next(clock))
    timer = PhaseTimer()  # starts at 10.0
    timer.lap("collect", 200)  # 0.5 s
    timer.lap("world_model")  # 0.5 s
    timer.lap("world_model")  # 2.0 s
    timer.lap("controller")  # 1.0 s
    assert timer.metrics() == {"time/collect_s": 0.5, "perf/collect_steps_per_s": 400.0, "time/world_model_s": 2.5,
                               "perf/world_model_updates_per_s": 0.8, "time/controller_s": 1.0,
                               "perf/controller_updates_per_s": 1.0}


class _Writer:
    def __init__(self):
        self.scalars = []

    def add_scalar(self, tag, value, step):
        self.scalars.append((tag, value, step))


def _logger(tmp_path, env_steps=None, global_step=0, **kwargs):
    logger = SimulusTensorBoardLogger(save_dir=str(tmp_path), name="", version="", **kwargs)
    logger._experiment = _Writer()
    if env_steps is not None:
        dm = SimpleNamespace(env_steps=env_steps)
        module = torch.nn.Module()
        module._trainer = SimpleNamespace(datamodule=dm, global_step=global_step)
        logger._module_ref = module  # keep it alive: the logger holds a weak reference
        logger.log_graph(module)
    return logger


def test_logger_x_axis_staging_and_hp_metric(tmp_path):
    logger = _logger(tmp_path, env_steps=1200, global_step=30)
    logger.stage({"time/collect_s": 1.0})
    logger.log_metrics({"eval/mean_return": 3.0}, step=99)  # no epoch-end log: nothing staged is written
    logger.log_metrics({"world_model/loss": 2.0, "epoch": 4.0}, step=99)
    logger.log_metrics({"eval/final_mean_return": 7.5}, step=99)
    rows = {tag: (value, step) for tag, value, step in logger.experiment.scalars}
    assert rows["eval/mean_return"] == (3.0, 1200)
    assert rows["world_model/loss"] == (2.0, 1200) and rows["time/collect_s"] == (1.0, 1200)
    assert rows["trainer/optimizer_steps"] == (30.0, 1200)
    assert rows["hp_metric"] == (7.5, 1200)
    assert [t for t, _, _ in logger.experiment.scalars].count("time/collect_s") == 1
    # Lightning's axis on request; Lightning's step without a DataModule
    lightning = _logger(tmp_path / "l", env_steps=1200, step_axis="lightning")
    lightning.log_metrics({"a": 1.0}, step=99)
    assert lightning.experiment.scalars == [("a", 1.0, 99)]
    bare = _logger(tmp_path / "b")
    bare.log_metrics({"a": 1.0}, step=5)
    bare.log_metrics({"env_steps": 80.0, "epoch": 1.0}, step=6)  # the logged env-step count, else
    bare.log_metrics({"b": 1.0}, step=7)  # the last one seen
    assert [s for _, _, s in bare.experiment.scalars] == [5, 80, 80, 80]
    with pytest.raises(ValueError, match="step_axis must be one of env_steps, lightning"):
        _logger(tmp_path / "x", step_axis="optimizer")


def test_collection_time_lands_in_collect_evaluation_and_checkpoint_in_their_own(tmp_path):
    """A training env that sleeps 0.1 s a step: each epoch's 10 collected steps (1 s of sleep,
    plus policy inference and replay writes, a few ms) must show in ``time/collect_s``, within
    10%, not in another phase or in ``time/other_s``; the periodic evaluation's env steps in
    ``time/eval_s``; the epoch checkpoint in ``time/checkpoint_s``. The sleep dominates the
    step so that the check holds on a loaded machine too."""
    from helpers import slow_env

    delay, steps = 0.1, 10
    env_id = slow_env.register(delay)
    fit_into(tmp_path, "--data.env.id", env_id, "--model.schedule.env_steps_per_epoch", str(steps),
             "--trainer.callbacks.max_episode_steps", "5")
    scalars = _scalars(tmp_path)
    slept = steps * delay  # the epoch's env steps; a reset costs one more delay when an episode ends
    for (_, collect), (_, wm), (_, ctrl), (_, other) in zip(
            scalars["time/collect_s"], scalars["time/world_model_s"], scalars["time/controller_s"],
            scalars["time/other_s"]):
        assert slept <= collect <= 1.1 * slept + 2 * delay, (collect, slept)  # within 10%, plus resets
        assert wm < slept and ctrl < slept and other < slept, (wm, ctrl, other)
    # the periodic evaluation (2 episodes of at most 5 steps) steps the slow env too: at least its resets
    assert all(v >= 2 * delay for _, v in scalars["time/eval_s"])
    assert all(v > 0 for _, v in scalars["time/checkpoint_s"])
    for (_, epoch), *parts in zip(scalars["time/epoch_s"], *(scalars[f"time/{k}_s"] for k in
                                  ("collect", "world_model", "controller", "eval", "checkpoint", "other"))):
        assert sum(v for _, v in parts) == pytest.approx(epoch, rel=1e-4)
    assert [v >= 3 * delay for _, v in scalars["time/final_eval_s"]] == [True]
