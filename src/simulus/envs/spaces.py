"""Gymnasium spaces <-> Simulus specs, and the adapter that puts any supported
gymnasium observation into the canonical dict form (see :mod:`simulus.spec`).

What each part of an env's observation is can be declared in the env config
(``data.env.observation``, passed to :class:`CanonicalObservation`)::

    observation:
      image: {modality: grid, vocab: [11, 6, 3]}   # integer (m, n, C) array, one vocab size per channel
      direction: {modality: categorical}           # vocab from the space (Discrete(4))
      mission: drop                                # left out

Keys are the keys of the env's ``Dict`` observation; an env whose observation is
not a ``Dict`` declares its whole observation under the key ``obs``
(:data:`WHOLE_OBSERVATION_KEY`). Keys not declared are mapped automatically.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from ..modalities import get_modality, modality_order
from ..spec import ActionSpec, ModalitySpec, ObsSpec

WHOLE_OBSERVATION_KEY = "obs"
"""The key that declares the whole observation of an env whose observation space is not a Dict."""


def declarable() -> tuple[str, ...]:
    """What a key can be declared as: one of the registered modalities, or ``drop`` (left out)."""
    return (*modality_order(), "drop")


def _vocab_kinds() -> tuple[str, ...]:
    """The modalities a ``vocab`` can be declared for (integer ones: categorical, grid)."""
    return tuple(kind for kind in modality_order() if get_modality(kind).integer)


class UnsupportedSpaceError(TypeError):
    pass


def _is_image(space: spaces.Space) -> bool:
    return isinstance(space, spaces.Box) and space.dtype == np.uint8 and len(space.shape) == 3 and space.shape[2] == 3


def _is_numeric_box(space: spaces.Space) -> bool:
    return isinstance(space, spaces.Box) and space.dtype is not None and (
        np.issubdtype(space.dtype, np.integer) or np.issubdtype(space.dtype, np.floating)
        or np.issubdtype(space.dtype, np.bool_))


def _is_integer_box(space: spaces.Space) -> bool:
    return _is_numeric_box(space) and not np.issubdtype(space.dtype, np.floating)


def obs_spec_from_space(space: spaces.Space) -> ObsSpec:
    """ObsSpec of a canonical Dict space (keys: registered modality kinds, image/vector/categorical/grid);
    each kind's spec comes from its registry record (``Modality.from_space``)."""
    order = modality_order()
    if not isinstance(space, spaces.Dict) or not set(space.spaces) <= set(order):
        raise UnsupportedSpaceError(f"not a canonical Simulus observation space: {space}")
    return ObsSpec(tuple(ModalitySpec(kind, *get_modality(kind).from_space(space.spaces[kind]))
                         for kind in order if kind in space.spaces))


def action_spec_from_space(space: spaces.Space) -> ActionSpec:
    if isinstance(space, spaces.Discrete):
        if int(space.start) != 0:
            raise UnsupportedSpaceError(
                f"Discrete action space {space} starts at {int(space.start)}: Simulus acts in 0..n-1; "
                "wrap the env in simulus.envs.spaces.ShiftDiscreteActions (make_env does this for gymnasium ids)")
        return ActionSpec("discrete", int(space.n))
    if isinstance(space, spaces.Box) and len(space.shape) == 1:
        return ActionSpec("continuous", int(space.shape[0]))
    raise UnsupportedSpaceError(
        f"unsupported action space {space}: Simulus takes Discrete(n) or a 1-D Box of continuous actions")


