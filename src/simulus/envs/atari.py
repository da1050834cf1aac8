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
life loss                      ends the episode, not game   does not end the episode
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
  of the ``NOOP`` action (index 0 of every minimal action set that has one; the two games without
  one, Backgammon and VideoCheckers, need ``full_action_space=True``), with
  ``k ~ U{1, ..., noop_max}`` in training and ``k = 1`` in evaluation.  The
  number is reported as ``info["noops"]``.  If the game ended during the
  no-ops (never observed in practice) it is reset again and the remaining
  no-ops are performed.
* **Frame skip and max-pool.**  An agent step repeats the action for
  ``frame_skip`` raw frames, summing the raw rewards, and stops early only
  when the *game* is over.  The observation is the pixel-wise maximum of the
  last two emulated raw frames (the reset observation pools the last no-op
  frame with the one before it), resized with ``cv2.INTER_AREA``.
* **Life loss (training only).**  A step that decreases the ALE lives
  counter returns ``terminated=True`` (a terminal for learning), but the game
  goes on: the next ``reset`` is a *soft* reset, one agent step of ``NOOP``
  (``frame_skip`` raw frames, max-pooled) in the same game, whose observation
  starts the next episode.  Only a real game over or the time limit resets the
  emulator (a *hard* reset with fresh random no-ops); so is a reset given a
  seed, or ``options={"full_reset": True}``.  This is the classic EpisodicLife
  behaviour of the authors' code, IRIS and DIAMOND (SPEC 8): every later-life
  state, and the HUD's life count, is seen in training.  ``info["life_loss"]``
  is set in both modes.  Lives increases (bonus lives, or counters that
  appear a few frames into the game as in Amidar or DemonAttack) are not life
  losses.
* **Games and episodes.**  ``info["game_return"]`` (raw, unclipped) and
  ``info["game_length"]`` (agent steps, soft-reset no-ops included) are set on
  the step that ends a game (game over or time limit), so training statistics
  can report whole-game returns beside the per-life episodes.  In the rare case
  that the game ends during a soft reset's no-op step, ``reset`` reports them
  and starts a new game.
