"""Pixels from any gymnasium env: render RGB frames and use them as the observation.

``EnvConfig(id="CartPole-v1", pixels={"size": 64})`` (``--data.env.pixels '{size: 64}'``)
builds the env with ``render_mode="rgb_array"``, replaces its observation by
``env.render()`` (gymnasium's ``AddRenderObservation``) and resizes each frame to
``size x size`` RGB uint8 (:class:`ResizeFrames`, OpenCV's ``INTER_AREA``), which
maps to the ``image`` modality. ``keep_state: true`` keeps the env's own observation
beside the frame (a ``Dict`` with keys ``state`` and ``pixels``; a ``Dict`` env keeps
its keys and gains ``pixels``).

Needs OpenCV and, for the classic-control envs, pygame: the ``pixels`` extra.
"""

from __future__ import annotations

import os
from typing import Any

# Classic-control envs render with pygame: no window, no display needed.
os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
from gymnasium import spaces  # noqa: E402
from gymnasium.wrappers import AddRenderObservation  # noqa: E402

PIXEL_OPTIONS = ("size", "keep_state")
RENDER_KEY = "pixels"


def _cv2():
    try:
        import cv2
    except ImportError as err:  # pragma: no cover - depends on the install
        raise ImportError("pixel observations resize frames with OpenCV: pip install 'simulus[pixels]' "
                          "(opencv-python-headless)") from err
    return cv2


def pixel_options(pixels: dict[str, Any]) -> dict[str, Any]:
    """Checks an EnvConfig ``pixels`` mapping (``{size: 64, keep_state: false}``) and fills defaults."""
    if not isinstance(pixels, dict):
        raise ValueError(f"pixels must be a mapping like {{size: 64}}, got {pixels!r}")
    unknown = sorted(set(pixels) - set(PIXEL_OPTIONS))
    if unknown:
        raise ValueError(f"unknown pixels options {unknown}; allowed: {list(PIXEL_OPTIONS)}")
    size = pixels.get("size", 64)
    if not isinstance(size, int) or isinstance(size, bool) or size < 1:
        raise ValueError(f"pixels.size must be a positive int, got {size!r}")
    keep_state = pixels.get("keep_state", False)
    if not isinstance(keep_state, bool):
        raise ValueError(f"pixels.keep_state must be true or false, got {keep_state!r}")
    return {"size": size, "keep_state": keep_state}


class ResizeFrames(gym.ObservationWrapper, gym.utils.RecordConstructorArgs):
    """Resizes RGB frames to ``size x size`` uint8 (``cv2.INTER_AREA``): the whole observation
    (``key=None``) or the entry ``key`` of a Dict observation."""

    def __init__(self, env: gym.Env, size: int = 64, key: str | None = None):
        gym.utils.RecordConstructorArgs.__init__(self, size=size, key=key)
        gym.ObservationWrapper.__init__(self, env)
        self._cv2 = _cv2()
        self.size, self.key = int(size), key
        space = env.observation_space
        frame = space if key is None else space[key]
        if not (isinstance(frame, spaces.Box) and len(frame.shape) == 3 and frame.shape[2] in (3, 4)):
            where = "observation" if key is None else f"observation key {key!r}"
            raise ValueError(f"ResizeFrames needs RGB frames (H, W, 3) as the {where}, got {frame}")
        resized = spaces.Box(0, 255, (self.size, self.size, 3), np.uint8)
        if key is None:
            self.observation_space = resized
        else:
            self.observation_space = spaces.Dict({**space.spaces, key: resized})

    def _resize(self, frame: np.ndarray) -> np.ndarray:
        frame = np.asarray(frame)[..., :3]
        if frame.shape[:2] != (self.size, self.size):
            frame = self._cv2.resize(frame, (self.size, self.size), interpolation=self._cv2.INTER_AREA)
        return np.ascontiguousarray(frame, dtype=np.uint8)

    def observation(self, obs):
        if self.key is None:
            return self._resize(obs)
        return {**obs, self.key: self._resize(obs[self.key])}


def make_pixel_env(env_id: str, pixels: dict[str, Any], **kwargs) -> gym.Env:
    """``gymnasium.make(env_id, render_mode="rgb_array", **kwargs)`` observing its resized frames."""
    opts = pixel_options(pixels)
    if kwargs.get("render_mode", "rgb_array") != "rgb_array":
        raise ValueError(f"pixels observations render with render_mode='rgb_array', but kwargs ask for "
                         f"render_mode={kwargs['render_mode']!r}")
    _cv2()  # fail before building the env when OpenCV is missing
    kwargs["render_mode"] = "rgb_array"
    env = gym.make(env_id, **kwargs)
    env = AddRenderObservation(env, render_only=not opts["keep_state"], render_key=RENDER_KEY)
    return ResizeFrames(env, size=opts["size"], key=RENDER_KEY if opts["keep_state"] else None)
