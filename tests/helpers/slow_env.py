"""A CartPole that sleeps a known time in every ``step`` and ``reset``: the wall time an
env costs, for the timing tests (``tests/test_tensorboard.py``). ``register()`` makes it
``simulus-test/SlowCartPole-v0`` in gymnasium's registry of this process."""

from __future__ import annotations

import time

import gymnasium as gym

ENV_ID = "simulus-test/SlowCartPole-v0"


class SlowCartPole(gym.Wrapper):
    """CartPole-v1, ``delay`` seconds slower per step and per reset."""

    def __init__(self, delay: float = 0.02, **kwargs):
        super().__init__(gym.make("CartPole-v1", **kwargs))
        self.delay = float(delay)
        self.calls = 0  # steps and resets, each costing ``delay``

    def reset(self, **kwargs):
        time.sleep(self.delay)
        self.calls += 1
        return self.env.reset(**kwargs)

    def step(self, action):
        time.sleep(self.delay)
        self.calls += 1
        return self.env.step(action)


def register(delay: float = 0.02) -> str:
    if ENV_ID not in gym.registry:
        gym.register(ENV_ID, entry_point=SlowCartPole, kwargs={"delay": delay}, max_episode_steps=500)
    return ENV_ID
