"""Device-ready code paths (issue 46): the acting policy and the replay's token cache stay on
the device, and a training step reads nothing back from it.

No GPU is needed: the old code paths are re-implemented here and compared with the new ones;
the ``meta`` device stands in for an accelerator where a value must not come back to the host
(a meta tensor has no data: ``.cpu()``, ``.item()`` or ``bool()`` of one raises); and a spy on
the tensor methods that read values back (``.cpu()``, ``.numpy()``, ``.item()``, ``bool()``, ...)
counts the calls the changed modules make during a training step. The last test runs only where
CUDA is: it counts the synchronising CUDA calls of the steps themselves.
"""

from __future__ import annotations

import collections
import importlib.util
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from simulus.data.buffer import ReplayBuffer
from simulus.modules.optim import OptimConfig
from simulus.modules.tokenizer import TokenizerModule
from simulus.nn.tokenizers.categorical import CategoricalTokenizer, GridTokenizer
from simulus.spec import ActionSpec, ModalitySpec, ObsSpec

ROOT = Path(__file__).resolve().parents[1]
SRC = ROOT / "src" / "simulus"
CHANGED = {str(SRC / p) for p in ("agent.py", "phases.py", "data/buffer.py", "modules/tokenizer.py",
                                  "nn/tokenizers/image.py", "nn/tokenizers/categorical.py")}
READ_BACKS = ("cpu", "numpy", "item", "tolist", "__array__", "__bool__", "__int__", "__float__", "__index__")


