"""DeepMind Control Suite tasks as gymnasium environments, from proprioception or from pixels.

Protocol (SPEC section 8, "DMC proprioception 500K"):

* the 18 tasks of :data:`DMC_TASKS`, named ``domain-task``;
* the observation is the task's ``OrderedDict`` of proprioceptive features,
  each flattened and concatenated in order into one float32 vector, exposed as
  ``{"vector": array of shape (n,)}``;
* actions are float32 vectors in ``[-1, 1]`` (affinely rescaled to the task's
  action-spec bounds, which are ``[-1, 1]`` for all 18 tasks);
* action repeat 2 by default, the rewards of the repeated control steps are
  summed;
* episodes never terminate (``terminated`` is always ``False``); they are
  truncated after ``time_limit`` control steps (1000 by default, i.e. 500 agent
  steps with action repeat 2).

From pixels (DreamerV3's ``dmc_vision``: ``embodied/envs/dmc.py`` with ``proprio: False``,
``size: [64, 64]``, action repeat 2; camera 2 for quadruped, 0 for every other domain):
``image=True, proprio=False`` observes only ``{"image": (64, 64, 3) uint8}``, the frame of
camera :func:`default_camera` rendered at its native size after every reset and step
(:class:`FrameRenderer`: byte for byte dm_control's ``physics.render``, without its per-frame
setup and at a 64x64 offscreen buffer instead of the model's 640x480). ``image=True`` alone
keeps the ``vector`` beside the frame.

Gymnasium ids: every task is registered as ``DMC/<domain>-<task>-v0`` (for
example ``DMC/walker-run-v0``) with the protocol's keyword arguments, when this
module is imported or :func:`register_dmc_envs` is called; registering does not
import ``dm_control``. The ``DMC`` namespace is deliberately not shimmy's
``dm_control`` one, whose environments follow other conventions. Gymnasium's
``TimeLimit``, ``OrderEnforcing`` and passive-checker wrappers are not applied:
``gym.make("DMC/walker-run-v0", seed=3)`` returns the :class:`DMCEnv` itself,
with ``env.spec`` set so that ``gym.make(env.spec)`` rebuilds it.

Rendering backend: ``MUJOCO_GL`` is set to ``"disabled"`` (unless the user has
already set it) *before* ``dm_control`` is imported. With the installed
``mujoco``/``dm_control`` this loads and steps every proprioceptive task
without any OpenGL library (no EGL/OSMesa needed on headless machines); training
never renders. To render frames (``render_mode="rgb_array"``), export
``MUJOCO_GL=egl`` (or ``osmesa``) before the process starts: dm_control reads
the variable once, when it is first imported. ``image=True`` needs it too; an env
built with it renders its first frame in ``__init__``, so a missing backend fails there.
On a machine without a GPU, ``egl`` runs Mesa's software rasterizer (llvmpipe), where the
cost of a frame is almost all the shadow map (the model's ``vis.quality.shadowsize``,
2048x2048 for cartpole): ``shadow_size`` trades it for speed
(``benchmarks/render_fps.py`` measures both).
"""

from __future__ import annotations

import os
import re
from collections import OrderedDict
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

__all__ = [
    "DMC_ENV_IDS",
    "DMC_NAMESPACE",
    "DMC_TASKS",
    "DMCEnv",
    "FrameRenderer",
    "default_camera",
    "dmc_env_id",
    "make_dmc_env",
    "register_dmc_envs",
    "resolve_dmc_task",
]

#: The 18 DMC proprioception tasks of the DreamerV3 / Simulus benchmark.
DMC_TASKS: tuple[str, ...] = (
    "acrobot-swingup",
    "ball_in_cup-catch",
    "cartpole-balance",
    "cartpole-balance_sparse",
    "cartpole-swingup",
    "cartpole-swingup_sparse",
    "cheetah-run",
    "finger-spin",
    "finger-turn_easy",
    "finger-turn_hard",
    "hopper-hop",
    "hopper-stand",
    "pendulum-swingup",
    "reacher-easy",
    "reacher-hard",
    "walker-run",
    "walker-stand",
    "walker-walk",
)

