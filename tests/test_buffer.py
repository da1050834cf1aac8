"""SPEC 5: the replay buffer's samplers and prioritized replay."""

import numpy as np
import pytest
import torch

from simulus.data.buffer import PriorityConfig, ReplayBuffer
from simulus.spec import ActionSpec, ModalitySpec, ObsSpec

SPEC = ObsSpec((ModalitySpec("vector", (2,)),))


def _buffer(episodes=(5, 3, 7), priority=None, open_last=False):
    buf = ReplayBuffer(SPEC, ActionSpec("discrete", 2), priority, capacity=2, seed=0)
    t = 0
    for e, n in enumerate(episodes):
        for i in range(n):
            last = i == n - 1 and not (open_last and e == len(episodes) - 1)
            buf.add({"vector": np.array([t, e], np.float32)}, t % 2, float(t), last, False)
            t += 1
    return buf


def test_segments_are_padded_after_the_episode_end():
    buf = _buffer()
    batch = buf.sample_segments(64, 4, prioritized=False)
    for start, obs, mask in zip(batch["indices"], batch["obs"]["vector"], batch["mask"]):
        ep = obs[0, 1]
        valid = obs[:, 1] == ep
        assert torch.equal(mask.bool(), valid & (torch.arange(4) < mask.sum()))
        assert obs[0, 0] == start
    assert batch["rewards"][batch["mask"] == 0].abs().sum() == 0


def test_steps_with_history_and_episode_end():
    buf = _buffer(open_last=True)  # episodes [0, 5), [5, 8), [8, 15) (open)
    np.testing.assert_array_equal(buf.steps_with_history(0), np.arange(15))
    np.testing.assert_array_equal(buf.steps_with_history(2), [2, 3, 4, 7, 10, 11, 12, 13, 14])
    np.testing.assert_array_equal(buf.episode_end(np.array([0, 4, 5, 9])), [4, 4, 7, 14])  # open: the newest step


def test_segments_at_given_starts_stop_at_the_episode_end_or_at_given_ends():
    buf = _buffer()  # episodes [0, 5), [5, 8), [8, 15); step t stores vector (t, episode)
    batch = buf.segments(np.array([3, 6, 9]), 4)
    assert batch["obs"]["vector"][:, :, 0].tolist() == [[3, 4, 4, 4], [6, 7, 7, 7], [9, 10, 11, 12]]
    assert batch["mask"].tolist() == [[1, 1, 0, 0], [1, 1, 0, 0], [1, 1, 1, 1]]
    assert batch["rewards"].tolist() == [[3, 4, 0, 0], [6, 7, 0, 0], [9, 10, 11, 12]]
    cut = buf.segments(np.array([3, 9]), 4, ends=np.array([3, 10]))
    assert cut["obs"]["vector"][:, :, 0].tolist() == [[3, 3, 3, 3], [9, 10, 10, 10]]
    assert cut["mask"].tolist() == [[1, 0, 0, 0], [1, 1, 0, 0]]


def test_burn_in_segments_are_padded_before_the_episode_start():
    buf = _buffer()
    batch = buf.sample_burn_in(64, 5, context=2)
    for obs, mask in zip(batch["obs"]["vector"], batch["mask"]):
        assert mask[-2:].all()  # context steps are real
        end, start = int(obs[-1, 0]), {0: 0, 1: 5, 2: 8}[int(obs[-1, 1])]
        n_real = min(5, end - start + 1)
        assert torch.equal(mask, (torch.arange(5) >= 5 - n_real).float())  # padding only at the start
        real = obs[mask.bool(), 0]
        assert torch.equal(real, torch.arange(real[0], real[0] + len(real), dtype=real.dtype))


def test_spec5_new_entries_get_priority_10():
    buf = _buffer()
    assert np.all(buf.data["priority"][: len(buf)] == 10.0)


def test_spec5_prioritized_frequencies_match_the_mixture():
    n, batch, draws = 200, 10, 4000
    buf = ReplayBuffer(SPEC, ActionSpec("discrete", 2), PriorityConfig(True, 0.3, 10.0), capacity=n, seed=1)
    for t in range(n):
        buf.add({"vector": np.zeros(2, np.float32)}, 0, 0.0, False, False)
    losses = np.linspace(0, 4, n)
    buf.write_priorities(np.arange(n), losses)
    counts = np.zeros(n)
    for _ in range(draws):
        np.add.at(counts, buf.sample_starts(batch), 1)
    soft = np.exp(losses) / np.exp(losses).sum()
    expected = draws * (3 * soft + 7 / n)  # 3 prioritized draws (soft << 1/3 so no-replacement ~ softmax) + 7 uniform
    # compare on 10 groups of 20 indices to average out multinomial noise
    got, exp = counts.reshape(10, -1).sum(1), expected.reshape(10, -1).sum(1)
    assert np.all(np.abs(got - exp) < 4 * np.sqrt(exp) + 5), (got, exp)
    # the prioritized part really follows the losses: the highest-loss group is drawn most
    assert got[-1] > 2 * got[0]


