"""Shared env checks for the tests (importable from any test module: pytest puts
tests/ on sys.path): gymnasium's check_env without the warnings that are not ours,
and the ``gymnasium.make(env.spec)`` round trip."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
from gymnasium.utils.env_checker import check_env

# What the checker says about any env behind wrappers, or about unbounded vector boxes: not ours to fix.
EXPECTED_WARNINGS = ("is different from the unwrapped version", "Box observation space m")


def check_quietly(env: gym.Env) -> None:
    """``check_env`` passes and warns of nothing but :data:`EXPECTED_WARNINGS`."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env, skip_render_check=True)
    unexpected = [str(w.message) for w in caught if not any(text in str(w.message) for text in EXPECTED_WARNINGS)]
    assert not unexpected, unexpected


def assert_same_obs(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for key in a:
        np.testing.assert_array_equal(a[key], b[key])


def assert_recreates(env: gym.Env, steps: int = 5, seed: int = 11) -> None:
    """``gymnasium.make(env.spec)`` builds the same env: same type and spaces, and the same
    observations, rewards and flags for the same seed and actions."""
    rebuilt = gym.make(env.spec)
    try:
        assert type(rebuilt) is type(env)
        assert rebuilt.observation_space == env.observation_space and rebuilt.action_space == env.action_space
        obs_a, _ = env.reset(seed=seed)
        obs_b, _ = rebuilt.reset(seed=seed)
        assert_same_obs(obs_a, obs_b)
        env.action_space.seed(5)
        for _ in range(steps):
            action = env.action_space.sample()
            a, b = env.step(action), rebuilt.step(action)
            assert_same_obs(a[0], b[0])
            assert a[1:4] == b[1:4]
            if a[2] or a[3]:
                break
    finally:
        rebuilt.close()
