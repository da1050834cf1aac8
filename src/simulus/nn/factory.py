"""Builds the three networks of an agent from the observation and action specs."""

from __future__ import annotations

from dataclasses import dataclass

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


def token_layout(tokenizer: MultiModalTokenizer, action_tokenizer: ActionTokenizer) -> TokenLayout:
    valid = {}
    if "categorical" in tokenizer.tokenizers:
        valid["categorical"] = tokenizer.tokenizers["categorical"].valid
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
    image_latent = None
    if tok.image is not None:
        table = tok.image.embedding_table
        side = int(round(tok.image.tokens_per_obs ** 0.5))
        image_latent = (table.shape[1], side)
    levels = tok.tokenizers["vector"].levels if "vector" in tok.tokenizers else None
    layout = ObsLayout(tokens=tok.tokens_per_modality, vocab=tok.vocab_sizes, image_latent=image_latent)
    return Networks(tok, act, wm, Controller(layout, action_spec, controller, levels))
