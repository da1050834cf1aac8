"""The controller: an LSTM actor-critic on tokens (SPEC 7).

Per-modality encoders read tokens, not decoded observations: image tokens
become their codebook latents (256 x 8 x 8) and go through two convolutions;
vector tokens become their quantised symlog values; categorical and grid tokens
get 64-d embeddings (a grid cell averages its channels). The features are
concatenated and fused by an MLP, then fed to an LSTM. The action taken is fed
back as its own LSTM step (embedding for discrete actions, the reconstructed
vector through a linear layer for continuous ones), in burn-in as in acting.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import nn

from ..modalities import get_modality, modality_order
from ..spec import ActionSpec
from .hl_gauss import HLGaussConfig, make_regression
from .outputs import StepOutput
from .returns import alive_mask, lambda_returns
from .sampling import sample_categorical


@dataclass
class ControllerConfig:
    """The LSTM actor-critic on tokens and its losses (SPEC 7)."""

    lstm_dim: int = 512
    """Hidden size of the LSTM (SPEC 7: 512, DMC 384)."""
    fuser: tuple[int, ...] = (512,)
    """Hidden widths of the MLP that fuses the modality features before the LSTM (Atari [512], DMC [384],
    Craftax [512, 512])."""
    shared_backbone: bool = True
    """Actor and critic share one encoder/LSTM core; false gives the critic its own (DMC: false)."""
    embed_dim: int = 64
    """Embedding width of categorical and grid tokens (SPEC 7: 64)."""
    image_channels: tuple[int, int] = (128, 64)
    """Output channels of the two convolutions on the image-token latents (SPEC 7: 128, 64)."""
    continuous_levels: int = 51
    """Uniform levels on [-1, 1] per continuous action dimension, for actor and action tokens (SPEC 2: 51)."""
    critic: HLGaussConfig = field(default_factory=HLGaussConfig)
    """The critic head: HL-Gauss classification (SPEC 7: 128 bins on [-15, 15])."""
    gamma: float = 0.99
    """Discount factor of the lambda-returns (SPEC 1: 0.99)."""
    lam: float = 0.95
    """Lambda of the lambda-returns (SPEC 1: 0.95)."""
    entropy_weight: float = 0.001
    """Weight of the policy-entropy bonus in the actor loss (SPEC 7: 0.001)."""
    return_scale_window: int = 500
    """Batches over which the running return scale (percentile range) is averaged (SPEC 7: 500)."""
    return_percentiles: tuple[float, float] = (2.5, 97.5)
    """Lower and upper percentiles, in %, whose range of lambda-returns scales the advantages (SPEC 7:
    2.5, 97.5)."""


@dataclass
class ObsLayout:
    """What the controller's encoders need: per kind, token count and vocab sizes, and
    what its registry record's ``layout_info`` took from the tokenizer (``info``; images:
    ``latent`` = (codebook dimension, latent grid side); vectors: ``levels``)."""

    tokens: dict[str, int]
    vocab: dict[str, tuple[int, ...]]
    info: dict[str, dict] = field(default_factory=dict)

    @property
    def image_latent(self) -> tuple[int, int] | None:
        """(channels, side) of the image-token latents, if there is an image."""
        return self.info.get("image", {}).get("latent")


class TokenEncoder(nn.Module):
    """One encoder per modality, in the fixed modality order, built by its registry record
    (``Modality.encoder``, :mod:`simulus.modalities`), registered as the attribute named
    after its kind (``encoder.image``, ``encoder.categorical``, ...); their features are
    concatenated. ``vector_levels`` (older callers) stands for the vector info's ``levels``."""

    def __init__(self, layout: ObsLayout, cfg: ControllerConfig, vector_levels: torch.Tensor | None = None):
        super().__init__()
        self.layout = layout
        info = dict(layout.info)
        if vector_levels is not None:
            info["vector"] = {**info.get("vector", {}), "levels": vector_levels}
        self.kinds = tuple(kind for kind in modality_order() if kind in layout.tokens)
        width = 0
        for kind in self.kinds:
            module, features = get_modality(kind).encoder(layout.tokens[kind], tuple(layout.vocab[kind]),
                                                          info.get(kind, {}), cfg)
            self.add_module(kind, module)
            width += features
        self.out_features = width

    def forward(self, tokens: dict[str, torch.Tensor], codebook: torch.Tensor | None = None) -> torch.Tensor:
        """tokens (B, ...) per kind -> (B, features)."""
        return torch.cat([getattr(self, kind)(tokens[kind], codebook) for kind in self.kinds], -1)


