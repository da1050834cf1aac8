"""Tests of the Craftax wrapper (simulus.envs.craftax).

Everything but the missing-extra test is skipped unless the optional extra is
installed (``pip install 'simulus[craftax]'``). One environment is shared by
the whole module (every env of a process shares the jitted reset and step):
compiling them takes about a minute on a CPU the first time; later runs load them
from the persistent JAX compilation cache (``~/.cache/simulus/jax`` or
``$SIMULUS_JAX_CACHE``) in a few seconds.
"""

from __future__ import annotations

import sys

import numpy as np
import pytest
from gymnasium import spaces

from simulus.envs.craftax import CRAFTAX_GRID_VOCAB, make_craftax_env

SKIP_REASON = "Craftax tests need the optional extra: pip install 'simulus[craftax]'"


@pytest.fixture(scope="module")
def env():
    pytest.importorskip("craftax", reason=SKIP_REASON)
    env = make_craftax_env(seed=0)
    yield env
    env.close()


@pytest.fixture(scope="module")
def jnp():
    return pytest.importorskip("jax.numpy", reason=SKIP_REASON)


def test_missing_extra_raises_import_error_naming_it(monkeypatch):
    for name in [m for m in sys.modules if m == "craftax" or m.startswith("craftax.")] + ["craftax"]:
        monkeypatch.setitem(sys.modules, name, None)
    with pytest.raises(ImportError, match=r"pip install 'simulus\[craftax\]'"):
        make_craftax_env()


def test_spaces_split_into_147_tokens_and_43_actions(env):
    space = env.observation_space
    assert list(space.spaces) == ["vector", "categorical", "grid"]
    grid = space["grid"].nvec
    assert grid.shape == (9, 11, 4)
    tokens = grid.shape[0] * grid.shape[1] + space["categorical"].nvec.shape[0] + space["vector"].shape[0]
    assert (grid.shape[0] * grid.shape[1], space["categorical"].nvec.shape[0], space["vector"].shape[0]) == (99, 1, 47)
    assert tokens == 147
    assert np.all(grid == np.array(CRAFTAX_GRID_VOCAB)) and CRAFTAX_GRID_VOCAB == (37, 5, 40, 20)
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


def test_tokens_match_the_flat_symbolic_observation(env):
    """Decode craftax's own flat observation independently and compare with the tokens."""
    import jax

    get_obs = jax.jit(env.craftax_env.get_obs)
    obs, _ = env.reset(seed=5)
    rng = np.random.default_rng(5)
    checked_mob_cells = 0
    for t in range(120):
        if t:
            obs, _, terminated, truncated, _ = env.step(int(rng.choice([1, 2, 3, 4, 5])))
            if terminated or truncated:
                obs, _ = env.reset()
        flat = np.asarray(get_obs(env.state))
        assert flat.shape == (9 * 11 * 83 + 51,)
        cells, features = flat[: 9 * 11 * 83].reshape(9, 11, 83), flat[9 * 11 * 83 :]
        grid = obs["grid"]
        for channel, (lo, hi) in enumerate([(0, 37), (37, 42)]):
            one_hot = cells[..., lo:hi]
            expected = np.where(one_hot.any(-1), one_hot.argmax(-1), 0)
            np.testing.assert_array_equal(grid[..., channel], expected)
        mobs = cells[..., 42:82]
        expected_mob = np.where(mobs.any(-1), mobs.argmax(-1) + 1, 0)
        np.testing.assert_array_equal(grid[..., 2], expected_mob)
        checked_mob_cells += int((expected_mob > 0).sum())
        np.testing.assert_array_equal(grid[..., 3] > 0, cells[..., 82] > 0)
        assert obs["categorical"][0] == features[31:35].argmax() == int(env.state.player_direction) - 1
        np.testing.assert_allclose(obs["vector"], np.concatenate([features[:31], features[35:]]), rtol=1e-6, atol=1e-7)
    assert checked_mob_cells > 0


def test_forced_death_terminates_and_reset_starts_a_new_world(env, jnp):
    env.reset(seed=2)
    env.state = env.state.replace(player_health=jnp.zeros_like(env.state.player_health))
    _, _, terminated, truncated, _ = env.step(0)
    assert (terminated, truncated) == (True, False)
    env.reset()
    _, _, terminated, truncated, _ = env.step(0)
    assert (terminated, truncated) == (False, False)
    assert int(env.state.timestep) == 1


def test_time_limit_truncates(env, jnp):
    env.reset(seed=3)
    limit = env.env_params.max_timesteps
    env.state = env.state.replace(timestep=jnp.asarray(limit - 1, dtype=env.state.timestep.dtype))
    _, _, terminated, truncated, _ = env.step(0)
    assert (terminated, truncated) == (False, True)


def test_light_level_channel_and_dark_cells(env):
    env.reset(seed=4)
    state = env.state
    level = int(state.player_level)
    row, col = (int(x) for x in state.player_position)
    light = state.light_map.at[level].set(0.37)
    light = light.at[level, row, col + 1].set(0.03)  # darken the cell right of the player
    env.state = state.replace(light_map=light)
    obs, *_ = env.step(0)  # NOOP leaves the light map alone
    grid = obs["grid"]
    lit = np.ones((9, 11), bool)
    lit[4, 6] = False  # the player sits at (4, 5) of the 9 x 11 view
    assert np.all(grid[..., 3][lit] == 7)  # floor(0.37 / 0.05)
    assert grid[4, 6].tolist() == [0, 0, 0, 0]  # dark: no block / item / mob, light level 0


@pytest.mark.filterwarnings("ignore:.*Box observation space (minimum|maximum) value")
def test_gymnasium_env_checker_passes(env):
    from gymnasium.utils.env_checker import check_env

    check_env(env, skip_render_check=True)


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


def test_spec_recreates_the_env(env):
    import gymnasium as gym

    rebuilt = gym.make(env.spec)
    try:
        assert rebuilt.observation_space == env.observation_space
        assert rebuilt.action_space == env.action_space
        first, _ = env.reset(seed=7)
        again, _ = rebuilt.reset(seed=7)
        for key in first:
            np.testing.assert_array_equal(first[key], again[key])
    finally:
        rebuilt.close()


def test_envs_share_the_jitted_game_and_keep_their_own_worlds(env):
    """A second env (an evaluation builds ``num_envs`` of them) reuses the first one's traced
    reset and step, and interleaving the two gives each the stream it gives alone."""
    other = make_craftax_env(seed=1)
    try:
        assert other._step_fn is env._step_fn and other._reset_fn is env._reset_fn
        actions = [5, 1, 3, 5, 2]
        alone = [env.reset(seed=11)[0]] + [env.step(a)[0] for a in actions]
        mine, theirs = [env.reset(seed=11)[0]], [other.reset(seed=12)[0]]
        for a in actions:
            mine.append(env.step(a)[0])
            theirs.append(other.step(4)[0])
        for a, b in zip(alone, mine):
            for key in a:
                np.testing.assert_array_equal(a[key], b[key])
        assert not np.array_equal(mine[0]["grid"], theirs[0]["grid"])
    finally:
        other.close()
