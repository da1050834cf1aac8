"""Tests of the Atari 100K environment protocol (``simulus.envs.atari``).

Most tests run the real Breakout ROM (shipped with ale-py); a few use a small
stand-in env where exact frame contents or rewards must be controlled.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np
import pytest

pytest.importorskip("ale_py")
cv2 = pytest.importorskip("cv2")
gymnasium = pytest.importorskip("gymnasium")

from simulus.envs.atari import (  # noqa: E402
    ATARI_GAMES,
    AtariProtocol,
    AtariProtocolWrapper,
    atari_action_space,
    atari_observation_space,
    make_atari_env,
    resolve_atari_game,
)

GAME = "Breakout"  # 5 lives, 4 minimal actions (NOOP, FIRE, RIGHT, LEFT)


@contextmanager
def atari(game: str = GAME, **kwargs: Any) -> Iterator[AtariProtocolWrapper]:
    """Build an Atari env with :func:`make_atari_env` and close it afterwards."""
    env = make_atari_env(game, **kwargs)
    try:
        yield env
    finally:
        env.close()


def record_base_steps(env: AtariProtocolWrapper) -> list[tuple[int, np.ndarray]]:
    """Record ``(action, raw frame)`` of every raw-env step taken by ``env``."""
    calls: list[tuple[int, np.ndarray]] = []
    base = env.env
    original_step = base.step

    def step(action):
        result = original_step(action)
        calls.append((int(action), result[0].copy()))
        return result

    base.step = step  # instance attribute shadows the method
    return calls


def add_reward_to_base(env: AtariProtocolWrapper, reward: float) -> None:
    """Make every raw frame of ``env`` yield ``reward`` instead of the game's reward."""
    base = env.env
    original_step = base.step

    def step(action):
        obs, _, terminated, truncated, info = original_step(action)
        return obs, reward, terminated, truncated, info

    base.step = step


def expected_image(frame: np.ndarray, size: int = 64) -> np.ndarray:
    """The protocol's resize of one raw frame."""
    return cv2.resize(frame, (size, size), interpolation=cv2.INTER_AREA)


def run_until_life_loss(env: AtariProtocolWrapper, max_steps: int = 3000):
    """Step ``env`` with seeded random actions until a life is lost."""
    rng = np.random.default_rng(0)
    for step in range(1, max_steps + 1):
        result = env.step(int(rng.integers(env.action_space.n)))
        if result[4]["life_loss"]:
            return step, result
        assert not (result[2] or result[3]), "episode ended without a life loss"
    pytest.fail(f"no life lost in {max_steps} random steps")


# --------------------------------------------------------------------------- names


def test_games_list_is_the_atari_100k_suite():
    assert len(ATARI_GAMES) == 26 and len(set(ATARI_GAMES)) == 26
    assert {"Breakout", "Pong", "UpNDown", "Jamesbond", "MsPacman"} <= set(ATARI_GAMES)
    assert resolve_atari_game("JamesBond") == "Jamesbond"  # paper spelling
    assert resolve_atari_game("breakout") == "Breakout"


@pytest.mark.parametrize("name, canonical", [
    ("breakout", "Breakout"), ("ALE/Breakout-v5", "Breakout"), ("BreakoutNoFrameskip-v4", "Breakout"),
    ("SpaceInvaders", "SpaceInvaders"), ("space_invaders", "SpaceInvaders"), ("ALE/MontezumaRevenge-v5",
    "MontezumaRevenge"), ("ms_pacman", "MsPacman"), ("up_n_down", "UpNDown")])
def test_any_ale_game_resolves_as_users_write_it(name, canonical):
    assert resolve_atari_game(name) == canonical


def test_every_ale_game_is_known_and_the_26_are_among_them():
    from simulus.envs.atari import ale_games, is_atari_100k_game

    games = ale_games()
    assert len(games) >= 100 and set(ATARI_GAMES) <= set(games)
    assert is_atari_100k_game("ALE/Pong-v5") and not is_atari_100k_game("SpaceInvaders")


def test_unknown_game_raises_clear_error():
    with pytest.raises(ValueError) as excinfo:
        make_atari_env("SpaceInvaderz", train=True)
    message = str(excinfo.value)
    assert "SpaceInvaderz" in message
    for game in ("Alien", "Breakout", "UpNDown"):
        assert game in message


# --------------------------------------------------------------------------- spaces


