"""The multi-modal observation tokenizer: one tokenizer per modality, composed
in the fixed order images, vectors, categoricals, 2D categoricals (SPEC 2)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import torch
from torch import nn

from ...modalities import get_modality, modality_order
from ...spec import ModalitySpec, ObsSpec
from ..outputs import StepOutput
from .base import ModalityTokenizer


@dataclass
class TokenizerConfig:
    """Settings of the per-modality tokenizers. ``image`` holds the keyword
    arguments of :class:`simulus.nn.tokenizers.image.ImageTokenizerConfig`."""

    image: dict[str, Any] = field(default_factory=dict)
    """Image VQ-VAE settings, the fields of ImageTokenizerConfig (image_size, base_channels, channel_mult,
    embed_dim, codebook_size, commitment_weight, perceptual_weight, ...; e.g. ``{perceptual_weight: 0}``)."""
    vector_outer: float = 6.0
    """Vector tokenizer: the quantisation levels span [-vector_outer, vector_outer] in symlog space (SPEC 2: 6)."""
    vector_points_per_segment: int = 32
    """Vector tokenizer: levels per segment [0, ln(1+pi)] and [ln(1+pi), outer] of each side, sharing endpoints
    (SPEC 2: 32, so 125 levels)."""
    encode_chunk: int = 256
    """Frames the image encoder tokenizes at once when it only infers (bounds the
    memory of tokenizing e.g. 128 segments x 22 frames for the controller)."""


def build_modality_tokenizer(spec: ModalitySpec, cfg: TokenizerConfig) -> ModalityTokenizer:
    """The tokenizer of one modality: its registry record's factory (``Modality.tokenizer``,
    :mod:`simulus.modalities`)."""
    return get_modality(spec.kind).tokenizer(spec, cfg)


class MultiModalTokenizer(nn.Module):
    """Tokenizes observation dicts ``{kind: tensor}``; reports the token layout."""

    def __init__(self, obs_spec: ObsSpec, cfg: TokenizerConfig | None = None):
        super().__init__()
        cfg = cfg or TokenizerConfig()
        self.obs_spec = obs_spec
        self.encode_chunk = cfg.encode_chunk
        self.tokenizers = nn.ModuleDict({m.kind: build_modality_tokenizer(m, cfg) for m in obs_spec.modalities})

    @property
    def kinds(self) -> tuple[str, ...]:
        return tuple(k for k in modality_order() if k in self.tokenizers)

    @property
    def tokens_per_modality(self) -> dict[str, int]:
        return {k: self.tokenizers[k].tokens_per_obs for k in self.kinds}

    @property
    def tokens_per_obs(self) -> int:
        return sum(self.tokens_per_modality.values())

    @property
    def vocab_sizes(self) -> dict[str, tuple[int, ...]]:
        return {k: self.tokenizers[k].vocab_sizes for k in self.kinds}

    @property
    def trainable(self) -> bool:
        return any(t.trainable for t in self.tokenizers.values())

    @property
    def image(self) -> ModalityTokenizer | None:
        return self.tokenizers["image"] if "image" in self.tokenizers else None

    def codebook(self) -> torch.Tensor | None:
        """The image codebook (the image-token embedding table downstream), detached."""
        return None if self.image is None else self.image.embedding_table.detach()

    @torch.no_grad()
    def encode(self, obs: dict[str, torch.Tensor], cached: dict[str, torch.Tensor] | None = None) -> dict[str, torch.Tensor]:
        """Tokens of every modality; ``cached`` holds already-computed tokens of some
        modalities (the replay buffer's image-token cache), used as they are."""
        cached = cached or {}
        missing = [k for k in self.kinds if k not in obs and k not in cached]
        if missing:
            raise KeyError(f"observation lacks modalities {missing}; has {sorted(obs)}")
        return {k: cached[k] if k in cached else self._encode(k, obs[k]) for k in self.kinds}

    @torch.no_grad()
    def encode_images(self, frames: torch.Tensor) -> torch.Tensor:
        """Image tokens of frames (N, H, W, 3), in chunks of ``encode_chunk``."""
        return self._encode("image", frames)

    def _encode(self, kind: str, x: torch.Tensor) -> torch.Tensor:
        tok = self.tokenizers[kind]
        if kind != "image":
            return tok.encode(x)
        frames = x.reshape(-1, *x.shape[-3:])
        if frames.shape[0] <= self.encode_chunk:
            return tok.encode(x)
        out = torch.cat([tok.encode(part) for part in frames.split(self.encode_chunk)])
        return out.view(*x.shape[:-3], -1)

    @torch.no_grad()
    def decode(self, tokens: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        return {k: self.tokenizers[k].decode(tokens[k]) for k in self.kinds}

    def loss(self, obs: dict[str, torch.Tensor]) -> StepOutput:
        """Sum of the trainable tokenizers' losses (only the image VQ-VAE learns)."""
        outs = {k: self.tokenizers[k].loss(obs[k]) for k in self.kinds if self.tokenizers[k].trainable}
        if not outs:
            raise TypeError("no modality of this observation has a trainable tokenizer")
        logs = {f"{k}/{name}": v for k, out in outs.items() for name, v in out.logs.items()}
        return StepOutput(sum(o.loss for o in outs.values()), logs)
