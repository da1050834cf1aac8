"""The world model: multi-modal embedding, RetNet + POP backbone, observation,
reward and termination heads, and the ensemble whose disagreement is the
intrinsic reward (SPEC 3, 3b, 4).

Alignment inside a training segment of ``T`` blocks (0-based, block ``t`` =
observation ``o_t`` then action ``a_t``): POP call ``j`` (``j = 1..T``) runs on
the state after blocks ``0..j-1``. It predicts ``o_j`` (for ``j < T``; the
observation loss skips ``j < context``, so the heads run on calls context..T-1 only)
and, from its LAST output, the reward ``r_(j-1)`` and termination ``d_(j-1)`` that
followed action ``a_(j-1)``. Reward and termination use the same latent. Call 0
(the state before the segment) would predict only ``o_0``, a context block, and is
not run.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import torch
import torch.nn.functional as F
from torch import nn

from ..modalities import get_modality
from .hl_gauss import HLGaussConfig, make_regression
from .outputs import StepOutput
from .retnet import RetNet, RetNetConfig
from .sampling import sample_categorical


@dataclass
class WorldModelConfig:
    """The RetNet world model with parallel observation prediction (SPEC 3, 4)."""

    retnet: RetNetConfig = field(default_factory=RetNetConfig)
    """The RetNet backbone (Atari: 10 layers, 4 heads, d_model 256)."""
    ensemble_size: int = 4
    """Observation heads of the ensemble whose disagreement is the intrinsic reward (SPEC 4: 4)."""
    reward: HLGaussConfig = field(default_factory=HLGaussConfig)
    """The reward head: HL-Gauss classification (SPEC 6: 128 bins on [-15, 15])."""
    context: int = 2
    """Real blocks the model is primed with before imagination; the observation
    loss skips the first ``context`` blocks of a training segment (SPEC 1: 2, DMC 1)."""
    segment_blocks: int = 10
    """Length of a training segment, in blocks (SPEC 1: Atari 10)."""


@dataclass
class TokenLayout:
    """What the world model needs to know about the tokens of one block."""

    obs_tokens: dict[str, int]  # kind -> tokens per observation, in embedding order
    obs_vocab: dict[str, tuple[int, ...]]  # kind -> vocab size per channel
    action_tokens: int
    action_vocab: int
    # kind -> (tokens, vocab) bool mask of the values a token may take (categoricals)
    valid_values: dict[str, torch.Tensor] = field(default_factory=dict)

    @property
    def tokens_per_obs(self) -> int:
        return sum(self.obs_tokens.values())

    @property
    def tokens_per_block(self) -> int:
        return self.tokens_per_obs + self.action_tokens


def _mlp_head(d: int, hidden: int, out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(d, hidden), nn.LayerNorm(hidden), nn.SiLU(), nn.Linear(hidden, out))


class _TokenLogits(nn.Module):
    """What every observation head does with its logits: values a token may not take
    (``layout.valid_values``) masked out, and a multichannel kind's logits split per channel."""

    def __init__(self, layout: TokenLayout):
        super().__init__()
        self.layout = layout
        for kind, mask in layout.valid_values.items():
            self.register_buffer(f"valid_{kind}", mask, persistent=False)

    def _channels(self, kind: str, logits: torch.Tensor) -> list[torch.Tensor]:
        """(..., tokens, sum of vocabs) -> list (one per channel) of (..., tokens, vocab)."""
        if kind in self.layout.valid_values:
            logits = logits.masked_fill(~getattr(self, f"valid_{kind}"), -1e9)
        return list(logits.split(list(self.layout.obs_vocab[kind]), -1))


class ObservationHeads(_TokenLogits):
    """One MLP head per modality on the POP outputs (grid: one per channel)."""

    def __init__(self, layout: TokenLayout, d: int):
        super().__init__(layout)
        self.heads = nn.ModuleDict(
            {kind: _mlp_head(d, 2 * d, sum(layout.obs_vocab[kind])) for kind in layout.obs_tokens}
        )

    def forward(self, pop: torch.Tensor) -> dict[str, list[torch.Tensor]]:
        """pop: (..., K_obs, d) -> kind -> list (one per channel) of logits (..., tokens, vocab)."""
        out, start = {}, 0
        for kind, n in self.layout.obs_tokens.items():
            out[kind] = self._channels(kind, self.heads[kind](pop[..., start:start + n, :]))
            start += n
        return out


