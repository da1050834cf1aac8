"""Observation mapping declared in the env config (``data.env.observation``), pixel
observations from any gymnasium env (``data.env.pixels``), and the space guards of
``simulus.envs.spaces`` (Discrete actions with a start, non-RGB uint8 frames, non-numeric Boxes)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces

from envcheck import assert_recreates, check_quietly
from helpers.tiny import fit

from simulus.envs.registry import EnvConfig, env_specs, make_env
from simulus.envs.spaces import (CanonicalObservation, ShiftDiscreteActions, UnsupportedSpaceError,
                                 action_spec_from_space, obs_spec_from_space)

MINIGRID = "MiniGrid-Empty-6x6-v0"
MINIGRID_DECL = {"image": {"modality": "grid", "vocab": [11, 6, 3]}, "direction": {"modality": "categorical"},
                 "mission": "drop"}
MINIGRID_CLI = "{image: {modality: grid, vocab: [11, 6, 3]}, direction: {modality: categorical}, mission: drop}"


class SpaceEnv(gym.Env):
    """Random observations of ``observation_space``; records every action it receives."""

    def __init__(self, observation_space, action_space=spaces.Discrete(2)):
        self.observation_space, self.action_space = observation_space, action_space
        self.received = []

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        if seed is not None:
            self.observation_space.seed(seed)
        return self.observation_space.sample(), {}

    def step(self, action):
        self.received.append(action)
        return self.observation_space.sample(), 0.0, False, False, {}


class FixedObsEnv(SpaceEnv):
    """Always observes ``value``."""

    def __init__(self, observation_space, value):
        super().__init__(observation_space)
        self.value = value

    def reset(self, *, seed=None, options=None):
        return self.value, {}

    def step(self, action):
        return self.value, 0.0, False, False, {}


# ---------------------------------------------------------------- MiniGrid
@pytest.fixture
def minigrid():
    return pytest.importorskip("minigrid", reason="needs the minigrid extra: pip install 'simulus[minigrid]'")


def test_minigrid_declared_maps_to_grid_and_categorical(minigrid):
    env = make_env(EnvConfig(MINIGRID, observation=MINIGRID_DECL), seed=0)
    space = env.observation_space
    assert list(space.spaces) == ["categorical", "grid"]
    assert space["categorical"] == spaces.MultiDiscrete([4])
    assert space["grid"] == spaces.MultiDiscrete(np.broadcast_to([11, 6, 3], (7, 7, 3)))
    obs_spec, act_spec = env_specs(env)
    assert obs_spec["grid"].shape == (7, 7) and obs_spec["grid"].vocab == (11, 6, 3)
    assert obs_spec["categorical"].vocab == (4,) and act_spec.n == 7
    raw = env.unwrapped
    obs, _ = env.reset(seed=0)
    env.action_space.seed(0)
    for _ in range(200):
        # the tokens are the env's own ids: grid == the raw image, categorical == the direction
        assert space.contains(obs) and obs["grid"].dtype == np.int64
        np.testing.assert_array_equal(obs["grid"], raw.gen_obs()["image"])
        assert obs["categorical"].tolist() == [raw.agent_dir]
        obs, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            obs, _ = env.reset()


def test_minigrid_passes_the_checker_and_recreates(minigrid):
    env = make_env(EnvConfig(MINIGRID, observation=MINIGRID_DECL), seed=0)
    check_quietly(env)
    assert_recreates(env, seed=3)
    assert env.spec.additional_wrappers[-1].kwargs == {"observation": MINIGRID_DECL}


def test_minigrid_undeclared_is_refused_naming_the_key(minigrid):
    with pytest.raises(UnsupportedSpaceError, match="'mission'") as err:
        make_env(EnvConfig(MINIGRID))
    assert "observation: {mission: drop}" in str(err.value) and "vocab" in str(err.value)


def test_minigrid_wrong_vocab_is_caught_at_the_first_observation(minigrid):
    decl = {**MINIGRID_DECL, "image": {"modality": "grid", "vocab": [5, 6, 3]}}
    env = make_env(EnvConfig(MINIGRID, observation=decl))
    with pytest.raises(ValueError, match=r"'image' \(grid\): channel 0 has value 8 .*\[5, 6, 3\]"):
        env.reset(seed=0)  # the goal (object id 8) is in view from the start


def test_unknown_declared_key_lists_the_env_keys(minigrid):
    with pytest.raises(ValueError, match=r"\['imgae'\].*\['direction', 'image', 'mission'\]"):
        make_env(EnvConfig(MINIGRID, observation={"imgae": "drop"}))


# ---------------------------------------------------------------- synthetic envs
def test_integer_box_grid_with_one_channel_and_drop():
    space = spaces.Dict({"board": spaces.Box(0, 9, (3, 4), np.int32), "note": spaces.Text(8),
                         "level": spaces.Box(0, 100, (2,), np.int64), "pos": spaces.Box(-1, 1, (2,)),
                         "vel": spaces.Box(-1, 1, (1,))})
    decl = {"board": {"modality": "grid", "vocab": [10]}, "note": "drop",
            "level": {"modality": "categorical", "vocab": 101}}
    env = CanonicalObservation(SpaceEnv(space), observation=decl)
    spec = obs_spec_from_space(env.observation_space)
    assert spec.kinds == ("vector", "categorical", "grid")
    assert spec["grid"].shape == (3, 4) and spec["grid"].vocab == (10,)
    assert spec["categorical"].vocab == (101, 101) and spec["vector"].shape == (3,)
    raw = space.sample()
    obs = env.observation(raw)
    assert obs["grid"].shape == (3, 4, 1) and obs["grid"].dtype == np.int64
    np.testing.assert_array_equal(obs["grid"][..., 0], raw["board"])
    np.testing.assert_array_equal(obs["vector"], np.concatenate([raw["pos"], raw["vel"]]))  # key order
    np.testing.assert_array_equal(obs["categorical"], raw["level"])
    assert env.observation_space.contains(obs)
    with pytest.raises(UnsupportedSpaceError, match="'note'.*Text"):
        CanonicalObservation(SpaceEnv(space), observation={k: v for k, v in decl.items() if k != "note"})


def test_out_of_vocab_value_names_key_channel_value_and_vocab():
    space = spaces.Dict({"map": spaces.Box(0, 255, (2, 2, 2), np.uint8), "kind": spaces.Box(0, 9, (3,), np.int64)})
    value = {"map": np.zeros((2, 2, 2), np.uint8), "kind": np.array([0, 1, 2])}
    value["map"][1, 0, 1] = 7
    env = CanonicalObservation(FixedObsEnv(space, value), observation={"map": {"modality": "grid", "vocab": [4, 5]},
                                                                       "kind": {"modality": "categorical", "vocab": 3}})
    with pytest.raises(ValueError, match=r"'map' \(grid\): channel 1 has value 7 at cell \(1, 0\).*\[4, 5\]"):
        env.reset()
    value["map"][1, 0, 1], value["kind"][2] = 4, 5
    with pytest.raises(ValueError, match=r"'kind' \(categorical\): variable 2 has value 5"):
        env.reset()


def test_declaration_errors_are_clear():
    space = spaces.Dict({"a": spaces.Box(-1, 1, (2,)), "b": spaces.Box(0, 3, (2, 2), np.int64)})
    cases = [({"a": {"modality": "tokens"}}, ValueError, "unknown modality 'tokens'"),
             ({"a": {"modality": "vector", "vocab": 3}}, ValueError, "vocab only applies"),
             ({"b": {"modality": "grid", "vocb": [4]}}, ValueError, r"unknown fields \['vocb'\]"),
             ({"b": {"modality": "grid"}}, UnsupportedSpaceError, "'b'.*needs one vocabulary size per channel"),
             ({"b": {"modality": "grid", "vocab": [4, 4]}}, ValueError, "needs 1 entries"),
             ({"a": {"modality": "grid", "vocab": [4]}}, UnsupportedSpaceError, "'a' declared grid"),
             ({"a": "drop", "b": "drop"}, UnsupportedSpaceError, "nothing is left")]
    for decl, error, message in cases:
        with pytest.raises(error, match=message):
            CanonicalObservation(SpaceEnv(space), observation=decl)
    with pytest.raises(ValueError, match="smaller than what its space"):
        CanonicalObservation(SpaceEnv(spaces.MultiDiscrete([4, 9])), observation={"obs": {"modality": "categorical",
                                                                                          "vocab": [4, 5]}})


def test_non_dict_observation_is_declared_under_obs():
    env = CanonicalObservation(SpaceEnv(spaces.Box(0, 4, (3, 3), np.int64)),
                               observation={"obs": {"modality": "grid", "vocab": 5}})
    assert obs_spec_from_space(env.observation_space)["grid"].vocab == (5,)
    with pytest.raises(ValueError, match="not a Dict.*under the key 'obs'"):
        CanonicalObservation(SpaceEnv(spaces.Box(-1, 1, (3,))), observation={"state": {"modality": "vector"}})


def test_multidiscrete_and_discrete_start_offsets_are_removed():
    space = spaces.Dict({"d": spaces.Discrete(3, start=-1), "m": spaces.MultiDiscrete([2, 4], start=[5, 1])})
    env = CanonicalObservation(FixedObsEnv(space, {"d": np.int64(1), "m": np.array([6, 1])}))
    assert env.observation_space["categorical"] == spaces.MultiDiscrete([3, 2, 4])
    assert env.reset()[0]["categorical"].tolist() == [2, 1, 0]


def test_single_channel_uint8_frames_are_refused_unless_declared_vector():
    for shape in [(64, 64, 1), (84, 84)]:
        with pytest.raises(UnsupportedSpaceError, match=rf"'obs' is a uint8 Box of shape \({shape[0]}, .*RGB"):
            CanonicalObservation(SpaceEnv(spaces.Box(0, 255, shape, np.uint8)))
        with pytest.raises(UnsupportedSpaceError, match="'frame'.*modality: vector"):
            CanonicalObservation(SpaceEnv(spaces.Dict({"frame": spaces.Box(0, 255, shape, np.uint8)})))
    env = CanonicalObservation(SpaceEnv(spaces.Box(0, 255, (8, 8, 1), np.uint8)), observation={"obs": "vector"})
    assert obs_spec_from_space(env.observation_space)["vector"].shape == (64,)
    ram = CanonicalObservation(SpaceEnv(spaces.Box(0, 255, (128,), np.uint8)))  # 1-D bytes stay a vector
    assert ram.observation_space["vector"].shape == (128,)


def test_non_numeric_box_is_refused_naming_the_key():
    box = spaces.Box(0, 1, (2,))
    box.dtype = np.dtype(object)  # gymnasium refuses this in the constructor; a custom space may not
    with pytest.raises(UnsupportedSpaceError, match="'payload' is a Box of dtype object"):
        CanonicalObservation(SpaceEnv(spaces.Dict({"payload": box, "x": spaces.Box(-1, 1, (1,))})))


# ---------------------------------------------------------------- actions
_SHIFTED_ID = "simulus-test/ShiftedActions-v0"


def _shifted_env():
    return SpaceEnv(spaces.Box(-1, 1, (2,), np.float32), spaces.Discrete(3, start=1))


def test_discrete_actions_with_a_start_reach_the_env_inside_its_space():
    if _SHIFTED_ID not in gym.registry:
        gym.register(_SHIFTED_ID, entry_point=_shifted_env, max_episode_steps=50)
    env = make_env(EnvConfig(_SHIFTED_ID), seed=0)
    assert env.action_space == spaces.Discrete(3) and env_specs(env)[1].n == 3
    env.reset(seed=0)
    for action in [0, 1, 2] * 10 + [env.action_space.sample() for _ in range(20)]:
        env.step(action)
    received, own = env.unwrapped.received, env.unwrapped.action_space
    assert len(received) == 50 and all(own.contains(a) for a in received)
    assert sorted({int(a) for a in received}) == [1, 2, 3]
    check_quietly(env)
    assert_recreates(env, seed=3)
    with pytest.raises(UnsupportedSpaceError, match="starts at 1.*ShiftDiscreteActions"):
        action_spec_from_space(spaces.Discrete(3, start=1))
    assert ShiftDiscreteActions(_shifted_env()).action(2) == 3


def test_observation_and_pixels_are_refused_for_benchmark_makers():
    with pytest.raises(ValueError, match="generic gymnasium ids.*dmc maker"):
        make_env(EnvConfig("walker-run", pixels={"size": 64}))


# ---------------------------------------------------------------- pixels
@pytest.fixture
def pixel_deps():
    pytest.importorskip("pygame", reason="needs the pixels extra: pip install 'simulus[pixels]'")
    pytest.importorskip("cv2", reason="needs the pixels extra: pip install 'simulus[pixels]'")


def test_pixel_cartpole_observes_resized_frames(pixel_deps):
    env = make_env(EnvConfig("CartPole-v1", pixels={"size": 64}), seed=0)
    assert env.observation_space == spaces.Dict({"image": spaces.Box(0, 255, (64, 64, 3), np.uint8)})
    assert env_specs(env)[0].kinds == ("image",)
    first, _ = env.reset(seed=0)
    frame = first["image"]
    assert frame.dtype == np.uint8 and frame.shape == (64, 64, 3)
    assert frame.min() < 200 and frame.max() == 255  # cart and pole drawn on white
    for _ in range(8):
        obs, *_ = env.step(1)
    assert np.abs(obs["image"].astype(int) - frame).sum() > 0  # the cart moved
    check_quietly(env)
    assert_recreates(env, seed=3)


def test_pixels_keep_state_and_bad_options(pixel_deps):
    env = make_env(EnvConfig("CartPole-v1", pixels={"size": 32, "keep_state": True}), seed=0)
    assert env_specs(env)[0].kinds == ("image", "vector")
    obs, _ = env.reset(seed=0)
    assert obs["image"].shape == (32, 32, 3) and obs["vector"].shape == (4,)
    with pytest.raises(ValueError, match=r"unknown pixels options \['sise'\]"):
        make_env(EnvConfig("CartPole-v1", pixels={"sise": 64}))
    with pytest.raises(ValueError, match="render_mode='rgb_array'"):
        make_env(EnvConfig("CartPole-v1", pixels={"size": 64}, kwargs={"render_mode": "human"}))


# ---------------------------------------------------------------- end to end
def _fit(tmp_path, *extra):
    """A tiny 2-epoch ``simulus fit`` (configs/tiny.yaml: 40 env steps and 2 steps of each phase per epoch)."""
    cli = fit(tmp_path, *extra)
    assert cli.datamodule.env_steps == 80 and len(cli.datamodule.buffer) == 80
    for phase, opt in zip(cli.model.active_phases, cli.trainer.optimizers):
        steps = [int(s["step"]) for s in opt.state.values() if "step" in s]
        assert steps and min(steps) == 4, f"{phase} optimizer did not step on every batch"
    assert (tmp_path / "run" / "checkpoints" / "last.ckpt").exists()
    return cli


def test_fit_on_declared_minigrid(tmp_path, minigrid):
    cli = _fit(tmp_path, "--data.env.id", MINIGRID, "--data.env.observation", MINIGRID_CLI)
    dm = cli.datamodule
    assert dm.env_cfg.observation == MINIGRID_DECL
    assert dm.obs_spec.kinds == ("categorical", "grid")
    assert dm.obs_spec["grid"].vocab == (11, 6, 3) and dm.obs_spec["categorical"].vocab == (4,)
    assert cli.model.active_phases == ("world_model", "controller")  # grid and categorical tokens need no training


def test_fit_on_pixel_cartpole(tmp_path, pixel_deps):
    cli = _fit(tmp_path, "--data.env.pixels", "{size: 64}")
    dm = cli.datamodule
    assert dm.obs_spec.kinds == ("image",) and dm.buffer.data["obs/image"].dtype.name == "uint8"
    assert cli.model.active_phases == ("tokenizer", "world_model", "controller")
