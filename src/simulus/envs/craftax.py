"""Craftax (``Craftax-Symbolic-v1``) as a multi-modal gymnasium environment.

Needs the optional extra ``craftax`` (JAX): ``pip install 'simulus[craftax]'``.
The game runs in JAX on the CPU (``JAX_PLATFORMS`` defaults to ``"cpu"`` when
this module imports JAX, so it never competes with PyTorch for GPU memory).

Observation layout
------------------
Craftax's flat symbolic observation (8268 floats for ``Craftax-Symbolic-v1``,
see ``craftax.craftax.renderer.render_craftax_symbolic``) is

1. the local ``9 x 11`` map, cell-major, 83 channels per cell: a one-hot of the
   37 block types, a one-hot of the 5 item types, 40 mob indicators
   (5 mob classes x 8 types: melee, passive, ranged, mob projectiles, player
   projectiles; channel ``8 * class + type``) and one binary light channel
   (``light > 0.05``); blocks, items and mobs of dark cells are zeroed;
2. 51 features: inventory (16), potions (6), intrinsics (9), the facing
   direction one-hot (4, at offset 31), armour (4), armour enchantments (4)
   and special values (8).

:class:`CraftaxEnv` turns it into ``99 + 1 + 47 = 147`` tokens:

``"grid"``: int64 ``(9, 11, 4)``, vocabularies ``(37, 5, 40, 20)``
    * channel 0, block: argmax of the block one-hot. Dark cells (all zeros)
      read as 0 = ``BlockType.INVALID``, a block that never appears in a world,
      so it doubles as "unseen" (the light channel tells dark cells apart too).
    * channel 1, item: argmax of the item one-hot; 0 = ``ItemType.NONE`` (also
      for dark cells).
    * channel 2, mob: 0 = no mob, else ``1 + c`` where ``c`` is the *first*
      active mob channel in craftax's order (melee < passive < ranged < mob
      projectiles < player projectiles, then by type). Several indicators can
      be active in one cell (e.g. an arrow flying over a zombie); the creature
      wins over the projectile. The shift by one fits the vocabulary of 40
      because the last used channel is 36 (player projectiles only use the
      types ``FIREBALL``/``ICEBALL``/``ARROW2`` = 2, 3, 4), so tokens stay in
      ``[0, 37]``; larger values are clipped to 39 as a guard.
    * channel 3, light level: ``clip(floor(light / 0.05), 0, 19)`` of the
      cell's continuous light value. The flat observation only carries the
      thresholded bit ``light > 0.05``, so by default (``light_from_state=True``)
      the value is read from the game state's light map, over the same 9 x 11
      view; lit cells get at least level 1 and dark cells level 0, so the token
      agrees with the observation's light bit. With ``light_from_state=False``
      only the bit is used (0 = dark, 19 = lit).
``"categorical"``: int64 ``(1,)``, vocabulary ``(4,)``: the facing direction
    (argmax of the direction one-hot: 0 left, 1 right, 2 up, 3 down).
``"vector"``: float32 ``(47,)``: the 51 features without the direction.

Episodes
--------
The craftax environment is built with ``auto_reset=False`` (the auto-resetting
one generates a new world on every step, 5-15x slower) and this wrapper resets
it itself. ``terminated`` is ``True`` when the player dies or beats the final
boss; ``truncated`` when craftax's step limit (``EnvParams.max_timesteps``,
100 000) is reached. Stepping a finished episode raises ``RuntimeError``.

JAX compilation
---------------
``reset`` and ``step`` are each one jitted function (game logic, observation
rendering and the token split together), compiled on first use and shared by
every environment of the same layout in the process (each new one would
otherwise trace and lower both again: seconds a pair). The
persistent JAX compilation cache is enabled (``cache_dir``, else
``$SIMULUS_JAX_CACHE``, else ``~/.cache/simulus/jax``) so later processes load
the compiled programs from disk instead of compiling again.
"""

from __future__ import annotations

import os
import secrets
from collections import OrderedDict
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

__all__ = [
    "CRAFTAX_ENV_IDS",
    "CRAFTAX_GRID_VOCAB",
    "CRAFTAX_NUM_ACTIONS",
    "CraftaxEnv",
    "default_jax_cache_dir",
    "make_craftax_env",
]

#: Environment ids this module supports.
CRAFTAX_ENV_IDS: tuple[str, ...] = ("Craftax-Symbolic-v1",)

