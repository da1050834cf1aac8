"""DeepMind Control Suite proprioception tasks as gymnasium environments.

Protocol (SPEC section 8, "DMC proprioception 500K"):

* the 18 tasks of :data:`DMC_TASKS`, named ``domain-task``;
* the observation is the task's ``OrderedDict`` of proprioceptive features,
  each flattened and concatenated in order into one float32 vector, exposed as
  ``{"vector": array of shape (n,)}``;
* actions are float32 vectors in ``[-1, 1]`` (affinely rescaled to the task's
  action-spec bounds, which are ``[-1, 1]`` for all 18 tasks);
* action repeat 2 by default, the rewards of the repeated control steps are
  summed;
* episodes never terminate (``terminated`` is always ``False``); they are
  truncated after ``time_limit`` control steps (1000 by default, i.e. 500 agent
  steps with action repeat 2).

Rendering backend: ``MUJOCO_GL`` is set to ``"disabled"`` (unless the user has
already set it) *before* ``dm_control`` is imported. With the installed
``mujoco``/``dm_control`` this loads and steps every proprioceptive task
without any OpenGL library (no EGL/OSMesa needed on headless machines); only
pixel rendering is unavailable, which this module never uses. Users who want
pixels can export ``MUJOCO_GL=egl`` before importing this module.
"""

from __future__ import annotations

import os
from collections import OrderedDict
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

__all__ = ["DMC_TASKS", "DMCEnv", "make_dmc_env"]

#: The 18 DMC proprioception tasks of the DreamerV3 / Simulus benchmark.
DMC_TASKS: tuple[str, ...] = (
    "acrobot-swingup",
    "ball_in_cup-catch",
    "cartpole-balance",
    "cartpole-balance_sparse",
    "cartpole-swingup",
    "cartpole-swingup_sparse",
    "cheetah-run",
    "finger-spin",
    "finger-turn_easy",
    "finger-turn_hard",
    "hopper-hop",
    "hopper-stand",
    "pendulum-swingup",
    "reacher-easy",
    "reacher-hard",
    "walker-run",
    "walker-stand",
    "walker-walk",
)


def _import_suite():
    """Import ``dm_control.suite`` with a headless-safe default GL backend."""
    os.environ.setdefault("MUJOCO_GL", "disabled")
    try:
        from dm_control import suite
    except ImportError as exc:  # pragma: no cover - depends on the install
        raise ImportError(
            "DMC environments need dm_control and mujoco: pip install 'simulus[dmc]'"
        ) from exc
    return suite


def _split_task(task: str) -> tuple[str, str]:
    """Validate a ``domain-task`` name and split it into its two parts."""
    if task not in DMC_TASKS:
        raise ValueError(f"unknown DMC task {task!r}; valid tasks are: {', '.join(DMC_TASKS)}")
    domain, name = task.split("-", 1)
    return domain, name


def _flatten_observation(observation: "OrderedDict[str, Any]") -> np.ndarray:
    """Concatenate a dm_control observation dict, in order, into a float32 vector."""
    return np.concatenate(
        [np.asarray(value, dtype=np.float64).reshape(-1) for value in observation.values()]
    ).astype(np.float32)


