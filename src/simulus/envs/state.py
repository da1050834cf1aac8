"""An environment's state as plain data, so that a resumed run continues the open
episode bit for bit (issue 12, exact resume).

:func:`capture_env_state` walks the wrapper chain, outermost first, and records
for every layer its plain-data attributes (numbers, strings, arrays, numpy
random generators, and tuples / lists / dicts / deques of them). Attributes that
are objects (spaces, specs, renderers, callables) are not state and are skipped.
Where the state lives outside Python, a layer gets a hook:

* ALE (``ale_py.env.AtariEnv``): the emulator state with its RNG
  (``cloneState(include_rng=True)``), serialised to bytes;
* dm_control (:class:`simulus.envs.dmc.DMCEnv`): MuJoCo's full integration state
  (``mj_getState(..., mjSTATE_INTEGRATION)``, warm start included), the task's
  random state and the step counters.

An environment whose innermost env is neither hooked nor known to keep all its
state in plain attributes (gymnasium's classic-control and toy-text envs, the
smoke envs) cannot be saved: :func:`capture_env_state` returns None and the
caller cuts the open episode at resume, saying so.

The captured state holds only tensors, Python scalars, strings, bytes and
containers, so checkpoints stay loadable with ``torch.load(weights_only=True)``:
restoring never unpickles code.
"""

from __future__ import annotations

import collections
from typing import Any

import gymnasium as gym
import numpy as np
import torch

# Innermost envs whose whole state is plain attributes of the env object.
PLAIN_STATE_MODULES = ("gymnasium.envs.classic_control", "gymnasium.envs.toy_text", "simulus.envs.smoke")

_SKIP = object()


def encode_plain(value: Any):
    """Plain data as checkpoint-safe values (tensors keep numpy's dtypes), or ``_SKIP`` for anything else."""
    if value is None or isinstance(value, (bool, int, float, str, bytes)):
        return value
    if isinstance(value, np.ndarray):
        if value.dtype == object:
            return _SKIP
        return {"__ndarray__": torch.from_numpy(np.ascontiguousarray(value).copy())}
    if isinstance(value, np.generic):
        return {"__npscalar__": torch.from_numpy(np.asarray(value).reshape(1).copy())}
    if isinstance(value, np.random.Generator):
        return {"__generator__": encode_plain(value.bit_generator.state)}
    if isinstance(value, np.random.RandomState):
        return {"__randomstate__": encode_plain(value.get_state())}
    if isinstance(value, collections.deque):
        items = [encode_plain(v) for v in value]
        return _SKIP if any(v is _SKIP for v in items) else {"__deque__": items, "maxlen": value.maxlen}
    if isinstance(value, (tuple, list)):
        items = [encode_plain(v) for v in value]
        if any(v is _SKIP for v in items):
            return _SKIP
        return {"__tuple__": items} if isinstance(value, tuple) else items
    if isinstance(value, dict):
        if not all(isinstance(k, str) for k in value):
            return _SKIP
        items = {k: encode_plain(v) for k, v in value.items()}
        return _SKIP if any(v is _SKIP for v in items.values()) else {"__dict__": items}
    return _SKIP


def decode_plain(value: Any):
    if isinstance(value, list):
        return [decode_plain(v) for v in value]
    if not isinstance(value, dict):
        return value
    if "__ndarray__" in value:
        return value["__ndarray__"].numpy().copy()
    if "__npscalar__" in value:
        return value["__npscalar__"].numpy()[0]
    if "__tuple__" in value:
        return tuple(decode_plain(v) for v in value["__tuple__"])
    if "__deque__" in value:
        return collections.deque((decode_plain(v) for v in value["__deque__"]), maxlen=value["maxlen"])
    if "__dict__" in value:
        return {k: decode_plain(v) for k, v in value["__dict__"].items()}
    if "__generator__" in value:
        state = decode_plain(value["__generator__"])
        generator = np.random.Generator(getattr(np.random, state["bit_generator"])())
        generator.bit_generator.state = state
        return generator
    if "__randomstate__" in value:
        random_state = np.random.RandomState()
        random_state.set_state(decode_plain(value["__randomstate__"]))
        return random_state
    raise ValueError(f"not an encoded environment state value: keys {sorted(value)}")


