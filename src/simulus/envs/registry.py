"""One entry point for every environment: Atari games by short name, DMC tasks
by ``domain-task``, Craftax by its id, anything else through ``gymnasium.make``.

Every environment comes back with a canonical dict observation space (see
:mod:`simulus.spec`) and Discrete or [-1, 1] Box actions.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym

from ..spec import ActionSpec, ObsSpec
from .spaces import CanonicalObservation, RescaleActions, action_spec_from_space, obs_spec_from_space


@dataclass
class EnvConfig:
    """Which environment to run.

    id: an Atari-100K game (``Breakout``), a DMC task (``walker-run``), a Craftax id
      (``Craftax-Symbolic-v1``) or any registered gymnasium id (``CartPole-v1``).
    kwargs: extra keyword arguments for the maker.
    """

    id: str = "CartPole-v1"
    kwargs: dict[str, Any] = field(default_factory=dict)


def _atari_games() -> tuple[str, ...]:
    try:
        from .atari import ATARI_GAMES
    except ImportError:
        return ()
    return ATARI_GAMES


def _dmc_tasks() -> tuple[str, ...]:
    from .dmc import DMC_TASKS

    return DMC_TASKS


def benchmark_of(env_id: str) -> str:
    """``atari``, ``dmc``, ``craftax`` or ``gym``."""
    if env_id in _atari_games():
        return "atari"
    if env_id in _dmc_tasks():
        return "dmc"
    if env_id.startswith("Craftax"):
        return "craftax"
    return "gym"


def _gymnasium_env(env_id: str, **kwargs) -> gym.Env:
    from .smoke import register_smoke_envs

    register_smoke_envs()  # the JAX-free multi-modal smoke environment (simulus/MultiModalSmoke-v0)
    if env_id not in gym.registry:
        raise ValueError(
            f"unknown environment id {env_id!r}. Use an Atari-100K game ({', '.join(_atari_games()[:4])}, ...), "
            f"a DMC task ({', '.join(_dmc_tasks()[:3])}, ...), Craftax-Symbolic-v1, or a registered gymnasium id; "
            "list those with: python -c \"import gymnasium; gymnasium.pprint_registry()\"")
    env = gym.make(env_id, **kwargs)
    env = CanonicalObservation(env)
    if isinstance(env.action_space, gym.spaces.Box):
        env = RescaleActions(env)
    action_spec_from_space(env.action_space)  # fails early on unsupported action spaces
    return env


def make_env(cfg: EnvConfig, *, train: bool = True, seed: int | None = None) -> gym.Env:
    """Build the environment; ``train`` selects training-time or test-time wrappers."""
    kind = benchmark_of(cfg.id)
    if kind == "atari":
        from .atari import make_atari_env

        env = make_atari_env(cfg.id, train=train, seed=seed, **cfg.kwargs)
    elif kind == "dmc":
        from .dmc import make_dmc_env

        env = make_dmc_env(cfg.id, seed=seed, **cfg.kwargs)
    elif kind == "craftax":
        from .craftax import make_craftax_env

        env = make_craftax_env(cfg.id, seed=seed, **cfg.kwargs)
    else:
        env = _gymnasium_env(cfg.id, **cfg.kwargs)
        if seed is not None:
            env.action_space.seed(seed)
    return env


def env_specs(env: gym.Env) -> tuple[ObsSpec, ActionSpec]:
    return obs_spec_from_space(env.observation_space), action_spec_from_space(env.action_space)
