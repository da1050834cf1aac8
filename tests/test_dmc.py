"""Tests of the DMC proprioception environments (simulus.envs.dmc)."""

from __future__ import annotations

import os

import numpy as np
import pytest

pytest.importorskip("dm_control", reason="DMC tests need dm_control (pip install 'simulus[dmc]')")

from gymnasium import spaces  # noqa: E402

from simulus.envs.dmc import DMC_TASKS, make_dmc_env  # noqa: E402

# Observation and action sizes of the flattened proprioceptive tasks.
KNOWN_DIMS = {
    "acrobot-swingup": (6, 1),
    "ball_in_cup-catch": (8, 2),
    "cartpole-swingup": (5, 1),
    "cheetah-run": (17, 6),
    "finger-spin": (9, 2),
    "finger-turn_hard": (12, 2),
    "hopper-hop": (15, 4),
    "pendulum-swingup": (3, 1),
    "reacher-easy": (6, 2),
    "walker-run": (24, 6),
}


def test_task_list():
    assert len(DMC_TASKS) == 18
    assert len(set(DMC_TASKS)) == 18


def test_headless_backend_is_set():
    make_dmc_env("pendulum-swingup", seed=0).close()
    assert os.environ.get("MUJOCO_GL")


@pytest.mark.parametrize("task", DMC_TASKS)
def test_every_task_constructs_and_matches_its_spaces(task):
    env = make_dmc_env(task, seed=0)
    assert isinstance(env.observation_space, spaces.Dict)
    assert list(env.observation_space.spaces) == ["vector"]
    box = env.observation_space["vector"]
    assert box.dtype == np.float32 and len(box.shape) == 1
    act = env.action_space
    assert isinstance(act, spaces.Box) and act.dtype == np.float32
    assert np.all(act.low == -1.0) and np.all(act.high == 1.0)
    if task in KNOWN_DIMS:
        assert (box.shape[0], act.shape[0]) == KNOWN_DIMS[task]

    obs, info = env.reset(seed=1)
    assert set(obs) == {"vector"}
    assert obs["vector"].dtype == np.float32
    assert env.observation_space.contains(obs)
    for _ in range(3):
        obs, reward, terminated, truncated, info = env.step(act.sample())
        assert env.observation_space.contains(obs)
        assert isinstance(reward, float)
        assert terminated is False and truncated is False
    env.close()


@pytest.mark.filterwarnings("ignore:.*Box observation space (minimum|maximum) value")
def test_gymnasium_env_checker_passes():
    from gymnasium.utils.env_checker import check_env

    check_env(make_dmc_env("cartpole-swingup", seed=0), skip_render_check=True)


def test_unknown_task_raises_naming_it_and_listing_valid_ones():
    with pytest.raises(ValueError) as excinfo:
        make_dmc_env("walker-fly")
    message = str(excinfo.value)
    assert "walker-fly" in message
    assert all(task in message for task in DMC_TASKS)


def test_action_repeat_sums_rewards_like_raw_dm_control():
    from dm_control import suite

    seed = 3
    env = make_dmc_env("cheetah-run", seed=seed)
    raw = suite.load("cheetah", "run", task_kwargs={"random": seed})
    obs, _ = env.reset()
    time_step = raw.reset()
    np.testing.assert_allclose(obs["vector"], np.concatenate([v.ravel() for v in time_step.observation.values()]), rtol=1e-6)

    rng = np.random.default_rng(0)
    for _ in range(20):
        action = rng.uniform(-1, 1, size=env.action_space.shape).astype(np.float32)
        obs, reward, *_ = env.step(action)
        first = raw.step(action)
        second = raw.step(action)
        assert reward == pytest.approx(first.reward + second.reward, rel=1e-9, abs=1e-12)
        expected = np.concatenate([v.ravel() for v in second.observation.values()]).astype(np.float32)
        np.testing.assert_array_equal(obs["vector"], expected)


def test_episode_truncates_at_500_agent_steps_and_never_terminates():
    env = make_dmc_env("pendulum-swingup", seed=0)
    assert env.unwrapped.max_episode_steps == 500
    env.reset()
    action = np.zeros(env.action_space.shape, np.float32)
    for t in range(1, 501):
        _, _, terminated, truncated, info = env.step(action)
        assert terminated is False
        assert truncated is (t == 500)
    assert info["control_steps"] == 1000
    with pytest.raises(RuntimeError):
        env.step(action)
    # A fresh episode starts after reset.
    env.reset()
    _, _, terminated, truncated, info = env.step(action)
    assert (terminated, truncated, info["control_steps"]) == (False, False, 2)


def test_time_limit_not_a_multiple_of_action_repeat():
    env = make_dmc_env("cartpole-balance", seed=0, action_repeat=2, time_limit=5)
    env.reset()
    ends = [env.step(env.action_space.sample())[3] for _ in range(3)]
    assert ends == [False, False, True]


def test_seeding_is_deterministic():
    def first_obs_and_rewards(env, **reset_kwargs):
        obs, _ = env.reset(**reset_kwargs)
        rewards = [env.step(np.full(env.action_space.shape, 0.5, np.float32))[1] for _ in range(5)]
        return obs["vector"], rewards

    a = first_obs_and_rewards(make_dmc_env("reacher-hard", seed=7))
    b = first_obs_and_rewards(make_dmc_env("reacher-hard", seed=7))
    c = first_obs_and_rewards(make_dmc_env("reacher-hard"), seed=7)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[0], c[0])
    assert a[1] == b[1] == c[1]
    d = first_obs_and_rewards(make_dmc_env("reacher-hard", seed=8))
    assert not np.array_equal(a[0], d[0])