def test_spec5_uniform_when_prioritization_is_off():
    buf = ReplayBuffer(SPEC, ActionSpec("discrete", 2), PriorityConfig(False), capacity=100, seed=2)
    for t in range(100):
        buf.add({"vector": np.zeros(2, np.float32)}, 0, 0.0, False, False)
    buf.write_priorities(np.arange(50), np.full(50, 100.0))
    counts = np.bincount(np.concatenate([buf.sample_starts(10) for _ in range(2000)]), minlength=100)
    assert abs(counts[:50].sum() - counts[50:].sum()) < 0.1 * counts.sum()


def test_spec5_priority_update_touches_only_the_sampled_indices():
    buf = _buffer()
    before = buf.data["priority"][: len(buf)].copy()
    batch = buf.sample_segments(4, 3)
    idx = batch["indices"].numpy()
    buf.write_priorities(batch["indices"], torch.arange(4, dtype=torch.float32) + 0.5)
    after = buf.data["priority"][: len(buf)]
    changed = np.nonzero(after != before)[0]
    assert set(changed) == set(idx)
    for i, v in zip(idx, np.arange(4) + 0.5):
        assert after[i] in (np.arange(4) + 0.5)[idx == i]


def test_spec5_updates_keyed_by_indices_survive_a_prefetched_batch():
    """The reference wrote losses to the wrong samples when its loader prefetched the
    next batch; here the loss goes back to the batch's own indices."""
    buf = _buffer()
    a = buf.sample_segments(4, 3)
    b = buf.sample_segments(4, 3)  # prefetched before a's update
    buf.write_priorities(a["indices"], torch.full((4,), 1.0))
    assert np.all(buf.data["priority"][a["indices"].numpy()] == 1.0)
    untouched = np.setdiff1d(b["indices"].numpy(), a["indices"].numpy())
    assert np.all(buf.data["priority"][untouched] == 10.0)


def test_state_dict_roundtrip_and_bad_state():
    buf = _buffer(open_last=True)
    state = buf.state_dict()
    other = ReplayBuffer(SPEC, ActionSpec("discrete", 2))
    other.load_state_dict(state)
    assert len(other) == len(buf)
    for k in buf.data:
        assert np.array_equal(other.data[k][: len(buf)], buf.data[k][: len(buf)])
    torch.testing.assert_close(other.sample_segments(8, 3)["obs"]["vector"], buf.sample_segments(8, 3)["obs"]["vector"])
    wrong = ReplayBuffer(ObsSpec((ModalitySpec("vector", (3,)),)), ActionSpec("discrete", 2))
    with pytest.raises(ValueError, match="does not match"):
        wrong.load_state_dict(state)


def test_empty_buffer_sampling_is_a_clear_error():
    buf = ReplayBuffer(SPEC, ActionSpec("discrete", 2))
    with pytest.raises(RuntimeError, match="empty"):
        buf.sample_frames(2)


def test_image_token_cache_encodes_each_frame_once_per_tokenizer_version():
    spec = ObsSpec((ModalitySpec("image", (4, 4, 3)),))
    buf = ReplayBuffer(spec, ActionSpec("discrete", 2), capacity=2, seed=0)
    for t in range(10):
        buf.add({"image": np.full((4, 4, 3), t, np.uint8)}, 0, 0.0, t == 9, False)
    calls = []

    def encode(frames, offset=0):
        calls.append(len(frames))
        return frames[:, 0, 0, :2].long() + offset  # a "tokenizer": 2 tokens per frame

    idx = np.array([[1, 2, 2], [3, 1, 9]])
    tok = buf.cached_tokens(idx, 0, encode)
    assert tok.shape == (2, 3, 2) and tok[..., 0].tolist() == [[1, 2, 2], [3, 1, 9]]
    assert calls == [4]  # unique frames 1, 2, 3, 9
    buf.cached_tokens(np.array([2, 3, 4]), 0, encode)
    assert calls == [4, 1]  # only frame 4 is new
    # a tokenizer update makes every cached token stale
    tok = buf.cached_tokens(np.array([2, 3]), 1, lambda f: encode(f, offset=100))
    assert calls == [4, 1, 2] and tok[:, 0].tolist() == [102, 103]
    # growing the buffer keeps the cache
    for t in range(10):
        buf.add({"image": np.zeros((4, 4, 3), np.uint8)}, 0, 0.0, False, False)
    buf.cached_tokens(np.array([2, 3]), 1, encode)
    assert calls == [4, 1, 2]


def test_cached_tokens_equal_direct_encoding_in_training(tmp_path):
    """The agent's WM/controller batches read the cache; its tokens are the tokenizer's."""
    from pathlib import Path

    from simulus.cli import SimulusCLI

    tiny = str(Path(__file__).resolve().parents[1] / "configs" / "tiny.yaml")
    cli = SimulusCLI(args=["fit", "--config", tiny, "--data.env.id", "Breakout", "--trainer.default_root_dir", str(tmp_path)])
    agent, buf = cli.model, cli.datamodule.buffer
    assert int(agent.tokenizer.version) == 4  # 2 tokenizer steps per epoch
    fresh = buf._token_version[: len(buf)] == int(agent.tokenizer.version)
    assert fresh.any()  # the last epoch's WM / controller batches filled the cache
    idx = np.nonzero(fresh)[0][:16]
    direct = agent.tokenizer.net.encode({"image": torch.from_numpy(buf.data["obs/image"][idx])})["image"]
    torch.testing.assert_close(torch.from_numpy(buf._tokens[idx].astype(np.int64)), direct)