class EnsembleHeads(_TokenLogits):
    """The ensemble's ``E`` observation heads (each the same MLP per modality as
    :class:`ObservationHeads`), with the members' weights stacked so that one batched
    product per layer runs every member: no Python loop over members (issue 13).

    :meth:`forward` takes each member's own rows, (P, R, ..., K_obs, d) for the members
    ``members`` (all E when None); :meth:`shared` runs every member on the same input.
    Parameters are initialised as E separate :class:`ObservationHeads` would be (same draws,
    same order); checkpoints written with per-member heads (``ensemble.<m>.heads.<kind>.<i>``)
    load into the stacked layout."""

    def __init__(self, layout: TokenLayout, d: int, members: int):
        super().__init__(layout)
        self.members = members
        heads = [ObservationHeads(layout, d) for _ in range(members)]
        self.weights = nn.ModuleDict()
        for kind in layout.obs_tokens:
            per_member = [h.heads[kind] for h in heads]  # Linear, LayerNorm, SiLU, Linear

            def stacked(get):
                return nn.Parameter(torch.stack([get(m).detach() for m in per_member]))

            params = nn.ParameterDict({
                "w1": stacked(lambda m: m[0].weight.t()), "b1": stacked(lambda m: m[0].bias[None]),  # (E, d, h), (E, 1, h)
                "ln_w": stacked(lambda m: m[1].weight[None]), "ln_b": stacked(lambda m: m[1].bias[None]),
                "w2": stacked(lambda m: m[3].weight.t()), "b2": stacked(lambda m: m[3].bias[None]),  # (E, h, V), (E, 1, V)
            })
            # the linear layers' weights: weight decay applies to them as to any nn.Linear's
            # (optim.param_groups with decay_matrices_only), not to biases and norms
            params.weight_matrices = ("w1", "w2")
            self.weights[kind] = params
        self._register_load_state_dict_pre_hook(self._from_per_member_heads)

    def __len__(self) -> int:
        return self.members

    def _mlp(self, kind: str, x: torch.Tensor, members: torch.Tensor | None, shared: bool) -> torch.Tensor:
        """x: (P, M, d), or (M, d) when ``shared`` -> (P, M, V)."""
        w = self.weights[kind]
        params = [w[n] if members is None else w[n].index_select(0, members) for n in ("w1", "b1", "ln_w", "ln_b", "w2", "b2")]
        w1, b1, ln_w, ln_b, w2, b2 = params
        if shared:
            x = x.expand(w1.shape[0], *x.shape)
        h = torch.baddbmm(b1, x, w1)
        h = F.silu(F.layer_norm(h, h.shape[-1:]) * ln_w + ln_b)
        return torch.baddbmm(b2, h, w2)

    def _heads(self, pop: torch.Tensor, members: torch.Tensor | None, shared: bool) -> dict[str, list[torch.Tensor]]:
        lead = pop.shape[:-2] if shared else pop.shape[1:-2]
        n_out = self.members if members is None else members.numel()
        out, start = {}, 0
        for kind, n in self.layout.obs_tokens.items():
            x = pop[..., start:start + n, :]
            start += n
            x = x.reshape(-1, x.shape[-1]) if shared else x.reshape(x.shape[0], -1, x.shape[-1])
            out[kind] = self._channels(kind, self._mlp(kind, x, members, shared).view(n_out, *lead, n, -1))
        return out

    def forward(self, pop: torch.Tensor, members: torch.Tensor | None = None) -> dict[str, list[torch.Tensor]]:
        """pop: (P, R, ..., K_obs, d), member ``members[p]``'s own rows (``members`` None:
        P = E, in member order) -> kind -> list (per channel) of logits (P, R, ..., tokens, vocab)."""
        return self._heads(pop, members, shared=False)

    def shared(self, pop: torch.Tensor) -> dict[str, list[torch.Tensor]]:
        """Every member on the same input: pop (..., K_obs, d) -> logits (E, ..., tokens, vocab)."""
        return self._heads(pop, None, shared=True)

    # the per-member layout's parameter of each stacked one, and whether it was transposed
    LEGACY = {"w1": ("0.weight", True), "b1": ("0.bias", False), "ln_w": ("1.weight", False),
              "ln_b": ("1.bias", False), "w2": ("3.weight", True), "b2": ("3.bias", False)}

    def legacy_names(self) -> list[str]:
        """The per-member layout's parameter names (``<m>.heads.<kind>.<layer>.<weight|bias>``),
        in the order its modules listed them."""
        return [f"{m}.heads.{kind}.{suffix}" for m in range(self.members) for kind in self.layout.obs_tokens
                for suffix, _ in self.LEGACY.values()]  # LEGACY lists them in that order

    @classmethod
    def stack_legacy(cls, name: str, per_member: list[torch.Tensor]) -> torch.Tensor:
        """The stacked parameter ``name`` (or a tensor shaped like it: an AdamW moment) from the
        members' tensors of its per-member layout."""
        transpose = cls.LEGACY[name][1]
        return torch.stack([t.t() if transpose else t[None] for t in per_member])

    def _from_per_member_heads(self, state_dict, prefix, *args):
        old = f"{prefix}0.heads."
        if not any(k.startswith(old) for k in state_dict):
            return
        for kind in self.layout.obs_tokens:
            for name, (suffix, _) in self.LEGACY.items():
                keys = [f"{prefix}{m}.heads.{kind}.{suffix}" for m in range(self.members)]
                if not all(k in state_dict for k in keys):
                    continue
                state_dict[f"{prefix}weights.{kind}.{name}"] = self.stack_legacy(name, [state_dict.pop(k) for k in keys])