# ---------------------------------------------------------------- declarations
def _plain(value: Any) -> Any:
    """``value`` as plain JSON-able Python (lists, dicts, str, int, float), for the recorded spec."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple, np.ndarray)):
        return [_plain(v) for v in value]
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.floating):
        return float(value)
    return value


def normalize_observation_declarations(observation: dict[str, Any] | None) -> dict[str, Any] | None:
    """Checks the form of an ``observation`` declaration and returns it as plain JSON-able
    values: each key maps to ``"drop"`` or ``{"modality": kind}`` (plus ``"vocab"`` where given).
    A bare kind (``direction: categorical``) is short for ``{modality: categorical}``."""
    if observation is None:
        return None
    if not isinstance(observation, dict):
        raise ValueError(f"observation declarations must be a mapping of observation key -> modality, got {observation!r}")
    out: dict[str, Any] = {}
    for key, decl in observation.items():
        where = f"observation declaration for key {key!r}"
        if isinstance(decl, str):
            decl = "drop" if decl == "drop" else {"modality": decl}
        if decl == "drop":
            out[str(key)] = "drop"
            continue
        if not isinstance(decl, dict) or "modality" not in decl:
            raise ValueError(f"{where} must be 'drop' or {{modality: <{'|'.join(modality_order())}>, vocab: ...}}, got {decl!r}")
        unknown = sorted(set(decl) - {"modality", "vocab"})
        if unknown:
            raise ValueError(f"{where} has unknown fields {unknown}; allowed: modality, vocab")
        modality = decl["modality"]
        if modality not in declarable():
            raise ValueError(f"{where}: unknown modality {modality!r}; expected one of {declarable()}")
        if modality == "drop":
            out[str(key)] = "drop"
            continue
        entry: dict[str, Any] = {"modality": modality}
        if decl.get("vocab") is not None:
            if modality not in _vocab_kinds():
                raise ValueError(f"{where}: vocab only applies to {' and '.join(_vocab_kinds())} modalities, not {modality}")
            vocab = _plain(decl["vocab"])
            items = vocab if isinstance(vocab, list) else [vocab]
            if not items or not all(isinstance(v, int) and not isinstance(v, bool) and v >= 1 for v in items):
                raise ValueError(f"{where}: vocab must be a positive int or a list of positive ints, got {decl['vocab']!r}")
            entry["vocab"] = vocab
        out[str(key)] = entry
    return out


@dataclass
class _Entry:
    """How one key of the env's observation goes into the canonical dict."""

    key: Any  # None: the whole (non-Dict) observation
    kind: str
    space: spaces.Space  # the canonical space of this part (image Box, vector Box, MultiDiscrete)
    start: np.ndarray | None = None  # subtracted from integer values (Discrete/MultiDiscrete start)
    add_channel: bool = False  # (m, n) grid -> (m, n, 1)

    @property
    def name(self) -> str:
        return WHOLE_OBSERVATION_KEY if self.key is None else str(self.key)

    @property
    def bound(self) -> np.ndarray | None:
        return np.asarray(self.space.nvec) if get_modality(self.kind).integer else None


def _mapping_hint(name: str) -> str:
    whole = f" (the whole observation of a non-Dict env is the key {WHOLE_OBSERVATION_KEY!r})" \
        if name == WHOLE_OBSERVATION_KEY else ""
    return (f"declare it{whole} in the env config: `observation: {{{name}: drop}}` to leave it out, or "
            f"`observation: {{{name}: {{modality: grid, vocab: [...]}}}}` (or categorical with vocab, or vector) "
            "to say what it is")


def _vocab(decl_vocab: Any, n: int, name: str, what: str) -> np.ndarray:
    if isinstance(decl_vocab, int):
        return np.full(n, decl_vocab, np.int64)
    vocab = np.asarray(decl_vocab, np.int64)
    if vocab.shape != (n,):
        raise ValueError(f"observation key {name!r}: vocab {decl_vocab} needs {n} entries (one per {what})")
    return vocab


def _check_not_smaller(name: str, declared: np.ndarray, own: np.ndarray, space: spaces.Space) -> None:
    if np.any(declared < own):
        raise ValueError(f"observation key {name!r}: declared vocab {declared.tolist()} is smaller than what "
                         f"its space {space} can take ({own.tolist()})")


def _int_start(space: spaces.Space) -> np.ndarray:
    return np.asarray(getattr(space, "start", 0), np.int64)


