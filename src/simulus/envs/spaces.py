"""Gymnasium spaces <-> Simulus specs, and the adapter that puts any supported
gymnasium observation into the canonical dict form (see :mod:`simulus.spec`)."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from ..spec import MODALITY_ORDER, ActionSpec, ModalitySpec, ObsSpec


class UnsupportedSpaceError(TypeError):
    pass


def _is_image(space: spaces.Space) -> bool:
    return isinstance(space, spaces.Box) and space.dtype == np.uint8 and len(space.shape) == 3 and space.shape[2] == 3


def obs_spec_from_space(space: spaces.Space) -> ObsSpec:
    """ObsSpec of a canonical Dict space (keys image/vector/categorical/grid)."""
    if not isinstance(space, spaces.Dict) or not set(space.spaces) <= set(MODALITY_ORDER):
        raise UnsupportedSpaceError(f"not a canonical Simulus observation space: {space}")
    mods = []
    for kind in MODALITY_ORDER:
        if kind not in space.spaces:
            continue
        sub = space.spaces[kind]
        if kind == "image":
            mods.append(ModalitySpec("image", tuple(sub.shape)))
        elif kind == "vector":
            mods.append(ModalitySpec("vector", (int(np.prod(sub.shape)),)))
        elif kind == "categorical":
            mods.append(ModalitySpec("categorical", (len(sub.nvec),), tuple(int(v) for v in sub.nvec)))
        else:
            nvec = np.asarray(sub.nvec)
            mods.append(ModalitySpec("grid", tuple(nvec.shape[:2]), tuple(int(v) for v in nvec.reshape(-1, nvec.shape[-1]).max(0))))
    return ObsSpec(tuple(mods))


def action_spec_from_space(space: spaces.Space) -> ActionSpec:
    if isinstance(space, spaces.Discrete):
        return ActionSpec("discrete", int(space.n))
    if isinstance(space, spaces.Box) and len(space.shape) == 1:
        return ActionSpec("continuous", int(space.shape[0]))
    raise UnsupportedSpaceError(
        f"unsupported action space {space}: Simulus takes Discrete(n) or a 1-D Box of continuous actions")


class CanonicalObservation(gym.ObservationWrapper, gym.utils.RecordConstructorArgs):
    """Maps a gymnasium observation space to the canonical dict:

    * ``Box`` uint8 ``(H, W, 3)`` -> ``image``; any other ``Box`` -> ``vector`` (flattened);
    * ``Discrete`` / ``MultiDiscrete`` (1-D) / ``MultiBinary`` (1-D) -> ``categorical``;
    * ``MultiDiscrete`` of shape ``(m, n, C)`` -> ``grid``;
    * ``Dict`` -> several modalities: its vector parts are concatenated into one
      vector and its categorical parts into one categorical, in key order.

    Anything else raises :class:`UnsupportedSpaceError` naming the space.
    """

    def __init__(self, env: gym.Env):
        gym.utils.RecordConstructorArgs.__init__(self)
        gym.ObservationWrapper.__init__(self, env)
        self._plan = self._make_plan(env.observation_space)
        out: dict[str, spaces.Space] = {}
        vec = [p for p in self._plan if p[1] == "vector"]
        cat = [p for p in self._plan if p[1] == "categorical"]
        for key, kind, sub in self._plan:
            if kind == "image":
                out["image"] = sub
            elif kind == "grid":
                out["grid"] = sub
        if vec:
            n = sum(int(np.prod(s.shape)) for _, _, s in vec)
            out["vector"] = spaces.Box(-np.inf, np.inf, (n,), np.float32)
        if cat:
            out["categorical"] = spaces.MultiDiscrete(np.concatenate([self._nvec(s) for _, _, s in cat]))
        self.observation_space = spaces.Dict({k: out[k] for k in MODALITY_ORDER if k in out})

    @staticmethod
    def _nvec(space: spaces.Space) -> np.ndarray:
        if isinstance(space, spaces.Discrete):
            return np.array([space.n])
        if isinstance(space, spaces.MultiBinary):
            return np.full(int(np.prod(space.shape)), 2)
        return np.asarray(space.nvec).reshape(-1)

    def _make_plan(self, space: spaces.Space, key: Any = None) -> list[tuple[Any, str, spaces.Space]]:
        if isinstance(space, spaces.Dict):
            plan = []
            for k, sub in space.spaces.items():
                if isinstance(sub, spaces.Dict):
                    raise UnsupportedSpaceError(f"nested Dict observation space under key {k!r}: {sub}")
                plan += self._make_plan(sub, k)
            kinds = [kind for _, kind, _ in plan]
            for kind in ("image", "grid"):
                if kinds.count(kind) > 1:
                    raise UnsupportedSpaceError(f"Dict observation with more than one {kind} entry: {space}")
            return plan
        if _is_image(space):
            return [(key, "image", space)]
        if isinstance(space, spaces.Box):
            return [(key, "vector", space)]
        if isinstance(space, spaces.Discrete):
            if space.start != 0:
                raise UnsupportedSpaceError(f"Discrete observation space with start {space.start} != 0: {space}")
            return [(key, "categorical", space)]
        if isinstance(space, spaces.MultiBinary) and len(space.shape) == 1:
            return [(key, "categorical", space)]
        if isinstance(space, spaces.MultiDiscrete):
            if np.asarray(space.nvec).ndim == 1:
                return [(key, "categorical", space)]
            if np.asarray(space.nvec).ndim == 3:
                return [(key, "grid", space)]
        raise UnsupportedSpaceError(
            f"unsupported observation space {space}"
            + (f" (key {key!r})" if key is not None else "")
            + ": Simulus reads Box (vector, or uint8 HxWx3 image), Discrete, MultiDiscrete, MultiBinary and Dicts of them")

    def observation(self, obs):
        vec, cat, out = [], [], {}
        for key, kind, _ in self._plan:
            value = obs if key is None else obs[key]
            if kind == "vector":
                vec.append(np.asarray(value, np.float32).reshape(-1))
            elif kind == "categorical":
                cat.append(np.asarray(value, np.int64).reshape(-1))
            elif kind == "image":
                out["image"] = np.asarray(value, np.uint8)
            else:
                out["grid"] = np.asarray(value, np.int64)
        if vec:
            out["vector"] = np.concatenate(vec)
        if cat:
            out["categorical"] = np.concatenate(cat)
        return {k: out[k] for k in MODALITY_ORDER if k in out}


class RescaleActions(gym.ActionWrapper, gym.utils.RecordConstructorArgs):
    """Agents act in [-1, 1]; the wrapped env's finite Box bounds are restored here."""

    def __init__(self, env: gym.Env):
        gym.utils.RecordConstructorArgs.__init__(self)
        gym.ActionWrapper.__init__(self, env)
        box = env.action_space
        if not (np.all(np.isfinite(box.low)) and np.all(np.isfinite(box.high))):
            raise UnsupportedSpaceError(f"continuous action space needs finite bounds, got {box}")
        self._low, self._high = box.low.astype(np.float32), box.high.astype(np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, box.shape, np.float32)

    def action(self, action):
        a = np.clip(np.asarray(action, np.float32), -1, 1)
        return self._low + (a + 1.0) * 0.5 * (self._high - self._low)
