"""The online replay buffer (SPEC 5).

Steps are stored contiguously, episode after episode: per modality observations
(images as uint8), the action taken, the reward and ``terminated`` flag that
followed it, and the episode each step belongs to. Three samplers:

* :meth:`ReplayBuffer.sample_frames` - single observations, uniform (tokenizer);
* :meth:`ReplayBuffer.sample_segments` - ``T`` steps from a start index, padded
  (mask 0) after the episode's end (world model). Starts are drawn from the
  prioritized mixture of SPEC 5 or uniformly;
* :meth:`ReplayBuffer.sample_burn_in` - ``L`` steps ending at an index, padded
  (mask 0) before the episode's start (controller burn-in + context).

Priorities hold one loss per segment start; new entries get ``initial_priority``
and :meth:`write_priorities` writes losses back to the indices a batch was
sampled from (the batch carries them), never to "the last batch".

Devices. Batches carry host (numpy) copies of their indices beside the tensors,
``batch["host"]`` (``frame_indices``; ``indices`` for segments): Lightning moves the
tensors to the device and leaves numpy arrays alone, so the agent reads indices
without waiting for the device. The image-token cache lives on the device its
encoder returns tokens on (the per-frame versions stay host numpy). Losses on a CUDA
device are copied to pinned host memory without waiting and written when the
priorities are next read (:meth:`flush_priorities`: the next segment sample, a
state_dict); elsewhere they are written at once.

Storage. In memory by default (and the whole buffer goes into a checkpoint). With
``storage=DIR`` the fields that never change once written (observations, actions,
rewards, flags, episode starts) are append-only memory-mapped files in ``DIR``
(``<field>.bin``, raw C-order arrays, and ``layout.json``); :meth:`state_dict`
then flushes the steps added since the last save to disk and returns only the
committed size and the small fields that change in place (priorities, episode
ends). A checkpoint so costs the model, the optimisers and the new steps, not the
whole buffer, and a resume from any checkpoint reads the first ``size`` steps of
the files: steps written after that checkpoint are overwritten as collection goes on.
"""

from __future__ import annotations

import functools
import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ..atomic import write_text_atomic
from ..modalities import get_modality
from ..spec import ActionSpec, ObsSpec

MUTABLE = ("episode_end", "priority")  # written in place after the step (kept in memory, saved in checkpoints)


def _to_device(array: np.ndarray, device: torch.device) -> torch.Tensor:
    """A host array on ``device``, the host not waiting for the copy (CUDA: through pinned
    memory, which the caching host allocator keeps until the copy is done); on the CPU the
    array itself, shared."""
    tensor = torch.from_numpy(np.ascontiguousarray(array))
    if device.type == "cpu":
        return tensor
    if device.type == "cuda":
        tensor = tensor.pin_memory()
    return tensor.to(device, non_blocking=True)


