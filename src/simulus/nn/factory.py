"""Builds the three networks of an agent from the observation and action specs."""

from __future__ import annotations

from dataclasses import dataclass

from ..modalities import get_modality
from ..spec import ActionSpec, ObsSpec
from .controller import Controller, ControllerConfig, ObsLayout
from .tokenizers.actions import ActionTokenizer
from .tokenizers.multimodal import MultiModalTokenizer, TokenizerConfig
from .world_model import TokenLayout, WorldModel, WorldModelConfig


@dataclass
class Networks:
    tokenizer: MultiModalTokenizer
    action_tokenizer: ActionTokenizer
    world_model: WorldModel
    controller: Controller


def layout_info(tokenizer: MultiModalTokenizer) -> dict[str, dict]:
    """Per kind, what its registry record's ``layout_info`` takes from its built tokenizer
    (``valid`` masks for the world-model heads, the controller encoders' ``info``)."""
    return {kind: get_modality(kind).layout_info(tokenizer.tokenizers[kind]) for kind in tokenizer.kinds}


def token_layout(tokenizer: MultiModalTokenizer, action_tokenizer: ActionTokenizer) -> TokenLayout:
    valid = {kind: info["valid"] for kind, info in layout_info(tokenizer).items() if info.get("valid") is not None}
    return TokenLayout(
        obs_tokens=tokenizer.tokens_per_modality,
        obs_vocab=tokenizer.vocab_sizes,
        action_tokens=action_tokenizer.tokens_per_action,
        action_vocab=action_tokenizer.vocab_size,
        valid_values=valid,
    )


def build_networks(obs_spec: ObsSpec, action_spec: ActionSpec, tokenizer: TokenizerConfig | None = None,
                   world_model: WorldModelConfig | None = None, controller: ControllerConfig | None = None) -> Networks:
    controller = controller or ControllerConfig()
    world_model = world_model or WorldModelConfig()
    tok = MultiModalTokenizer(obs_spec, tokenizer)
    if tok.image is not None and tok.image.embedding_table.shape[1] != world_model.retnet.d_model:
        raise ValueError(f"the image codebook vectors are the world model's image-token embeddings: "
                         f"tokenizer.image.embed_dim ({tok.image.embedding_table.shape[1]}) must equal "
                         f"world_model.retnet.d_model ({world_model.retnet.d_model})")
    act = ActionTokenizer(action_spec, controller.continuous_levels)
    wm = WorldModel(token_layout(tok, act), world_model)
    layout = ObsLayout(tokens=tok.tokens_per_modality, vocab=tok.vocab_sizes, info=layout_info(tok))
    return Networks(tok, act, wm, Controller(layout, action_spec, controller))
