"""Tests of the DMC environments (simulus.envs.dmc): proprioception, and pixels (image=True)."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

pytest.importorskip("dm_control", reason="DMC tests need dm_control (pip install 'simulus[dmc]')")

import gymnasium as gym  # noqa: E402
from gymnasium import spaces  # noqa: E402
from gymnasium.envs.registration import EnvSpec  # noqa: E402
from gymnasium.utils.env_checker import check_env  # noqa: E402

from simulus.envs.dmc import (  # noqa: E402
    DMC_ENV_IDS,
    DMC_TASKS,
    DMCEnv,
    default_camera,
    dmc_env_id,
    make_dmc_env,
    register_dmc_envs,
    resolve_dmc_task,
)

# Observation and action sizes of the flattened proprioceptive tasks.
KNOWN_DIMS = {
    "acrobot-swingup": (6, 1),
    "ball_in_cup-catch": (8, 2),
    "cartpole-swingup": (5, 1),
    "cheetah-run": (17, 6),
    "finger-spin": (9, 2),
    "finger-turn_hard": (12, 2),
    "hopper-hop": (15, 4),
    "pendulum-swingup": (3, 1),
    "reacher-easy": (6, 2),
    "walker-run": (24, 6),
}


def test_task_list():
    assert len(DMC_TASKS) == 18
    assert len(set(DMC_TASKS)) == 18


def test_headless_backend_is_set():
    make_dmc_env("pendulum-swingup", seed=0).close()
    assert os.environ.get("MUJOCO_GL")


@pytest.mark.parametrize("task", DMC_TASKS)
def test_every_task_constructs_and_matches_its_spaces(task):
    env = make_dmc_env(task, seed=0)
    assert isinstance(env.observation_space, spaces.Dict)
    assert list(env.observation_space.spaces) == ["vector"]
    box = env.observation_space["vector"]
    assert box.dtype == np.float32 and len(box.shape) == 1
    act = env.action_space
    assert isinstance(act, spaces.Box) and act.dtype == np.float32
    assert np.all(act.low == -1.0) and np.all(act.high == 1.0)
    if task in KNOWN_DIMS:
        assert (box.shape[0], act.shape[0]) == KNOWN_DIMS[task]

    obs, info = env.reset(seed=1)
    assert set(obs) == {"vector"}
    assert obs["vector"].dtype == np.float32
    assert env.observation_space.contains(obs)
    for _ in range(3):
        obs, reward, terminated, truncated, info = env.step(act.sample())
        assert env.observation_space.contains(obs)
        assert isinstance(reward, float)
        assert terminated is False and truncated is False
    env.close()




def test_unknown_task_raises_naming_it_and_listing_valid_ones():
    with pytest.raises(ValueError) as excinfo:
        make_dmc_env("walker-fly")
    message = str(excinfo.value)
    assert "walker-fly" in message
    assert all(task in message for task in DMC_TASKS)


def test_action_repeat_sums_rewards_like_raw_dm_control():
    from dm_control import suite

    seed = 3
    env = make_dmc_env("cheetah-run", seed=seed)
    raw = suite.load("cheetah", "run", task_kwargs={"random": seed})
    obs, _ = env.reset()
    time_step = raw.reset()
    np.testing.assert_allclose(obs["vector"], np.concatenate([v.ravel() for v in time_step.observation.values()]), rtol=1e-6)

    rng = np.random.default_rng(0)
    for _ in range(20):
        action = rng.uniform(-1, 1, size=env.action_space.shape).astype(np.float32)
        obs, reward, *_ = env.step(action)
        first = raw.step(action)
        second = raw.step(action)
        assert reward == pytest.approx(first.reward + second.reward, rel=1e-9, abs=1e-12)
        expected = np.concatenate([v.ravel() for v in second.observation.values()]).astype(np.float32)
        np.testing.assert_array_equal(obs["vector"], expected)


def test_episode_truncates_at_500_agent_steps_and_never_terminates():
    env = make_dmc_env("pendulum-swingup", seed=0)
    assert env.unwrapped.max_episode_steps == 500
    env.reset()
    action = np.zeros(env.action_space.shape, np.float32)
    for t in range(1, 501):
        _, _, terminated, truncated, info = env.step(action)
        assert terminated is False
        assert truncated is (t == 500)
    assert info["control_steps"] == 1000
    with pytest.raises(RuntimeError):
        env.step(action)
    # A fresh episode starts after reset.
    env.reset()
    _, _, terminated, truncated, info = env.step(action)
    assert (terminated, truncated, info["control_steps"]) == (False, False, 2)


def test_time_limit_not_a_multiple_of_action_repeat():
    env = make_dmc_env("cartpole-balance", seed=0, action_repeat=2, time_limit=5)
    env.reset()
    ends = [env.step(env.action_space.sample())[3] for _ in range(3)]
    assert ends == [False, False, True]


def test_seeding_is_deterministic():
    def first_obs_and_rewards(env, **reset_kwargs):
        obs, _ = env.reset(**reset_kwargs)
        rewards = [env.step(np.full(env.action_space.shape, 0.5, np.float32))[1] for _ in range(5)]
        return obs["vector"], rewards

    a = first_obs_and_rewards(make_dmc_env("reacher-hard", seed=7))
    b = first_obs_and_rewards(make_dmc_env("reacher-hard", seed=7))
    c = first_obs_and_rewards(make_dmc_env("reacher-hard"), seed=7)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[0], c[0])
    assert a[1] == b[1] == c[1]
    d = first_obs_and_rewards(make_dmc_env("reacher-hard", seed=8))
    assert not np.array_equal(a[0], d[0])


# --- gymnasium registration, names, env checker, spec round trip, rendering ---------------------


def _run_python(code: str, mujoco_gl: str | None) -> subprocess.CompletedProcess:
    """Run ``code`` in a fresh interpreter with ``MUJOCO_GL`` set to ``mujoco_gl`` (``None``: unset)."""
    env = dict(os.environ)
    env.pop("MUJOCO_GL", None)
    if mujoco_gl is not None:
        env["MUJOCO_GL"] = mujoco_gl
    return subprocess.run(
        [sys.executable, "-W", "error::UserWarning", "-c", textwrap.dedent(code)],
        env=env, capture_output=True, text=True, timeout=120,
    )


def _assert_ok(result: subprocess.CompletedProcess) -> None:
    assert result.returncode == 0 and result.stdout.strip().endswith("OK"), (
        f"subprocess failed (rc={result.returncode})\nstdout:\n{result.stdout}\nstderr:\n{result.stderr}"
    )


def test_env_ids_follow_the_dmc_namespace():
    assert DMC_ENV_IDS == tuple(f"DMC/{task}-v0" for task in DMC_TASKS)
    assert [dmc_env_id(task) for task in DMC_TASKS] == list(DMC_ENV_IDS)
    assert dmc_env_id("Walker_Run") == "DMC/walker-run-v0"
    with pytest.raises(ValueError, match="walker-fly"):
        dmc_env_id("walker-fly")


def test_registration_registers_every_task_without_importing_dm_control():
    result = _run_python(
        """
        import sys
        import gymnasium as gym
        from simulus.envs.dmc import DMC_ENV_IDS, DMC_TASKS, register_dmc_envs

        for env_id in DMC_ENV_IDS:  # importing the module registers; start from a clean slate
            gym.registry.pop(env_id, None)
        register_dmc_envs()
        register_dmc_envs()  # idempotent: re-registering would warn ("Overriding ..."), an error here
        assert len(DMC_TASKS) == 18
        for task, env_id in zip(DMC_TASKS, DMC_ENV_IDS):
            spec = gym.spec(env_id)
            assert spec.entry_point == "simulus.envs.dmc:DMCEnv", spec.entry_point
            assert spec.kwargs == {"task": task, "action_repeat": 2, "time_limit": 1000}, spec.kwargs
            assert spec.max_episode_steps is None, spec.max_episode_steps
            assert spec.order_enforce is False and spec.disable_env_checker is True
        loaded = sorted(m for m in sys.modules if m.split(".")[0] in ("dm_control", "mujoco"))
        assert not loaded, loaded
        print("OK")
        """,
        mujoco_gl=None,
    )
    _assert_ok(result)


@pytest.mark.parametrize(
    "name",
    ["walker-run", "DMC/walker-run-v0", "dmc/walker-run", "walker_run", "Walker-Run", "WALKER_RUN",
     " walker-run-v0"],
)
def test_resolve_accepts_the_usual_spellings(name):
    assert resolve_dmc_task(name) == "walker-run"


@pytest.mark.parametrize("task", DMC_TASKS)
def test_resolve_round_trips_every_task(task):
    for spelling in (task, task.upper(), task.replace("-", "_"), dmc_env_id(task), f"dmc/{task}"):
        assert resolve_dmc_task(spelling) == task, spelling
    assert resolve_dmc_task(task.replace("_", "-").title()) == task  # "Ball-In-Cup-Catch"


@pytest.mark.parametrize(
    "name", ["walker-fly", "walker", "run", "", "dm_control/walker-run-v0", "DMC/walker-run-v1", None, 3]
)
def test_resolve_rejects_unknown_names(name):
    assert resolve_dmc_task(name) is None


@pytest.mark.parametrize("name", ["DMC/ball_in_cup-catch-v0", "Ball_In_Cup_Catch", "finger-turn-easy"])
def test_make_dmc_env_accepts_resolvable_names(name):
    env = make_dmc_env(name, seed=0)
    assert env.unwrapped.task == resolve_dmc_task(name)
    assert env.spec.id == dmc_env_id(name)


def test_gym_make_by_id_reproduces_the_protocol():
    env = gym.make("DMC/walker-run-v0", seed=3)
    assert type(env) is DMCEnv and env.unwrapped is env  # no gymnasium wrappers (no TimeLimit)
    protocol = (env.task, env.action_repeat, env.time_limit, env.max_episode_steps)
    assert protocol == ("walker-run", 2, 1000, 500)
    assert env.spec.max_episode_steps is None
    reference = make_dmc_env("walker-run", seed=3)
    assert type(reference) is DMCEnv and reference.spec.id == "DMC/walker-run-v0"
    np.testing.assert_array_equal(env.reset()[0]["vector"], reference.reset()[0]["vector"])


@pytest.mark.filterwarnings("ignore:.*Box observation space (minimum|maximum) value")
@pytest.mark.parametrize("task", ["cartpole-balance", "walker-run", "cartpole-swingup"])
def test_gymnasium_env_checker_passes(task):
    env = make_dmc_env(task, seed=0)
    check_env(env.unwrapped, skip_render_check=True)
    check_env(env, skip_render_check=True)
    check_env(gym.make(dmc_env_id(task)), skip_render_check=True)


def _rollout(env, **reset_kwargs):
    obs, _ = env.reset(**reset_kwargs)
    rng = np.random.default_rng(0)
    steps = []
    for _ in range(5):
        action = rng.uniform(-1, 1, env.action_space.shape).astype(np.float32)
        next_obs, reward, terminated, truncated, _ = env.step(action)
        steps.append((reward, terminated, truncated, next_obs["vector"]))
    return obs["vector"], steps


@pytest.mark.parametrize("task", ["walker-run", "hopper-hop"])
def test_spec_round_trip_rebuilds_the_same_env(task):
    env = make_dmc_env(task, seed=5)
    for spec in (env.spec, EnvSpec.from_json(env.spec.to_json())):
        clone = gym.make(spec)
        assert type(clone) is DMCEnv
        assert clone.observation_space == env.observation_space
        assert clone.action_space == env.action_space
        assert clone.spec.kwargs == env.spec.kwargs
    first, steps = _rollout(env)  # the constructor seed
    clone_first, clone_steps = _rollout(gym.make(env.spec))
    np.testing.assert_array_equal(first, clone_first)
    assert [s[:3] for s in steps] == [s[:3] for s in clone_steps]
    for (_, _, _, a), (_, _, _, b) in zip(steps, clone_steps):
        np.testing.assert_array_equal(a, b)
    # An explicit reset seed matches as well, and a different constructor seed does not.
    np.testing.assert_array_equal(_rollout(env, seed=11)[0], _rollout(gym.make(env.spec), seed=11)[0])
    assert not np.array_equal(first, _rollout(make_dmc_env(task, seed=6))[0])


def test_spec_round_trip_keeps_non_default_arguments():
    env = make_dmc_env("cartpole-balance", seed=0, action_repeat=3, time_limit=7, render_mode="rgb_array",
                       render_height=32, render_width=48, camera_id=1)
    clone = gym.make(env.spec)
    assert (clone.action_repeat, clone.time_limit, clone.max_episode_steps) == (3, 7, 3)
    rendering = (clone.render_mode, clone.render_height, clone.render_width, clone.camera_id)
    assert rendering == ("rgb_array", 32, 48, 1)


@pytest.mark.filterwarnings("ignore:.*not in the possible render_modes")
def test_render_metadata_and_arguments():
    assert DMCEnv.metadata["render_modes"] == ["rgb_array"]
    cartpole = make_dmc_env("cartpole-balance", seed=0)  # control timestep 0.01 s
    assert cartpole.metadata["render_fps"] == pytest.approx(50.0)
    slower = make_dmc_env("cartpole-balance", seed=0, action_repeat=4)
    assert slower.metadata["render_fps"] == pytest.approx(25.0)
    assert make_dmc_env("walker-run", seed=0).metadata["render_fps"] == pytest.approx(20.0)  # 0.025 s
    assert cartpole.render_mode is None and (cartpole.render_height, cartpole.render_width) == (64, 64)
    assert cartpole.camera_id == 0
    cartpole.reset()
    with pytest.warns(UserWarning, match="render_mode"):
        assert cartpole.render() is None
    with pytest.raises(ValueError, match="render_mode"):
        make_dmc_env("cartpole-balance", render_mode="human_pixels")


@pytest.mark.parametrize("mujoco_gl", ["disabled", None])
def test_render_without_gl_backend_raises_a_clear_error(mujoco_gl):
    # MUJOCO_GL=disabled is what scripts/test.sh exports, and what simulus sets when it is unset.
    result = _run_python(
        """
        from simulus.envs.dmc import make_dmc_env

        env = make_dmc_env("cartpole-balance", seed=0, render_mode="rgb_array")
        env.reset()
        try:
            env.render()
        except RuntimeError as exc:
            message = str(exc)
        else:
            raise AssertionError("render() did not raise without a GL backend")
        assert "MUJOCO_GL=egl" in message and "training does not need" in message, message
        env.step(env.action_space.sample())  # the environment itself still works
        print("OK")
        """,
        mujoco_gl=mujoco_gl,
    )
    _assert_ok(result)


_EGL_PROBE: list[subprocess.CompletedProcess] = []


def _skip_without_egl() -> None:
    """Skip (once probed, for every caller) where dm_control cannot render under MUJOCO_GL=egl."""
    if not _EGL_PROBE:
        _EGL_PROBE.append(_run_python(
            """
            import os
            from dm_control import suite

            env = suite.load("cartpole", "balance")
            env.reset()
            assert env.physics.render(16, 16, camera_id=0).shape == (16, 16, 3)
            print("OK")
            os._exit(0)
            """,
            mujoco_gl="egl",
        ))
    probe = _EGL_PROBE[0]
    if probe.returncode != 0:
        pytest.skip(f"EGL rendering is unavailable on this machine (MUJOCO_GL=egl; Debian: libegl1, "
                    f"libgl1-mesa-dri): {probe.stderr.strip().splitlines()[-1:]}")


def test_rendering_with_egl_in_a_subprocess():
    _skip_without_egl()
    result = _run_python(
        """
        import warnings

        import numpy as np
        from gymnasium.utils.env_checker import check_env
        from simulus.envs.dmc import make_dmc_env

        env = make_dmc_env("cartpole-balance", seed=0, render_mode="rgb_array")
        env.reset()
        frame = env.render()
        assert isinstance(frame, np.ndarray), type(frame)
        assert frame.shape == (64, 64, 3) and frame.dtype == np.uint8, (frame.shape, frame.dtype)
        assert frame.min() < frame.max(), "constant frame"
        wide = make_dmc_env("walker-run", seed=0, render_mode="rgb_array", render_height=48, render_width=80)
        wide.reset()
        assert wide.render().shape == (48, 80, 3)
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=".*Box observation space (minimum|maximum) value")
            check_env(env.unwrapped)  # with the render checks
        print("OK")
        """,
        mujoco_gl="egl",
    )
    _assert_ok(result)


# --- pixels: image=True, the frame renderer ------------------------------------------------------


def test_dreamerv3_cameras():
    # DreamerV3's embodied/envs/dmc.py: DEFAULT_CAMERAS = dict(quadruped=2, rodent=4), else camera 0
    assert {task: default_camera(task) for task in ("cartpole-balance", "walker-walk", "reacher-easy")} == {
        "cartpole-balance": 0, "walker-walk": 0, "reacher-easy": 0}
    assert make_dmc_env("cartpole-balance", seed=0).camera_id == 0


def test_an_env_must_observe_something():
    with pytest.raises(ValueError, match="must observe something"):
        make_dmc_env("cartpole-balance", image=False, proprio=False)


def test_image_observations_need_a_gl_backend():
    result = _run_python(
        """
        from simulus.envs.dmc import make_dmc_env

        try:
            make_dmc_env("cartpole-balance", seed=0, image=True, proprio=False)
        except RuntimeError as exc:
            message = str(exc)
        else:
            raise AssertionError("an image env was built without a GL backend")
        assert "MUJOCO_GL=egl" in message and "image=True" in message, message
        print("OK")
        """,
        mujoco_gl="disabled",
    )
    _assert_ok(result)


def test_frame_renderer_gives_dm_control_s_frames_byte_for_byte():
    """The pixel env's observation is what ``physics.render(64, 64, camera_id=0)`` (DreamerV3's
    DMC-vision observation) gives for the same state: after a reset, over random-action steps, and
    after an env state restored as a checkpoint resumes it. One process renders with one
    shadow-map size only: llvmpipe contexts of other sizes change each other's frames."""
    _skip_without_egl()
    result = _run_python(
        """
        import os

        import gymnasium as gym
        import numpy as np
        from simulus.envs.dmc import FrameRenderer, make_dmc_env
        from simulus.envs.state import capture_env_state, restore_env_state

        env = make_dmc_env("cartpole-balance", seed=3, image=True, proprio=False)
        assert list(env.observation_space.spaces) == ["image"]
        assert env.observation_space["image"].shape == (64, 64, 3)
        assert env.observation_space["image"].dtype == np.uint8
        physics = env.unwrapped.dm_env.physics
        obs, _ = env.reset(seed=4)
        assert env.observation_space.contains(obs) and set(obs) == {"image"}
        rng = np.random.default_rng(0)
        frames = [obs["image"]]
        for _ in range(12):
            obs, _, _, _, _ = env.step(rng.uniform(-1, 1, env.action_space.shape).astype(np.float32))
            frames.append(obs["image"])
            np.testing.assert_array_equal(obs["image"], physics.render(64, 64, camera_id=0))
        assert len({f.tobytes() for f in frames}) > 10, "the frames do not move"
        # a second renderer of the same physics, made after dm_control's context, agrees too
        other = FrameRenderer(physics, 64, 64, camera_id=0)
        np.testing.assert_array_equal(other.render(), physics.render(64, 64, camera_id=0))
        other.close()
        # the model's settings are as they were (dm_control's own renders still work at 640x480)
        assert physics.render(480, 640, camera_id=0).shape == (480, 640, 3)
        # an env state restored (exact resume) renders the same frame in a fresh env
        saved = capture_env_state(env)
        step = env.step(np.zeros(1, np.float32))[0]["image"]
        fresh = gym.make(env.spec)
        fresh.reset(seed=9)
        restore_env_state(fresh, saved)
        np.testing.assert_array_equal(fresh.step(np.zeros(1, np.float32))[0]["image"], step)
        # image and proprioception together
        both = make_dmc_env("cartpole-balance", seed=0, image=True)
        obs, _ = both.reset()
        assert list(obs) == ["image", "vector"] and obs["vector"].shape == (5,)
        for e in (env, fresh, both):
            e.close()
        print("OK")
        os._exit(0)  # dm_control's render contexts free themselves through a thread pool shut down at exit
        """,
        mujoco_gl="egl",
    )
    _assert_ok(result)


