"""Exact resume (issue 12): a run stopped at an epoch boundary and resumed computes the
same next losses, returns and weights, bit for bit, as the uninterrupted run (CPU)."""

import pytest
import torch

COMMON = ["--model.schedule.collection_epochs", "4", "--model.world_model.retnet.dropout", "0.1"]


def _epoch_metrics(cli) -> dict:
    return {k: float(v) for k, v in cli.trainer.callback_metrics.items() if "/" in k}


@pytest.mark.parametrize("env_id", ["CartPole-v1", "Breakout", "walker-run"])
def test_resumed_run_equals_uninterrupted_run(fit_tiny, env_id):
    whole = fit_tiny("--data.env.id", env_id, "--trainer.max_epochs", "4", *COMMON, run="whole")
    fit_tiny("--data.env.id", env_id, "--trainer.max_epochs", "3", *COMMON, run="split")
    resumed = fit_tiny("--data.env.id", env_id, "--trainer.max_epochs", "4", *COMMON, "--ckpt_path", "last",
                  run="split")
    expected, got = _epoch_metrics(whole), _epoch_metrics(resumed)
    assert {"world_model/loss", "controller/loss", "eval/mean_return"} <= expected.keys()
    assert got == expected
    a, b = whole.datamodule.buffer, resumed.datamodule.buffer
    assert a.size == b.size == 160
    for key in a.data:
        assert (a.data[key][: a.size] == b.data[key][: b.size]).all(), key
    for (name, x), (_, y) in zip(whole.model.state_dict().items(), resumed.model.state_dict().items()):
        torch.testing.assert_close(x, y, rtol=0, atol=0, msg=name)


class _OpaqueStateEnv(__import__("gymnasium").Env):
    """Keeps its state in an object Simulus cannot save."""

    observation_space = __import__("gymnasium").spaces.Box(-1.0, 1.0, (2,), "float32")
    action_space = __import__("gymnasium").spaces.Discrete(2)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = type("Counter", (), {"n": 0})()
        return self.observation_space.sample(), {}

    def step(self, action):
        self.t.n += 1
        return self.observation_space.sample(), 1.0, False, self.t.n >= 30, {}


def test_an_env_that_cannot_be_saved_cuts_the_episode_and_says_so(fit_tiny):
    import gymnasium

    gymnasium.register("test/OpaqueState-v0", entry_point=_OpaqueStateEnv)
    fit_tiny("--data.env.id", "test/OpaqueState-v0", "--trainer.max_epochs", "1", *COMMON)
    with pytest.warns(UserWarning, match=r"resume is not exact: the open training episode was cut, because "
                                         r".*_OpaqueStateEnv keeps state that Simulus cannot save"):
        resumed = fit_tiny("--data.env.id", "test/OpaqueState-v0", "--trainer.max_epochs", "2", *COMMON,
                      "--ckpt_path", "last")
    buffer = resumed.datamodule.buffer
    assert buffer.data["episode_start"][40] == 40  # a new episode after the cut