def observation_ce(logits: dict[str, list[torch.Tensor]], targets: dict[str, torch.Tensor]) -> torch.Tensor:
    """Cross-entropy per observation token (multichannel kinds, grid: summed over
    channels), averaged over the observation's tokens: (...) with the leading shape
    of the targets."""
    total, count = 0.0, 0
    for kind, channels in logits.items():
        tgt = targets[kind]
        if not get_modality(kind).multichannel:  # one channel: (..., tokens)
            tgt = tgt.unsqueeze(-1)
        ce = sum(
            F.cross_entropy(lg.flatten(0, -2).float(), tgt[..., c].flatten(), reduction="none").view(tgt.shape[:-1])
            for c, lg in enumerate(channels)
        )
        total = total + ce.sum(-1)
        count += ce.shape[-1]
    return total / count


def ensemble_jsd(member_logits: dict[str, list[torch.Tensor]]) -> torch.Tensor:
    """Jensen-Shannon divergence ``H(mean p_i) - mean H(p_i)`` of the members'
    next-token distributions: ``member_logits`` kind -> list (one per channel) of the
    members' logits stacked first, (E, ..., tokens, vocab) (:class:`EnsembleHeads`).
    Averaged over each modality's tokens (summed over a grid's channels) and summed over
    modalities: (...) leading shape."""
    total = 0.0
    for channels in member_logits.values():
        per_token = 0.0
        for lg in channels:
            logp = lg.float().log_softmax(-1)  # (E, ..., tok, V)
            p = logp.exp()
            mean_p = p.mean(0)
            h_mean = -(mean_p * mean_p.clamp_min(1e-12).log()).sum(-1)
            mean_h = -(p * logp).sum(-1).mean(0)
            per_token = per_token + (h_mean - mean_h).clamp_min(0)
        total = total + per_token.mean(-1)
    return total


def sample_tokens(logits: dict[str, list[torch.Tensor]], temperature: float = 1.0) -> dict[str, torch.Tensor]:
    """Tokens drawn from the heads' logits: (..., tokens), multichannel kinds (grid) (..., tokens, C)."""
    out = {}
    for kind, channels in logits.items():
        samples = [sample_categorical(lg, temperature) for lg in channels]
        out[kind] = torch.stack(samples, -1) if get_modality(kind).multichannel else samples[0]
    return out