def _measure():
    """benchmarks/_measure.py (its real-agent helpers and the OpCounter), imported as a module."""
    if "_measure" in sys.modules and hasattr(sys.modules["_measure"], "train_step"):
        return sys.modules["_measure"]
    spec = importlib.util.spec_from_file_location("_measure", ROOT / "benchmarks" / "_measure.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["_measure"] = module
    spec.loader.exec_module(module)
    return module


class _Setup:
    """A tiny config's real agent and DataModule, its replay filled by the acting policy."""

    def __init__(self, env_id: str):
        m = _measure()
        self.cli, self.agent, self.dm, _ = m.build_config("tiny", env_id)
        m.fill_replay(self.agent, self.dm, m.min_collect(self.agent))
        self.optimizers = m.optimizers_of(self.agent)

    def draw(self, phase: str, batch: int = 4, device: str = "cpu") -> dict:
        return _measure().draw(self.dm, phase, batch, device)


@pytest.fixture(scope="module")
def breakout():
    return _Setup("Breakout")


@pytest.fixture(scope="module")
def smoke():
    return _Setup("simulus/MultiModalSmoke-v0")


@pytest.fixture(scope="module")
def cartpole():
    return _Setup("CartPole-v1")


class _ReadBackSpy:
    """Counts the calls of ``READ_BACKS`` made directly from the changed modules (on a GPU
    each is a wait for the device when its tensor lives there), with where they came from."""

    def __init__(self, monkeypatch):
        self.calls: collections.Counter = collections.Counter()
        for name in READ_BACKS:
            original = getattr(torch.Tensor, name)
            monkeypatch.setattr(torch.Tensor, name, self._wrap(name, original))

    def _wrap(self, name, original):
        def spied(tensor, *args, **kwargs):
            caller = sys._getframe(1)
            if caller.f_code.co_filename in CHANGED:
                self.calls[(name, Path(caller.f_code.co_filename).name, caller.f_lineno)] += 1
            return original(tensor, *args, **kwargs)

        return spied


# ------------------------------------------------------------------ 1. the acting policy
def _old_act_batch(policy, obs: dict[str, np.ndarray]) -> np.ndarray:
    """ActingPolicy.act_batch before issue 46: its exploration mask was a device tensor whose
    ``.any()`` the host read every env step."""
    ctrl, device = policy.controller, policy.device
    batch = {k: torch.as_tensor(np.asarray(v), device=device) for k, v in obs.items()}
    n = next(iter(batch.values())).shape[0]
    if policy.state is None:
        policy.state = ctrl.initial_state(n, device)
    policy.state = ctrl.observe(policy.state, policy.tokenizer.encode(batch), policy.tokenizer.codebook())
    index = ctrl.sample(ctrl.policy_logits(policy.state), policy.temperature)
    if policy.epsilon:
        explore = torch.as_tensor(policy.rng.random(n) < policy.epsilon, device=device)
        if explore.any():
            high = ctrl.cfg.continuous_levels if ctrl.continuous else ctrl.action_spec.n
            random = torch.as_tensor(policy.rng.integers(0, high, tuple(index.shape)), device=device)
            mask = explore.view(-1, *([1] * (index.dim() - 1)))
            index = torch.where(mask, random, index)
    action = ctrl.index_to_action(index)
    policy.state = ctrl.feed_action(policy.state, action)
    action = action.cpu().numpy()
    return action.astype(np.float32) if ctrl.continuous else action.astype(np.int64)


def _observations(setup: _Setup, steps: int, n: int) -> list[dict[str, np.ndarray]]:
    buf = setup.dm.buffer
    return [{k: np.asarray(buf.data[f"obs/{k}"][t: t + n]) for k in setup.agent.obs_spec.kinds} for t in range(steps)]


@pytest.mark.parametrize("env", ["cartpole", "smoke"])  # discrete actions; continuous (and categorical, grid)
@pytest.mark.parametrize("epsilon", [0.3, 1.0])
def test_acting_policy_actions_and_draws_equal_the_old_selection(env, epsilon, request):
    """The exploration decision moved to the host: the same numpy draws in the same order,
    the same actions, the same recurrent state, the same torch RNG stream."""
    setup = request.getfixturevalue(env)
    observations = _observations(setup, 12, 5)
    runs = []
    for act in (lambda p, o: p.act_batch(o), _old_act_batch):
        policy = setup.agent.policy(temperature=1.0, epsilon=epsilon, seed=3)
        torch.manual_seed(11)
        actions = [act(policy, obs) for obs in observations]
        policy.reset(2)
        actions.append(act(policy, observations[0]))
        runs.append((actions, policy.rng.bit_generator.state, [t.clone() for c in policy.state.cores for t in c],
                     torch.get_rng_state()))
    (new, new_rng, new_state, new_torch), (old, old_rng, old_state, old_torch) = runs
    assert all(a.dtype == b.dtype and np.array_equal(a, b) for a, b in zip(new, old))
    assert new_rng == old_rng and torch.equal(new_torch, old_torch)
    assert all(torch.equal(a, b) for a, b in zip(new_state, old_state))
    explored = np.concatenate(new) if setup.agent.controller.net.continuous else np.stack(new)
    assert len(np.unique(explored)) > 1  # the draws did something


def test_acting_policy_reads_no_device_value_but_the_actions(cartpole, monkeypatch):
    """With exploration on, one act_batch makes no host-sync op (the old one read ``explore.any()``)
    and reads one tensor back, on one line: the actions (``action.cpu().numpy()``)."""
    m = _measure()
    obs = _observations(cartpole, 1, 6)[0]
    counted = []
    for act in (lambda p, o: p.act_batch(o), _old_act_batch):
        policy = cartpole.agent.policy(epsilon=0.5, seed=0)
        act(policy, obs)  # the first call builds the state
        with m.OpCounter("cpu") as ops:
            act(policy, obs)
        counted.append(ops.sync_ops)
    assert counted[0] == 0 and counted[1] > 0, counted
    spy = _ReadBackSpy(monkeypatch)
    cartpole.agent.policy(epsilon=0.5, seed=0).act_batch(obs)
    assert {name for name, _, _ in spy.calls} == {"cpu", "numpy"}
    assert len({(file, line) for _, file, line in spy.calls}) == 1 and sum(spy.calls.values()) == 2


# ---------------------------------------------------------- 2., 3. host indices, token cache
def test_batches_carry_host_indices_that_stay_on_the_host_when_the_batch_moves(breakout):
    """Lightning's move to the device (``move_data_to_device``, meta standing in for a GPU)
    moves the tensors and leaves the numpy copies of the indices alone."""
    for phase in ("world_model", "controller"):
        batch = breakout.dm.sample(_plan_step(phase))
        frames, starts = batch["frame_indices"].numpy().copy(), batch.get("indices")
        moved = _move(batch, "meta")
        assert moved["frame_indices"].device.type == "meta" and moved["mask"].device.type == "meta"
        host = moved["host"]
        assert isinstance(host["frame_indices"], np.ndarray) and np.array_equal(host["frame_indices"], frames)
        if phase == "world_model":
            assert isinstance(host["indices"], np.ndarray) and np.array_equal(host["indices"], starts.numpy())
        else:
            assert "indices" not in host


def _plan_step(phase: str, batch: int = 4):
    from simulus.schedule import PlanStep

    return PlanStep(phase, batch_size=batch)


def _move(batch: dict, device: str) -> dict:
    from lightning.fabric.utilities.apply_func import move_data_to_device

    return move_data_to_device(batch, torch.device(device))


def test_cached_tokens_equal_a_fresh_encode_on_the_encoders_device(breakout, monkeypatch):
    """The agent's cached tokens are the tokenizer's encoding of the batch's frames, int64 on
    the encoder's device; the cache is an int16 tensor there (32 codes); the agent reads no
    value back: host indices and the version as a Python int."""
    agent, buf = breakout.agent, breakout.dm.buffer
    batch = breakout.draw("world_model")
    spy = _ReadBackSpy(monkeypatch)
    from simulus.phases import PHASES

    agent.add_cached_tokens(PHASES["world_model"], batch)
    assert not spy.calls, spy.calls
    tokens = batch["obs_tokens"]["image"]
    fresh = agent.tokenizer.net.encode({"image": batch["obs"]["image"]})["image"]
    assert tokens.dtype == torch.int64 and tokens.device == fresh.device and torch.equal(tokens, fresh)
    assert buf._token_cache.dtype == torch.int16 and buf._token_cache.device == fresh.device
    versions = buf._token_version[batch["host"]["frame_indices"].reshape(-1)]
    assert (versions == agent.tokenizer.host_version).all()


def _image_buffer(frames: int = 10, capacity: int = 2) -> ReplayBuffer:
    buf = ReplayBuffer(ObsSpec((ModalitySpec("image", (4, 4, 3)),)), ActionSpec("discrete", 2), capacity=capacity)
    for t in range(frames):
        buf.add({"image": np.full((4, 4, 3), t, np.uint8)}, 0, 0.0, t == frames - 1, False)
    return buf


def test_the_token_cache_lives_where_the_encoder_returns_tokens():
    """An encoder on the meta device (a stand-in for a GPU: its tensors cannot come to the
    host): stale frames are written and batches read with device indices, the cache grows on
    the device, and a frame is still encoded once per version."""
    buf = _image_buffer()
    calls = []

    def encode(frames):
        calls.append(len(frames))
        return torch.zeros(len(frames), 3, dtype=torch.long, device="meta")

    out = buf.cached_tokens(np.array([[1, 2, 2], [5, 1, 9]]), 0, encode)
    assert out.device.type == "meta" and out.dtype == torch.int64 and out.shape == (2, 3, 3)
    assert buf._token_cache.device.type == "meta" and calls == [4]
    for t in range(10):  # past the capacity: the cache grows
        buf.add({"image": np.zeros((4, 4, 3), np.uint8)}, 0, 0.0, False, False)
    assert buf._token_cache.device.type == "meta" and buf._token_cache.shape[0] == buf.capacity
    buf.cached_tokens(np.array([2, 5, 15]), 0, encode)
    assert calls == [4, 1]  # only frame 15 is new
    buf.cached_tokens(np.array([2]), 1, encode)
    assert calls == [4, 1, 1]  # a new tokenizer version


def test_the_token_cache_holds_codes_past_int16_as_int32():
    buf = _image_buffer()
    tokens = buf.cached_tokens(np.array([3, 4]), 0, lambda f: f[:, 0, 0, :2].long() * 10_000, vocab=2**16)
    assert buf._token_cache.dtype == torch.int32 and tokens[:, 0].tolist() == [30_000, 40_000]
    small = _image_buffer()
    small.cached_tokens(np.array([3]), 0, lambda f: f[:, 0, 0, :2].long(), vocab=2**15)
    assert small._token_cache.dtype == torch.int16


def test_the_tokenizer_version_has_a_host_copy_that_checkpoints_restore():
    """``bump_version`` moves the buffer and the Python int together; a checkpoint keeps the
    buffer alone (the keys are those of before), and loading one (old ones too) sets the int."""
    from simulus.nn.tokenizers.multimodal import MultiModalTokenizer

    def module():
        net = MultiModalTokenizer(ObsSpec((ModalitySpec("vector", (3,)),)))
        return TokenizerModule(net, OptimConfig(1e-4, 0.01, (0.9, 0.999), 10.0))

    tok = module()
    for _ in range(3):
        tok.bump_version()
    assert tok.host_version == 3 and int(tok.version) == 3
    state = tok.state_dict()
    assert [k for k in state if "version" in k] == ["version"]
    other = module()
    other.load_state_dict({**state, "version": torch.tensor(7)})
    assert other.host_version == 7


def test_the_agent_reads_the_restored_version(breakout):
    agent = breakout.agent
    state = {k: v.clone() for k, v in agent.state_dict().items()}  # (a state_dict shares the tensors)
    saved = int(agent.tokenizer.version)
    try:
        agent.load_state_dict({**state, "tokenizer.version": torch.tensor(saved + 5)})
        assert agent.tokenizer.host_version == saved + 5
    finally:
        agent.load_state_dict(state)
    assert agent.tokenizer.host_version == saved


# ------------------------------------------------------------------------ 4. priorities
def _vector_buffer(seed: int = 0) -> ReplayBuffer:
    buf = ReplayBuffer(ObsSpec((ModalitySpec("vector", (2,)),)), ActionSpec("discrete", 2), capacity=8, seed=seed)
    for t in range(60):
        buf.add({"vector": np.full(2, t, np.float32)}, 0, 0.0, t % 13 == 12, False)
    return buf


def test_priorities_written_equal_the_old_path():
    """At once on the CPU: the stored priorities are the old ``data[idx] = losses`` (repeated
    indices too), and the mean is numpy's, as before."""
    new, old = _vector_buffer(), _vector_buffer()
    losses = torch.tensor([1.5, 2.25, 7.0, 0.125], dtype=torch.float64)
    idx = np.array([3, 5, 3, 40])
    new.write_priorities(idx, losses)
    old.data["priority"][idx] = losses.float().numpy()
    assert new.data["priority"].tobytes() == old.data["priority"].tobytes() and new.data["priority"][3] == 7.0
    mean = new.priority_stats()["mean"]
    assert mean.dtype == torch.float32 and mean.item() == old.data["priority"][: old.size].mean()


def test_deferred_priorities_land_before_the_next_sample_and_in_the_checkpoint():
    """The CUDA path (deferred: a host copy now, written when next read), taken here on the CPU:
    the next sample draws the same starts as with writes at once, the mean logged right after
    the write is the mean the write gives, and a state_dict holds every write."""
    now, later = _vector_buffer(), _vector_buffer()
    later.defer_priorities = True
    losses = torch.Generator().manual_seed(0)
    for _ in range(6):
        a, b = now.sample_segments(6, 3), later.sample_segments(6, 3)
        assert np.array_equal(a["host"]["indices"], b["host"]["indices"])
        idx = np.concatenate([a["host"]["indices"], a["host"]["indices"][:2]])  # repeated starts too
        values = torch.rand(len(idx), generator=losses) * 20
        before = later.data["priority"].copy()
        now.write_priorities(idx, values)
        later.write_priorities(idx, values)
        assert later.data["priority"].tobytes() == before.tobytes()  # not written yet
        expected, got = now.priority_stats()["mean"], later.priority_stats()["mean"]
        assert got.dtype == expected.dtype == torch.float32
        torch.testing.assert_close(got, expected, rtol=1e-6, atol=0)
    state = later.state_dict()
    assert state["data"]["priority"].numpy().tobytes() == now.data["priority"][: now.size].tobytes()
    assert later._pending is None


def test_a_loaded_state_drops_a_deferred_write():
    buf = _vector_buffer()
    state = buf.state_dict()
    buf.defer_priorities = True
    buf.write_priorities(np.array([1, 2]), torch.tensor([99.0, 98.0]))
    buf.load_state_dict(state)
    buf.flush_priorities()
    assert buf.data["priority"][: buf.size].tobytes() == state["data"]["priority"].numpy().tobytes()


# ------------------------------------------------------------------ 5. codebook counts
def test_code_counts_equal_bincount():
    """The fixed-size sum that replaced ``torch.bincount`` (whose output size depends on the
    data, a host sync on a GPU) gives the same counts, unused codes included, as float32."""
    tokens = torch.randint(0, 40, (3, 16), generator=torch.Generator().manual_seed(0))
    flat = tokens.flatten()
    counts = flat.new_zeros(64).index_add_(0, flat, torch.ones_like(flat)).float()
    reference = torch.bincount(flat, minlength=64).float()
    assert counts.dtype == reference.dtype == torch.float32 and torch.equal(counts, reference)


def test_the_image_tokenizer_loss_logs_the_bincount_usage_and_makes_no_sync_op(breakout):
    m = _measure()
    image = breakout.agent.tokenizer.net.image
    frames = torch.from_numpy(np.asarray(breakout.dm.buffer.data["obs/image"][:6]))
    with torch.no_grad():
        tokens = image(frames).tokens
        with m.OpCounter("cpu") as ops:
            logs = image.loss(frames).logs
    assert ops.sync_ops == 0, ops.sync_names
    counts = torch.bincount(tokens.flatten(), minlength=image.config.codebook_size).float()
    probs = counts / counts.sum()
    assert logs["codebook_usage"] == (counts > 0).float().mean()
    assert logs["codebook_perplexity"] == (-(probs * torch.log(probs.clamp_min(1e-12))).sum()).exp()


# -------------------------------------------------------------- 6. categorical value checks
def test_categorical_values_are_checked_on_the_cpu_and_not_read_back_from_a_device():
    """The CPU keeps its guard; on another device (meta here) the values are not read back:
    the env wrapper (``CanonicalObservation``) checked every one on the host."""
    cat, grid = CategoricalTokenizer((3, 5)), GridTokenizer((2, 2), (4, 3))
    with pytest.raises(ValueError, match="outside its vocabularies"):
        cat.encode(torch.tensor([[0, 5]]))
    with pytest.raises(ValueError, match="outside its channel vocabularies"):
        grid.encode(torch.full((1, 2, 2, 2), 3))
    assert cat.encode(torch.tensor([[2, 4]])).tolist() == [[2, 7]]
    cat, grid = cat.to("meta"), grid.to("meta")
    assert cat.encode(torch.zeros(4, 2, dtype=torch.long, device="meta")).device.type == "meta"
    assert grid.encode(torch.zeros(4, 2, 2, 2, dtype=torch.long, device="meta")).shape == (4, 4, 2)


# ------------------------------------------------------------------ a whole training step
@pytest.mark.parametrize("env", ["breakout", "smoke"])
def test_a_training_step_reads_nothing_back_from_the_device(env, request, monkeypatch):
    """Every phase's step as ``SimulusAgent.training_step`` runs it (``_measure.train_step``),
    the replay's CUDA priority path taken (deferred) and the categorical checks as off a CPU:
    the changed modules call no read-back (``.cpu()``, ``.numpy()``, ``.item()``, ``bool()``,
    ...) and the step has no host-sync op. A positive control: tensor indices are read back."""
    import simulus.nn.tokenizers.categorical as categorical

    m = _measure()
    setup = request.getfixturevalue(env)
    buf = setup.dm.buffer
    monkeypatch.setattr(buf, "defer_priorities", True)
    monkeypatch.setattr(categorical, "_checked_here", lambda x: False)
    phases = [p for p in ("tokenizer", "world_model", "controller") if p in setup.agent.active_phases]
    for phase in phases * 2:
        batch = setup.draw(phase)  # drawing applies the last deferred write (outside the step)
        with pytest.MonkeyPatch.context() as spied:
            spy = _ReadBackSpy(spied)
            with m.OpCounter("cpu") as ops:
                m.train_step(setup.agent, phase, batch, setup.optimizers)
        assert not spy.calls, (phase, dict(spy.calls))
        assert ops.sync_ops == 0, (phase, ops.sync_names)
    buf.flush_priorities()
    with pytest.MonkeyPatch.context() as spied:
        spy = _ReadBackSpy(spied)
        buf.write_priorities(torch.arange(2), torch.ones(2))
    assert any(name == "cpu" for name, _, _ in spy.calls)
    buf.flush_priorities()


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_on_cuda_the_changed_paths_make_no_synchronising_call(monkeypatch):
    """On a GPU: a step of every phase (after one warm-up step each) under
    ``torch.cuda.set_sync_debug_mode("warn")`` gets no warning from the changed modules, and an
    act_batch exactly one (the actions' read-back). Warnings from elsewhere are printed."""
    m = _measure()
    for env_id in ("Breakout", "simulus/MultiModalSmoke-v0"):
        cli, agent, dm, _ = m.build_config("tiny", env_id)
        m.fill_replay(agent, dm, m.min_collect(agent), device="cuda")
        optimizers = m.optimizers_of(agent)
        obs = {k: np.asarray(dm.buffer.data[f"obs/{k}"][:4]) for k in agent.obs_spec.kinds}
        policy = agent.policy(epsilon=0.5)
        policy.act_batch(obs)
        for phase in agent.active_phases:
            m.train_step(agent, phase, m.draw(dm, phase, 4, "cuda"), optimizers)
        checks = [(phase, lambda p=phase, b=m.draw(dm, phase, 4, "cuda"): m.train_step(agent, p, b, optimizers))
                  for phase in agent.active_phases] + [("act", lambda: policy.act_batch(obs))]
        for name, run in checks:
            torch.cuda.synchronize()
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                torch.cuda.set_sync_debug_mode("warn")
                try:
                    run()
                finally:
                    torch.cuda.set_sync_debug_mode("default")
            syncs = [w for w in caught if "synchroniz" in str(w.message)]
            ours = [f"{Path(w.filename).name}:{w.lineno}" for w in syncs if w.filename in CHANGED]
            print(env_id, name, "synchronising calls:", [f"{Path(w.filename).name}:{w.lineno}" for w in syncs])
            assert len(ours) == (1 if name == "act" else 0), (env_id, name, ours)
        dm.buffer.flush_priorities()
