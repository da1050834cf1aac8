"""Gymnasium spaces -> Simulus modalities, and clear errors for what is unsupported."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces

from simulus.envs.registry import EnvConfig, env_specs, make_env
from simulus.envs.spaces import CanonicalObservation, RescaleActions, UnsupportedSpaceError, obs_spec_from_space


class SpaceEnv(gym.Env):
    def __init__(self, observation_space, action_space=spaces.Discrete(2)):
        self.observation_space, self.action_space = observation_space, action_space

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return self.observation_space.sample(), {}

    def step(self, action):
        return self.observation_space.sample(), 0.0, False, False, {}


def test_dict_observation_maps_to_modalities():
    space = spaces.Dict({"pos": spaces.Box(-1, 1, (2,)), "vel": spaces.Box(-1, 1, (3,)), "mode": spaces.Discrete(4),
                         "flags": spaces.MultiBinary(2), "frame": spaces.Box(0, 255, (8, 8, 3), np.uint8),
                         "map": spaces.MultiDiscrete(np.full((3, 4, 2), 5))})
    env = CanonicalObservation(SpaceEnv(space))
    spec = obs_spec_from_space(env.observation_space)
    assert spec.kinds == ("image", "vector", "categorical", "grid")
    assert spec["vector"].shape == (5,) and spec["categorical"].vocab == (2, 2, 4) and spec["grid"].vocab == (5, 5)
    obs, _ = env.reset(seed=0)
    assert obs["vector"].dtype == np.float32 and obs["categorical"].shape == (3,) and obs["grid"].shape == (3, 4, 2)


@pytest.mark.parametrize("space", [spaces.Text(5), spaces.Tuple((spaces.Discrete(2), spaces.Discrete(3))),
                                   spaces.Dict({"a": spaces.Dict({"b": spaces.Discrete(2)})})])
def test_unsupported_observation_space_names_the_space(space):
    with pytest.raises(UnsupportedSpaceError, match="(?i)unsupported|nested") as err:
        CanonicalObservation(SpaceEnv(space))
    assert type(space).__name__ in str(err.value) or "Dict" in str(err.value)
    assert "drop}" in str(err.value)  # and says how to declare it (tests/test_obs_mapping.py)


def test_unsupported_action_space_names_the_space():
    env = CanonicalObservation(SpaceEnv(spaces.Box(-1, 1, (2,)), spaces.MultiDiscrete([2, 3])))
    with pytest.raises(UnsupportedSpaceError, match="MultiDiscrete"):
        env_specs(env)


def test_continuous_actions_are_rescaled_from_unit_box():
    env = RescaleActions(SpaceEnv(spaces.Box(-1, 1, (1,)), spaces.Box(np.array([0.0, -2.0]), np.array([1.0, 2.0]))))
    np.testing.assert_allclose(env.action(np.array([-1.0, 1.0])), [0.0, 2.0])
    np.testing.assert_allclose(env.action(np.array([0.0, 0.0])), [0.5, 0.0])


def test_make_env_generic_gymnasium_ids():
    env = make_env(EnvConfig("Pendulum-v1"))
    obs_spec, act_spec = env_specs(env)
    assert obs_spec.kinds == ("vector",) and act_spec.kind == "continuous"
    assert env.action_space.low.min() == -1.0
    with pytest.raises(ValueError, match="unknown environment id 'Nope-v0'"):
        make_env(EnvConfig("Nope-v0"))
