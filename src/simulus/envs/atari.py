"""Atari 100K environment protocol (SPEC section 8).

This module turns a raw Arcade Learning Environment (ALE) game into the
environment the Simulus agent is trained and evaluated on.  The protocol is the
standard Atari 100K one used by IRIS / REM / Simulus:

=============================  ===========================  ==========================
Setting                        Training (``train=True``)    Evaluation (``train=False``)
=============================  ===========================  ==========================
sticky actions                 off (prob. 0)                off (prob. 0)
action set                     minimal                      minimal
frame skip                     4, max over last 2 frames    4, max over last 2 frames
observation                    64x64 RGB, ``INTER_AREA``    64x64 RGB, ``INTER_AREA``
no-ops at reset                uniform in ``[1, noop_max]``  exactly 1
episode limit (truncation)     20K frames = 5K steps        108K frames = 27K steps
life loss                      ends the episode             does not end the episode
reward                         sign-clipped                 raw
=============================  ===========================  ==========================

The training and evaluation environments differ *only* in the last four rows;
:class:`AtariProtocol` holds exactly these settings and
:meth:`AtariProtocol.for_split` builds both variants from the same arguments.

Implementation choice
---------------------
The protocol is implemented by a single wrapper, :class:`AtariProtocolWrapper`,
around the raw ALE env (``gymnasium.make("ALE/<Game>-v5", frameskip=1,
repeat_action_probability=0.0, full_action_space=False, obs_type="rgb")``),
rather than with gymnasium's ``AtariPreprocessing``.  ``AtariPreprocessing``
comes close but differs from the protocol in ways that matter here:

* when the game ends part-way through a frame skip it returns the max-pool of
  *stale* frame buffers instead of the last two emulated frames;
* with ``terminal_on_life_loss`` it stops the frame skip at the life-loss
  frame, so the training and evaluation dynamics would differ on that step
  beyond "the episode ends";
* it has no reward clipping, no frame-based episode limit, no Dict
  observations and does not report the raw reward.

Doing everything in one place keeps the interaction between no-ops, frame
skip, life loss, truncation and reward clipping explicit and testable.

Protocol details worth knowing
------------------------------
* **No-ops.**  ``reset`` resets the ALE game and then performs ``k`` raw frames
  of the ``NOOP`` action (index 0 of every minimal action set), with
  ``k ~ U{1, ..., noop_max}`` in training and ``k = 1`` in evaluation.  The
  number is reported as ``info["noops"]``.  If the game ended during the
  no-ops (never observed in practice) it is reset again and the remaining
  no-ops are performed.
* **Frame skip and max-pool.**  An agent step repeats the action for
  ``frame_skip`` raw frames, summing the raw rewards, and stops early only
  when the *game* is over.  The observation is the pixel-wise maximum of the
  last two emulated raw frames (the reset observation pools the last no-op
  frame with the one before it), resized with ``cv2.INTER_AREA``.
* **Life loss.**  In training a step that decreases the ALE lives counter
  returns ``terminated=True`` (``info["life_loss"]`` is set either way).  The
  next ``reset`` then starts a *new full game* with fresh random no-ops (no
  "continue from the current life" trick): simple, and it matches the paper's
  setup.  Lives increases (bonus lives, or counters that appear a few frames
  into the game as in Amidar or DemonAttack) are not life losses.
* **Episode limit.**  ``max_frames`` counts the frames *driven by the agent*
  after the reset no-ops, i.e. the episode is truncated after
  ``ceil(max_frames / frame_skip)`` agent steps (5 000 in training, 27 000 in
  evaluation).  The ALE's own frame limit is disabled so it cannot cut an
  agent step in half; the no-op frames (at most ``noop_max``) are not counted.
* **Rewards.**  Training rewards are ``sign(sum of raw rewards over the frame
  skip)``; evaluation rewards are the raw sum.  ``info["raw_reward"]`` always
  holds the raw sum, so episode scores can be computed in either mode.

Observation and action spaces follow the project-wide contract: observations
are ``{"image": uint8 array (size, size, 3)}`` in a
``gymnasium.spaces.Dict`` and the action space is ``Discrete(n)`` over the
game's minimal action set.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, SupportsFloat

import gymnasium
import numpy as np
from gymnasium import spaces

__all__ = [
    "ATARI_GAMES",
    "AtariProtocol",
    "AtariProtocolWrapper",
    "atari_action_space",
    "atari_env_id",
    "atari_observation_space",
    "make_atari_env",
    "resolve_atari_game",
]

#: The 26 games of the Atari 100K benchmark, by ALE short name.
ATARI_GAMES: tuple[str, ...] = (
    "Alien",
    "Amidar",
    "Assault",
    "Asterix",
    "BankHeist",
    "BattleZone",
    "Boxing",
    "Breakout",
    "ChopperCommand",
    "CrazyClimber",
    "DemonAttack",
    "Freeway",
    "Frostbite",
    "Gopher",
    "Hero",
    "Jamesbond",
    "Kangaroo",
    "Krull",
    "KungFuMaster",
    "MsPacman",
    "Pong",
    "PrivateEye",
    "Qbert",
    "RoadRunner",
    "Seaquest",
    "UpNDown",
)

_GAMES_BY_LOWER_NAME: dict[str, str] = {game.lower(): game for game in ATARI_GAMES}

#: Key of the image modality in the observation dict.
IMAGE_KEY = "image"


def resolve_atari_game(game: str) -> str:
    """Return the canonical short name of an Atari 100K game.

    Matching is case-insensitive, so ``"JamesBond"`` (as spelled in the paper)
    resolves to ``"Jamesbond"`` (as spelled by the ALE).

    Args:
        game: A game short name such as ``"Breakout"``.

    Returns:
        The canonical name, an element of :data:`ATARI_GAMES`.

    Raises:
        ValueError: If ``game`` is not one of the 26 Atari 100K games; the
            message names it and lists the valid names.
    """
    canonical = _GAMES_BY_LOWER_NAME.get(str(game).lower())
    if canonical is None:
        raise ValueError(
            f"Unknown Atari 100K game {game!r}. Valid names are: "
            + ", ".join(ATARI_GAMES)
        )
    return canonical


def atari_env_id(game: str) -> str:
    """Return the gymnasium id of the raw ALE env of ``game`` (``"ALE/<Game>-v5"``)."""
    return f"ALE/{resolve_atari_game(game)}-v5"


def atari_observation_space(size: int = 64) -> spaces.Dict:
    """Return the observation space of every Atari env.

    It is ``Dict({"image": Box(0, 255, (size, size, 3), uint8)})``.
    """
    return spaces.Dict(
        {IMAGE_KEY: spaces.Box(low=0, high=255, shape=(size, size, 3), dtype=np.uint8)}
    )


def atari_action_space(game: str) -> spaces.Discrete:
    """Return ``Discrete(n)`` over the minimal action set of ``game``.

    This briefly builds the raw ALE env to read the minimal action set from
    the ROM, so it costs a fraction of a second.
    """
    env = _make_raw_ale_env(resolve_atari_game(game))
    try:
        return spaces.Discrete(len(env.unwrapped.ale.getMinimalActionSet()))
    finally:
        env.close()


@dataclasses.dataclass(frozen=True)
class AtariProtocol:
    """Settings of the Atari protocol that a wrapper applies to a raw ALE env.

    The settings shared by training and evaluation are ``size`` and
    ``frame_skip`` (sticky actions are always off and the action set is always
    minimal; those are properties of the raw env).  The other four fields are
    exactly the ways in which training and evaluation differ.

    Attributes:
        size: Side of the square RGB observation, in pixels.
        frame_skip: Raw frames per agent step; the observation is the max over
            the last two of them.
        noop_max: At reset, the number of raw ``NOOP`` frames is drawn
            uniformly from ``[1, noop_max]`` (so ``1`` means exactly one;
            ``0`` disables no-ops).
        max_frames: Episode limit in agent-driven raw frames; the episode is
            truncated after ``ceil(max_frames / frame_skip)`` agent steps.
        terminate_on_life_loss: End the episode (``terminated=True``) when a
            life is lost.
        clip_reward: Return ``sign(reward)`` instead of the raw reward.
    """

    size: int = 64
    frame_skip: int = 4
    noop_max: int = 30
    max_frames: int = 20_000
    terminate_on_life_loss: bool = True
    clip_reward: bool = True

    def __post_init__(self) -> None:
        """Validate the settings."""
        if self.size < 1:
            raise ValueError(f"size must be positive, got {self.size}")
        if self.frame_skip < 1:
            raise ValueError(f"frame_skip must be positive, got {self.frame_skip}")
        if self.noop_max < 0:
            raise ValueError(f"noop_max must be non-negative, got {self.noop_max}")
        if self.max_frames < 1:
            raise ValueError(f"max_frames must be positive, got {self.max_frames}")

    @property
    def max_episode_steps(self) -> int:
        """Agent steps after which an episode is truncated."""
        return math.ceil(self.max_frames / self.frame_skip)

    @classmethod
    def for_split(
        cls,
        train: bool,
        *,
        size: int = 64,
        frame_skip: int = 4,
        noop_max: int = 30,
        max_frames_train: int = 20_000,
        max_frames_test: int = 108_000,
    ) -> AtariProtocol:
        """Build the training or the evaluation protocol.

        Args:
            train: ``True`` for the training protocol, ``False`` for evaluation.
            size: Observation side, shared by both.
            frame_skip: Frame skip, shared by both.
            noop_max: Maximum number of reset no-ops in *training*; evaluation
                always performs exactly one.
            max_frames_train: Training episode limit in frames.
            max_frames_test: Evaluation episode limit in frames.
        """
        if train:
            return cls(
                size=size,
                frame_skip=frame_skip,
                noop_max=noop_max,
                max_frames=max_frames_train,
                terminate_on_life_loss=True,
                clip_reward=True,
            )
        return cls(
            size=size,
            frame_skip=frame_skip,
            noop_max=1,
            max_frames=max_frames_test,
            terminate_on_life_loss=False,
            clip_reward=False,
        )


class AtariProtocolWrapper(gymnasium.Wrapper, gymnasium.utils.RecordConstructorArgs):
    """Apply :class:`AtariProtocol` to a raw ALE env (see the module docstring).

    The wrapped env must behave like the raw ALE env built by
    :func:`make_atari_env`: one raw frame per ``step``, RGB frames of shape
    ``(H, W, 3)`` as observations, action ``0`` is ``NOOP`` and ``info``
    carries ``"lives"`` (and ideally ``"episode_frame_number"``).  Only
    ``reset``/``step`` of the wrapped env are used, so it can be replaced by a
    stand-in in tests.

    ``step`` returns ``info`` with the keys ``"raw_reward"`` (sum of the raw
    rewards over the frame skip), ``"lives"``, ``"life_loss"``,
    ``"game_over"`` (the game itself ended, as opposed to an episode ended by
    life loss or truncation), ``"episode_step"`` and the ALE's
    ``"episode_frame_number"`` / ``"frame_number"`` when available.  ``reset``
    returns ``"raw_reward"`` (0.0), ``"lives"``, ``"noops"``,
    ``"episode_step"`` (0) and the ALE frame counters.

    Args:
        env: The raw ALE env (``frameskip=1``).
        protocol: The protocol settings.
        seed: Seed used by the first ``reset`` that is not given one; it seeds
            both the emulator and the no-op sampler.

    The constructor arguments are recorded, so ``env.spec.make()`` rebuilds
    the whole env (raw ALE env included).
    """

    def __init__(
        self, env: gymnasium.Env, protocol: AtariProtocol, seed: int | None = None
    ) -> None:
        gymnasium.utils.RecordConstructorArgs.__init__(self, protocol=protocol, seed=seed)
        gymnasium.Wrapper.__init__(self, env)
        import cv2  # deferred: optional dependency of the ``atari`` extra

        self._cv2 = cv2
        self.protocol = protocol
        if not isinstance(env.action_space, spaces.Discrete):
            raise TypeError(
                f"AtariProtocolWrapper needs a Discrete action space, got {env.action_space}"
            )
        self.observation_space = atari_observation_space(protocol.size)
        self.action_space = spaces.Discrete(int(env.action_space.n))
        self._noop_action = 0
        self._pending_seed = seed
        self._noop_rng = np.random.default_rng(seed)
        self._prev_frame: np.ndarray | None = None
        self._last_frame: np.ndarray | None = None
        self._lives = 0
        self._episode_step = 0
        self._needs_reset = True
        self.last_noops = 0

    @property
    def max_episode_steps(self) -> int:
        """Agent steps after which an episode is truncated."""
        return self.protocol.max_episode_steps

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Start a new full game and perform the reset no-ops.

        Args:
            seed: Reseeds the emulator and the no-op sampler.  If ``None``,
                the seed given at construction is used on the first reset.
            options: Forwarded to the raw env's ``reset``.

        Returns:
            The observation and an info dict (see the class docstring).
        """
        if seed is None:
            seed = self._pending_seed
        self._pending_seed = None
        if seed is not None:
            self._noop_rng = np.random.default_rng(seed)

        frame, info = self.env.reset(seed=seed, options=options)
        self._prev_frame, self._last_frame = None, frame
        noops = self._sample_noops()
        remaining = noops
        while remaining > 0:
            frame, _, terminated, truncated, step_info = self.env.step(self._noop_action)
            info = {**info, **step_info}
            self._prev_frame, self._last_frame = self._last_frame, frame
            remaining -= 1
            if terminated or truncated:
                frame, info = self.env.reset(options=options)
                self._prev_frame, self._last_frame = None, frame

        self.last_noops = noops
        self._lives = int(info.get("lives", 0))
        self._episode_step = 0
        self._needs_reset = False
        reset_info = self._frame_counters(info)
        reset_info.update(raw_reward=0.0, lives=self._lives, noops=noops, episode_step=0)
        return self._observation(), reset_info

    def step(
        self, action: Any
    ) -> tuple[dict[str, np.ndarray], SupportsFloat, bool, bool, dict[str, Any]]:
        """Repeat ``action`` for ``frame_skip`` raw frames.

        Returns:
            ``(obs, reward, terminated, truncated, info)``: ``reward`` is
            sign-clipped if the protocol says so, ``terminated`` is set on game
            over and, if the protocol says so, on life loss, and ``truncated``
            when the episode limit is reached without termination.

        Raises:
            RuntimeError: If called before ``reset`` or after the episode ended.
        """
        if self._needs_reset:
            raise RuntimeError(
                "AtariProtocolWrapper.step called before reset() or after the "
                "episode ended; call reset() first."
            )
        raw_reward = 0.0
        game_over = False
        base_truncated = False
        info: dict[str, Any] = {}
        for _ in range(self.protocol.frame_skip):
            frame, reward, game_over, base_truncated, info = self.env.step(action)
            raw_reward += float(reward)
            self._prev_frame, self._last_frame = self._last_frame, frame
            if game_over or base_truncated:
                break

        self._episode_step += 1
        lives = int(info.get("lives", self._lives))
        life_loss = lives < self._lives
        self._lives = lives

        terminated = bool(game_over) or (
            life_loss and self.protocol.terminate_on_life_loss
        )
        truncated = not terminated and (
            bool(base_truncated) or self._episode_step >= self.protocol.max_episode_steps
        )
        self._needs_reset = terminated or truncated

        reward = float(np.sign(raw_reward)) if self.protocol.clip_reward else raw_reward
        step_info = self._frame_counters(info)
        step_info.update(
            raw_reward=raw_reward,
            lives=lives,
            life_loss=life_loss,
            game_over=bool(game_over),
            episode_step=self._episode_step,
        )
        return self._observation(), reward, terminated, truncated, step_info

    def _sample_noops(self) -> int:
        """Draw the number of reset no-ops from ``U{1, ..., noop_max}``."""
        if self.protocol.noop_max == 0:
            return 0
        return int(self._noop_rng.integers(1, self.protocol.noop_max + 1))

    def _observation(self) -> dict[str, np.ndarray]:
        """Max-pool the last two raw frames and resize to ``size x size``."""
        assert self._last_frame is not None
        frame = np.asarray(self._last_frame, dtype=np.uint8)
        if self.protocol.frame_skip > 1 and self._prev_frame is not None:
            frame = np.maximum(frame, np.asarray(self._prev_frame, dtype=np.uint8))
        size = self.protocol.size
        image = self._cv2.resize(frame, (size, size), interpolation=self._cv2.INTER_AREA)
        return {IMAGE_KEY: np.ascontiguousarray(image, dtype=np.uint8)}

    @staticmethod
    def _frame_counters(info: dict[str, Any]) -> dict[str, Any]:
        """Copy the ALE frame counters from a raw-env info dict, when present."""
        return {
            key: int(info[key])
            for key in ("episode_frame_number", "frame_number")
            if key in info
        }


