"""The modality registry: one :class:`Modality` record per observation kind.

Everything the project does differently per kind of observation is a field of
that kind's record, and every layer reads it from here instead of branching on
the kind's name:

=====================  ==========================================================
layer                  reads
=====================  ==========================================================
``spec.py``            ``order`` (the fixed order of the kinds), ``check``, ``array_shape``
``envs/spaces.py``     ``from_space`` (canonical space -> spec), ``integer`` (vocab
                       declarable, values checked), ``concatenate`` (several keys -> one)
``data/buffer.py``     ``dtype`` (the replay arrays)
``nn/tokenizers``      ``tokenizer``
``nn/factory.py``      ``layout_info`` (what the heads and encoders need from the tokenizer)
``nn/world_model.py``  ``embedding``, ``multichannel`` (heads, CE, sampling)
``nn/controller.py``   ``encoder`` (module and output width)
=====================  ==========================================================

Adding a modality is one more :func:`register_modality` call below (plus its
tokenizer class and tests): see CONTRIBUTING.md, "Adding a modality".

Why here and not in ``nn/``: :mod:`simulus.spec` validates specs with these records
and the replay buffer reads their dtypes, and neither may pull in torch (nor may
the command-line entry point, ``entry.py`` / ``sweep.py``, which import neither).
So this module imports only the standard library; the nn parts of a record are
small factory functions whose bodies import torch modules when they are first
called (building a network), never at import. The nn building blocks they return
live in :mod:`simulus.nn.embeddings` (world-model embeddings, controller encoders)
and :mod:`simulus.nn.tokenizers`.

Parameter creation order is part of every seeded run: the factories create exactly
the modules, in the order, that the per-kind code before this registry created
(state-dict keys included: ``world_model.net.embedding.tables.grid.0.weight``,
``controller.net.core.encoder.categorical.weight``, ...).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Callable

if TYPE_CHECKING:  # pragma: no cover - types only
    from torch import nn

    from .nn.controller import ControllerConfig
    from .nn.tokenizers.base import ModalityTokenizer
    from .nn.tokenizers.multimodal import TokenizerConfig
    from .spec import ModalitySpec

Shape = tuple[int, ...]


def _same_shape(spec: "ModalitySpec") -> Shape:
    return spec.shape


def _no_info(tokenizer: "ModalityTokenizer") -> dict[str, Any]:
    return {}


@dataclass(frozen=True)
class Modality:
    """Everything that is particular to one kind of observation. In the function fields,
    ``spec`` is a :class:`simulus.spec.ModalitySpec` of this kind."""

    kind: str
    """The name: the key of this modality in observation dicts, specs, batches and configs."""
    order: int
    """Its place in the fixed order of the kinds (ascending): the order of the modalities
    in an ``ObsSpec`` and of their tokens in every block (image 10, vector 20, categorical 30,
    grid 40; a new kind takes a free number where its tokens should go)."""
    dtype: str
    """numpy dtype name of one step's array (canonical observation, replay buffer)."""
    check: Callable[["ModalitySpec"], None]
    """``check(spec)`` raises ``ValueError`` if ``spec.shape`` / ``spec.vocab`` do not fit
    this kind (positive vocab sizes are checked for every kind)."""
    from_space: Callable[[Any], tuple[Shape, Shape]]
    """``from_space(space) -> (shape, vocab)``: the spec fields of this kind's entry in a
    canonical gymnasium ``Dict`` observation space (duck-typed: ``.shape``, ``.nvec``)."""
    tokenizer: Callable[["ModalitySpec", "TokenizerConfig"], "ModalityTokenizer"]
    """``tokenizer(spec, tokenizer_config)``: the ``ModalityTokenizer`` of this modality."""
    embedding: Callable[[Shape, int], "nn.Module"]
    """``embedding(vocab_sizes, d)``: the world model's embedding of this kind's tokens, a
    module called as ``module(tokens, codebook) -> (..., tokens, d)`` (``codebook``: the image
    tokenizer's codebook, passed at call time; ``None`` when there is no image)."""
    encoder: Callable[[int, Shape, dict[str, Any], "ControllerConfig"], tuple["nn.Module", int]]
    """``encoder(tokens, vocab_sizes, info, controller_config) -> (module, width)``: the
    controller's encoder of this kind's tokens, called as ``module(tokens, codebook) -> (B, width)``;
    ``info`` is this kind's :attr:`layout_info`."""
    array_shape: Callable[["ModalitySpec"], Shape] = _same_shape
    """``array_shape(spec)``: the shape of one step's array (default: ``spec.shape``)."""
    multichannel: bool = False
    """Its tokens carry one index per channel (``(..., tokens, C)``, one vocab size per
    channel: grid): the world-model head predicts ``C`` distributions per token, the
    cross-entropy sums them, sampling stacks them. Otherwise tokens are ``(..., tokens)``
    and ``vocab_sizes`` has one entry."""
    integer: bool = False
    """Observations are integer indices into a vocabulary: a ``vocab`` may be declared for it
    (``data.env.observation``) and ``CanonicalObservation`` checks every value against it."""
    concatenate: bool = False
    """Several keys of an env's observation mapped to this kind are concatenated into one
    (1-D kinds: vector, categorical); otherwise an observation has at most one of them."""
    layout_info: Callable[["ModalityTokenizer"], dict[str, Any]] = _no_info
    """``layout_info(tokenizer) -> dict``: what the networks downstream need from the built
    tokenizer: ``valid`` (a ``(tokens, vocab)`` bool mask of the values each token may take;
    the world-model heads mask the others), and anything the controller encoder reads from
    ``info`` (image: ``latent`` = (codebook dim, latent side); vector: ``levels``)."""


