"""Tests of the JAX-free multi-modal smoke environment (simulus.envs.smoke)."""

from __future__ import annotations

from collections import deque

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from gymnasium.utils.env_checker import check_env

from simulus.envs.smoke import SMOKE_ENV_ID, MultiModalSmokeEnv, register_smoke_envs


def _rollout(env, seed, n_steps, action_seed=0):
    """Observations, rewards and end flags of ``n_steps`` random steps (resetting when done)."""
    env.action_space.seed(action_seed)
    obs, _ = env.reset(seed=seed)
    trace = [obs]
    for _ in range(n_steps):
        obs, reward, terminated, truncated, _ = env.step(env.action_space.sample())
        trace.append((obs, reward, terminated, truncated))
        if terminated or truncated:
            trace.append(env.reset()[0])
    return trace


def _flatten(trace):
    out = []
    for item in trace:
        obs = item[0] if isinstance(item, tuple) else item
        out.extend(np.asarray(obs[k]).tobytes() for k in obs)
        if isinstance(item, tuple):
            out.append(item[1:])
    return out


@pytest.mark.parametrize("continuous", [False, True])
def test_spaces_match_observations_over_random_steps(continuous):
    env = MultiModalSmokeEnv(continuous_actions=continuous)
    space = env.observation_space
    assert isinstance(space, spaces.Dict)
    assert list(space.spaces) == ["vector", "categorical", "grid"]
    assert space["vector"].shape == (3,) and space["vector"].dtype == np.float32
    assert space["categorical"].nvec.tolist() == [3, 5]
    assert space["grid"].nvec.shape == (5, 5, 2)
    assert np.all(space["grid"].nvec[..., 0] == 4) and np.all(space["grid"].nvec[..., 1] == 3)
    if continuous:
        assert isinstance(env.action_space, spaces.Box) and env.action_space.shape == (2,)
        assert env.action_space.dtype == np.float32
        assert np.all(env.action_space.low == -1) and np.all(env.action_space.high == 1)
    else:
        assert isinstance(env.action_space, spaces.Discrete) and env.action_space.n == 4

    for item in _rollout(env, seed=0, n_steps=500):
        obs = item[0] if isinstance(item, tuple) else item
        assert list(obs) == ["vector", "categorical", "grid"]
        assert obs["categorical"].dtype == np.int64 and obs["grid"].dtype == np.int64
        assert space.contains(obs)
        # Exactly one agent on the board; one goal unless the agent stands on it.
        assert (obs["grid"][..., 0] == 3).sum() == 1
        assert (obs["grid"][..., 0] == 2).sum() <= 1


@pytest.mark.filterwarnings("ignore:.*Box observation space (minimum|maximum) value")
@pytest.mark.parametrize("continuous", [False, True])
def test_gymnasium_env_checker_passes(continuous):
    check_env(MultiModalSmokeEnv(continuous_actions=continuous), skip_render_check=True)


def test_seeding_is_deterministic():
    a = _flatten(_rollout(MultiModalSmokeEnv(), seed=7, n_steps=200))
    b = _flatten(_rollout(MultiModalSmokeEnv(), seed=7, n_steps=200))
    c = _flatten(_rollout(MultiModalSmokeEnv(), seed=8, n_steps=200))
    assert a == b
    assert a != c


def _shortest_path_actions(grid):
    """Discrete actions along a shortest agent->goal path, by BFS on the observed board."""
    board = grid[..., 0]
    start = tuple(np.argwhere(board == 3)[0])
    goal = tuple(np.argwhere(board == 2)[0])
    moves = [(-1, 0), (1, 0), (0, -1), (0, 1)]
    parent = {start: None}
    queue = deque([start])
    while queue:
        cell = queue.popleft()
        if cell == goal:
            break
        for action, (dr, dc) in enumerate(moves):
            nxt = (cell[0] + dr, cell[1] + dc)
            if 0 <= nxt[0] < board.shape[0] and 0 <= nxt[1] < board.shape[1] and board[nxt] != 1 and nxt not in parent:
                parent[nxt] = (cell, action)
                queue.append(nxt)
    actions, cell = [], goal
    while parent[cell] is not None:
        cell, action = parent[cell]
        actions.append(action)
    return actions[::-1]


@pytest.mark.parametrize("seed", range(10))
def test_reaching_the_goal_terminates_with_reward(seed):
    env = MultiModalSmokeEnv()
    obs, _ = env.reset(seed=seed)
    plan = _shortest_path_actions(obs["grid"])
    assert 1 <= len(plan) <= 8
    total = 0.0
    for i, action in enumerate(plan):
        obs, reward, terminated, truncated, _ = env.step(action)
        total += reward
        assert not truncated
        assert terminated is (i == len(plan) - 1)
    assert total > 0.5
    with pytest.raises(RuntimeError):
        env.step(0)


def test_episodes_truncate_at_50_steps():
    env = MultiModalSmokeEnv(continuous_actions=True)
    env.reset(seed=0)
    stay = np.zeros(2, np.float32)
    for t in range(1, 51):
        obs, reward, terminated, truncated, _ = env.step(stay)
        assert not terminated
        assert truncated is (t == 50)
        assert reward == pytest.approx(-0.01)
    assert obs["categorical"][1] == 4 and obs["vector"][2] == pytest.approx(1.0)


def test_random_episodes_end():
    env = MultiModalSmokeEnv()
    env.action_space.seed(0)
    for episode in range(20):
        env.reset(seed=episode)
        for t in range(1, 51):
            _, _, terminated, truncated, _ = env.step(env.action_space.sample())
            if terminated or truncated:
                break
        assert terminated or truncated
        assert t <= 50


def test_rewards_depend_on_actions():
    """On the same board, walking to the goal pays; standing still only costs time."""
    discrete = MultiModalSmokeEnv()
    obs, _ = discrete.reset(seed=3)
    good = sum(discrete.step(a)[1] for a in _shortest_path_actions(obs["grid"]))
    still = MultiModalSmokeEnv(continuous_actions=True)
    obs_still, _ = still.reset(seed=3)
    np.testing.assert_array_equal(obs["grid"], obs_still["grid"])  # same board for both action spaces
    bad = sum(still.step(np.zeros(2, np.float32))[1] for _ in range(50))
    assert good > 0.5 > -0.4 > bad


def test_register_is_idempotent_and_make_works():
    register_smoke_envs()
    register_smoke_envs()
    assert SMOKE_ENV_ID == "simulus/MultiModalSmoke-v0"
    env = gym.make(SMOKE_ENV_ID)
    obs, _ = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    assert isinstance(env.unwrapped, MultiModalSmokeEnv)
    env = gym.make(SMOKE_ENV_ID, continuous_actions=True)
    assert isinstance(env.action_space, spaces.Box)


def test_ansi_render():
    env = MultiModalSmokeEnv(render_mode="ansi")
    env.reset(seed=0)
    picture = env.render()
    assert picture.count("A") == 1 and picture.count("G") == 1 and len(picture.splitlines()) == 5
