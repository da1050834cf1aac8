"""One entry point for every environment: Atari games by name (any game ale-py
ships), DMC tasks by ``domain-task``, Craftax by its id, anything else through
``gymnasium.make``.

Every environment comes back with a canonical dict observation space (see
:mod:`simulus.spec`) and Discrete or [-1, 1] Box actions.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym

from .. import benchmarks
from ..benchmarks import benchmark_of, env_kind  # noqa: F401 - benchmark_of: re-exported
from ..spec import ActionSpec, ObsSpec
from .spaces import (CanonicalObservation, RescaleActions, ShiftDiscreteActions, action_spec_from_space,
                     obs_spec_from_space)
from .smoke import register_smoke_envs

register_smoke_envs()  # once, on import: the JAX-free multi-modal smoke env (simulus/MultiModalSmoke-v0)


@dataclass
class EnvConfig:
    """Which environment to run."""

    id: str = "CartPole-v1"
    """An Atari game (``Breakout``, ``space_invaders``, ``ALE/Pong-v5``: any game ale-py
    ships, with the Atari 100K protocol), a DMC task (``walker-run``, ``DMC/walker-run-v0``),
    a Craftax id (``Craftax-Symbolic-v1``) or any registered gymnasium id (``CartPole-v1``)."""
    kwargs: dict[str, Any] = field(default_factory=dict)
    """Extra keyword arguments for the environment's maker."""
    observation: dict[str, Any] | None = None
    """(gymnasium ids) what each key of the env's observation is, for keys the
    automatic mapping gets wrong or cannot map: ``{key: drop}`` or ``{key: {modality:
    grid|categorical|vector|image, vocab: ...}}``; a non-Dict observation is the key
    ``obs``. See :mod:`simulus.envs.spaces`."""
    pixels: dict[str, Any] | None = None
    """(gymnasium ids) observe rendered RGB frames instead, resized to ``size x size``:
    ``{size: 64}``, optionally ``keep_state: true`` to keep the env's own observation
    too. See :mod:`simulus.envs.pixels`."""


def _atari_games() -> tuple[str, ...]:
    try:
        from .atari import ATARI_GAMES
    except ImportError:
        return ()
    return ATARI_GAMES


def _dmc_tasks() -> tuple[str, ...]:
    from .dmc import DMC_TASKS

    return DMC_TASKS


def _atari_game(env_id: str) -> str | None:
    """The ALE short name ``env_id`` names (any ALE game, any spelling), else None."""
    try:
        from .atari import is_atari_100k_game, resolve_atari_game
    except ImportError:  # pragma: no cover - opencv/ale-py missing
        return None
    if not is_atari_100k_game(env_id) and env_id in gym.registry and not env_id.startswith("ALE/"):
        return None  # a registered non-ALE gymnasium env (CartPole-v1, ...)
    try:
        return resolve_atari_game(env_id)
    except ValueError:
        return None


def _dmc_task(env_id: str) -> str | None:
    from .dmc import resolve_dmc_task

    return resolve_dmc_task(env_id)


def _craftax_id(env_id: str) -> str | None:
    """``env_id`` if the Craftax maker builds it (a ``Craftax...`` id), else None."""
    return env_id if env_id.startswith("Craftax") else None


# env_kind (which maker builds an id) and benchmark_of (whose scores its runs report) come
# from simulus.benchmarks, whose records name the resolvers above and the makers below.


def canonical_env_id(env_id: str) -> str:
    """The id as runs and reports name it: ``breakout`` -> ``Breakout``, ``DMC/walker-run-v0``
    -> ``walker-run``; other ids unchanged."""
    return benchmarks.resolve_env(env_id)[1]


# Gymnasium ids registered on importing a package: id prefix -> (package, the extra that installs it).
_PLUGIN_IDS = {"MiniGrid-": ("minigrid", "minigrid"), "BabyAI-": ("minigrid", "minigrid")}


def _register_plugin_envs(env_id: str) -> None:
    for prefix, (package, extra) in _PLUGIN_IDS.items():
        if env_id.startswith(prefix) and env_id not in gym.registry:
            try:
                importlib.import_module(package)
            except ImportError as err:
                raise ImportError(f"{env_id!r} needs the {package} package: pip install 'simulus[{extra}]'") from err


def _gymnasium_env(env_id: str, observation: dict[str, Any] | None = None, pixels: dict[str, Any] | None = None,
                   **kwargs) -> gym.Env:
    _register_plugin_envs(env_id)  # MiniGrid-*, BabyAI-*: registered by importing minigrid
    if env_id not in gym.registry:
        raise ValueError(
            f"unknown environment id {env_id!r}. Use an Atari game ({', '.join(_atari_games()[:4])}, ..., "
            "any game ale-py ships), "
            f"a DMC task ({', '.join(_dmc_tasks()[:3])}, ...), Craftax-Symbolic-v1, or a registered gymnasium id; "
            "list those with: python -c \"import gymnasium; gymnasium.pprint_registry()\"")
    if pixels is not None:
        from .pixels import make_pixel_env

        env = make_pixel_env(env_id, pixels, **kwargs)
    else:
        env = gym.make(env_id, **kwargs)
    env = CanonicalObservation(env, observation=observation)
    if isinstance(env.action_space, gym.spaces.Box):
        env = RescaleActions(env)
    elif isinstance(env.action_space, gym.spaces.Discrete) and int(env.action_space.start) != 0:
        env = ShiftDiscreteActions(env)
    action_spec_from_space(env.action_space)  # fails early on unsupported action spaces
    return env


# The makers of the benchmarks' records (simulus.benchmarks), all called as
# ``maker(cfg, train=..., seed=...)``.


def _make_atari(cfg: EnvConfig, *, train: bool, seed: int | None) -> gym.Env:
    from .atari import make_atari_env

    return make_atari_env(cfg.id, train=train, seed=seed, **cfg.kwargs)


def _make_dmc(cfg: EnvConfig, *, train: bool, seed: int | None) -> gym.Env:
    from .dmc import make_dmc_env

    return make_dmc_env(cfg.id, seed=seed, **cfg.kwargs)


def _make_craftax(cfg: EnvConfig, *, train: bool, seed: int | None) -> gym.Env:
    from .craftax import make_craftax_env

    return make_craftax_env(cfg.id, seed=seed, **cfg.kwargs)


def _make_gymnasium(cfg: EnvConfig, *, train: bool, seed: int | None) -> gym.Env:
    env = _gymnasium_env(cfg.id, observation=cfg.observation, pixels=cfg.pixels, **cfg.kwargs)
    if seed is not None:
        env.action_space.seed(seed)
    return env


def make_env(cfg: EnvConfig, *, train: bool = True, seed: int | None = None) -> gym.Env:
    """Build the environment with the maker of the benchmark record that claims its id
    (:func:`simulus.benchmarks.env_kind`); ``train`` selects training-time or test-time wrappers."""
    kind = env_kind(cfg.id)
    if kind != benchmarks.FALLBACK and (cfg.observation is not None or cfg.pixels is not None):
        raise ValueError(f"env.observation and env.pixels apply to generic gymnasium ids; {cfg.id!r} is built by the "
                         f"{kind} maker, which already gives canonical observations")
    return benchmarks.resolve(benchmarks.benchmark(kind).maker)(cfg, train=train, seed=seed)


def env_specs(env: gym.Env) -> tuple[ObsSpec, ActionSpec]:
    return obs_spec_from_space(env.observation_space), action_spec_from_space(env.action_space)