#: Gymnasium namespace of the registered tasks (``DMC/walker-run-v0``).
DMC_NAMESPACE = "DMC"

#: The gymnasium ids of :data:`DMC_TASKS`, in the same order.
DMC_ENV_IDS: tuple[str, ...] = tuple(f"{DMC_NAMESPACE}/{task}-v0" for task in DMC_TASKS)

#: Import path of the registered entry point (the class itself, see ``gym.register``).
_ENTRY_POINT = f"{__name__}:DMCEnv"

_RENDER_HELP = (
    "DMC frames (DMCEnv.render(), image=True observations) need an OpenGL backend: export "
    "MUJOCO_GL=egl (GPU or headless EGL) or MUJOCO_GL=osmesa (CPU software rendering) before the "
    "process starts; dm_control and mujoco read MUJOCO_GL once, when they are first imported, so "
    "setting it later has no effect. simulus defaults to MUJOCO_GL=disabled because training does "
    "not need rendering unless it observes pixels."
)


#: Cameras of DreamerV3's DMC protocol where it is not camera 0 (``DMC.DEFAULT_CAMERAS`` in
#: ``embodied/envs/dmc.py`` of github.com/danijar/dreamerv3).
DEFAULT_CAMERAS: dict[str, int] = {"quadruped": 2}


def default_camera(task: str) -> int:
    """The camera DreamerV3 renders ``task`` with: 2 for quadruped, else 0."""
    return DEFAULT_CAMERAS.get(_split_task(task)[0], 0)


def _squash(text: str) -> str:
    """Lower-case ``text`` and drop everything that is not a letter or a digit."""
    return re.sub(r"[^0-9a-z]", "", text.lower())


_SQUASHED_TASKS: dict[str, str] = {_squash(task): task for task in DMC_TASKS}
assert len(_SQUASHED_TASKS) == len(DMC_TASKS), "squashed DMC task names must be unique"


def resolve_dmc_task(name: Any) -> str | None:
    """The :data:`DMC_TASKS` entry that ``name`` spells, or ``None``.

    Accepted spellings of one task (case-insensitive, separators free):
    ``walker-run``, ``walker_run``, ``Walker-Run``, ``DMC/walker-run-v0``,
    ``dmc/walker-run``. Names are compared once squashed to lower-case letters
    and digits, after dropping an optional ``DMC`` namespace and ``v0`` version,
    so ``ball_in_cup-catch`` and ``finger-turn_easy`` resolve too.
    """
    if not isinstance(name, str):
        return None
    squashed = _squash(name)
    candidates = [squashed]
    if squashed.endswith("v0"):  # no task name ends in "v0"
        candidates.append(squashed[:-2])
    prefix = _squash(DMC_NAMESPACE)  # no task name starts with "dmc"
    candidates += [c[len(prefix):] for c in list(candidates) if c.startswith(prefix)]
    for candidate in candidates:
        if candidate in _SQUASHED_TASKS:
            return _SQUASHED_TASKS[candidate]
    return None


def _canonical_task(task: Any) -> str:
    """Resolve ``task`` with :func:`resolve_dmc_task` or raise a ValueError listing the tasks."""
    resolved = resolve_dmc_task(task)
    if resolved is None:
        raise ValueError(
            f"unknown DMC task {task!r}; valid tasks are: {', '.join(DMC_TASKS)} "
            f"(also spelled like 'walker_run', 'Walker-Run' or '{DMC_NAMESPACE}/walker-run-v0')"
        )
    return resolved


def dmc_env_id(task: str) -> str:
    """The gymnasium id of a DMC task, e.g. ``"walker-run"`` -> ``"DMC/walker-run-v0"``.

    ``task`` may be any spelling :func:`resolve_dmc_task` accepts.

    Raises:
        ValueError: if ``task`` names no DMC task.
    """
    return f"{DMC_NAMESPACE}/{_canonical_task(task)}-v0"


