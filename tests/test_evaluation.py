"""Evaluation: exact episode counts, test-time wrappers, results.json, `simulus test`."""

import json

import gymnasium as gym
import numpy as np
import pytest

from helpers.tiny import fit_into, run_tiny

from simulus.evaluation.evaluator import run_episodes


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("eval")
    cli = fit_into(root / "run")
    return cli, root / "run"


class CountingEnv(gym.Wrapper):
    resets = 0

    def reset(self, **kw):
        CountingEnv.resets += 1
        return self.env.reset(**kw)


@pytest.mark.parametrize("episodes,num_envs", [(7, 3), (5, 8), (4, 4)])
def test_final_evaluation_runs_exactly_the_configured_episodes(trained, episodes, num_envs):
    cli, _ = trained
    dm = cli.datamodule
    made = []

    def make(seed):
        made.append(seed)
        return CountingEnv(dm.make_env(train=False, seed=seed))

    CountingEnv.resets = 0
    returns = run_episodes(cli.model, make, episodes, num_envs=num_envs, max_steps=30)
    assert len(returns) == episodes
    assert CountingEnv.resets == episodes
    assert len(made) == min(episodes, num_envs)
    assert cli.model.training  # the policy went back to train mode


def test_evaluation_uses_test_time_wrappers(trained, monkeypatch):
    cli, _ = trained
    dm = cli.datamodule
    seen = []
    orig = dm.make_env

    def spy(train=True, seed=None):
        seen.append(train)
        return orig(train=train, seed=seed)

    monkeypatch.setattr(dm, "make_env", spy)
    cb = cli.model.evaluation_callback()
    cb.evaluate(cli.trainer, cli.model, 2, seed_offset=0)
    assert seen and not any(seen)


def test_fit_writes_results_json(trained):
    _, run = trained
    result = json.loads((run / "results.json").read_text())
    assert result["format"] == "simulus-result/1"
    assert result["benchmark"] == "gym" and result["env_id"] == "CartPole-v1"
    assert len(result["final_returns"]) == 3
    assert result["final_mean_return"] == pytest.approx(np.mean(result["final_returns"]))
    assert [e["epoch"] for e in result["eval_curve"]] == [1, 2]
    assert result["env_steps"] == 80 and result["config"]["model"]["schedule"]["env_steps_per_epoch"] == 40


def test_simulus_test_runs_the_final_evaluation_on_a_checkpoint(trained, tmp_path):
    _, run = trained
    ckpt = run / "checkpoints" / "last.ckpt"
    out = tmp_path / "test_run"
    cli = run_tiny("test", out, "--ckpt_path", str(ckpt))
    result = json.loads((out / "results.json").read_text())
    assert len(result["final_returns"]) == 3 and result["env_steps"] == 80
    assert cli.trainer.callback_metrics["test/episodes"] == 3


def test_corrupt_checkpoint_is_a_clear_error(tmp_path):
    bad = tmp_path / "bad.ckpt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="bad.ckpt is corrupt or not a PyTorch checkpoint"):
        run_tiny("test", tmp_path / "r", "--ckpt_path", str(bad))


def test_simulus_validate_runs_a_short_evaluation(trained, tmp_path):
    _, run = trained
    cli = run_tiny("validate", tmp_path, "--ckpt_path", str(run / "checkpoints" / "last.ckpt"))
    assert "val/mean_return" in cli.trainer.callback_metrics


def test_test_without_a_checkpoint_is_refused(tmp_path):
    with pytest.raises(ValueError, match="evaluates a trained agent: pass --ckpt_path"):
        run_tiny("test", tmp_path / "r")


def test_fit_into_a_finished_run_without_resume_is_refused(trained):
    _, run = trained
    before = (run / "results.json").read_bytes()
    with pytest.raises(ValueError, match="already holds a run .*--ckpt_path last"):
        fit_into(run)
    assert (run / "results.json").read_bytes() == before


def test_resuming_a_finished_run_keeps_its_result(trained):
    _, run = trained
    before = (run / "results.json").read_bytes()
    fit_into(run, "--ckpt_path", "last")
    assert (run / "results.json").read_bytes() == before
    assert not list(run.glob("results.*.json"))


def test_a_new_result_keeps_the_previous_one(tmp_path):
    from simulus.evaluation.results import write_result

    fields = dict(benchmark="gym", env_id="CartPole-v1", seed=0, env_steps=10, eval_curve=[])
    write_result(tmp_path, final_returns=[1.0], **fields)
    write_result(tmp_path, final_returns=[2.0], **fields)
    kept = list(tmp_path.glob("results.*.json"))
    assert len(kept) == 1 and json.loads(kept[0].read_text())["final_returns"] == [1.0]
    assert json.loads((tmp_path / "results.json").read_text())["final_returns"] == [2.0]


def test_test_episodes_of_an_env_without_time_limit_are_capped(monkeypatch):
    import gymnasium as gym

    from simulus.evaluation import evaluator

    class Endless(gym.Env):
        observation_space = gym.spaces.Dict({"vector": gym.spaces.Box(-1, 1, (2,), np.float32)})
        action_space = gym.spaces.Discrete(2)

        def reset(self, *, seed=None, options=None):
            return {"vector": np.zeros(2, np.float32)}, {}

        def step(self, action):
            return {"vector": np.zeros(2, np.float32)}, 1.0, False, False, {}

    class Policy:
        def reset(self, row=None):
            pass

        def keep_rows(self, rows):  # the acting policy's per-env state, here nothing
            pass

        def act_batch(self, batch):
            return np.zeros(len(batch["vector"]), np.int64)

    class Agent:
        training = False

        def eval(self):
            pass

        def train(self, mode=True):
            pass

        def policy(self, **kw):
            return Policy()

    monkeypatch.setattr(evaluator, "DEFAULT_STEP_CAP", 25)
    with pytest.warns(UserWarning, match="no episode time limit"):
        returns = evaluator.run_episodes(Agent(), lambda s: Endless(), episodes=2, num_envs=2)
    assert returns == [25.0, 25.0]


def test_results_are_readable_by_others(tmp_path):
    import os
    import stat

    from simulus.evaluation.results import write_result

    old = os.umask(0o022)
    try:
        path = write_result(tmp_path, benchmark="gym", env_id="CartPole-v1", seed=0, env_steps=1, eval_curve=[],
                            final_returns=[1.0])
    finally:
        os.umask(old)
    assert stat.S_IMODE(path.stat().st_mode) == 0o644