class RecurrentCore(nn.Module):
    """Encoders -> fuser MLP -> LSTM, with the action fed back as its own step."""

    def __init__(self, layout: ObsLayout, action: ActionSpec, cfg: ControllerConfig, vector_levels):
        super().__init__()
        self.encoder = TokenEncoder(layout, cfg, vector_levels)
        layers, width = [], self.encoder.out_features
        for h in cfg.fuser:
            layers += [nn.Linear(width, h), nn.SiLU()]
            width = h
        self.fuser = nn.Sequential(*layers)
        self.action_in = nn.Embedding(action.n, width) if action.kind == "discrete" else nn.Linear(action.n, width)
        self.lstm = nn.LSTMCell(width, cfg.lstm_dim)

    def observe(self, state, tokens, codebook=None):
        return self.lstm(self.fuser(self.encoder(tokens, codebook)), state)

    def feed_action(self, state, action):
        return self.lstm(self.action_in(action.long() if isinstance(self.action_in, nn.Embedding) else action.float()), state)


class ReturnScale(nn.Module):
    """Running ``P_hi - P_lo`` of lambda-returns: the mean over the last ``window``
    batches of each batch's percentile range. ``update`` takes the batch returns
    (gather them across ranks first under DDP)."""

    def __init__(self, window: int = 500, percentiles: tuple[float, float] = (2.5, 97.5)):
        super().__init__()
        self.percentiles = percentiles
        self.register_buffer("ranges", torch.zeros(window))
        self.register_buffer("count", torch.zeros((), dtype=torch.long))

    @torch.no_grad()
    def update(self, returns: torch.Tensor) -> torch.Tensor:
        flat = returns.detach().float().flatten()
        lo, hi = torch.quantile(flat, torch.tensor([p / 100 for p in self.percentiles], device=flat.device))
        # tensor arithmetic only: no value read back to the host (no device sync per step)
        self.ranges.index_copy_(0, (self.count % self.ranges.numel()).view(1), (hi - lo).view(1).to(self.ranges))
        self.count += 1
        return self.value

    @property
    def value(self) -> torch.Tensor:
        """Mean of the stored ranges (0 before the first): unfilled slots are zeros."""
        n = torch.clamp(self.count, max=self.ranges.numel())
        return self.ranges.sum() / n.clamp_min(1).to(self.ranges)


@dataclass
class ControllerState:
    cores: list[tuple[torch.Tensor, torch.Tensor]]  # (h, c) per recurrent core

    def select(self, rows) -> "ControllerState":
        """The state of the given batch rows only."""
        return ControllerState([(h[rows], c[rows]) for h, c in self.cores])

    def masked(self, keep: torch.Tensor) -> "ControllerState":
        k = keep.float().unsqueeze(-1)
        return ControllerState([(h * k, c * k) for h, c in self.cores])