class DMCEnv(gym.Env):
    """A DMC task with action repeat, a flat vector observation and a time limit.

    Use :func:`make_dmc_env` to build one. The underlying dm_control environment
    is loaded with an infinite time limit; this wrapper counts control steps and
    truncates the episode itself, so ``time_limit`` need not be a multiple of
    ``action_repeat`` (the last agent step then repeats fewer times).

    ``info`` holds ``"control_steps"``, the number of control (physics-control)
    steps taken in the current episode.
    """

    metadata = {"render_modes": []}

    def __init__(
        self,
        task: str,
        *,
        seed: int | None = None,
        action_repeat: int = 2,
        time_limit: int = 1000,
    ) -> None:
        domain, name = _split_task(task)
        if action_repeat < 1:
            raise ValueError(f"action_repeat must be >= 1, got {action_repeat}")
        if time_limit < 1:
            raise ValueError(f"time_limit must be >= 1, got {time_limit}")
        suite = _import_suite()
        self.task = task
        self.action_repeat = int(action_repeat)
        self.time_limit = int(time_limit)
        self._env = suite.load(
            domain,
            name,
            task_kwargs={"random": seed, "time_limit": float("inf")},
        )

        obs_dim = sum(int(np.prod(spec.shape)) for spec in self._env.observation_spec().values())
        self.observation_space = spaces.Dict(
            OrderedDict(vector=spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32))
        )
        action_spec = self._env.action_spec()
        self._action_low = np.broadcast_to(action_spec.minimum, action_spec.shape).astype(np.float64)
        self._action_high = np.broadcast_to(action_spec.maximum, action_spec.shape).astype(np.float64)
        self._rescale = not (np.all(self._action_low == -1.0) and np.all(self._action_high == 1.0))
        self.action_space = spaces.Box(-1.0, 1.0, action_spec.shape, np.float32)
        self._control_steps = 0
        self._needs_reset = True

    @property
    def dm_env(self):
        """The wrapped ``dm_control`` environment."""
        return self._env

    @property
    def max_episode_steps(self) -> int:
        """Number of agent steps in a full episode: ``ceil(time_limit / action_repeat)``."""
        return -(-self.time_limit // self.action_repeat)

    def _to_env_action(self, action: np.ndarray) -> np.ndarray:
        """Clip an agent action to ``[-1, 1]`` and map it onto the task's bounds."""
        action = np.clip(np.asarray(action, dtype=np.float64).reshape(self.action_space.shape), -1.0, 1.0)
        if self._rescale:
            action = self._action_low + (action + 1.0) * 0.5 * (self._action_high - self._action_low)
        return action

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Start an episode; ``seed`` re-seeds the task's random state in place."""
        super().reset(seed=seed)
        if seed is not None:
            self._env.task.random.seed(seed)
        time_step = self._env.reset()
        self._control_steps = 0
        self._needs_reset = False
        return {"vector": _flatten_observation(time_step.observation)}, {"control_steps": 0}

    def step(
        self, action: np.ndarray
    ) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        """Apply ``action`` for up to ``action_repeat`` control steps, summing rewards."""
        if self._needs_reset:
            raise RuntimeError("call reset() before step() (the episode is over or never started)")
        env_action = self._to_env_action(action)
        reward = 0.0
        truncated = False
        time_step = None
        for _ in range(min(self.action_repeat, self.time_limit - self._control_steps)):
            time_step = self._env.step(env_action)
            self._control_steps += 1
            reward += float(time_step.reward or 0.0)
            if time_step.last():
                # None of the 18 tasks ends an episode by itself; should the
                # task ever do so, the episode is cut off (never "terminal").
                truncated = True
                break
        truncated = truncated or self._control_steps >= self.time_limit
        self._needs_reset = truncated
        obs = {"vector": _flatten_observation(time_step.observation)}
        return obs, reward, False, truncated, {"control_steps": self._control_steps}

    def close(self) -> None:
        """Release the dm_control environment."""
        self._env.close()


def make_dmc_env(
    task: str,
    *,
    seed: int | None = None,
    action_repeat: int = 2,
    time_limit: int = 1000,
) -> gym.Env:
    """Build a DMC proprioception task following the benchmark protocol.

    Args:
        task: one of :data:`DMC_TASKS`, e.g. ``"walker-run"``.
        seed: seed of the task's random state (initial states); ``None`` draws
            one from the OS. ``reset(seed=...)`` re-seeds it later.
        action_repeat: control steps per agent step; rewards are summed.
        time_limit: episode length in control steps (1000 = 500 agent steps
            with the default action repeat).

    Returns:
        A :class:`DMCEnv` with a ``Dict(vector=Box(-inf, inf, (n,), float32))``
        observation space and a ``Box(-1, 1, (k,), float32)`` action space.

    Raises:
        ValueError: if ``task`` is not one of :data:`DMC_TASKS`.
    """
    return DMCEnv(task, seed=seed, action_repeat=action_repeat, time_limit=time_limit)