def _last_writes(idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The distinct values of ``idx`` and, for each, the position of its last occurrence
    (which write of a repeated index lands: the last, as numpy's assignment keeps it)."""
    distinct, first_from_end = np.unique(idx[::-1], return_index=True)
    return distinct, len(idx) - 1 - first_from_end


@dataclass
class PriorityConfig:
    """Prioritized world-model replay (SPEC 5). ``enabled: false`` is the ablation."""

    enabled: bool = True
    """Sample world-model segments by their loss (false: uniform replay, the ablation)."""
    alpha: float = 0.3
    """Fraction of a batch drawn from softmax(losses), the rest uniform (SPEC 5: 0.3)."""
    initial: float = 10.0
    """Priority (loss value) of new entries, so that they are sampled soon (SPEC 5: 10)."""


class ReplayBuffer:
    def __init__(self, obs_spec: ObsSpec, action_spec: ActionSpec, priority: PriorityConfig | None = None,
                 capacity: int = 1024, seed: int = 0, storage: str | os.PathLike | None = None):
        self.obs_spec = obs_spec
        self.action_spec = action_spec
        self.priority = priority or PriorityConfig()
        self.storage = None if storage is None else Path(storage)
        self.size = 0
        self.committed = 0  # steps flushed to the storage files (disk storage)
        self.num_episodes = 0
        self._open_episode = False
        self.generator = torch.Generator().manual_seed(seed)
        self.defer_priorities: bool | None = None
        """Defer priority writes until they are read: None (default) when the losses are on
        a CUDA device; True also elsewhere (tests of that path on the CPU); False never."""
        self._pending = None  # a deferred priority write: (indices, host losses, copy done event, device losses)
        # steps the storage files held before this buffer grew them (a resume needs its size of them)
        self._rows_found = self._open_storage() if self.storage is not None else 0
        self._alloc(max(capacity, self._rows_found, 1))

    # ----------------------------------------------------------------- storage
    @functools.cached_property
    def layout(self) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
        """Every field's per-step shape and dtype."""
        act_shape = (self.action_spec.n,) if self.action_spec.kind == "continuous" else ()
        act_dtype = np.float32 if self.action_spec.kind == "continuous" else np.int64
        # each modality's dtype is its registry record's (simulus.modalities)
        out = {f"obs/{m.kind}": (tuple(m.array_shape), get_modality(m.kind).dtype) for m in self.obs_spec.modalities}
        out.update(action=(act_shape, act_dtype), reward=((), np.float32), terminated=((), bool),
                   episode_start=((), np.int64), episode_end=((), np.int64), priority=((), np.float32))
        return {k: (shape, np.dtype(dtype)) for k, (shape, dtype) in out.items()}

    @property
    def appended(self) -> tuple[str, ...]:
        """The fields that never change once a step is written (disk storage keeps them in files)."""
        return tuple(k for k in self.layout if k not in MUTABLE)

    def _step_bytes(self, field: str) -> int:
        shape, dtype = self.layout[field]
        return int(np.prod(shape, dtype=np.int64)) * dtype.itemsize

    def _fields(self, n: int, names=None) -> dict[str, np.ndarray]:
        """In-memory arrays of ``n`` steps for ``names`` (all fields by default)."""
        out = {k: np.zeros((n, *self.layout[k][0]), self.layout[k][1]) for k in (names or self.layout)}
        if "episode_end" in out:
            out["episode_end"][:] = -1
        return out

    @staticmethod
    def file_name(field: str) -> str:
        """The storage file of a field (``obs/image`` -> ``obs.image.bin``)."""
        return f"{field.replace('/', '.')}.bin"

    def _file(self, field: str) -> Path:
        return self.storage / self.file_name(field)

    def _open_storage(self) -> int:
        """Prepare the storage directory for this layout; returns the steps its files can hold."""
        self.storage.mkdir(parents=True, exist_ok=True)
        layout = {k: [list(self.layout[k][0]), self.layout[k][1].str] for k in self.appended}
        meta = self.storage / "layout.json"
        if meta.exists() and json.loads(meta.read_text()) != layout:
            raise ValueError(f"replay storage {self.storage} holds steps of another layout ({meta}); it belongs to "
                             "another environment: use another run directory")
        if not meta.exists():
            write_text_atomic(meta, json.dumps(layout, indent=1))
        return min(self._file(k).stat().st_size // self._step_bytes(k) if self._file(k).exists() else 0
                   for k in self.appended)

    def _stored_steps(self, directory: Path, field: str, size: int, why: str) -> np.memmap:
        """The first ``size`` steps of ``field`` in the storage directory ``directory``, read-only."""
        path = Path(directory) / self.file_name(field)
        if not path.exists() or path.stat().st_size < size * self._step_bytes(field):
            raise ValueError(f"replay storage file {path} holds fewer than {why}")
        shape, dtype = self.layout[field]
        return np.memmap(path, dtype=dtype, mode="r", shape=(size, *shape))

    def _map(self, field: str, capacity: int) -> np.memmap:
        """The field's file, grown to ``capacity`` steps (sparse: the new part costs no writes), mapped."""
        shape, dtype = self.layout[field]
        path = self._file(field)
        nbytes = capacity * self._step_bytes(field)
        with open(path, "ab") as f:
            if f.tell() < nbytes:
                f.truncate(nbytes)
        return np.memmap(path, dtype=dtype, mode="r+", shape=(capacity, *shape))

    def _alloc(self, capacity: int) -> None:
        if self.storage is None:
            new = self._fields(capacity)
        else:
            new = {k: self._map(k, capacity) for k in self.appended}
            new.update(self._fields(capacity, MUTABLE))
        versions = np.full(capacity, -1, np.int64)
        tokens = None
        if hasattr(self, "data"):
            for k, v in self.data.items():
                if not isinstance(new[k], np.memmap):  # a mapped file keeps its steps
                    new[k][: self.size] = v[: self.size]
            versions[: self.size] = self._token_version[: self.size]
            old = self._token_cache
            if old is not None:  # grown where it lives (on the device: no trip through the host)
                tokens = old.new_zeros((capacity, old.shape[1]))
                tokens[: self.size] = old[: self.size]
        self.data = new
        self.capacity = capacity
        # Image-token cache (not checkpointed: it is rebuilt as frames are sampled): the tokens
        # on the encoder's device, their tokenizer versions on the host (compared with host indices).
        self._token_version, self._token_cache = versions, tokens

    def add(self, obs: dict[str, np.ndarray], action, reward: float, terminated: bool, truncated: bool) -> int:
        """Store one step: the observation, the action taken in it, and what followed."""
        if self.size == self.capacity:
            self._alloc(2 * self.capacity)
        i = self.size
        if not self._open_episode:
            self._start = i
            self._open_episode = True
        for m in self.obs_spec.kinds:
            self.data[f"obs/{m}"][i] = obs[m]
        d = self.data
        d["action"][i] = action
        d["reward"][i] = reward
        d["terminated"][i] = terminated
        d["episode_start"][i] = self._start
        d["priority"][i] = self.priority.initial
        self.size += 1
        if terminated or truncated:
            d["episode_end"][self._start: self.size] = i
            self._open_episode = False
            self.num_episodes += 1
        return i

    def end_episode(self) -> None:
        """Close the open episode (e.g. when collection stops mid-episode for good)."""
        if self._open_episode:
            self.data["episode_end"][self._start: self.size] = self.size - 1
            self._open_episode = False
            self.num_episodes += 1

    def __len__(self) -> int:
        return self.size

    def episode_end(self, idx: np.ndarray) -> np.ndarray:
        """The last stored step of each step's episode (of the open episode: the newest step)."""
        end = self.data["episode_end"][idx]
        return np.where(end < 0, self.size - 1, end)

    def steps_with_history(self, before: int) -> np.ndarray:
        """Stored steps with at least ``before`` earlier steps in their episode, ascending (where
        an imagination with a ``before + 1``-step world-model context may start)."""
        return np.nonzero(np.arange(self.size) - self.data["episode_start"][: self.size] >= before)[0]

    def _gather(self, idx: np.ndarray, mask: np.ndarray) -> dict[str, torch.Tensor]:
        d = self.data
        out = {"obs": {m: torch.from_numpy(np.asarray(d[f"obs/{m}"][idx])) for m in self.obs_spec.kinds}}
        out["actions"] = torch.from_numpy(np.asarray(d["action"][idx]))
        out["rewards"] = torch.from_numpy(d["reward"][idx] * mask)
        out["terminated"] = torch.from_numpy(d["terminated"][idx] & mask.astype(bool))
        out["mask"] = torch.from_numpy(mask.astype(np.float32))
        out["frame_indices"] = torch.from_numpy(idx)
        out["host"] = {"frame_indices": idx}  # numpy: stays on the host when the batch moves to a device
        return out

    # ---------------------------------------------------------------- samplers
    def _randint(self, high: int, n: int, generator: torch.Generator | None = None) -> np.ndarray:
        return torch.randint(0, high, (n,), generator=generator or self.generator).numpy()

    def _require(self, n: int) -> None:
        if self.size == 0:
            raise RuntimeError("the replay buffer is empty: collect steps before sampling")

    def sample_frames(self, n: int, generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
        """``n`` stored frames drawn uniformly (``generator``: another than the buffer's own)."""
        self._require(n)
        idx = self._randint(self.size, n, generator)
        return {m: torch.from_numpy(np.asarray(self.data[f"obs/{m}"][idx])) for m in self.obs_spec.kinds}

    def sample_starts(self, n: int, prioritized: bool | None = None,
                      generator: torch.Generator | None = None) -> np.ndarray:
        """Segment starts: ``alpha * n`` from softmax(priorities) without replacement,
        the rest uniform, shuffled (SPEC 5); uniform when prioritization is off."""
        self._require(n)
        self.flush_priorities()
        generator = generator or self.generator
        prioritized = self.priority.enabled if prioritized is None else prioritized
        n_prio = min(int(round(self.priority.alpha * n)), self.size) if prioritized else 0
        parts = []
        if n_prio:
            probs = torch.softmax(torch.from_numpy(self.data["priority"][: self.size]).double(), 0)
            parts.append(torch.multinomial(probs, n_prio, replacement=False, generator=generator).numpy())
        parts.append(self._randint(self.size, n - n_prio, generator))
        idx = np.concatenate(parts)
        return idx[torch.randperm(n, generator=generator).numpy()]

    def sample_segments(self, n: int, length: int, prioritized: bool | None = None,
                        generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
        starts = self.sample_starts(n, prioritized, generator)
        batch = self.segments(starts, length)
        batch["indices"] = torch.from_numpy(starts)
        batch["host"]["indices"] = starts
        return batch

    def segments(self, starts: np.ndarray, length: int, ends: np.ndarray | None = None) -> dict[str, torch.Tensor]:
        """The ``length`` stored steps from each of ``starts`` (a world-model batch: obs,
        actions, rewards, terminated, mask, frame_indices), padded (mask 0, the last real
        step repeated) past each segment's last step: ``ends``, or by default the end of its
        start's episode (the newest step for an episode still open)."""
        starts = np.asarray(starts)
        idx = starts[:, None] + np.arange(length)
        end = (self.episode_end(starts) if ends is None else np.asarray(ends))[:, None]
        mask = idx <= end
        return self._gather(np.minimum(idx, end), mask)

    def sample_burn_in(self, n: int, length: int, context: int) -> dict[str, torch.Tensor]:
        """``length`` steps ending at a uniformly drawn index that has at least
        ``context - 1`` earlier steps in its episode; earlier steps outside the
        episode are padding (mask 0)."""
        self._require(n)
        valid = self.steps_with_history(context - 1)
        if valid.size == 0:
            raise RuntimeError(f"no stored episode has the {context} steps an imagination context needs")
        ends = valid[self._randint(valid.size, n)]
        idx = ends[:, None] - np.arange(length)[::-1]
        start = self.data["episode_start"][ends][:, None]
        mask = idx >= start
        return self._gather(np.maximum(idx, start), mask)

    def cached_tokens(self, idx: np.ndarray, version: int, encode, vocab: int | None = None) -> torch.Tensor:
        """Image tokens of the stored frames ``idx`` (host indices, any shape) under tokenizer
        ``version``: frames encoded under another version (or never) are encoded now
        with ``encode(frames uint8 (N, H, W, 3)) -> tokens (N, n)`` and cached, so a
        frame is encoded at most once per tokenizer version. The cache lives on the device
        ``encode`` returns tokens on, as int16 (int32 for a ``vocab`` of more than 2**15
        codes); the tokens come back int64 (*idx.shape, n) on that device, never passing
        through the host."""
        flat = np.asarray(idx, np.int64).reshape(-1)
        unique = np.unique(flat)
        stale = unique[self._token_version[unique] != version]
        if stale.size:
            tokens = encode(torch.from_numpy(np.asarray(self.data["obs/image"][stale])))
            dtype = torch.int16 if vocab is None or vocab <= 2**15 else torch.int32
            cache = self._token_cache
            if (cache is None or cache.shape[1] != tokens.shape[1] or cache.device != tokens.device
                    or cache.dtype != dtype):
                self._token_cache = cache = torch.zeros((self.capacity, tokens.shape[1]), dtype=dtype,
                                                        device=tokens.device)
                self._token_version[:] = -1
            cache[_to_device(stale, cache.device)] = tokens.to(dtype)
            self._token_version[stale] = version
        cache = self._token_cache
        return cache[_to_device(flat, cache.device)].long().view(*np.shape(idx), -1)

    @property
    def _tokens(self) -> np.ndarray | None:
        """The token cache as a host array (a copy: for inspection and tests, never in training)."""
        return None if self._token_cache is None else self._token_cache.cpu().numpy()

    def write_priorities(self, indices: torch.Tensor | np.ndarray, losses: torch.Tensor | np.ndarray) -> None:
        """Segment ``indices[i]``'s priority becomes ``losses[i]`` (SPEC 5: its last world-model loss).
        Pass host indices (the batch's ``host["indices"]``): a device tensor is read back.
        Losses on a CUDA device are deferred (``defer_priorities``): copied to pinned host
        memory without waiting, written by :meth:`flush_priorities` when priorities are next read."""
        idx = np.asarray(indices.cpu() if torch.is_tensor(indices) else indices, np.int64)
        if torch.is_tensor(losses) and (losses.device.type == "cuda" if self.defer_priorities is None
                                        else self.defer_priorities):
            self.flush_priorities()
            values = losses.detach().float()
            cuda = values.device.type == "cuda"
            host = torch.empty(values.shape, dtype=torch.float32, pin_memory=cuda)
            host.copy_(values, non_blocking=cuda)
            done = None
            if cuda:  # the copy is queued behind the step; flush_priorities waits for this event only
                done = torch.cuda.Event()
                done.record(torch.cuda.current_stream(values.device))
            self._pending = (idx, host, done, values)
            return
        val = np.asarray(losses.detach().float().cpu() if torch.is_tensor(losses) else losses, np.float32)
        self.data["priority"][idx] = val

    def flush_priorities(self) -> None:
        """Write a deferred priority update (waiting for its copy from the device, if not done)."""
        if self._pending is None:
            return
        idx, host, done, _ = self._pending
        self._pending = None
        if done is not None:
            done.synchronize()
        distinct, last = _last_writes(idx)
        self.data["priority"][distinct] = host.numpy()[last]

    def priority_stats(self) -> dict[str, torch.Tensor]:
        """The stored steps' priorities: ``mean`` (float32, as numpy computes it). With a
        deferred write pending, the mean it will give, computed on the losses' device
        (float64 sums) so that nothing waits for it."""
        prio = self.data["priority"][: self.size]
        if self._pending is None:
            return {"mean": torch.as_tensor(prio.mean())}
        idx, _, _, values = self._pending
        distinct, last = _last_writes(idx)
        kept = np.ones(self.size, bool)
        kept[distinct] = False
        rest = float(prio[kept].sum(dtype=np.float64))  # the priorities the write leaves alone
        total = values[_to_device(last, values.device)].double().sum() + rest
        return {"mean": (total / self.size).float()}

    # ------------------------------------------------------------- checkpoints
    def commit(self) -> int:
        """Flush the steps added since the last commit to the storage files (msync: on
        disk when this returns); returns the bytes of steps committed."""
        if self.storage is None or self.committed == self.size:
            self.committed = self.size
            return 0
        written = 0
        for k, v in self.data.items():
            if isinstance(v, np.memmap):
                v.flush()
                written += (self.size - self.committed) * v[0].nbytes
        self.committed = self.size
        return written

    def copy_steps_from(self, source: str | os.PathLike, size: int) -> None:
        """Fill this buffer's storage with the first ``size`` steps of another storage
        directory (a resume from another run's checkpoint: that run's files stay untouched)."""
        source = Path(source)
        if self.storage is None:
            raise ValueError("copy_steps_from needs a buffer with disk storage")
        meta = source / "layout.json"
        if not meta.exists() or json.loads(meta.read_text()) != json.loads((self.storage / "layout.json").read_text()):
            raise ValueError(f"replay storage {source} is missing or holds steps of another layout")
        if self.capacity < size:
            self._alloc(size)
        for k in self.appended:
            self.data[k][:size] = self._stored_steps(source, k, size, f"the {size} steps to copy")
            self.data[k].flush()
        self._rows_found = max(self._rows_found, size)

    def state_dict(self) -> dict:
        """In memory: every field. On disk: the committed size and the in-place fields
        (the steps themselves are in the storage files, flushed here)."""
        self.flush_priorities()
        self.commit()
        on_disk = self.storage is not None
        return {
            "size": self.size,
            "num_episodes": self.num_episodes,
            "open_episode": self._open_episode,
            "start": getattr(self, "_start", 0),
            "generator": self.generator.get_state(),
            "storage": "disk" if on_disk else "memory",
            "data": {k: torch.from_numpy(np.array(v[: self.size])) for k, v in self.data.items()
                     if not on_disk or k in MUTABLE},
        }

    def load_state_dict(self, state: dict, source: str | os.PathLike | None = None) -> None:
        """Restore a saved buffer. A disk-storage state reads its first ``size`` steps
        from this buffer's storage files (they must hold them); a buffer in memory reads
        them, read-only, from the storage directory ``source`` (inspecting a run)."""
        try:
            size = int(state["size"])
            data = dict(state["data"])
            expected = self._fields(0)
            if state.get("storage", "memory") == "disk" and self.storage is None:
                if source is None:
                    raise ValueError("the checkpoint keeps its steps in replay storage files: pass their "
                                     "directory (<run>/replay/rank<r>) as source")
                for k in self.appended:
                    steps = self._stored_steps(source, k, size, f"the checkpoint's {size} steps")
                    data[k] = torch.from_numpy(np.array(steps))
            elif state.get("storage", "memory") == "disk":
                if self._rows_found < size:
                    raise ValueError(f"replay storage {self.storage} holds {self._rows_found} steps, and the "
                                     f"checkpoint needs {size}: the run directory's replay/ files are incomplete")
                expected = {k: v for k, v in expected.items() if k in MUTABLE}
            if set(data) != set(expected):
                raise ValueError(f"fields {sorted(data)} != {sorted(expected)}")
            for k, v in data.items():
                if tuple(v.shape[1:]) != expected[k].shape[1:] or v.shape[0] != size:
                    raise ValueError(f"field {k!r} has shape {tuple(v.shape)}")
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"replay buffer state does not match this environment's spaces: {e}") from e
        self._pending = None  # a deferred write of the priorities being replaced
        self.size = 0
        self._alloc(max(size, 1, self._rows_found))
        for k, v in data.items():
            self.data[k][:size] = v.numpy()
        self.size = size
        # steps read from a checkpoint into storage files still need their commit
        self.committed = size if state.get("storage") == "disk" else 0
        self.num_episodes = int(state["num_episodes"])
        self._open_episode = bool(state["open_episode"])
        self._start = int(state["start"])
        self.generator.set_state(state["generator"])