MODALITIES: dict[str, Modality] = {}
"""The registry, kind -> record. Add to it with :func:`register_modality` (tests may
``monkeypatch.setitem`` a record in and out)."""


def register_modality(record: Modality) -> Modality:
    """Adds ``record`` to :data:`MODALITIES`; its kind and order must be new."""
    if record.kind in MODALITIES:
        raise ValueError(f"modality kind {record.kind!r} is already registered")
    clash = [m.kind for m in MODALITIES.values() if m.order == record.order]
    if clash:
        raise ValueError(f"modality {record.kind!r}: order {record.order} is already taken by {clash[0]!r}")
    MODALITIES[record.kind] = record
    return record


def modality_order() -> tuple[str, ...]:
    """The registered kinds in their fixed order."""
    return tuple(sorted(MODALITIES, key=lambda kind: MODALITIES[kind].order))


def get_modality(kind: str) -> Modality:
    """The record of ``kind``; an unknown kind raises ``ValueError`` naming the known ones."""
    try:
        return MODALITIES[kind]
    except (KeyError, TypeError):
        raise ValueError(f"unknown modality kind {kind!r}; expected one of {modality_order()}") from None


# ------------------------------------------------------------------ the nn parts
# Each imports its torch modules when first called: this module stays import-light.
def _token_embedding(vocab: Shape, d: int):
    from .nn.embeddings import TokenEmbedding

    return TokenEmbedding(vocab[0], d)


def _channel_mean_embedding(vocab: Shape, d: int):
    from .nn.embeddings import ChannelMeanEmbedding

    return ChannelMeanEmbedding(vocab, d)


def _codebook_embedding(vocab: Shape, d: int):
    from .nn.embeddings import CodebookEmbedding

    return CodebookEmbedding(d)


def _flat_embedding_encoder(tokens: int, vocab: Shape, info: dict[str, Any], cfg: "ControllerConfig"):
    """One embedding table, the token embeddings concatenated (categorical)."""
    from .nn.embeddings import TokenEmbedding

    return TokenEmbedding(vocab[0], cfg.embed_dim, flat=True), tokens * cfg.embed_dim


def _channel_mean_encoder(tokens: int, vocab: Shape, info: dict[str, Any], cfg: "ControllerConfig"):
    """One table per channel, a token the mean of its channels', concatenated (grid)."""
    from .nn.embeddings import ChannelMeanEmbedding

    return ChannelMeanEmbedding(vocab, cfg.embed_dim, flat=True), tokens * cfg.embed_dim


def _levels_encoder(tokens: int, vocab: Shape, info: dict[str, Any], cfg: "ControllerConfig"):
    """The tokens' quantised symlog values (vector)."""
    from .nn.embeddings import LevelValues

    if info.get("levels") is None:
        raise ValueError("the vector encoder needs the vector tokenizer's levels (layout info 'levels')")
    return LevelValues(info["levels"]), tokens


def _codebook_conv_encoder(tokens: int, vocab: Shape, info: dict[str, Any], cfg: "ControllerConfig"):
    """The tokens' codebook latents (channels x side x side) through two convolutions (image)."""
    from .nn.embeddings import CodebookConvEncoder

    if info.get("latent") is None:
        raise ValueError("the image encoder needs the codebook latent (layout info 'latent': (channels, side))")
    channels, side = info["latent"]
    c1, c2 = cfg.image_channels
    return CodebookConvEncoder(channels, side, c1, c2), c2 * side * side