class _FlakyEnv:
    """A stand-in env whose step ``bad_at`` returns a bad reward or observation."""

    def __init__(self, bad_at: int, what: str):
        self.bad_at, self.what, self.t = bad_at, what, 0
        self.spec = None

    def reset(self, seed=None):
        self.t = 0
        return {"vector": np.zeros(3, np.float32)}, {}

    def step(self, action):
        self.t += 1
        obs, reward = {"vector": np.zeros(3, np.float32)}, 1.0
        if self.t == self.bad_at:
            if self.what == "reward":
                reward = float("nan")
            elif self.what == "inf_reward":
                reward = float("inf")
            else:
                obs["vector"][1] = np.nan
        return obs, reward, False, False, {}


@pytest.mark.parametrize("what, message", [("reward", r"non-finite reward nan at step 3"),
                                           ("inf_reward", r"non-finite reward inf at step 3"),
                                           ("obs", r"non-finite observation 'vector' at flat index \[1\]")])
def test_collector_names_non_finite_env_values(what, message):
    from simulus.data.datamodule import Collector
    from simulus.spec import ActionSpec, ModalitySpec, ObsSpec

    buffer = ReplayBuffer(ObsSpec((ModalitySpec("vector", (3,)),)), ActionSpec("discrete", 2), PriorityConfig())

    class Zero:
        def reset(self):
            pass

        def act(self, obs):
            return 0

    collector = Collector(_FlakyEnv(3, what), buffer, seed=0)
    with pytest.raises(ValueError, match=message):
        collector.collect(Zero(), 10)
    assert len(buffer) == 2  # nothing non-finite was stored


# ------------------------------------------------------------ disk storage (issue 12)
def _fill(buf, n, start=0):
    for t in range(start, start + n):
        buf.add({"vector": np.array([t, 0], np.float32)}, t % 2, float(t), t % 7 == 6, False)


def _disk(tmp_path, capacity=2):
    return ReplayBuffer(SPEC, ActionSpec("discrete", 2), capacity=capacity, seed=0, storage=tmp_path / "replay")


def test_disk_storage_samples_what_memory_storage_samples(tmp_path):
    mem, disk = ReplayBuffer(SPEC, ActionSpec("discrete", 2), capacity=2, seed=0), _disk(tmp_path)
    _fill(mem, 50)
    _fill(disk, 50)
    assert disk.capacity >= 50 and isinstance(disk.data["obs/vector"], np.memmap)
    a, b = mem.sample_segments(16, 4), disk.sample_segments(16, 4)
    for key in ("actions", "rewards", "mask", "indices"):
        assert torch.equal(a[key], b[key])
    assert torch.equal(a["obs"]["vector"], b["obs"]["vector"])


def test_disk_state_holds_only_the_in_place_fields_and_commits_new_steps(tmp_path):
    buf = _disk(tmp_path)
    _fill(buf, 30)
    state = buf.state_dict()
    assert state["storage"] == "disk" and set(state["data"]) == {"episode_end", "priority"}
    assert buf.committed == 30 and buf.commit() == 0  # nothing new to write
    _fill(buf, 5, start=30)
    assert buf.commit() == 5 * (8 + 8 + 4 + 1 + 8)  # obs (2 x float32), action, reward, terminated, episode_start


def test_a_resume_reads_the_committed_steps_and_overwrites_later_ones(tmp_path):
    buf = _disk(tmp_path)
    _fill(buf, 30)
    state = buf.state_dict()
    _fill(buf, 12, start=30)  # collected after the checkpoint, then killed
    buf.commit()
    resumed = _disk(tmp_path)
    resumed.load_state_dict(state)
    assert len(resumed) == 30
    assert (resumed.data["obs/vector"][:30, 0] == np.arange(30)).all()
    _fill(resumed, 3, start=100)
    assert (resumed.data["obs/vector"][30:33, 0] == [100, 101, 102]).all()


def test_missing_or_foreign_replay_files_are_named(tmp_path):
    buf = _disk(tmp_path)
    _fill(buf, 30)
    state = buf.state_dict()
    for path in (tmp_path / "replay").glob("*.bin"):
        with open(path, "r+b") as f:
            f.truncate(10)
    with pytest.raises(ValueError, match=r"replay storage .* holds 1 steps, and the checkpoint needs 30"):
        _disk(tmp_path).load_state_dict(state)
    with pytest.raises(ValueError, match="holds steps of another layout"):
        ReplayBuffer(ObsSpec((ModalitySpec("vector", (3,)),)), ActionSpec("discrete", 2), storage=tmp_path / "replay")