class MultiModalEmbedding(nn.Module):
    """One embedding per modality, built by its registry record (``Modality.embedding``,
    :mod:`simulus.modalities`: image tokens use the tokenizer's codebook, passed at call
    time; a grid cell is the mean of its channels' embeddings); then the action tokens."""

    def __init__(self, layout: TokenLayout, d: int):
        super().__init__()
        self.layout = layout
        self.d = d
        self.tables = nn.ModuleDict()
        for kind, vocab in layout.obs_vocab.items():
            self.tables[kind] = get_modality(kind).embedding(tuple(vocab), d)
        self.action = nn.Embedding(layout.action_vocab, d)

    def embed_obs(self, tokens: dict[str, torch.Tensor], codebook: torch.Tensor | None = None) -> torch.Tensor:
        return torch.cat([self.tables[kind](tokens[kind], codebook) for kind in self.layout.obs_tokens], -2)

    def forward(self, obs_tokens, action_tokens, codebook=None) -> torch.Tensor:
        """(B, T, ...) tokens -> (B, T * K, d) block-interleaved embeddings."""
        x = torch.cat([self.embed_obs(obs_tokens, codebook), self.action(action_tokens)], -2)
        return x.flatten(1, 2)


class WorldModel(nn.Module):
    def __init__(self, layout: TokenLayout, cfg: WorldModelConfig | None = None):
        super().__init__()
        cfg = cfg or WorldModelConfig()
        self.cfg = cfg
        self.layout = layout
        d = cfg.retnet.d_model
        self.embedding = MultiModalEmbedding(layout, d)
        self.backbone = RetNet(cfg.retnet, layout.tokens_per_block, layout.tokens_per_obs)
        self.obs_heads = ObservationHeads(layout, d)
        self.regression = make_regression(cfg.reward)
        self.reward_head = nn.Sequential(nn.Linear(d, 2 * d), nn.SiLU(), nn.Linear(2 * d, self.regression.out_features))
        self.termination_head = _mlp_head(d, d, 2)
        self.ensemble = EnsembleHeads(layout, d, cfg.ensemble_size)

    # ------------------------------------------------------------------ training
    def forward(self, obs_tokens: dict[str, torch.Tensor], action_tokens: torch.Tensor, rewards: torch.Tensor,
                terminated: torch.Tensor, mask: torch.Tensor, codebook: torch.Tensor | None = None, *,
                members: list[tuple[int, int, int]] | None = None,
                totals: tuple[torch.Tensor, torch.Tensor] | None = None) -> StepOutput:
        """Losses on a batch of segments: tokens (B, T, ...), rewards/terminated/mask (B, T).

        ``members`` and ``totals`` make this one micro-batch of a larger batch
        (:meth:`accumulate`): ensemble member ``m`` trains on rows ``start:stop`` of it for
        each ``(m, start, stop)``, and the masked means divide by the whole batch's
        ``(observation weight, step weight)``."""
        b, T = mask.shape
        ctx = self.cfg.context
        x = self.embedding(obs_tokens, action_tokens, codebook)
        # POP calls 1..T only: call 0 would predict o_0, which is context (ctx >= 1), and reads
        # no reward. Index i of ``pop`` is call i + 1.
        pop = self.backbone(x, pop="blocks", hidden=False, pop_from=1).pop  # (B, T, K_obs, d)
        mask = mask.float()

        # Observations o_ctx..o_(T-1) from POP calls ctx..T-1: the heads run on the blocks the
        # loss counts, not on the context blocks.
        obs_mask = mask[:, ctx:]
        targets = {k: v[:, ctx:] for k, v in obs_tokens.items()}
        obs_ce = observation_ce(self.obs_heads(pop[:, ctx - 1:T - 1]), targets)  # (B, T - ctx)

        # Reward and termination of block t from the last output of POP call t + 1.
        latent = pop[:, :, -1].contiguous()  # (B, T, d), copied once for both heads
        reward_logits = self.reward_head(latent)
        reward_loss = self.regression.loss(reward_logits, rewards)
        term_logits = self.termination_head(latent).float()
        term_loss = F.cross_entropy(term_logits.flatten(0, 1), terminated.long().flatten(), reduction="none").view(b, T)

        # Ensemble on stop-gradient features; member m trains on its own share of the batch.
        feats = pop[:, ctx - 1:T - 1].detach()
        ens_ce = self._ensemble_ce(feats, targets, members)
        obs_total, step_total = (None, None) if totals is None else totals

        def masked_mean(v, w, total=None):
            return (v * w).sum() / (w.sum().clamp_min(1.0) if total is None else total)

        obs_loss = masked_mean(obs_ce, obs_mask, obs_total)
        rew_loss = masked_mean(reward_loss, mask, step_total)
        ter_loss = masked_mean(term_loss, mask, step_total)
        ens_loss = masked_mean(ens_ce, obs_mask, obs_total)
        per_sample = (obs_ce * obs_mask).sum(1) / obs_mask.sum(1).clamp_min(1) + (reward_loss * mask).sum(1) / mask.sum(1).clamp_min(1)
        with torch.no_grad():
            reward_pred = self.regression.predict(reward_logits.detach())
            term_acc = masked_mean((term_logits.argmax(-1) == terminated.long()).float(), mask, step_total)
            reward_mae = masked_mean((reward_pred - rewards.float()).abs(), mask, step_total)
        logs = {"obs_loss": obs_loss, "reward_loss": rew_loss, "termination_loss": ter_loss,
                "ensemble_loss": ens_loss, "termination_acc": term_acc, "reward_mae": reward_mae}
        # per-sample loss (obs CE + reward loss): the replay priorities (SPEC 5)
        return StepOutput(obs_loss + rew_loss + ter_loss + ens_loss, logs, per_sample.detach())

    def _ensemble_ce(self, feats: torch.Tensor, obs_tokens: dict[str, torch.Tensor],
                     members: list[tuple[int, int, int]] | None) -> torch.Tensor:
        """Each member's observation CE on its own rows of ``feats`` (B, T, K_obs, d), in one
        batched pass: (B, T), every row's CE from the member that owns it. ``members``: see
        :meth:`forward` (None: row i belongs to member perm[i] % E for a random permutation perm:
        member m owns the rows where perm takes the values m, m + E, ...: argsort(perm)[m::E], a
        size known without reading the permutation back: no nonzero, no device sync)."""
        b = feats.shape[0]
        device = feats.device
        n_members = len(self.ensemble)
        if members is None:
            where = torch.argsort(torch.randperm(b, device=device))
            per = -(-b // n_members)  # rows per member, the last ones padded with valid 0
            pad = per * n_members - b
            padded = where.repeat(-(-(b + pad) // b))[: b + pad] if pad else where  # pad with real rows
            rows = padded.view(per, n_members).t()  # (E, per): member m's rows where[m::E]
            valid = (torch.arange(per * n_members, device=device) < b).view(per, n_members).t()
            ids = None
        else:  # a micro-batch whose rows come grouped by member: (m, start, stop)
            per = max(stop - start for _, start, stop in members)
            index = [list(range(start, stop)) + [start] * (per - (stop - start)) for _, start, stop in members]
            mask = [[1] * (stop - start) + [0] * (per - (stop - start)) for _, start, stop in members]
            rows = torch.tensor(index, device=device)
            valid = torch.tensor(mask, device=device, dtype=torch.bool)
            ids = torch.tensor([m for m, _, _ in members], device=device)
        logits = self.ensemble(feats[rows], ids)  # (P, per, T, ...)
        ce = observation_ce(logits, {k: v[rows] for k, v in obs_tokens.items()})  # (P, per, T)
        ce = ce * valid[..., None]
        return torch.zeros(b, ce.shape[-1], device=device, dtype=ce.dtype).index_put_(
            (rows.flatten(),), ce.flatten(0, 1), accumulate=True)

    def accumulate(self, obs_tokens: dict[str, torch.Tensor], action_tokens: torch.Tensor, rewards: torch.Tensor,
                   terminated: torch.Tensor, mask: torch.Tensor, codebook: torch.Tensor | None, micro_batch: int,
                   backward: Callable[[torch.Tensor], None]) -> StepOutput:
        """:meth:`forward` on a batch in micro-batches of ``micro_batch`` segments, calling
        ``backward`` on each micro-batch's loss as it goes (gradient accumulation): only one
        micro-batch's activations are alive at a time. The gradients, the loss, the logs
        and the per-sample losses are the whole batch's, up to float rounding (with dropout,
        another draw of the dropout masks), and the ensemble members get the same rows.

        Returns the (detached) loss and logs summed over the micro-batches."""
        b = mask.shape[0]
        n_members = len(self.ensemble)
        # the rows of member m as forward() draws them (the same random draw), grouped by member
        where = torch.argsort(torch.randperm(b, device=mask.device))
        order = torch.cat([where[m::n_members] for m in range(n_members)])
        sizes = [len(range(m, b, n_members)) for m in range(n_members)]
        starts = [sum(sizes[:m]) for m in range(n_members)]
        weights = mask.float()
        totals = (weights[:, self.cfg.context:].sum().clamp_min(1.0), weights.sum().clamp_min(1.0))
        loss = torch.zeros((), device=mask.device)
        logs: dict[str, torch.Tensor] = {}
        per_sample = torch.zeros(b, device=mask.device)
        for lo in range(0, b, micro_batch):
            hi = min(lo + micro_batch, b)
            rows = order[lo:hi]
            members = [(m, max(s, lo) - lo, min(s + n, hi) - lo) for m, (s, n) in enumerate(zip(starts, sizes))
                       if max(s, lo) < min(s + n, hi)]
            out = self({k: v[rows] for k, v in obs_tokens.items()}, action_tokens[rows], rewards[rows],
                       terminated[rows], mask[rows], codebook, members=members, totals=totals)
            backward(out.loss)
            loss = loss + out.loss.detach()
            for k, v in out.logs.items():
                logs[k] = logs.get(k, 0.0) + v.detach()
            per_sample = per_sample.index_copy(0, rows, out.per_sample_loss)
        return StepOutput(loss, logs, per_sample)

    # --------------------------------------------------------------- predictions
    def readout(self, latent: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(predicted reward, termination probability) from POP output latents (..., d): the
        last output of the POP call after a block reads that block's reward and termination
        (SPEC 3)."""
        reward = self.regression.predict(self.reward_head(latent))
        done_prob = self.termination_head(latent).float().softmax(-1)[..., 1]
        return reward, done_prob

    @torch.no_grad()
    def predict_blocks(self, obs_tokens: dict[str, torch.Tensor], action_tokens: torch.Tensor,
                       codebook: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Teacher-forced (predicted reward, termination probability) of every block of real
        segments (tokens (B, T, ...)), each (B, T), as training reads them (:meth:`forward`)."""
        pop = self.backbone(self.embedding(obs_tokens, action_tokens, codebook), pop="blocks", hidden=False,
                            pop_from=1).pop
        return self.readout(pop[:, :, -1])

    # --------------------------------------------------------------- imagination
    @torch.no_grad()
    def observe(self, state: "WorldModelState | None", obs_tokens, action_tokens, codebook=None) -> "WorldModelState":
        """Feed real blocks (B, C, ...) without predicting (``state`` None: from the start)."""
        x = self.embedding(obs_tokens, action_tokens, codebook)
        retention, start = (None, 0) if state is None else (state.retention, state.position)
        out = self.backbone(x, retention, start=start, pop="none", hidden=False)
        return WorldModelState(out.states, start + x.shape[1])

    @torch.no_grad()
    def step(self, state: "WorldModelState | None", obs_tokens, action_tokens, codebook=None,
             temperature: float = 1.0) -> "WorldModelStep":
        """One imagination step: feed the block (o_t, a_t) (tokens (B, ...)), then one
        POP call predicts o_(t+1) (sampled), r_t, d_t and the ensemble disagreement."""
        x = self.embedding({k: v[:, None] for k, v in obs_tokens.items()}, action_tokens[:, None], codebook)
        retention, start = (None, 0) if state is None else (state.retention, state.position)
        out = self.backbone(x, retention, start=start, pop="last", hidden=False)
        pop = out.pop[:, 0]  # (B, K_obs, d)
        next_tokens = sample_tokens(self.obs_heads(pop), temperature)
        reward, done_prob = self.readout(pop[:, -1])
        jsd = ensemble_jsd(self.ensemble.shared(pop))
        return WorldModelStep(WorldModelState(out.states, start + x.shape[1]), next_tokens, reward, done_prob, jsd)


@dataclass
class WorldModelState:
    """Where an imagined (or primed) sequence stands: the retention states and the
    number of tokens fed so far."""

    retention: list
    position: int


@dataclass
class WorldModelStep:
    """What one imagination step predicts, and the state after it."""

    state: WorldModelState
    obs_tokens: dict[str, torch.Tensor]  # sampled o_(t+1), (B, ...) per kind
    reward: torch.Tensor  # (B,) predicted r_t
    done_prob: torch.Tensor  # (B,) P(d_t)
    jsd: torch.Tensor  # (B,) ensemble disagreement about o_(t+1): the intrinsic reward