def _image_tokenizer(spec: "ModalitySpec", cfg: "TokenizerConfig"):
    from .nn.tokenizers.image import ImageTokenizer, ImageTokenizerConfig

    image_cfg = ImageTokenizerConfig(**cfg.image)
    if image_cfg.image_size != spec.shape[0] or spec.shape[0] != spec.shape[1]:
        raise ValueError(f"image tokenizer is set for {image_cfg.image_size}px square frames, observations are {spec.shape}")
    return ImageTokenizer(image_cfg)


def _vector_tokenizer(spec: "ModalitySpec", cfg: "TokenizerConfig"):
    from .nn.tokenizers.vector import VectorTokenizer

    return VectorTokenizer(spec.shape[0], cfg.vector_outer, cfg.vector_points_per_segment)


def _categorical_tokenizer(spec: "ModalitySpec", cfg: "TokenizerConfig"):
    from .nn.tokenizers.categorical import CategoricalTokenizer

    return CategoricalTokenizer(spec.vocab)


def _grid_tokenizer(spec: "ModalitySpec", cfg: "TokenizerConfig"):
    from .nn.tokenizers.categorical import GridTokenizer

    return GridTokenizer(spec.shape, spec.vocab)


def _image_info(tokenizer) -> dict[str, Any]:
    table = tokenizer.embedding_table
    return {"latent": (table.shape[1], int(round(tokenizer.tokens_per_obs ** 0.5)))}


# ------------------------------------------------------------------ spec checks and spaces
def _check_image(spec: "ModalitySpec") -> None:
    if len(spec.shape) != 3 or spec.shape[2] != 3:
        raise ValueError(f"image modality needs shape (H, W, 3), got {spec.shape}")


def _check_1d(spec: "ModalitySpec") -> None:
    if len(spec.shape) != 1:
        raise ValueError(f"{spec.kind} modality needs a 1-D shape, got {spec.shape}")


def _check_categorical(spec: "ModalitySpec") -> None:
    _check_1d(spec)
    if len(spec.vocab) != spec.shape[0]:
        raise ValueError(f"categorical modality needs one vocab size per variable: shape {spec.shape}, vocab {spec.vocab}")


def _check_grid(spec: "ModalitySpec") -> None:
    if len(spec.shape) != 2 or not spec.vocab:
        raise ValueError(f"grid modality needs shape (m, n) and one vocab size per channel, got {spec.shape}, {spec.vocab}")


def _grid_array_shape(spec: "ModalitySpec") -> Shape:
    return (*spec.shape, len(spec.vocab))


def _image_from_space(space) -> tuple[Shape, Shape]:
    return tuple(space.shape), ()


def _vector_from_space(space) -> tuple[Shape, Shape]:
    return (int(math.prod(space.shape)),), ()


def _categorical_from_space(space) -> tuple[Shape, Shape]:
    return (len(space.nvec),), tuple(int(v) for v in space.nvec)


def _grid_from_space(space) -> tuple[Shape, Shape]:
    import numpy as np

    nvec = np.asarray(space.nvec)
    return tuple(nvec.shape[:2]), tuple(int(v) for v in nvec.reshape(-1, nvec.shape[-1]).max(0))


# ------------------------------------------------------------------ the records
# image: uint8 (H, W, 3) frames; VQ-VAE tokens, embedded by the tokenizer's codebook.
register_modality(Modality(
    kind="image", order=10, dtype="uint8", check=_check_image, from_space=_image_from_space,
    tokenizer=_image_tokenizer, embedding=_codebook_embedding, encoder=_codebook_conv_encoder,
    layout_info=_image_info,
))

# vector: float32 (n,); one symlog-quantised token per feature.
register_modality(Modality(
    kind="vector", order=20, dtype="float32", check=_check_1d, from_space=_vector_from_space,
    tokenizer=_vector_tokenizer, embedding=_token_embedding, encoder=_levels_encoder, concatenate=True,
    layout_info=lambda tokenizer: {"levels": tokenizer.levels},
))

# categorical: int64 (n,), one vocab size per variable; one (offset) token per variable.
register_modality(Modality(
    kind="categorical", order=30, dtype="int64", check=_check_categorical, from_space=_categorical_from_space,
    tokenizer=_categorical_tokenizer, embedding=_token_embedding, encoder=_flat_embedding_encoder,
    integer=True, concatenate=True, layout_info=lambda tokenizer: {"valid": tokenizer.valid},
))

# grid: int64 (m, n, C), one vocab size per channel; one token of C indices per cell.
register_modality(Modality(
    kind="grid", order=40, dtype="int64", check=_check_grid, from_space=_grid_from_space,
    tokenizer=_grid_tokenizer, embedding=_channel_mean_embedding, encoder=_channel_mean_encoder,
    array_shape=_grid_array_shape, multichannel=True, integer=True,
))