def register_dmc_envs() -> None:
    """Register every task of :data:`DMC_TASKS` with gymnasium as ``DMC/<task>-v0``.

    Idempotent and cheap (ids already in the registry are left alone) and does
    not import ``dm_control``. The registered keyword arguments reproduce the
    benchmark protocol (``action_repeat=2``, ``time_limit=1000`` control steps);
    ``gym.make`` keyword arguments (``seed``, ``render_mode``, ...) go to
    :class:`DMCEnv`. No gymnasium ``TimeLimit`` is added (the environment
    truncates itself), nor ``OrderEnforcing`` or the passive checker, so
    ``gym.make`` returns the :class:`DMCEnv` itself.
    """
    for task, env_id in zip(DMC_TASKS, DMC_ENV_IDS):
        if env_id in gym.registry:
            continue
        gym.register(
            id=env_id,
            entry_point=_ENTRY_POINT,
            kwargs={"task": task, "action_repeat": 2, "time_limit": 1000},
            max_episode_steps=None,
            order_enforce=False,
            disable_env_checker=True,
        )


def _import_suite():
    """Import ``dm_control.suite`` with a headless-safe default GL backend."""
    os.environ.setdefault("MUJOCO_GL", "disabled")
    import logging

    before = list(logging.root.handlers)
    try:
        from dm_control import suite
    except ImportError as exc:  # pragma: no cover - depends on the install
        raise ImportError(
            "DMC environments need dm_control and mujoco: pip install 'simulus[dmc]'"
        ) from exc
    finally:
        # a module-level logging call in dm_control's import configures the root logger with a
        # handler bound to the sys.stderr of that moment (a closed one later, under pytest or any
        # stderr redirection); logging stays the application's to configure
        for handler in [h for h in logging.root.handlers if h not in before]:
            logging.root.removeHandler(handler)
    return suite


def _split_task(task: str) -> tuple[str, str]:
    """Validate a task name (any accepted spelling) and split it into domain and task."""
    domain, name = _canonical_task(task).split("-", 1)
    return domain, name


def _flatten_observation(observation: "OrderedDict[str, Any]") -> np.ndarray:
    """Concatenate a dm_control observation dict, in order, into a float32 vector."""
    return np.concatenate(
        [np.asarray(value, dtype=np.float64).reshape(-1) for value in observation.values()]
    ).astype(np.float32)


