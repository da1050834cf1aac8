"""Tests of the Craftax wrapper (simulus.envs.craftax).

Skipped unless the optional extra is installed (``pip install 'simulus[craftax]'``).
One environment is shared by the whole module: compiling craftax's reset and
step takes about a minute on a CPU the first time; later runs load them from
the persistent JAX compilation cache (``~/.cache/simulus/jax`` or
``$SIMULUS_JAX_CACHE``) in a few seconds.
"""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("craftax", reason="Craftax tests need the optional extra: pip install 'simulus[craftax]'")

import jax.numpy as jnp  # noqa: E402
from gymnasium import spaces  # noqa: E402

from simulus.envs.craftax import CRAFTAX_GRID_VOCAB, make_craftax_env  # noqa: E402


@pytest.fixture(scope="module")
def env():
    env = make_craftax_env(seed=0)
    yield env
    env.close()


def _token_count(observation_space: spaces.Dict) -> dict[str, int]:
    grid = observation_space["grid"].nvec
    return {
        "grid": grid.shape[0] * grid.shape[1],
        "categorical": observation_space["categorical"].nvec.shape[0],
        "vector": observation_space["vector"].shape[0],
    }


def test_spaces_split_into_147_tokens_and_43_actions(env):
    space = env.observation_space
    assert list(space.spaces) == ["vector", "categorical", "grid"]
    assert _token_count(space) == {"grid": 99, "categorical": 1, "vector": 47}
    assert space["grid"].nvec.shape == (9, 11, 4)
    assert np.all(space["grid"].nvec == np.array(CRAFTAX_GRID_VOCAB))
    assert CRAFTAX_GRID_VOCAB == (37, 5, 40, 20)
    assert np.all(space["categorical"].nvec == [4])
    assert space["vector"].dtype == np.float32
    assert isinstance(env.action_space, spaces.Discrete) and env.action_space.n == 43


def test_random_steps_stay_in_vocab_and_reset_after_termination(env):
    obs, info = env.reset(seed=1)
    assert env.observation_space.contains(obs)
    assert info["achievements"].shape == (len(env.achievement_names),)
    rng = np.random.default_rng(0)
    episodes_ended, seen_mobs = 0, set()
    for _ in range(1500):
        obs, reward, terminated, truncated, _ = env.step(int(rng.integers(43)))
        assert env.observation_space.contains(obs)
        assert isinstance(reward, float)
        # The direction token is the game's facing direction (craftax counts from 1).
        assert obs["categorical"][0] == int(env.state.player_direction) - 1
        seen_mobs.update(np.unique(obs["grid"][..., 2]).tolist())
        if terminated or truncated:
            episodes_ended += 1
            assert terminated  # a random agent dies long before the 100k-step limit
            with pytest.raises(RuntimeError):
                env.step(0)
            obs, _ = env.reset()
            assert env.observation_space.contains(obs)
            assert int(env.state.timestep) == 0
            assert float(env.state.player_health) > 0
    assert episodes_ended >= 1, "a random agent should die within 1500 steps"
    assert len(seen_mobs) > 1, "some mob should come into view"


def test_forced_death_terminates_and_reset_starts_a_new_world(env):
    env.reset(seed=2)
    env.state = env.state.replace(player_health=jnp.zeros_like(env.state.player_health))
    _, _, terminated, truncated, _ = env.step(0)
    assert (terminated, truncated) == (True, False)
    obs, _ = env.reset()
    _, _, terminated, truncated, _ = env.step(0)
    assert (terminated, truncated) == (False, False)
    assert int(env.state.timestep) == 1


def test_time_limit_truncates(env):
    env.reset(seed=3)
    limit = env._params.max_timesteps
    env.state = env.state.replace(timestep=jnp.asarray(limit - 1, dtype=env.state.timestep.dtype))
    _, _, terminated, truncated, _ = env.step(0)
    assert (terminated, truncated) == (False, True)


def test_light_channel_and_dark_cells(env):
    env.reset(seed=4)
    state = env.state
    level = int(state.player_level)
    light = state.light_map.at[level].set(0.37)
    row, col = (int(x) for x in state.player_position)
    # Darken the cell right of the player (grid cell (4, 6)).
    light = light.at[level, row, col + 1].set(0.03)
    env.state = state.replace(light_map=light)
    obs, *_ = env.step(0)  # NOOP leaves the light map alone
    grid = obs["grid"]
    lit = np.ones((9, 11), bool)
    lit[4, 6] = False
    assert np.all(grid[..., 3][lit] == 7)  # floor(0.37 / 0.05)
    assert grid[4, 6].tolist() == [0, 0, 0, 0]  # dark: no block/item/mob, light 0


def test_seeding_is_deterministic(env):
    first, _ = env.reset(seed=123)
    actions = [5, 1, 3, 5, 2, 4, 0, 5]
    run1 = [env.step(a)[0] for a in actions]
    second, _ = env.reset(seed=123)
    run2 = [env.step(a)[0] for a in actions]
    for a, b in zip([first, *run1], [second, *run2]):
        for key in a:
            np.testing.assert_array_equal(a[key], b[key])
    other, _ = env.reset(seed=124)
    assert not np.array_equal(first["grid"], other["grid"])