def _auto_entry(key: Any, space: spaces.Space) -> _Entry:
    name = WHOLE_OBSERVATION_KEY if key is None else str(key)
    if isinstance(space, spaces.Dict):
        raise UnsupportedSpaceError(
            f"nested Dict observation space under key {name!r}: {space}; {_mapping_hint(name)}")
    if isinstance(space, spaces.Box):
        if not _is_numeric_box(space):
            raise UnsupportedSpaceError(
                f"observation key {name!r} is a Box of dtype {space.dtype}, not numbers: {space}; {_mapping_hint(name)}")
        if _is_image(space):
            return _Entry(key, "image", space)
        if space.dtype == np.uint8 and len(space.shape) >= 2:
            raise UnsupportedSpaceError(
                f"observation key {name!r} is a uint8 Box of shape {space.shape}: it looks like a frame but Simulus "
                "images are RGB (H, W, 3). Convert it to RGB with a wrapper (e.g. repeat a grayscale channel 3 "
                "times), render RGB frames instead (`pixels: {size: 64}`), or, if it really is a vector of "
                f"numbers, declare `observation: {{{name}: {{modality: vector}}}}`")
        return _Entry(key, "vector", spaces.Box(-np.inf, np.inf, (int(np.prod(space.shape)),), np.float32))
    if isinstance(space, spaces.Discrete):
        return _Entry(key, "categorical", spaces.MultiDiscrete([int(space.n)]), _int_start(space).reshape(1))
    if isinstance(space, spaces.MultiBinary) and len(space.shape) == 1:
        return _Entry(key, "categorical", spaces.MultiDiscrete(np.full(space.shape, 2)))
    if isinstance(space, spaces.MultiDiscrete) and np.asarray(space.nvec).ndim in (1, 3):
        kind = "categorical" if np.asarray(space.nvec).ndim == 1 else "grid"
        return _Entry(key, kind, spaces.MultiDiscrete(np.asarray(space.nvec)), _int_start(space))
    raise UnsupportedSpaceError(
        f"observation key {name!r} has an unsupported space {space}: Simulus reads Box (vector, or uint8 HxWx3 "
        f"image), Discrete, MultiDiscrete (1-D, or (m, n, C) grids), MultiBinary and Dicts of them; "
        f"{_mapping_hint(name)}")


def _declared_entry(key: Any, space: spaces.Space, decl: dict[str, Any]) -> _Entry:
    name = WHOLE_OBSERVATION_KEY if key is None else str(key)
    kind, vocab = decl["modality"], decl.get("vocab")
    refuse = f"observation key {name!r} declared {kind} but its space is {space}"
    if kind == "image":
        if not _is_image(space):
            raise UnsupportedSpaceError(f"{refuse}: an image needs a uint8 Box of shape (H, W, 3)")
        return _Entry(key, "image", space)
    if kind == "vector":
        if not _is_numeric_box(space):
            raise UnsupportedSpaceError(f"{refuse}: a vector needs a Box of numbers (it is flattened to float32)")
        return _Entry(key, "vector", spaces.Box(-np.inf, np.inf, (int(np.prod(space.shape)),), np.float32))
    if kind == "categorical":
        if isinstance(space, (spaces.Discrete, spaces.MultiDiscrete, spaces.MultiBinary)):
            if isinstance(space, spaces.Discrete):
                own = np.array([int(space.n)], np.int64)
            elif isinstance(space, spaces.MultiBinary):
                own = np.full(int(np.prod(space.shape)), 2, np.int64)
            else:
                own = np.asarray(space.nvec, np.int64).reshape(-1)
            nvec = own if vocab is None else _vocab(vocab, own.size, name, "variable")
            _check_not_smaller(name, nvec, own, space)
            start = np.broadcast_to(_int_start(space), np.shape(getattr(space, "nvec", own))).reshape(-1)
            return _Entry(key, "categorical", spaces.MultiDiscrete(nvec), start.copy())
        if _is_integer_box(space):
            n = int(np.prod(space.shape))
            if vocab is None:
                if space.dtype != np.bool_:
                    raise UnsupportedSpaceError(
                        f"{refuse}: an integer Box needs its vocabulary declared: "
                        f"`{name}: {{modality: categorical, vocab: <int, or a list of {n} ints>}}`")
                vocab = 2
            return _Entry(key, "categorical", spaces.MultiDiscrete(_vocab(vocab, n, name, "variable")))
        raise UnsupportedSpaceError(
            f"{refuse}: categorical needs Discrete, MultiDiscrete, MultiBinary or an integer Box (with vocab)")
    if kind != "grid":
        raise UnsupportedSpaceError(
            f"{refuse}: no gymnasium space maps to the {kind} modality yet (envs/spaces.py, _declared_entry)")
    shape = np.shape(space.nvec) if isinstance(space, spaces.MultiDiscrete) else tuple(getattr(space, "shape", None) or ())
    if not (isinstance(space, spaces.MultiDiscrete) or _is_integer_box(space)) or len(shape) not in (2, 3):
        raise UnsupportedSpaceError(
            f"{refuse}: a grid needs integers of shape (m, n, C) or (m, n) (one channel): "
            "a MultiDiscrete or an integer Box with vocab")
    channels = shape[2] if len(shape) == 3 else 1
    if isinstance(space, spaces.MultiDiscrete):
        own = np.asarray(space.nvec, np.int64).reshape(-1, channels).max(0)
        per_channel = own if vocab is None else _vocab(vocab, channels, name, "channel")
        _check_not_smaller(name, per_channel, own, space)
        nvec = np.asarray(space.nvec, np.int64).reshape(*shape[:2], channels) if vocab is None else None
        start = np.broadcast_to(_int_start(space), shape).reshape(*shape[:2], channels).copy()
    else:
        if vocab is None:
            raise UnsupportedSpaceError(
                f"{refuse}: an integer Box grid needs one vocabulary size per channel: "
                f"`{name}: {{modality: grid, vocab: [<{channels} ints>]}}`")
        per_channel, nvec, start = _vocab(vocab, channels, name, "channel"), None, None
    if nvec is None:
        nvec = np.broadcast_to(per_channel, (*shape[:2], channels)).copy()
    return _Entry(key, "grid", spaces.MultiDiscrete(nvec), start, add_channel=len(shape) == 2)