class FrameRenderer:
    """One offscreen MuJoCo renderer for one dm_control ``physics``, reused for every frame.

    ``render()`` returns the ``(height, width, 3)`` uint8 frame of ``camera_id`` for the
    physics' current state: the same scene, lighting, shadow map and 4x multisampling as
    ``physics.render(height, width, camera_id=camera_id)``, and the same bytes (tests/test_dmc.py),
    without dm_control's per-call camera and scene setup. The GL context, scene and offscreen
    buffer are made once, the buffer at the frame's size (dm_control's is the model's
    ``offwidth x offheight``, 640x480 for the suite's models). ``shadow_size`` replaces the model's
    shadow-map size (``vis.quality.shadowsize``); ``0`` turns shadows off. Under software GL
    the shadow map is most of a frame's cost, and another size changes the frame (shadow edges).
    The model's own settings are left as they were. Keep to one shadow size a process: under
    llvmpipe, a dm_control context rendered other frames (its shadows as of the other size) once a
    renderer with another size had rendered in the same process (benchmarks/render_fps.py times
    each path in a process of its own for that reason).
    """

    def __init__(self, physics, height: int, width: int, camera_id: int | str = 0,
                 shadow_size: int | None = None) -> None:
        import mujoco

        height, width = int(height), int(width)
        model = physics.model.ptr
        if isinstance(camera_id, str):
            found = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera_id)
            if found < 0:
                raise ValueError(f"the model has no camera named {camera_id!r}")
            camera_id = found
        if not -1 <= int(camera_id) < model.ncam:
            raise ValueError(f"camera_id {camera_id} is out of range [-1, {model.ncam})")
        if shadow_size is not None and int(shadow_size) < 0:
            raise ValueError(f"shadow_size must be >= 0 (0: no shadows), got {shadow_size}")
        from mujoco.rendering.classic import gl_context

        if getattr(gl_context, "GLContext", None) is None:  # MUJOCO_GL=disabled
            raise RuntimeError(f"{_RENDER_HELP} (MUJOCO_GL={os.environ.get('MUJOCO_GL')!r})")
        self.physics, self.height, self.width = physics, height, width
        self.camera_id, self.shadow_size = int(camera_id), shadow_size
        vis = model.vis
        saved = (vis.global_.offwidth, vis.global_.offheight, vis.quality.shadowsize)
        # the context reads these once, when it is made: the offscreen buffer at the frame's size
        vis.global_.offwidth, vis.global_.offheight = width, height
        if shadow_size is not None:
            vis.quality.shadowsize = int(shadow_size)
        try:
            self._renderer = mujoco.Renderer(model, height=height, width=width)
        except Exception as exc:
            raise RuntimeError(f"{_RENDER_HELP} (making a {width}x{height} renderer failed with "
                               f"MUJOCO_GL={os.environ.get('MUJOCO_GL')!r}: {exc})") from exc
        finally:
            vis.global_.offwidth, vis.global_.offheight, vis.quality.shadowsize = saved
        if shadow_size == 0:
            self._renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        self._camera = mujoco.MjvCamera()
        if self.camera_id == -1:
            mujoco.mjv_defaultFreeCamera(model, self._camera)
        else:
            self._camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
            self._camera.fixedcamid = self.camera_id

    def render(self) -> np.ndarray:
        """The frame of the physics' current state, a new ``(height, width, 3)`` uint8 array."""
        if self._renderer is None:
            raise RuntimeError("FrameRenderer.render() after close()")
        self._renderer.update_scene(self.physics.data.ptr, camera=self._camera)
        return self._renderer.render()

    def close(self) -> None:
        """Free the GL context (idempotent)."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


class DMCEnv(gym.Env):
    """A DMC task with action repeat, a flat vector and / or image observation and a time limit.

    Use :func:`make_dmc_env` (or ``gym.make("DMC/walker-run-v0")``) to build
    one. The underlying dm_control environment is loaded with an infinite time
    limit; this wrapper counts control steps and truncates the episode itself,
    so ``time_limit`` need not be a multiple of ``action_repeat`` (the last
    agent step then repeats fewer times).

    ``info`` holds ``"control_steps"``, the number of control (physics-control)
    steps taken in the current episode.

    Observation: ``{"vector": ...}`` (``proprio=True``, the default), ``{"image": ...}``
    (``image=True, proprio=False``: the benchmark from pixels) or both. The image is the
    ``(render_height, render_width, 3)`` uint8 frame of camera ``camera_id`` (``None``:
    :func:`default_camera`) after the reset or the step's last control step, from one
    :class:`FrameRenderer` kept for the env's life (``shadow_size`` as there).

    Rendering: with ``render_mode="rgb_array"``, :meth:`render` returns the same
    frame. Both need ``MUJOCO_GL=egl`` (or ``osmesa``) exported before the process
    starts. ``metadata["render_fps"]`` is set per instance to
    ``1 / (control timestep * action_repeat)``, one frame per agent step.
    """

    # render_fps depends on the task and the action repeat: set in __init__.
    metadata = {"render_modes": ["rgb_array"], "render_fps": None}

    def __init__(
        self,
        task: str,
        *,
        seed: int | None = None,
        action_repeat: int = 2,
        time_limit: int = 1000,
        render_mode: str | None = None,
        render_height: int = 64,
        render_width: int = 64,
        camera_id: int | str | None = None,
        image: bool = False,
        proprio: bool = True,
        shadow_size: int | None = None,
    ) -> None:
        domain, name = _split_task(task)
        if not (image or proprio):
            raise ValueError("a DMC env must observe something: image=True, proprio=True or both")
        if action_repeat < 1:
            raise ValueError(f"action_repeat must be >= 1, got {action_repeat}")
        if time_limit < 1:
            raise ValueError(f"time_limit must be >= 1, got {time_limit}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode must be None or one of {self.metadata['render_modes']}, got {render_mode!r}"
            )
        if int(render_height) < 1 or int(render_width) < 1:
            raise ValueError(f"render size must be positive, got {render_height}x{render_width}")
        suite = _import_suite()
        self.task = f"{domain}-{name}"
        self.action_repeat = int(action_repeat)
        self.time_limit = int(time_limit)
        self.render_mode = render_mode
        self.render_height = int(render_height)
        self.render_width = int(render_width)
        self.camera_id = default_camera(task) if camera_id is None else camera_id
        self.image, self.proprio = bool(image), bool(proprio)
        self.shadow_size = shadow_size
        self._env = suite.load(
            domain,
            name,
            task_kwargs={"random": seed, "time_limit": float("inf")},
        )
        self.metadata = {
            **type(self).metadata,
            "render_fps": 1.0 / (float(self._env.control_timestep()) * self.action_repeat),
        }

        obs_dim = sum(int(np.prod(spec.shape)) for spec in self._env.observation_spec().values())
        entries: OrderedDict[str, spaces.Space] = OrderedDict()
        if self.image:
            entries["image"] = spaces.Box(0, 255, (self.render_height, self.render_width, 3), np.uint8)
        if self.proprio:
            entries["vector"] = spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32)
        self.observation_space = spaces.Dict(entries)
        self._renderer: FrameRenderer | None = None
        if self.image:
            self._renderer = FrameRenderer(self._env.physics, self.render_height, self.render_width,
                                           self.camera_id, shadow_size)
            self._renderer.render()  # fails here, not in the first step, where GL cannot render
        action_spec = self._env.action_spec()
        self._action_low = np.broadcast_to(action_spec.minimum, action_spec.shape).astype(np.float64)
        self._action_high = np.broadcast_to(action_spec.maximum, action_spec.shape).astype(np.float64)
        self._rescale = not (np.all(self._action_low == -1.0) and np.all(self._action_high == 1.0))
        self.action_space = spaces.Box(-1.0, 1.0, action_spec.shape, np.float32)
        self._control_steps = 0
        self._needs_reset = True

    @property
    def dm_env(self):
        """The wrapped ``dm_control`` environment."""
        return self._env

    @property
    def max_episode_steps(self) -> int:
        """Number of agent steps in a full episode: ``ceil(time_limit / action_repeat)``."""
        return -(-self.time_limit // self.action_repeat)

    def _observation(self, time_step) -> dict[str, np.ndarray]:
        obs: dict[str, np.ndarray] = {}
        if self.image:
            obs["image"] = self._renderer.render()
        if self.proprio:
            obs["vector"] = _flatten_observation(time_step.observation)
        return obs

    def _to_env_action(self, action: np.ndarray) -> np.ndarray:
        """Clip an agent action to ``[-1, 1]`` and map it onto the task's bounds."""
        action = np.clip(np.asarray(action, dtype=np.float64).reshape(self.action_space.shape), -1.0, 1.0)
        if self._rescale:
            action = self._action_low + (action + 1.0) * 0.5 * (self._action_high - self._action_low)
        return action

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Start an episode; ``seed`` re-seeds the task's random state in place."""
        super().reset(seed=seed)
        if seed is not None:
            self._env.task.random.seed(seed)
        time_step = self._env.reset()
        self._control_steps = 0
        self._needs_reset = False
        return self._observation(time_step), {"control_steps": 0}

    def step(
        self, action: np.ndarray
    ) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        """Apply ``action`` for up to ``action_repeat`` control steps, summing rewards."""
        if self._needs_reset:
            raise RuntimeError("call reset() before step() (the episode is over or never started)")
        env_action = self._to_env_action(action)
        reward = 0.0
        truncated = False
        time_step = None
        for _ in range(min(self.action_repeat, self.time_limit - self._control_steps)):
            time_step = self._env.step(env_action)
            self._control_steps += 1
            reward += float(time_step.reward or 0.0)
            if time_step.last():
                # None of the 18 tasks ends an episode by itself; should the
                # task ever do so, the episode is cut off (never "terminal").
                truncated = True
                break
        truncated = truncated or self._control_steps >= self.time_limit
        self._needs_reset = truncated
        return self._observation(time_step), reward, False, truncated, {"control_steps": self._control_steps}

    def render(self) -> np.ndarray | None:
        """The current frame as an ``(render_height, render_width, 3)`` uint8 array.

        Returns ``None`` (with a warning) when the environment was built without
        a ``render_mode``, as gymnasium environments do.

        Raises:
            RuntimeError: if no OpenGL backend is available, e.g. because the
                process started with ``MUJOCO_GL=disabled`` (simulus's default);
                the message says to export ``MUJOCO_GL=egl`` or ``osmesa``.
        """
        if self.render_mode is None:
            gym.logger.warn(
                "DMCEnv.render() was called without a render_mode; build the environment with "
                "render_mode='rgb_array' to get frames."
            )
            return None
        if self._renderer is None:  # made on first use: ValueError for a bad camera, RuntimeError for GL
            self._renderer = FrameRenderer(self._env.physics, self.render_height, self.render_width,
                                           self.camera_id, self.shadow_size)
        return self._renderer.render()

    def close(self) -> None:
        """Release the renderer and the dm_control environment."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        self._env.close()


def make_dmc_env(
    task: str,
    *,
    seed: int | None = None,
    action_repeat: int = 2,
    time_limit: int = 1000,
    render_mode: str | None = None,
    **kwargs: Any,
) -> gym.Env:
    """Build a DMC proprioception task following the benchmark protocol.

    The environment is built through gymnasium (``gym.make("DMC/<task>-v0")``,
    without any gymnasium wrapper), so it is a :class:`DMCEnv` whose ``spec``
    records every argument and ``gym.make(env.spec)`` builds it again.

    Args:
        task: one of :data:`DMC_TASKS`, e.g. ``"walker-run"``, or any spelling
            :func:`resolve_dmc_task` accepts (``"DMC/walker-run-v0"``,
            ``"walker_run"``, ...).
        seed: seed of the task's random state (initial states); ``None`` draws
            one from the OS. ``reset(seed=...)`` re-seeds it later.
        action_repeat: control steps per agent step; rewards are summed.
        time_limit: episode length in control steps (1000 = 500 agent steps
            with the default action repeat).
        render_mode: ``None`` (training) or ``"rgb_array"``; rendering needs
            ``MUJOCO_GL=egl`` (or ``osmesa``) exported before the process starts.
        **kwargs: further :class:`DMCEnv` arguments (``image``, ``proprio``,
            ``render_height``, ``render_width``, ``camera_id``, ``shadow_size``).

    Returns:
        A :class:`DMCEnv` with a ``Dict(vector=Box(-inf, inf, (n,), float32))``
        observation space and a ``Box(-1, 1, (k,), float32)`` action space.

    Raises:
        ValueError: if ``task`` names no DMC task.
    """
    env_id = dmc_env_id(task)
    register_dmc_envs()
    return gym.make(
        env_id,
        disable_env_checker=True,
        seed=seed,
        action_repeat=action_repeat,
        time_limit=time_limit,
        render_mode=render_mode,
        **kwargs,
    )


register_dmc_envs()
