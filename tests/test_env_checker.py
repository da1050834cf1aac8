"""Every env the project builds passes gymnasium's env checker and can be
re-created from its spec (``gymnasium.make(env.spec)``), as gymnasium users expect.

DMC and Craftax envs are checked in their own test files (test_dmc.py,
test_craftax.py), beside their protocol tests."""

from __future__ import annotations

import pytest
from envcheck import assert_recreates, check_quietly

from simulus.envs.registry import EnvConfig, make_env

GENERIC = ["CartPole-v1", "Pendulum-v1", "MountainCarContinuous-v0", "simulus/MultiModalSmoke-v0"]


@pytest.mark.parametrize("env_id", GENERIC)
def test_generic_envs_pass_the_checker_and_recreate(env_id):
    env = make_env(EnvConfig(env_id), seed=0)
    try:
        check_quietly(env)
        assert_recreates(env)
    finally:
        env.close()


@pytest.mark.parametrize("train", [True, False])
def test_atari_envs_pass_the_checker_and_recreate(train):
    pytest.importorskip("ale_py")
    env = make_env(EnvConfig("Breakout"), train=train, seed=0)
    try:
        check_quietly(env)
        assert_recreates(env, steps=20)
    finally:
        env.close()