MAP_SHAPE: tuple[int, int] = (9, 11)
NUM_BLOCK_TYPES = 37
NUM_ITEM_TYPES = 5
NUM_MOB_CHANNELS = 40  # 5 mob classes x 8 types
NUM_LIGHT_LEVELS = 20
LIGHT_STEP = 0.05
CELL_CHANNELS = NUM_BLOCK_TYPES + NUM_ITEM_TYPES + NUM_MOB_CHANNELS + 1  # + light bit = 83
NUM_FLAT_FEATURES = 51
DIRECTION_OFFSET = 31  # inventory (16) + potions (6) + intrinsics (9)
NUM_DIRECTIONS = 4
NUM_VECTOR_FEATURES = NUM_FLAT_FEATURES - NUM_DIRECTIONS  # 47

#: Vocabulary of each grid channel: block, item, mob, light level.
CRAFTAX_GRID_VOCAB: tuple[int, int, int, int] = (
    NUM_BLOCK_TYPES,
    NUM_ITEM_TYPES,
    NUM_MOB_CHANNELS,
    NUM_LIGHT_LEVELS,
)
#: Number of discrete actions of Craftax (full game).
CRAFTAX_NUM_ACTIONS = 43

_EXTRA_HINT = "pip install 'simulus[craftax]'"


def default_jax_cache_dir() -> Path:
    """Default persistent JAX compilation cache: ``$SIMULUS_JAX_CACHE`` or ``~/.cache/simulus/jax``."""
    env = os.environ.get("SIMULUS_JAX_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "simulus" / "jax"


def _import_craftax():
    """Import JAX and craftax (on the CPU by default), or explain how to install them."""
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    try:
        import jax
        import jax.numpy as jnp
        from craftax.craftax import constants
        from craftax.craftax.envs.craftax_symbolic_env import get_map_obs_shape
        from craftax.craftax_env import make_craftax_env_from_name
    except ImportError as exc:
        raise ImportError(
            f"Craftax environments need the optional extra 'craftax' (JAX + craftax): {_EXTRA_HINT}"
        ) from exc
    return jax, jnp, constants, get_map_obs_shape, make_craftax_env_from_name


def _enable_compilation_cache(jax, cache_dir: str | os.PathLike | None) -> str:
    """Point JAX's persistent compilation cache at ``cache_dir`` (or keep a user's choice).

    The cache directory is process-global in JAX: without an explicit
    ``cache_dir``, a directory the user already configured is left alone.
    """
    current = jax.config.jax_compilation_cache_dir
    if cache_dir is None and current:
        return current
    path = Path(cache_dir) if cache_dir is not None else default_jax_cache_dir()
    path.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(path))
    return str(path)


def _check_layout(constants, get_map_obs_shape, env, params) -> None:
    """Fail loudly if the installed craftax's observation layout differs from the one assumed here."""
    expected_map = (*MAP_SHAPE, CELL_CHANNELS)
    checks = {
        "map observation shape": (tuple(get_map_obs_shape()), expected_map),
        "number of block types": (len(constants.BlockType), NUM_BLOCK_TYPES),
        "number of item types": (len(constants.ItemType), NUM_ITEM_TYPES),
        "observation size": (
            int(env.observation_space(params).shape[0]),
            int(np.prod(expected_map)) + NUM_FLAT_FEATURES,
        ),
        "number of actions": (int(env.num_actions), CRAFTAX_NUM_ACTIONS),
    }
    bad = {name: got for name, (got, want) in checks.items() if got != want}
    if bad:
        details = ", ".join(f"{name}: got {bad[name]}, expected {checks[name][1]}" for name in bad)
        raise RuntimeError(f"unsupported craftax observation layout ({details})")


_GAMES: dict[tuple[str, bool], tuple] = {}


def _game(env_id: str, light_from_state: bool) -> tuple:
    """``(craftax env, its default params, jitted reset, jitted step)`` for one layout, built
    once per process (after :func:`_check_layout`) and shared by every :class:`CraftaxEnv` of
    that layout. The game is functional (its state lives in the pytree each call returns),
    so sharing is safe; it spares each new environment (every evaluation builds
    ``num_envs`` of them) the JAX tracing and lowering of both functions, several seconds a
    pair even when the persistent compilation cache holds the compiled programs."""
    key = (env_id, light_from_state)
    if key not in _GAMES:
        jax, jnp, constants, get_map_obs_shape, make_from_name = _import_craftax()
        env = make_from_name(env_id, auto_reset=False)
        params = env.default_params
        _check_layout(constants, get_map_obs_shape, env, params)
        _GAMES[key] = (env, params, *_jitted(jax, jnp, constants, env, params, light_from_state))
    return _GAMES[key]