class CanonicalObservation(gym.ObservationWrapper, gym.utils.RecordConstructorArgs):
    """Maps a gymnasium observation space to the canonical dict.

    Automatically (keys not declared in ``observation``):

    * ``Box`` uint8 ``(H, W, 3)`` -> ``image``; any other numeric ``Box`` -> ``vector``
      (flattened), except uint8 frames that are not RGB (``(H, W)``, ``(H, W, 1)``, ...),
      which are refused;
    * ``Discrete`` / ``MultiDiscrete`` (1-D) / ``MultiBinary`` (1-D) -> ``categorical``
      (a ``start`` offset is subtracted);
    * ``MultiDiscrete`` of shape ``(m, n, C)`` -> ``grid``;
    * ``Dict`` -> several modalities: its vector parts are concatenated into one
      vector and its categorical parts into one categorical, in key order.

    ``observation`` declares keys explicitly (see the module docstring):
    ``{key: "drop" | {"modality": "image" | "vector" | "categorical" | "grid", "vocab": ...}}``.

    Anything else raises :class:`UnsupportedSpaceError` naming the key and the space.
    Integer values are checked against their vocabulary at every observation.
    """

    def __init__(self, env: gym.Env, observation: dict[str, Any] | None = None):
        observation = normalize_observation_declarations(observation) or None
        gym.utils.RecordConstructorArgs.__init__(self, observation=observation)
        gym.ObservationWrapper.__init__(self, env)
        self._plan = self._make_plan(env.observation_space, observation or {})
        if not self._plan:
            raise UnsupportedSpaceError(f"nothing is left of the observation {env.observation_space} after `drop`")
        out: dict[str, spaces.Space] = {}
        for kind in modality_order():
            parts = [e for e in self._plan if e.kind == kind]
            record = get_modality(kind)
            if not parts:
                continue
            if not record.concatenate:  # at most one (_make_plan)
                out[kind] = parts[-1].space
            elif record.integer:  # several integer parts: one MultiDiscrete
                out[kind] = spaces.MultiDiscrete(np.concatenate([np.asarray(e.space.nvec) for e in parts]))
            else:  # several numeric parts: one flat Box
                n = sum(int(e.space.shape[0]) for e in parts)
                out[kind] = spaces.Box(-np.inf, np.inf, (n,), np.dtype(record.dtype))
        self.observation_space = spaces.Dict(out)

    @staticmethod
    def _make_plan(space: spaces.Space, declared: dict[str, Any]) -> list[_Entry]:
        if isinstance(space, spaces.Dict):
            unknown = [k for k in declared if k not in space.spaces]
            if unknown:
                raise ValueError(f"observation declares keys {unknown} that the env's observation does not have; "
                                 f"its keys are {list(space.spaces)}")
            items = list(space.spaces.items())
        else:
            unknown = [k for k in declared if k != WHOLE_OBSERVATION_KEY]
            if unknown:
                raise ValueError(f"observation declares keys {unknown} but the env's observation is not a Dict "
                                 f"({space}): declare the whole observation under the key {WHOLE_OBSERVATION_KEY!r}")
            items = [(None, space)]
        plan = []
        for key, sub in items:
            decl = declared.get(WHOLE_OBSERVATION_KEY if key is None else key)
            if decl == "drop":
                continue
            plan.append(_auto_entry(key, sub) if decl is None else _declared_entry(key, sub, decl))
        for kind in (k for k in modality_order() if not get_modality(k).concatenate):
            keys = [e.name for e in plan if e.kind == kind]
            if len(keys) > 1:
                raise UnsupportedSpaceError(
                    f"observation with more than one {kind} entry (keys {keys}) in {space}: at most one {kind} is "
                    f"supported; drop or re-declare the others (`observation: {{{keys[-1]}: drop}}`)")
        return plan

    @staticmethod
    def _checked(entry: _Entry, value: Any) -> np.ndarray:
        x = np.asarray(value).astype(np.int64)
        if get_modality(entry.kind).concatenate:
            x = x.reshape(-1)
        elif entry.add_channel:
            x = x[..., None]
        if entry.start is not None:
            x = x - entry.start
        bound = entry.bound
        bad = (x < 0) | (x >= bound)
        if bad.any():
            idx = np.unravel_index(int(np.flatnonzero(bad)[0]), x.shape)
            value_at, vocab_at = int(x[idx] + (0 if entry.start is None else entry.start[idx])), int(bound[idx])
            if get_modality(entry.kind).multichannel:
                channel = idx[-1]
                vocab = bound.reshape(-1, bound.shape[-1]).max(0).tolist()
                raise ValueError(
                    f"observation key {entry.name!r} (grid): channel {channel} has value {value_at} at cell "
                    f"{tuple(int(i) for i in idx[:2])}, outside [0, {vocab_at}) of the declared vocab {vocab}; "
                    "fix the vocab in the env's observation declaration")
            raise ValueError(
                f"observation key {entry.name!r} ({entry.kind}): variable {int(idx[0])} has value {value_at}, "
                f"outside [0, {vocab_at}) of the vocab {bound.tolist()}; fix the vocab in the env's observation declaration")
        return x

    def observation(self, obs):
        parts: dict[str, list[np.ndarray]] = {}
        for e in self._plan:
            value = obs if e.key is None else obs[e.key]
            record = get_modality(e.kind)
            if record.integer:  # checked against its vocabulary
                x = self._checked(e, value)
            else:
                x = np.asarray(value, record.dtype)
                if record.concatenate:
                    x = x.reshape(-1)
            parts.setdefault(e.kind, []).append(x)
        return {k: np.concatenate(parts[k]) if get_modality(k).concatenate else parts[k][-1]
                for k in modality_order() if k in parts}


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