* **Episode limit.**  ``max_frames`` counts the frames *driven by the agent*
  in the whole game (soft-reset no-ops included, the hard reset's no-ops not):
  a game is truncated after ``ceil(max_frames / frame_skip)`` agent steps
  (5 000 in training, 27 000 in evaluation), however many lives it took.  The
  ALE's own frame limit is disabled so it cannot cut an agent step in half.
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
import functools
import math
import re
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
    "ale_games",
    "is_atari_100k_game",
    "is_atari_game",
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

#: Key of the image modality in the observation dict.
IMAGE_KEY = "image"


def _squash(name: str) -> str:
    """Lower-case alphanumerics only: ``"Space_Invaders"`` -> ``"spaceinvaders"``."""
    return re.sub(r"[^0-9a-z]", "", name.lower())


def _bare_name(game: str) -> str:
    """Strip the usual gymnasium decorations: ``ALE/Pong-v5`` or ``PongNoFrameskip-v4`` -> ``Pong``."""
    name = re.sub(r"^ALE[/:]", "", str(game).strip(), flags=re.IGNORECASE)
    name = re.sub(r"-v\d+$", "", name)
    return re.sub(r"(NoFrameskip|Deterministic)$", "", name)


_ATARI_100K_BY_KEY: dict[str, str] = {_squash(game): game for game in ATARI_GAMES}


@functools.lru_cache(maxsize=1)
def ale_games() -> tuple[str, ...]:
    """Every game that the installed ale-py ships, by short name (``ALE/<name>-v5``).

    Raises:
        ImportError: If ale-py is not installed (the ``atari`` extra).
    """
    ale_py = _import_ale_py()
    gymnasium.register_envs(ale_py)
    names = (env_id[len("ALE/"):-len("-v5")] for env_id in gymnasium.registry
             if env_id.startswith("ALE/") and env_id.endswith("-v5"))
    return tuple(sorted(names))


def _ale_games_by_key() -> dict[str, str]:
    try:
        return {_squash(game): game for game in ale_games()}
    except ImportError:
        return {}


def resolve_atari_game(game: str) -> str:
    """Return the ALE short name of an Atari game, as users write it.

    Accepts a short name in any case and spelling (``"Breakout"``,
    ``"breakout"``, ``"space_invaders"``, ``"JamesBond"`` as in the paper), or a
    gymnasium id (``"ALE/Breakout-v5"``, ``"BreakoutNoFrameskip-v4"``).  The 26
    Atari 100K games resolve without ale-py; every other game that ale-py ships
    resolves when it is installed.

    Returns:
        The canonical name (``"Jamesbond"``, ``"SpaceInvaders"``).

    Raises:
        ValueError: If ``game`` is no ALE game; the message names it and says
            where the valid names are.
    """
    key = _squash(_bare_name(game))
    canonical = _ATARI_100K_BY_KEY.get(key) or _ale_games_by_key().get(key)
    if canonical is None:
        try:
            known = f"any of the {len(ale_games())} games that ale-py ships"
        except ImportError:
            known = "other ALE games once the 'atari' extra is installed (pip install 'simulus[atari]')"
        raise ValueError(
            f"Unknown Atari game {game!r}. Use an Atari 100K game ("
            + ", ".join(ATARI_GAMES)
            + f") or {known}; list them with: "
            "python -c \"import simulus.envs.atari as a; print(a.ale_games())\""
        )
    return canonical


def is_atari_game(game: str) -> bool:
    """Whether ``game`` names an ALE game (see :func:`resolve_atari_game`)."""
    try:
        resolve_atari_game(game)
    except ValueError:
        return False
    return True


def is_atari_100k_game(game: str) -> bool:
    """Whether ``game`` is one of the 26 games of the Atari 100K benchmark."""
    return _squash(_bare_name(game)) in _ATARI_100K_BY_KEY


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
    ``(H, W, 3)`` as observations, action ``noop_action`` is ``NOOP`` and ``info``
    carries ``"lives"`` (and ideally ``"episode_frame_number"``).  Only
    ``reset``/``step`` of the wrapped env are used, so it can be replaced by a
    stand-in in tests.

    ``step`` returns ``info`` with the keys ``"raw_reward"`` (sum of the raw
    rewards over the frame skip), ``"lives"``, ``"life_loss"``,
    ``"game_over"`` (the game itself ended, as opposed to an episode ended by
    life loss or truncation), ``"episode_step"`` (steps of this episode),
    ``"game_step"`` (agent steps of the whole game), on the step that ends the
    game ``"game_return"`` / ``"game_length"``, and the ALE's
    ``"episode_frame_number"`` / ``"frame_number"`` when available.  ``reset``
    returns ``"raw_reward"`` (that of the soft reset's no-op step, else 0.0),
    ``"lives"``, ``"noops"`` (0 for a soft reset), ``"soft_reset"``,
    ``"episode_step"`` (0), ``"game_step"`` and the ALE frame counters.

    Args:
        env: The raw ALE env (``frameskip=1``).
        protocol: The protocol settings.
        seed: Seed used by the first ``reset`` that is not given one; it seeds
            both the emulator and the no-op sampler.
        noop_action: Index of ``NOOP`` in the env's action set.

    The constructor arguments are recorded, so ``env.spec.make()`` rebuilds
    the whole env (raw ALE env included).
    """

    def __init__(
        self, env: gymnasium.Env, protocol: AtariProtocol, seed: int | None = None, noop_action: int = 0
    ) -> None:
        gymnasium.utils.RecordConstructorArgs.__init__(self, protocol=protocol, seed=seed, noop_action=noop_action)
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
        self._noop_action = int(noop_action)
        self._pending_seed = seed
        self._noop_rng = np.random.default_rng(seed)
        self._prev_frame: np.ndarray | None = None
        self._last_frame: np.ndarray | None = None
        self._lives = 0
        self._episode_step = 0
        self._game_step = 0
        self._game_return = 0.0
        self._needs_reset = True
        self._game_needs_reset = True
        self.last_noops = 0

    @property
    def max_episode_steps(self) -> int:
        """Agent steps after which an episode is truncated."""
        return self.protocol.max_episode_steps

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Start the next episode: a soft reset after a training life loss, else a new game.

        Args:
            seed: Reseeds the emulator and the no-op sampler, and so always
                starts a new game.  If ``None``, the seed given at construction
                is used on the first reset.
            options: Forwarded to the raw env's ``reset``; ``{"full_reset":
                True}`` forces a new game even after a life loss.

        Returns:
            The observation and an info dict (see the class docstring).
        """
        options = dict(options or {})
        full_reset = bool(options.pop("full_reset", False))
        if seed is None:
            seed = self._pending_seed
        self._pending_seed = None
        if seed is None and not full_reset and not self._game_needs_reset:
            return self._soft_reset(options)
        return self._hard_reset(seed, options)

    def _hard_reset(
        self, seed: int | None, options: dict[str, Any], ended: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Reset the emulator and perform the reset no-ops (a new game)."""
        if seed is not None:
            self._noop_rng = np.random.default_rng(seed)
        frame, info = self.env.reset(seed=seed, options=options or None)
        self._prev_frame, self._last_frame = None, frame
        noops = self._sample_noops()
        remaining = noops
        while remaining > 0:
            frame, _, terminated, truncated, step_info = self.env.step(self._noop_action)
            info = {**info, **step_info}
            self._prev_frame, self._last_frame = self._last_frame, frame
            remaining -= 1
            if terminated or truncated:
                frame, info = self.env.reset(options=options or None)
                self._prev_frame, self._last_frame = None, frame

        self.last_noops = noops
        self._lives = int(info.get("lives", 0))
        self._episode_step = 0
        self._game_step = 0
        self._game_return = 0.0
        self._needs_reset = False
        self._game_needs_reset = False
        reset_info = self._frame_counters(info)
        reset_info.update(raw_reward=0.0, lives=self._lives, noops=noops, episode_step=0, game_step=0,
                          soft_reset=False, **(ended or {}))
        return self._observation(), reset_info

    def _soft_reset(self, options: dict[str, Any]) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Continue the game after a lost life: one ``NOOP`` agent step in the same game."""
        raw_reward, game_over, base_truncated, info = self._repeat(self._noop_action)
        self._game_step += 1
        self._game_return += raw_reward
        self._lives = int(info.get("lives", self._lives))
        if game_over or base_truncated or self._game_step >= self.protocol.max_episode_steps:
            # the game ended inside the no-op step: report it and start a new one
            return self._hard_reset(None, options, ended=self._game_summary())
        self.last_noops = 0
        self._episode_step = 0
        self._needs_reset = False
        reset_info = self._frame_counters(info)
        reset_info.update(raw_reward=raw_reward, lives=self._lives, noops=0, episode_step=0,
                          game_step=self._game_step, soft_reset=True)
        return self._observation(), reset_info

    def _repeat(self, action: Any) -> tuple[float, bool, bool, dict[str, Any]]:
        """Repeat ``action`` for up to ``frame_skip`` raw frames (fewer if the game ends)."""
        raw_reward = 0.0
        game_over = base_truncated = False
        info: dict[str, Any] = {}
        for _ in range(self.protocol.frame_skip):
            frame, reward, game_over, base_truncated, info = self.env.step(action)
            raw_reward += float(reward)
            self._prev_frame, self._last_frame = self._last_frame, frame
            if game_over or base_truncated:
                break
        return raw_reward, bool(game_over), bool(base_truncated), info

    def _game_summary(self) -> dict[str, Any]:
        return {"game_return": self._game_return, "game_length": self._game_step}

    def step(
        self, action: Any
    ) -> tuple[dict[str, np.ndarray], SupportsFloat, bool, bool, dict[str, Any]]:
        """Repeat ``action`` for ``frame_skip`` raw frames.

        Returns:
            ``(obs, reward, terminated, truncated, info)``: ``reward`` is
            sign-clipped if the protocol says so, ``terminated`` is set on game
            over and, if the protocol says so, on life loss, and ``truncated``
            when the game reaches the episode limit without termination.

        Raises:
            RuntimeError: If called before ``reset`` or after the episode ended.
        """
        if self._needs_reset:
            raise RuntimeError(
                "AtariProtocolWrapper.step called before reset() or after the "
                "episode ended; call reset() first."
            )
        raw_reward, game_over, base_truncated, info = self._repeat(action)
        self._episode_step += 1
        self._game_step += 1
        self._game_return += raw_reward
        lives = int(info.get("lives", self._lives))
        life_loss = lives < self._lives
        self._lives = lives

        terminated = game_over or (life_loss and self.protocol.terminate_on_life_loss)
        truncated = not terminated and (
            base_truncated or self._game_step >= self.protocol.max_episode_steps
        )
        self._needs_reset = terminated or truncated
        self._game_needs_reset = game_over or truncated

        reward = float(np.sign(raw_reward)) if self.protocol.clip_reward else raw_reward
        step_info = self._frame_counters(info)
        step_info.update(
            raw_reward=raw_reward,
            lives=lives,
            life_loss=life_loss,
            game_over=game_over,
            episode_step=self._episode_step,
            game_step=self._game_step,
        )
        if self._game_needs_reset:
            step_info.update(self._game_summary())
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


def _import_ale_py():
    try:
        import ale_py
    except ImportError as error:  # pragma: no cover - depends on the install
        raise ImportError(
            "Atari environments need the 'atari' extra: pip install 'simulus[atari]' "
            "(ale-py and opencv-python-headless)"
        ) from error
    return ale_py


def _make_raw_ale_env(game: str, full_action_space: bool = False) -> gymnasium.Env:
    """Build the raw ALE env: one frame per step, no sticky actions, minimal actions, RGB.

    The ALE's own episode frame limit is disabled (``0``); the protocol
    wrapper enforces the episode limit in agent steps.
    """
    gymnasium.register_envs(_import_ale_py())
    return gymnasium.make(
        f"ALE/{game}-v5",
        frameskip=1,
        repeat_action_probability=0.0,
        full_action_space=full_action_space,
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
    full_action_space: bool = False,
) -> gymnasium.Env:
    """Build an Atari 100K environment following the Simulus protocol.

    Args:
        game: An ALE game as :func:`resolve_atari_game` reads it: one of the
            26 games of :data:`ATARI_GAMES` or any other game ale-py ships,
            by short name (any case) or ``ALE/<Game>-v5`` id.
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
        full_action_space: Use all 18 ALE actions instead of the game's
            minimal set (the protocol's default); needed by the two games
            whose minimal set has no ``NOOP`` (Backgammon, VideoCheckers).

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
    raw_env = _make_raw_ale_env(canonical, full_action_space=full_action_space)
    meanings = raw_env.unwrapped.get_action_meanings()
    if "NOOP" not in meanings:
        raw_env.close()
        raise ValueError(
            f"Atari game {canonical}: its minimal action set {meanings} has no NOOP, which the protocol's "
            "no-op starts and soft resets after a lost life need. Build it with all 18 actions: "
            "--data.env.kwargs '{full_action_space: true}'")
    env = AtariProtocolWrapper(raw_env, protocol, seed=seed, noop_action=meanings.index("NOOP"))
    if seed is not None:
        env.action_space.seed(seed)
    return env