@pytest.mark.parametrize("train", [True, False])
def test_spaces_frames_and_sticky_actions(train):
    with atari(train=train, seed=0) as env:
        ale = env.unwrapped.ale
        assert ale.getFloat("repeat_action_probability") == 0.0
        assert isinstance(env.observation_space, gymnasium.spaces.Dict)
        assert env.observation_space == atari_observation_space(64)
        assert env.action_space == gymnasium.spaces.Discrete(len(ale.getMinimalActionSet()))
        assert env.action_space.n == 4 < len(ale.getLegalActionSet())
        assert env.action_space == atari_action_space(GAME)

        obs, info = env.reset()
        assert set(obs) == {"image"}
        assert obs["image"].shape == (64, 64, 3) and obs["image"].dtype == np.uint8
        assert obs in env.observation_space
        assert {"raw_reward", "lives", "episode_frame_number", "noops"} <= set(info)

        frame_before = info["episode_frame_number"]
        obs, reward, terminated, truncated, info = env.step(1)
        assert obs["image"].shape == (64, 64, 3) and obs["image"].dtype == np.uint8
        assert obs in env.observation_space
        assert {"raw_reward", "lives", "episode_frame_number"} <= set(info)
        assert info["episode_frame_number"] - frame_before == 4  # frame skip 4
        assert isinstance(reward, float) and not (terminated or truncated)


def test_size_parameter():
    with atari(train=False, seed=0, size=32) as env:
        obs, _ = env.reset()
        assert obs["image"].shape == (32, 32, 3)
        assert env.observation_space["image"].shape == (32, 32, 3)


# --------------------------------------------------------------------------- no-ops


def test_test_reset_takes_exactly_one_noop():
    with atari(train=False) as env:
        calls = record_base_steps(env)
        for seed in range(5):
            calls.clear()
            _, info = env.reset(seed=seed)
            assert [action for action, _ in calls] == [0]
            assert info["noops"] == 1
            assert info["episode_frame_number"] == 1


def test_train_reset_takes_between_1_and_30_noops():
    counts = []
    with atari(train=True) as env:
        calls = record_base_steps(env)
        for seed in range(15):
            calls.clear()
            _, info = env.reset(seed=seed)
            assert all(action == 0 for action, _ in calls)  # only NOOPs
            assert len(calls) == info["noops"] == info["episode_frame_number"]
            counts.append(len(calls))
    assert all(1 <= count <= 30 for count in counts)
    assert len(set(counts)) > 1  # really random


def test_seeding_is_reproducible():
    outcomes = []
    for _ in range(2):
        with atari(train=True, seed=123) as env:
            obs, info = env.reset()
            obs, *_ = env.step(1)
            outcomes.append((info["noops"], obs["image"]))
    assert outcomes[0][0] == outcomes[1][0]
    np.testing.assert_array_equal(outcomes[0][1], outcomes[1][1])


# --------------------------------------------------------------------------- frames


def test_observation_is_max_over_last_two_raw_frames():
    with atari(train=False, seed=0) as env:
        calls = record_base_steps(env)
        obs, _ = env.reset()
        # reset observation: last no-op frame pooled with the reset frame
        assert len(calls) == 1
        informative = 0
        for step in range(30):
            calls.clear()
            obs, *_ = env.step(1 if step == 0 else 2 + step % 2)  # FIRE, then move
            assert len(calls) == 4
            pooled = np.maximum(calls[-2][1], calls[-1][1])
            np.testing.assert_array_equal(obs["image"], expected_image(pooled))
            informative += not np.array_equal(
                expected_image(pooled), expected_image(calls[-1][1])
            )
        assert informative > 0  # the check above can tell pooling from "last frame"