class Controller(nn.Module):
    def __init__(self, layout: ObsLayout, action: ActionSpec, cfg: ControllerConfig | None = None,
                 vector_levels: torch.Tensor | None = None):
        super().__init__()
        cfg = cfg or ControllerConfig()
        self.cfg = cfg
        self.action_spec = action
        self.continuous = action.kind == "continuous"
        self.actor_core = RecurrentCore(layout, action, cfg, vector_levels)
        self.critic_core = None if cfg.shared_backbone else RecurrentCore(layout, action, cfg, vector_levels)
        n_logits = action.n * cfg.continuous_levels if self.continuous else action.n
        self.actor = nn.Linear(cfg.lstm_dim, n_logits)
        self.value_fn = make_regression(cfg.critic)
        self.critic = nn.Linear(cfg.lstm_dim, self.value_fn.out_features)
        self.return_scale = ReturnScale(cfg.return_scale_window, cfg.return_percentiles)
        self.register_buffer("action_grid", torch.linspace(-1, 1, cfg.continuous_levels), persistent=False)

    @property
    def cores(self) -> list[RecurrentCore]:
        return [self.actor_core] + ([] if self.critic_core is None else [self.critic_core])

    def initial_state(self, batch: int, device=None) -> ControllerState:
        z = lambda: torch.zeros(batch, self.cfg.lstm_dim, device=device)
        return ControllerState([(z(), z()) for _ in self.cores])

    def observe(self, state: ControllerState, tokens, codebook=None) -> ControllerState:
        return ControllerState([core.observe(s, tokens, codebook) for core, s in zip(self.cores, state.cores)])

    def feed_action(self, state: ControllerState, action: torch.Tensor) -> ControllerState:
        return ControllerState([core.feed_action(s, action) for core, s in zip(self.cores, state.cores)])

    def policy_logits(self, state: ControllerState) -> torch.Tensor:
        logits = self.actor(state.cores[0][0])
        return logits.unflatten(-1, (self.action_spec.n, -1)) if self.continuous else logits

    def value_logits(self, state: ControllerState) -> torch.Tensor:
        return self.critic(state.cores[-1][0])

    def value(self, state: ControllerState) -> torch.Tensor:
        return self.value_fn.predict(self.value_logits(state))

    def distribution(self, logits: torch.Tensor, temperature: float = 1.0) -> torch.distributions.Categorical:
        # validate_args=False: the checks read values back to the host (a device sync each call)
        return torch.distributions.Categorical(logits=logits.float() / temperature, validate_args=False)

    def sample(self, logits: torch.Tensor, temperature: float = 1.0) -> torch.Tensor:
        """Action indices drawn from :meth:`distribution` (per dimension for continuous
        actions), by inverse transform (:func:`sample_categorical`: no per-category draws,
        no checks read back)."""
        return sample_categorical(logits, temperature)

    def index_to_action(self, index: torch.Tensor) -> torch.Tensor:
        """Sampled index (discrete action, or per-dimension level) -> env action."""
        return self.action_grid[index] if self.continuous else index

    def log_prob_entropy(self, logits, index):
        dist = self.distribution(logits)
        lp, ent = dist.log_prob(index), dist.entropy()
        if self.continuous:  # independent dimensions
            lp, ent = lp.sum(-1), ent.sum(-1)
        return lp, ent

    def loss(self, logits: torch.Tensor, actions: torch.Tensor, value_logits: torch.Tensor, rewards: torch.Tensor,
             dones: torch.Tensor, critic_only: bool = False, gather=None) -> StepOutput:
        """Actor-critic loss over an imagined rollout.

        logits: (B, H, ...) policy logits at o_0..o_(H-1); actions: (B, H, ...) sampled
        indices; value_logits: (B, H + 1, bins) at o_0..o_H; rewards, dones: (B, H).
        """
        values = self.value_fn.predict(value_logits).detach()
        returns = lambda_returns(rewards, values, dones, self.cfg.gamma, self.cfg.lam)  # (B, H)
        alive = alive_mask(dones)
        weight_sum = alive.sum().clamp_min(1.0)
        critic_loss = (self.value_fn.loss(value_logits[:, :-1], returns) * alive).sum() / weight_sum
        scale = torch.clamp(self.return_scale.update(returns if gather is None else gather(returns)), min=1.0)
        logp, entropy = self.log_prob_entropy(logits, actions)
        advantage = ((returns - values[:, :-1]) / scale).detach()
        policy_loss = -(logp * advantage * alive).sum() / weight_sum
        entropy_mean = (entropy * alive).sum() / weight_sum
        actor_loss = policy_loss - self.cfg.entropy_weight * entropy_mean
        loss = critic_loss if critic_only else critic_loss + actor_loss
        logs = {"critic_loss": critic_loss.detach(), "policy_loss": policy_loss.detach(), "entropy": entropy_mean.detach(),
                "return_scale": scale.detach(), "lambda_return": returns.mean().detach(), "value": values.mean()}
        return StepOutput(loss, logs)