def _layers(env) -> list:
    out = [env]
    while isinstance(out[-1], gym.Wrapper):
        out.append(out[-1].env)
    return out


def _is_ale(layer) -> bool:
    return type(layer).__module__.startswith("ale_py") and hasattr(layer, "ale")


def _is_dmc(layer) -> bool:
    from .dmc import DMCEnv  # dm_control is imported only when a DMC env is built

    return isinstance(layer, DMCEnv)


def state_support(env) -> str | None:
    """None when ``env``'s state can be captured, else why not (named for the log)."""
    inner = _layers(env)[-1]
    if _is_ale(inner) or _is_dmc(inner) or type(inner).__module__.startswith(PLAIN_STATE_MODULES):
        return None
    return (f"{type(inner).__module__}.{type(inner).__qualname__} keeps state that Simulus cannot save "
            "(only ALE, dm_control and gymnasium's classic-control / toy-text envs can be)")


def _ale_state(layer) -> dict:
    return {"ale": bytes(layer.ale.cloneState(include_rng=True).serialize())}


def _restore_ale(layer, hook: dict) -> None:
    import ale_py

    layer.ale.restoreState(ale_py.ALEState(hook["ale"]))


def _dmc_state(layer) -> dict:
    import mujoco

    env = layer.dm_env
    physics = env.physics
    spec = mujoco.mjtState.mjSTATE_INTEGRATION
    buf = np.empty(mujoco.mj_stateSize(physics.model.ptr, spec), np.float64)
    mujoco.mj_getState(physics.model.ptr, physics.data.ptr, buf, spec)
    return {"physics": encode_plain(buf), "random": encode_plain(env.task.random.get_state()),
            "step_count": int(env._step_count), "reset_next_step": bool(env._reset_next_step)}


def _restore_dmc(layer, hook: dict) -> None:
    import mujoco

    env = layer.dm_env
    physics = env.physics
    spec = mujoco.mjtState.mjSTATE_INTEGRATION
    mujoco.mj_setState(physics.model.ptr, physics.data.ptr, decode_plain(hook["physics"]), spec)
    # dm_control leaves the data after mj_step1 at the end of every step (positions,
    # velocities and what depends on them up to date): recompute that, nothing more
    mujoco.mj_step1(physics.model.ptr, physics.data.ptr)
    env.task.random.set_state(decode_plain(hook["random"]))
    env._step_count = hook["step_count"]
    env._reset_next_step = hook["reset_next_step"]


def capture_env_state(env) -> dict | None:
    """The state of ``env`` and all its wrappers, or None when it cannot be captured."""
    if state_support(env) is not None:
        return None
    layers = []
    for layer in _layers(env):
        attrs = {}
        for name, value in vars(layer).items():
            encoded = encode_plain(value)
            if encoded is not _SKIP:
                attrs[name] = encoded
        hook = _ale_state(layer) if _is_ale(layer) else _dmc_state(layer) if _is_dmc(layer) else None
        layers.append({"type": f"{type(layer).__module__}.{type(layer).__qualname__}", "attrs": attrs, "hook": hook})
    return {"layers": layers}


def restore_env_state(env, state: dict) -> None:
    """Put ``state`` (from :func:`capture_env_state` on an env built the same way) into ``env``."""
    layers = _layers(env)
    saved = state["layers"]
    types = [f"{type(layer).__module__}.{type(layer).__qualname__}" for layer in layers]
    if types != [s["type"] for s in saved]:
        raise ValueError(f"the saved environment state is of wrappers {[s['type'] for s in saved]}, "
                         f"but this environment is {types}")
    for layer, layer_state in zip(layers, saved):
        for name, encoded in layer_state["attrs"].items():
            value = decode_plain(encoded)
            current = vars(layer).get(name)
            # a generator is set in place: other objects may hold the same one
            if isinstance(value, np.random.Generator) and isinstance(current, np.random.Generator):
                current.bit_generator.state = value.bit_generator.state
            elif isinstance(value, np.random.RandomState) and isinstance(current, np.random.RandomState):
                current.set_state(value.get_state())
            else:
                setattr(layer, name, value)
        hook = layer_state["hook"]
        if hook is not None:
            (_restore_ale if _is_ale(layer) else _restore_dmc)(layer, hook)
