"""The modality registry (:mod:`simulus.modalities`): every kind has a complete record,
and a new modality registered in a test (one record, nothing else) flows end to end:
spec -> replay buffer -> tokenizer -> world-model loss and imagination step ->
controller encoder and loss."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from gymnasium import spaces

from simulus.data.buffer import ReplayBuffer
from simulus.envs.spaces import (CanonicalObservation, UnsupportedSpaceError, normalize_observation_declarations,
                                 obs_spec_from_space)
from simulus.modalities import MODALITIES, Modality, get_modality, modality_order, register_modality
from simulus.nn.controller import ControllerConfig
from simulus.nn.embeddings import TokenEmbedding
from simulus.nn.factory import build_networks
from simulus.nn.retnet import RetNetConfig
from simulus.nn.tokenizers.base import ModalityTokenizer
from simulus.nn.tokenizers.multimodal import TokenizerConfig, build_modality_tokenizer
from simulus.nn.world_model import WorldModelConfig
from simulus.spec import ActionSpec, ModalitySpec, ObsSpec

BUILT_IN = ("image", "vector", "categorical", "grid")
EXAMPLES = {
    "image": ModalitySpec("image", (64, 64, 3)),
    "vector": ModalitySpec("vector", (3,)),
    "categorical": ModalitySpec("categorical", (2,), (3, 4)),
    "grid": ModalitySpec("grid", (2, 2), (3, 2)),
}
TOKENIZER = TokenizerConfig(image={"base_channels": 8, "embed_dim": 16, "codebook_size": 32, "perceptual_weight": 0.0})
CONTROLLER = ControllerConfig(lstm_dim=16, fuser=(16,), embed_dim=4, image_channels=(8, 4))


def _wm_config(context: int = 1) -> WorldModelConfig:
    return WorldModelConfig(retnet=RetNetConfig(d_model=16, num_layers=1, num_heads=2, dropout=0.0, decay_blocks=(1, 2)),
                            context=context, ensemble_size=2)


def _example_obs(spec: ModalitySpec, lead: tuple[int, ...], g: torch.Generator) -> torch.Tensor:
    shape = (*lead, *spec.array_shape)
    if spec.kind == "image":
        return torch.randint(0, 256, shape, generator=g, dtype=torch.uint8)
    if spec.kind == "vector":
        return torch.randn(shape, generator=g)
    high = torch.tensor(spec.vocab)  # categorical: per variable; grid: per channel (last axis)
    return (torch.rand(shape, generator=g) * high).long()


# ------------------------------------------------------------------ the records
def test_built_in_kinds_in_their_order():
    assert modality_order()[:4] == BUILT_IN and set(MODALITIES) == set(BUILT_IN)
    orders = [get_modality(k).order for k in modality_order()]
    assert orders == sorted(orders) and len(set(orders)) == len(orders)


@pytest.mark.parametrize("kind", modality_order())
def test_every_kind_has_a_complete_record(kind):
    assert kind in EXAMPLES, f"add an example spec of {kind!r} to EXAMPLES (and its space to _canonical_space)"
    record = get_modality(kind)
    assert isinstance(record, Modality) and record.kind == kind
    with pytest.raises(dataclasses.FrozenInstanceError):
        record.dtype = "float64"
    for f in dataclasses.fields(Modality):
        value = getattr(record, f.name)
        assert value is not None, f.name
        if f.type.startswith("Callable"):
            assert callable(value), f.name
    spec = EXAMPLES[kind]
    np.dtype(record.dtype)  # a numpy dtype name
    # the tokenizer, and token shapes as `multichannel` says
    tok = record.tokenizer(spec, TOKENIZER)
    assert isinstance(tok, ModalityTokenizer) and tok.kind == kind
    tokens = tok.eval().encode(_example_obs(spec, (2,), torch.Generator().manual_seed(0)))
    expected = (2, tok.tokens_per_obs, len(tok.vocab_sizes)) if record.multichannel else (2, tok.tokens_per_obs)
    assert tuple(tokens.shape) == expected
    assert record.multichannel or len(tok.vocab_sizes) == 1
    # the world-model embedding: (..., tokens, d)
    codebook = tok.embedding_table.detach() if kind == "image" else None
    emb = record.embedding(tok.vocab_sizes, 16)
    assert tuple(emb(tokens, codebook).shape) == (2, tok.tokens_per_obs, 16)
    # the controller encoder: (B, width)
    info = record.layout_info(tok)
    assert isinstance(info, dict)
    encoder, width = record.encoder(tok.tokens_per_obs, tok.vocab_sizes, info, CONTROLLER)
    assert tuple(encoder(tokens, codebook).shape) == (2, width)
    # canonical space -> the same spec
    assert ModalitySpec(kind, *record.from_space(_canonical_space(spec))) == spec


def _canonical_space(spec: ModalitySpec) -> spaces.Space:
    if spec.kind == "image":
        return spaces.Box(0, 255, spec.shape, np.uint8)
    if spec.kind == "vector":
        return spaces.Box(-np.inf, np.inf, spec.shape, np.float32)
    if spec.kind == "categorical":
        return spaces.MultiDiscrete(spec.vocab)
    return spaces.MultiDiscrete(np.broadcast_to(spec.vocab, spec.array_shape))


def test_canonical_space_round_trip_through_the_records():
    space = spaces.Dict({k: _canonical_space(s) for k, s in EXAMPLES.items()})
    assert obs_spec_from_space(space) == ObsSpec(tuple(EXAMPLES.values()))


def test_register_refuses_a_taken_kind_or_order():
    with pytest.raises(ValueError, match="already registered"):
        register_modality(get_modality("vector"))
    with pytest.raises(ValueError, match="order 20 is already taken by 'vector'"):
        register_modality(dataclasses.replace(get_modality("vector"), kind="other"))
    assert set(MODALITIES) == set(BUILT_IN)


# ------------------------------------------------------------------ unknown kinds
def test_unknown_kind_errors_name_the_known_ones():
    with pytest.raises(ValueError, match=r"unknown modality kind 'binary'; expected one of \('image', 'vector', "
                                         r"'categorical', 'grid'\)"):
        ModalitySpec("binary", (4,))
    with pytest.raises(ValueError, match="expected one of .*'grid'"):
        get_modality("audio")
    with pytest.raises(ValueError, match="unknown modality 'audio'; expected one of .*'grid', 'drop'"):
        normalize_observation_declarations({"x": {"modality": "audio"}})
    with pytest.raises(UnsupportedSpaceError, match="not a canonical"):
        obs_spec_from_space(spaces.Dict({"binary": spaces.MultiBinary(4)}))


# ------------------------------------------------------------------ a new modality
class BinaryTokenizer(ModalityTokenizer):
    """A bit per token: the bit itself."""

    kind = "binary"

    def __init__(self, n: int):
        super().__init__()
        self.tokens_per_obs = n
        self.vocab_sizes = (2,)

    def encode(self, x):
        return x.long()

    def decode(self, tokens):
        return tokens.bool()


def _check_binary(spec):
    if len(spec.shape) != 1 or spec.vocab not in ((), (2,) * spec.shape[0]):
        raise ValueError(f"binary modality needs a 1-D shape, got {spec.shape}")


BINARY = Modality(
    kind="binary", order=35,  # between categorical and grid
    dtype="bool",
    check=_check_binary,
    from_space=lambda space: ((int(np.prod(space.shape)),), ()),
    tokenizer=lambda spec, cfg: BinaryTokenizer(spec.shape[0]),
    embedding=lambda vocab, d: TokenEmbedding(vocab[0], d),
    encoder=lambda tokens, vocab, info, cfg: (TokenEmbedding(vocab[0], cfg.embed_dim, flat=True), tokens * cfg.embed_dim),
    integer=True,
)


@pytest.fixture
def binary(monkeypatch):
    monkeypatch.setitem(MODALITIES, "binary", BINARY)
    return BINARY


def test_a_new_modality_joins_spec_and_order(binary):
    assert modality_order() == ("image", "vector", "categorical", "binary", "grid")
    spec = ObsSpec((ModalitySpec("vector", (3,)), ModalitySpec("binary", (4,)), EXAMPLES["grid"]))
    assert spec["binary"].array_shape == (4,)
    with pytest.raises(ValueError, match="must follow the order .*'binary', 'grid'"):
        ObsSpec((ModalitySpec("binary", (4,)), ModalitySpec("vector", (3,))))
    with pytest.raises(ValueError, match="binary modality needs a 1-D shape"):
        ModalitySpec("binary", (2, 2))
    space = spaces.Dict({"vector": spaces.Box(-1, 1, (3,)), "binary": spaces.MultiBinary(4)})
    assert obs_spec_from_space(space) == ObsSpec((ModalitySpec("vector", (3,)), ModalitySpec("binary", (4,))))
    # declarable, but no gymnasium space maps to it until envs/spaces.py learns one
    assert normalize_observation_declarations({"b": "binary"}) == {"b": {"modality": "binary"}}
    with pytest.raises(UnsupportedSpaceError, match="no gymnasium space maps to the binary modality"):
        CanonicalObservation._make_plan(spaces.Dict({"b": spaces.MultiBinary(4)}), {"b": {"modality": "binary"}})
    assert isinstance(build_modality_tokenizer(spec["binary"], TokenizerConfig()), BinaryTokenizer)


def test_a_new_modality_flows_end_to_end(binary, tmp_path):
    obs_spec = ObsSpec((ModalitySpec("vector", (3,)), ModalitySpec("binary", (4,)), EXAMPLES["grid"]))
    action = ActionSpec("discrete", 3)
    # replay buffer: the record's dtype, on disk too
    buffer = ReplayBuffer(obs_spec, action, capacity=4, seed=0, storage=tmp_path / "replay")
    assert buffer.layout["obs/binary"] == ((4,), np.dtype(bool))
    rng = np.random.default_rng(0)
    for t in range(24):
        obs = {"vector": rng.normal(size=3).astype(np.float32), "binary": rng.integers(0, 2, 4).astype(bool),
               "grid": np.stack([rng.integers(0, 3, (2, 2)), rng.integers(0, 2, (2, 2))], -1)}
        buffer.add(obs, int(rng.integers(3)), float(rng.normal()), False, t % 8 == 7)
    seg = buffer.sample_segments(4, 5)
    assert seg["obs"]["binary"].dtype == torch.bool and tuple(seg["obs"]["binary"].shape) == (4, 5, 4)

    # tokenizer, world-model loss (gradients reach the new embedding), imagination, controller
    torch.manual_seed(0)
    nets = build_networks(obs_spec, action, TokenizerConfig(), _wm_config(context=2), CONTROLLER)
    assert nets.tokenizer.kinds == ("vector", "binary", "grid")
    tokens = nets.tokenizer.encode(seg["obs"])
    assert tuple(tokens["binary"].shape) == (4, 5, 4)
    act_tok = nets.action_tokenizer.encode(seg["actions"])
    wm = nets.world_model
    out = wm(tokens, act_tok, seg["rewards"], seg["terminated"], seg["mask"])
    assert torch.isfinite(out.loss)
    out.loss.backward()
    assert wm.embedding.tables["binary"].weight.grad.abs().sum() > 0
    assert wm.obs_heads.heads["binary"][-1].weight.grad.abs().sum() > 0

    # one imagination step after a real block: the new kind is embedded, predicted and sampled
    with torch.no_grad():
        state = wm.eval().observe(None, {k: v[:, :1] for k, v in tokens.items()}, act_tok[:, :1])
        step = wm.step(state, {k: v[:, 1] for k, v in tokens.items()}, act_tok[:, 1])
    nxt, jsd = step.obs_tokens, step.jsd
    assert tuple(nxt["binary"].shape) == (4, 4) and set(nxt["binary"].unique().tolist()) <= {0, 1}
    assert tuple(nxt["grid"].shape) == (4, 4, 2) and torch.isfinite(jsd).all() and jsd.shape == (4,)

    # controller: the record's encoder, registered under the kind's name, in the fixed order
    ctrl = nets.controller
    encoder = ctrl.actor_core.encoder
    assert encoder.kinds == ("vector", "binary", "grid")
    assert encoder.out_features == 3 + 4 * 4 + 4 * 4
    assert {"actor_core.encoder.binary.weight", "actor_core.encoder.grid.0.weight"} <= set(ctrl.state_dict())
    state = ctrl.observe(ctrl.initial_state(4), nxt)
    (ctrl.policy_logits(state).sum() + ctrl.value_logits(state).sum()).backward()
    assert encoder.binary.weight.grad.abs().sum() > 0
