"""Every env the project builds passes gymnasium's env checker and can be
re-created from its spec (``gymnasium.make(env.spec)``), as gymnasium users expect.

DMC and Craftax envs are checked in their own test files (test_dmc.py,
test_craftax.py), beside their protocol tests."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from simulus.envs.registry import EnvConfig, make_env

GENERIC = ["CartPole-v1", "Pendulum-v1", "MountainCarContinuous-v0", "simulus/MultiModalSmoke-v0"]
# What the checker says about any env behind wrappers, or about unbounded vector boxes: not ours to fix.
_EXPECTED = ("is different from the unwrapped version", "Box observation space m")


def _check(env: gym.Env) -> None:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env, skip_render_check=True)
    unexpected = [str(w.message) for w in caught if not any(text in str(w.message) for text in _EXPECTED)]
    assert not unexpected, unexpected


def _assert_same_obs(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for key in a:
        np.testing.assert_array_equal(a[key], b[key])


def _assert_recreates(env: gym.Env, steps: int = 5) -> None:
    rebuilt = gym.make(env.spec)
    try:
        assert type(rebuilt) is type(env)
        assert rebuilt.observation_space == env.observation_space and rebuilt.action_space == env.action_space
        obs_a, _ = env.reset(seed=11)
        obs_b, _ = rebuilt.reset(seed=11)
        _assert_same_obs(obs_a, obs_b)
        env.action_space.seed(5)
        for _ in range(steps):
            action = env.action_space.sample()
            a, b = env.step(action), rebuilt.step(action)
            _assert_same_obs(a[0], b[0])
            assert a[1:4] == b[1:4]
            if a[2] or a[3]:
                break
    finally:
        rebuilt.close()


@pytest.mark.parametrize("env_id", GENERIC)
def test_generic_envs_pass_the_checker_and_recreate(env_id):
    env = make_env(EnvConfig(env_id), seed=0)
    try:
        _check(env)
        _assert_recreates(env)
    finally:
        env.close()


@pytest.mark.parametrize("train", [True, False])
def test_atari_envs_pass_the_checker_and_recreate(train):
    pytest.importorskip("ale_py")
    env = make_env(EnvConfig("Breakout"), train=train, seed=0)
    try:
        _check(env)
        _assert_recreates(env, steps=20)
    finally:
        env.close()