class ShiftDiscreteActions(gym.ActionWrapper, gym.utils.RecordConstructorArgs):
    """Agents act in ``0..n-1``; a wrapped ``Discrete(n, start)`` env receives ``action + start``."""

    def __init__(self, env: gym.Env):
        gym.utils.RecordConstructorArgs.__init__(self)
        gym.ActionWrapper.__init__(self, env)
        if not isinstance(env.action_space, spaces.Discrete):
            raise UnsupportedSpaceError(f"ShiftDiscreteActions needs a Discrete action space, got {env.action_space}")
        self._start = env.action_space.start
        self.action_space = spaces.Discrete(int(env.action_space.n))

    def action(self, action):
        return self._start + np.int64(action)


def check_step(env, obs: dict, reward, episode_step: int) -> None:
    """A NaN or infinite reward or observation value, or an observation that does not
    have its space's keys and shapes, stops collection at once, naming the env, the
    key and the step (it would otherwise crash far away, or train on it)."""
    problems, shapes = [], []
    if not np.isfinite(reward):
        problems.append(f"reward {reward}")
    space = getattr(env, "observation_space", None)
    if isinstance(space, spaces.Dict):
        for key, sub in space.spaces.items():
            if key not in obs:
                shapes.append(f"no observation {key!r} (its keys: {sorted(obs)})")
            elif sub.shape is not None and np.shape(obs[key]) != tuple(sub.shape):
                shapes.append(f"observation {key!r} of shape {np.shape(obs[key])}, where its space has {tuple(sub.shape)}")
    for key, value in obs.items():
        value = np.asarray(value)
        if value.dtype.kind == "f" and not np.isfinite(value).all():
            bad = np.flatnonzero(~np.isfinite(value.reshape(-1)))
            problems.append(f"observation {key!r} at flat index {bad[:5].tolist()} ({value.reshape(-1)[bad[0]]})")
    env_id = getattr(getattr(env, "spec", None), "id", None) or type(getattr(env, "unwrapped", env)).__name__
    if shapes:
        raise ValueError(f"environment {env_id} returned {' and '.join(shapes)} at step {episode_step} of an episode; "
                         "an env must return observations of its own observation_space: fix the environment")
    if problems:
        raise ValueError(f"environment {env_id} returned a non-finite {' and '.join(problems)} at step {episode_step} "
                         "of an episode; Simulus trains only on finite values: fix the environment, or clip / "
                         "replace those values in a gymnasium wrapper (data.env.id pointing at a wrapped env)")