def _jitted(jax, jnp, constants, env, params, light_from_state: bool):
    """Reset and step functions that also split the observation, jitted (compiled on first use)."""
    map_size = int(np.prod(MAP_SHAPE)) * CELL_CHANNELS
    view = jnp.array(MAP_SHAPE, dtype=jnp.int32)
    pad = constants.MAX_OBS_DIM + 2

    def split(flat, state):
        cells = flat[:map_size].reshape(*MAP_SHAPE, CELL_CHANNELS)
        b0, i0, m0 = NUM_BLOCK_TYPES, NUM_BLOCK_TYPES + NUM_ITEM_TYPES, CELL_CHANNELS - 1
        block = jnp.argmax(cells[..., :b0], axis=-1)
        item = jnp.argmax(cells[..., b0:i0], axis=-1)
        mobs = cells[..., i0:m0]
        mob = jnp.where(mobs.max(axis=-1) > 0, jnp.argmax(mobs, axis=-1) + 1, 0)
        mob = jnp.minimum(mob, NUM_MOB_CHANNELS - 1)
        lit = cells[..., m0] > 0
        if light_from_state:
            padded = jnp.pad(state.light_map[state.player_level], pad, constant_values=0.0)
            corner = state.player_position - view // 2 + pad
            light = jax.lax.dynamic_slice(padded, corner, MAP_SHAPE)
            level = jnp.clip(jnp.floor(light / LIGHT_STEP), 0, NUM_LIGHT_LEVELS - 1).astype(jnp.int32)
            level = jnp.where(lit, jnp.maximum(level, 1), 0)
        else:
            level = jnp.where(lit, NUM_LIGHT_LEVELS - 1, 0)
        grid = jnp.stack([block, item, mob, level], axis=-1).astype(jnp.int32)

        features = flat[map_size:]
        direction = jnp.argmax(features[DIRECTION_OFFSET : DIRECTION_OFFSET + NUM_DIRECTIONS])[None]
        vector = jnp.concatenate(
            [features[:DIRECTION_OFFSET], features[DIRECTION_OFFSET + NUM_DIRECTIONS :]]
        ).astype(jnp.float32)
        return grid, direction.astype(jnp.int32), vector

    def reset_fn(key):
        key, sub = jax.random.split(key)
        flat, state = env.reset(sub, params)
        return key, state, split(flat, state), state.achievements

    def step_fn(key, state, action):
        key, sub = jax.random.split(key)
        flat, state, reward, done, _ = env.step(sub, state, action, params)
        timeout = state.timestep >= params.max_timesteps
        terminated = done & ((state.player_health <= 0) | ~timeout)
        truncated = done & ~terminated
        return key, state, split(flat, state), reward, terminated, truncated, state.achievements

    return jax.jit(reset_fn), jax.jit(step_fn)