class FakeAle(gymnasium.Env):
    """Stand-in raw env: frame ``t`` has a bright block at a ``t``-dependent place.

    The game ends after ``game_length`` raw frames; every raw frame yields
    ``reward``.
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(self, game_length: int = 1000, reward: float = 0.0) -> None:
        self.observation_space = gymnasium.spaces.Box(0, 255, (210, 160, 3), np.uint8)
        self.action_space = gymnasium.spaces.Discrete(4)
        self.game_length = game_length
        self.reward = reward
        self.t = 0

    def frame(self) -> np.ndarray:
        frame = np.zeros((210, 160, 3), np.uint8)
        row = (self.t * 20) % 200
        frame[row : row + 10, :, self.t % 3] = 50 + self.t % 200
        return frame

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return self.frame(), {"lives": 3, "episode_frame_number": 0}

    def step(self, action):
        self.t += 1
        over = self.t >= self.game_length
        info = {"lives": 3, "episode_frame_number": self.t}
        return self.frame(), self.reward, over, False, info


def test_max_pool_and_early_game_over_with_stand_in_env():
    fake = FakeAle(game_length=1 + 4 + 2, reward=2.0)  # 1 no-op, 1 full step, 2 frames
    env = AtariProtocolWrapper(fake, AtariProtocol.for_split(False), seed=0)
    frames = {}
    original_frame = fake.frame

    def frame():
        frames[fake.t] = original_frame()
        return frames[fake.t]

    fake.frame = frame
    obs, _ = env.reset()
    np.testing.assert_array_equal(
        obs["image"], expected_image(np.maximum(frames[0], frames[1]))
    )
    obs, reward, terminated, truncated, info = env.step(0)
    pooled = np.maximum(frames[4], frames[5])
    np.testing.assert_array_equal(obs["image"], expected_image(pooled))
    assert not np.array_equal(expected_image(pooled), expected_image(frames[5]))
    assert reward == info["raw_reward"] == 8.0 and not (terminated or truncated)
    # the game ends on the 2nd raw frame of this step: pool frames 6 and 7
    obs, reward, terminated, truncated, info = env.step(0)
    np.testing.assert_array_equal(
        obs["image"], expected_image(np.maximum(frames[6], frames[7]))
    )
    assert terminated and not truncated and info["game_over"]
    assert reward == info["raw_reward"] == 4.0
    with pytest.raises(RuntimeError):
        env.step(0)


# --------------------------------------------------------------------------- life loss


def test_training_episode_ends_on_life_loss_but_the_game_goes_on():
    """SPEC 8: a lost life is a terminal for learning; the next reset is a soft one."""
    with atari(train=True, seed=0) as env:
        env.reset()
        _, (_, _, terminated, truncated, info) = run_until_life_loss(env)
        assert terminated and not truncated
        assert info["lives"] == 4 and not info["game_over"]
        assert "game_return" not in info  # the game is not over
        assert not env.unwrapped.ale.game_over()
        with pytest.raises(RuntimeError):
            env.step(0)
        frame_before = info["episode_frame_number"]
        _, info = env.reset()
        assert info["soft_reset"] and info["noops"] == 0
        assert info["lives"] == 4  # the same game, one life down ...
        assert info["episode_frame_number"] == frame_before + 4  # ... one NOOP agent step later


def test_soft_reset_observation_is_the_next_frame_of_the_same_game():
    with atari(train=True, seed=0) as env:
        env.reset()
        run_until_life_loss(env)
        calls = record_base_steps(env)
        base_resets = []
        original_reset = env.env.reset
        env.env.reset = lambda **kw: base_resets.append(kw) or original_reset(**kw)
        obs, info = env.reset()
        assert base_resets == []  # the emulator was not reset
        assert [action for action, _ in calls] == [0, 0, 0, 0]  # one NOOP agent step
        pooled = np.maximum(calls[-2][1], calls[-1][1])
        np.testing.assert_array_equal(obs["image"], expected_image(pooled))


def test_seeded_or_full_reset_after_life_loss_starts_a_new_game():
    for kwargs in ({"seed": 3}, {"options": {"full_reset": True}}):
        with atari(train=True, seed=0) as env:
            env.reset()
            run_until_life_loss(env)
            _, info = env.reset(**kwargs)
            assert not info["soft_reset"] and info["lives"] == 5
            assert info["episode_frame_number"] == info["noops"] >= 1


def test_lives_fall_within_one_game_and_refill_only_after_game_over():
    """Consecutive training episodes under a random policy, checked on raw ALE."""
    rng = np.random.default_rng(1)
    with atari(train=True, seed=1) as env:
        _, info = env.reset()
        ale = env.unwrapped.ale
        assert info["lives"] == ale.lives() == 5
        games, lives_seen, episode_ends = 0, [], []
        for _ in range(3000):
            _, _, terminated, truncated, info = env.step(int(rng.integers(env.action_space.n)))
            lives_seen.append(ale.lives())
            if terminated or truncated:
                ended = dict(info)
                _, info = env.reset()
                episode_ends.append((ended, info))
                if ended["game_over"] or truncated:
                    games += 1
                    assert "game_return" in ended and not info["soft_reset"]
                    assert info["lives"] == 5 == ale.lives()
                else:  # a life lost: the next episode continues the same game
                    assert ended["life_loss"] and "game_return" not in ended
                    assert info["soft_reset"] and info["lives"] == ended["lives"] == ale.lives() < 5
                    assert info["game_step"] == ended["game_step"] + 1
        assert games >= 2 and len(episode_ends) >= 5 * games
        # most training frames now show fewer than full lives (it was 0% with full resets)
        assert np.mean(np.asarray(lives_seen) < 5) > 0.5


def test_game_return_sums_the_raw_rewards_of_all_lives():
    with atari(train=True, seed=2) as env:
        env.reset()
        add_reward_to_base(env, 1.0)  # every raw frame: +1, clipped to +1 per agent step
        rng = np.random.default_rng(2)
        total = steps = 0.0
        for _ in range(5000):
            _, reward, terminated, truncated, info = env.step(int(rng.integers(env.action_space.n)))
            total += info["raw_reward"]
            steps += 1
            assert reward == 1.0
            if "game_return" in info:
                break
            if terminated or truncated:
                _, reset_info = env.reset()
                total += reset_info["raw_reward"]  # the soft reset's NOOP step
                steps += 1
        assert info["game_over"]
        assert info["game_return"] == total and info["game_length"] == steps == info["game_step"]


def test_training_time_limit_counts_the_frames_of_the_whole_game():
    with atari(train=True, seed=0, max_frames_train=60 * 4) as env:
        env.reset()
        rng = np.random.default_rng(0)
        lives_lost, agent_steps = 0, 0
        while True:
            _, _, terminated, truncated, info = env.step(int(rng.integers(env.action_space.n)))
            agent_steps += 1
            if terminated:
                assert info["life_loss"] and not info["game_over"]
                lives_lost += 1
                _, reset_info = env.reset()
                agent_steps += 1  # the soft reset's NOOP step is part of the game
                assert reset_info["soft_reset"]
            elif truncated:
                break
        assert lives_lost >= 1  # the limit spanned several lives ...
        assert agent_steps == info["game_step"] == info["game_length"] == 60  # ... and counted all of them
        _, info = env.reset()
        assert not info["soft_reset"] and info["lives"] == 5


def test_test_episode_continues_after_life_loss():
    with atari(train=False, seed=0) as env:
        env.reset()
        _, (_, _, terminated, truncated, info) = run_until_life_loss(env)
        assert info["lives"] == 4
        assert not terminated and not truncated
        *_, info = env.step(1)  # the episode goes on
        assert info["lives"] == 4


def test_test_episode_is_a_whole_game():
    rng = np.random.default_rng(0)
    with atari(train=False, seed=0) as env:
        env.reset()
        life_losses, total = 0, 0.0
        for _ in range(5000):
            _, reward, terminated, truncated, info = env.step(int(rng.integers(env.action_space.n)))
            total += reward
            life_losses += info["life_loss"]
            if terminated or truncated:
                break
        assert terminated and info["game_over"] and info["lives"] == 0
        assert life_losses == 5  # never stopped at any of them
        assert info["game_return"] == total


# --------------------------------------------------------------------------- rewards


@pytest.mark.parametrize("raw, clipped", [(5.0, 1.0), (-3.0, -1.0), (0.0, 0.0)])
def test_rewards_clipped_in_training_only(raw, clipped):
    for train, expected in ((True, clipped), (False, 4 * raw)):
        with atari(train=train, seed=0) as env:
            env.reset()
            add_reward_to_base(env, raw)
            _, reward, _, _, info = env.step(0)
            assert info["raw_reward"] == 4 * raw
            assert reward == expected


# --------------------------------------------------------------------------- limits


@pytest.mark.parametrize("train", [True, False])
def test_truncation_at_frame_limit(train):
    limit = {"max_frames_train": 40} if train else {"max_frames_test": 20}
    steps = 10 if train else 5
    with atari(train=train, seed=0, **limit) as env:
        assert env.max_episode_steps == steps
        for _ in range(2):  # also after a reset
            env.reset()
            for step in range(1, steps + 1):
                # NOOP never launches the Breakout ball, so no life can be lost
                _, _, terminated, truncated, info = env.step(0)
                assert not terminated
                assert truncated == (step == steps)
                assert info["episode_step"] == step


def test_default_episode_limits():
    assert AtariProtocol.for_split(True).max_episode_steps == 20_000 // 4
    assert AtariProtocol.for_split(False).max_episode_steps == 108_000 // 4


def test_train_and_test_differ_exactly_in_protocol_fields():
    train, test = AtariProtocol.for_split(True), AtariProtocol.for_split(False)
    differing = {
        field.name
        for field in dataclasses.fields(AtariProtocol)
        if getattr(train, field.name) != getattr(test, field.name)
    }
    assert differing == {"noop_max", "max_frames", "terminate_on_life_loss", "clip_reward"}
    assert (train.noop_max, test.noop_max) == (30, 1)
    assert (train.max_frames, test.max_frames) == (20_000, 108_000)
    assert train.terminate_on_life_loss and not test.terminate_on_life_loss
    assert train.clip_reward and not test.clip_reward
    assert (train.size, train.frame_skip) == (test.size, test.frame_skip) == (64, 4)


# --------------------------------------------------------------------------- all games


def test_all_26_games_construct_and_reset():
    for game in ATARI_GAMES:
        with atari(game, train=False, seed=0) as env:
            ale = env.unwrapped.ale
            assert env.unwrapped.get_action_meanings()[0] == "NOOP", game
            assert env.action_space.n == len(ale.getMinimalActionSet()), game
            assert ale.getFloat("repeat_action_probability") == 0.0, game
            obs, info = env.reset()
            assert obs["image"].shape == (64, 64, 3), game
            assert obs["image"].dtype == np.uint8, game
            assert info["noops"] == 1, game


def test_passes_gymnasium_env_checker_and_spec_rebuilds_env():
    from gymnasium.utils.env_checker import check_env

    with atari("Pong", train=True, seed=1) as env:
        with pytest.warns(UserWarning, match="different from the unwrapped"):
            check_env(env, skip_render_check=True)
        rebuilt = env.spec.make()
        try:
            assert isinstance(rebuilt, AtariProtocolWrapper)
            assert rebuilt.protocol == env.protocol
        finally:
            rebuilt.close()


# --------------------------------------------------------------------------- any ALE game

OTHER_GAMES = ("SpaceInvaders", "MontezumaRevenge", "Pitfall", "Enduro", "Tetris", "Skiing")


@pytest.mark.parametrize("game", OTHER_GAMES)
def test_other_ale_games_run_under_the_same_protocol(game):
    for train in (True, False):
        with atari(game, train=train, seed=0) as env:
            assert env.unwrapped.ale.getFloat("repeat_action_probability") == 0.0
            assert env.action_space.n == len(env.unwrapped.ale.getMinimalActionSet())
            obs, info = env.reset()
            assert obs["image"].shape == (64, 64, 3) and (info["noops"] == 1) != train
            for _ in range(20):
                *_, terminated, truncated, _ = env.step(env.action_space.sample())
                if terminated or truncated:
                    env.reset()


def test_games_without_noop_need_the_full_action_set():
    with pytest.raises(ValueError, match="full_action_space"):
        make_atari_env("Backgammon", train=True)
    with atari("Backgammon", train=True, seed=0, full_action_space=True) as env:
        assert env.action_space.n == 18
        env.reset()
        env.step(0)


@pytest.mark.slow
def test_every_ale_game_constructs_and_steps():
    from simulus.envs.atari import ale_games

    for game in ale_games():
        kwargs = {"full_action_space": True} if game in ("Backgammon", "VideoCheckers") else {}
        with atari(game, train=True, seed=0, **kwargs) as env:
            env.reset()
            for _ in range(5):
                *_, terminated, truncated, _ = env.step(env.action_space.sample())
                if terminated or truncated:
                    env.reset()


def test_registry_routes_every_spelling_to_the_protocol_and_reports_by_benchmark():
    from simulus.envs.registry import EnvConfig, benchmark_of, canonical_env_id, env_kind, make_env

    for env_id in ("Breakout", "breakout", "ALE/Breakout-v5", "SpaceInvaders", "ALE/SpaceInvaders-v5"):
        assert env_kind(env_id) == "atari"
        env = make_env(EnvConfig(env_id), train=True, seed=0)
        try:
            assert isinstance(env, AtariProtocolWrapper) and env.protocol.terminate_on_life_loss
        finally:
            env.close()
    assert benchmark_of("breakout") == benchmark_of("ALE/Pong-v5") == "atari"  # human-normalised
    assert benchmark_of("SpaceInvaders") == "gym"  # no human reference: raw scores
    assert canonical_env_id("ALE/SpaceInvaders-v5") == "SpaceInvaders"
    assert env_kind("CartPole-v1") == "gym"