def _make_raw_ale_env(game: str) -> gymnasium.Env:
    """Build the raw ALE env: one frame per step, no sticky actions, minimal actions, RGB.

    The ALE's own episode frame limit is disabled (``0``); the protocol
    wrapper enforces the episode limit in agent steps.
    """
    try:
        import ale_py
    except ImportError as error:  # pragma: no cover - depends on the install
        raise ImportError(
            "Atari environments need the 'atari' extra: pip install 'simulus[atari]' "
            "(ale-py and opencv-python-headless)"
        ) from error
    gymnasium.register_envs(ale_py)
    return gymnasium.make(
        f"ALE/{game}-v5",
        frameskip=1,
        repeat_action_probability=0.0,
        full_action_space=False,
        obs_type="rgb",
        max_num_frames_per_episode=0,
    )


def make_atari_env(
    game: str,
    *,
    train: bool,
    seed: int | None = None,
    size: int = 64,
    frame_skip: int = 4,
    noop_max: int = 30,
    max_frames_train: int = 20_000,
    max_frames_test: int = 108_000,
) -> gymnasium.Env:
    """Build an Atari 100K environment following the Simulus protocol.

    Args:
        game: Short name of one of the 26 games in :data:`ATARI_GAMES`
            (case-insensitive).
        train: ``True`` for the training protocol (random no-ops in
            ``[1, noop_max]``, life loss ends the episode, sign-clipped
            rewards, ``max_frames_train`` limit), ``False`` for evaluation
            (1 no-op, full games, raw rewards, ``max_frames_test`` limit).
        seed: Seed of the first reset (emulator and no-op sampler) and of the
            action space's sampler.
        size: Side of the square RGB observation.
        frame_skip: Raw frames per agent step.
        noop_max: Maximum number of reset no-ops in training.
        max_frames_train: Training episode limit in frames.
        max_frames_test: Evaluation episode limit in frames.

    Returns:
        A :class:`AtariProtocolWrapper` whose observation space is
        ``Dict({"image": Box(0, 255, (size, size, 3), uint8)})`` and whose
        action space is ``Discrete(n)`` over the game's minimal action set.

    Raises:
        ValueError: If ``game`` is unknown or a setting is invalid.
    """
    canonical = resolve_atari_game(game)
    protocol = AtariProtocol.for_split(
        train,
        size=size,
        frame_skip=frame_skip,
        noop_max=noop_max,
        max_frames_train=max_frames_train,
        max_frames_test=max_frames_test,
    )
    raw_env = _make_raw_ale_env(canonical)
    if raw_env.unwrapped.get_action_meanings()[0] != "NOOP":  # pragma: no cover
        raw_env.close()
        raise RuntimeError(f"{canonical}: action 0 of the minimal action set is not NOOP")
    env = AtariProtocolWrapper(raw_env, protocol, seed=seed)
    if seed is not None:
        env.action_space.seed(seed)
    return env