def test_pixel_env_spec_round_trip_keeps_the_image_arguments():
    env = make_dmc_env("cartpole-balance", seed=0, proprio=True, image=False, shadow_size=512, camera_id=1)
    clone = gym.make(env.spec)
    assert (clone.image, clone.proprio, clone.shadow_size, clone.camera_id) == (False, True, 512, 1)


def test_a_smaller_shadow_map_changes_few_pixels(tmp_path):
    """``shadow_size=1024`` (half the cartpole model's 2048) against dm_control's frames of the same
    states, each in its own process (contexts of two shadow sizes in one process change each
    other's frames): at most a few shadow-edge pixels a frame differ."""
    _skip_without_egl()
    code = """
        import os
        import sys

        import numpy as np
        from simulus.envs.dmc import make_dmc_env

        mode, path = sys.argv[1], sys.argv[2]
        env = make_dmc_env("cartpole-balance", seed=3, image=mode == "small", proprio=mode != "small",
                           shadow_size=1024 if mode == "small" else None)
        physics = env.unwrapped.dm_env.physics
        rng = np.random.default_rng(0)
        obs, _ = env.reset(seed=4)
        frames = []
        for _ in range(12):
            obs, _, _, _, _ = env.step(rng.uniform(-1, 1, env.action_space.shape).astype(np.float32))
            frames.append(obs["image"] if mode == "small" else physics.render(64, 64, camera_id=0))
        np.save(path, np.stack(frames))
        print("OK")
        os._exit(0)
        """
    for mode in ("dm_control", "small"):
        result = _run_python(code.replace("sys.argv[1], sys.argv[2]", f"{mode!r}, {str(tmp_path / mode)!r}"), "egl")
        _assert_ok(result)
    reference, small = (np.load(tmp_path / f"{mode}.npy").astype(np.int16) for mode in ("dm_control", "small"))
    differing = (np.abs(small - reference).max(-1) > 0).sum((1, 2))  # pixels a frame
    assert differing.max() <= 8 and differing.mean() <= 2, differing