class CraftaxEnv(gym.Env):
    """``Craftax-Symbolic-v1`` with a ``grid`` / ``categorical`` / ``vector`` observation.

    See the module docstring for the token layout. Build it with
    :func:`make_craftax_env`.

    ``info`` holds ``"achievements"``: a bool array with one entry per craftax
    achievement, the achievements unlocked so far in the episode.
    """

    metadata = {"render_modes": []}

    def __init__(
        self,
        env_id: str = "Craftax-Symbolic-v1",
        *,
        seed: int | None = None,
        cache_dir: str | os.PathLike | None = None,
        light_from_state: bool = True,
    ) -> None:
        if env_id not in CRAFTAX_ENV_IDS:
            raise ValueError(f"unsupported Craftax env id {env_id!r}; supported: {', '.join(CRAFTAX_ENV_IDS)}")
        jax, _, constants, _, _ = _import_craftax()
        self.env_id = env_id
        self.light_from_state = bool(light_from_state)
        self.cache_dir = _enable_compilation_cache(jax, cache_dir)
        self._jax = jax
        self._env, self._params, self._reset_fn, self._step_fn = _game(env_id, self.light_from_state)
        self._achievement_names = tuple(a.name.lower() for a in constants.Achievement)

        self.observation_space = spaces.Dict(
            OrderedDict(
                vector=spaces.Box(-np.inf, np.inf, (NUM_VECTOR_FEATURES,), np.float32),
                categorical=spaces.MultiDiscrete(np.array([NUM_DIRECTIONS], dtype=np.int64)),
                grid=spaces.MultiDiscrete(
                    np.broadcast_to(np.array(CRAFTAX_GRID_VOCAB, dtype=np.int64), (*MAP_SHAPE, 4)).copy()
                ),
            )
        )
        self.action_space = spaces.Discrete(CRAFTAX_NUM_ACTIONS)

        self._key = jax.random.PRNGKey(self._draw_seed(seed))
        self._state = None
        self._needs_reset = True

    # ------------------------------------------------------------- helpers
    @staticmethod
    def _draw_seed(seed: int | None) -> int:
        return secrets.randbits(31) if seed is None else int(seed) % (2**32)

    @staticmethod
    def _to_obs(parts) -> dict[str, np.ndarray]:
        grid, direction, vector = parts
        return {
            "vector": np.asarray(vector, dtype=np.float32),
            "categorical": np.asarray(direction, dtype=np.int64),
            "grid": np.asarray(grid, dtype=np.int64),
        }

    @property
    def state(self):
        """The current craftax ``EnvState`` (a JAX pytree), or ``None`` before the first reset."""
        return self._state

    @state.setter
    def state(self, value) -> None:
        """Replace the game state (e.g. to set up a situation in tests)."""
        self._state = value

    @property
    def craftax_env(self):
        """The wrapped craftax environment (built with ``auto_reset=False``)."""
        return self._env

    @property
    def env_params(self):
        """The craftax ``EnvParams`` in use (e.g. ``max_timesteps``)."""
        return self._params

    @property
    def achievement_names(self) -> tuple[str, ...]:
        """Names of the entries of ``info["achievements"]``."""
        return self._achievement_names

    # ----------------------------------------------------------- gymnasium
    @property
    def max_episode_steps(self) -> int:
        """craftax's own step limit (``EnvParams.max_timesteps``): episodes are truncated there."""
        return int(self._params.max_timesteps)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Generate a new world; ``seed`` restarts the environment's random key."""
        super().reset(seed=seed)
        if seed is not None:
            self._key = self._jax.random.PRNGKey(self._draw_seed(seed))
        self._key, self._state, parts, achievements = self._reset_fn(self._key)
        parts, achievements = self._jax.device_get((parts, achievements))
        self._needs_reset = False
        return self._to_obs(parts), {"achievements": np.asarray(achievements, dtype=bool)}

    def step(self, action: int) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        """Advance the game by one step."""
        if self._needs_reset:
            raise RuntimeError("call reset() before step() (the episode is over or never started)")
        action = int(action)
        if not 0 <= action < CRAFTAX_NUM_ACTIONS:
            raise ValueError(f"action must be in [0, {CRAFTAX_NUM_ACTIONS}), got {action}")
        self._key, self._state, parts, reward, terminated, truncated, achievements = self._step_fn(
            self._key, self._state, np.int32(action)
        )
        parts, reward, terminated, truncated, achievements = self._jax.device_get(
            (parts, reward, terminated, truncated, achievements)
        )
        terminated, truncated = bool(terminated), bool(truncated)
        self._needs_reset = terminated or truncated
        info = {"achievements": np.asarray(achievements, dtype=bool)}
        return self._to_obs(parts), float(reward), terminated, truncated, info


def make_craftax_env(
    env_id: str = "Craftax-Symbolic-v1",
    *,
    seed: int | None = None,
    cache_dir: str | os.PathLike | None = None,
    light_from_state: bool = True,
) -> gym.Env:
    """Build a Craftax environment with the Simulus token layout.

    Args:
        env_id: craftax environment name; only ``"Craftax-Symbolic-v1"``.
        seed: seed of the environment's JAX random key; ``None`` draws one.
        cache_dir: persistent JAX compilation cache directory (default
            :func:`default_jax_cache_dir`).
        light_from_state: read the light-level channel from the game state's
            continuous light map (20 levels) instead of the observation's
            binary light bit (levels 0 and 19 only).

    Returns:
        A :class:`CraftaxEnv`: observation ``Dict(vector=Box(47), categorical=
        MultiDiscrete([4]), grid=MultiDiscrete((9, 11, 4)))``, ``Discrete(43)``
        actions.

    Raises:
        ImportError: if craftax (or JAX) is not installed; the message names
            the extra: ``pip install 'simulus[craftax]'``.
        ValueError: for an unsupported ``env_id``.
    """
    env = CraftaxEnv(env_id, seed=seed, cache_dir=cache_dir, light_from_state=light_from_state)
    # a spec, so that ``gymnasium.make(env.spec)`` re-creates the env (it is not in gymnasium's registry)
    env.spec = gym.envs.registration.EnvSpec(
        id=f"simulus/{env_id}", entry_point=f"{__name__}:CraftaxEnv", disable_env_checker=True,
        kwargs={"env_id": env_id, "seed": seed, "cache_dir": None if cache_dir is None else str(cache_dir),
                "light_from_state": light_from_state})
    return env
