"""RetNet with parallel observation prediction (POP), SPEC 3 / 3a.

Notation: a sequence is made of blocks of ``K`` tokens (one observation and the
action that followed it); the first ``K_obs`` tokens of a block are the
observation. Every head ``h`` of a layer has a decay ``eta_h`` and a recurrent
state ``S`` (``d_head x d_head``).

Three equivalent forms are implemented:

* :func:`retention_recurrent` - one token at a time, ``S_n = eta S_(n-1) + k_n^T v_n``,
  ``o_n = q_n S_n``. The reference the others are tested against.
* :func:`retention_chunkwise` - chunks of ``L`` tokens (any ``L``, not only
  multiples of ``K``): in-chunk masked retention plus the cross-chunk term from the
  state carried in; all chunk states come from one lower-triangular matrix
  product over chunks, with no Python loop.
* :func:`block_states` - the state at the end of every block, needed by POP, from
  the same algebra at block granularity.

POP runs ``K_obs`` learned prediction tokens on every block state ``S_t`` in one
batched call per layer: they see ``S_t`` and each other (causally), sit at the
rotary positions that the real next-observation tokens occupy, and never update
the state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F
import torch.utils.checkpoint
from torch import nn


@dataclass
class RetNetConfig:
    """The multi-scale retention backbone of the world model (SPEC 3)."""

    d_model: int = 256
    """Width of the token embeddings and hidden states (Atari 256, DMC 192, Craftax 256)."""
    num_layers: int = 10
    """Retention layers (Atari 10, DMC 10, Craftax 5)."""
    num_heads: int = 4
    """Retention heads per layer, each with its own decay (Atari 4, DMC 3, Craftax 4)."""
    ffn_mult: int = 4
    """Hidden width of the feed-forward block, in multiples of d_model (SPEC 3: 4)."""
    dropout: float = 0.1
    """Dropout probability in every layer (SPEC 1: 0.1)."""
    decay_blocks: tuple[float, float] = (4.0, 16.0)
    """Retention memory of the fastest and slowest head, in blocks (SPEC 3: Atari [4, 16], DMC [2, 2],
    Craftax [8, 40])."""
    chunk_blocks: int = 1
    """Training-time chunk length in blocks; the result does not depend on it (the
    tests prove every chunk length equal to the recurrence). The reference used
    5; 1 is about 10% faster and smaller here (benchmarks/wm_step.py)."""
    activation_checkpointing: bool = False
    """Recompute each layer in the backward pass instead of storing its
    activations: about a third more compute for a fraction of the memory."""


def retention_decays(tokens_per_block: int, decay_blocks: tuple[float, float], num_heads: int) -> torch.Tensor:
    """``eta_h = 1 - 2^(-linspace(log2(K eta_min), log2(K eta_max), H))`` (float64)."""
    lo, hi = decay_blocks
    if lo <= 0 or hi < lo:
        raise ValueError(f"decay range in blocks must satisfy 0 < min <= max, got {decay_blocks}")
    exps = torch.linspace(math.log2(tokens_per_block * lo), math.log2(tokens_per_block * hi), num_heads, dtype=torch.float64)
    return 1.0 - torch.pow(2.0, -exps)


# ----------------------------------------------------------------------------- rotary


def rotary_tables(positions: torch.Tensor, head_dim: int, dtype: torch.dtype, base: float = 10000.0):
    """Tables of RetNet's "theta shift" (xPos without its scale) at integer ``positions``
    (any shape): ``cos`` and the pair-signed ``sin`` (``-sin`` at even, ``+sin`` at odd
    indices, what :func:`rotate` multiplies the swapped pairs by), (*positions.shape,
    head_dim) each. Computed once per forward pass and shared by every layer."""
    if head_dim % 2:
        raise ValueError(f"head dimension must be even for rotary positions, got {head_dim}")
    angle = 1.0 / base ** torch.linspace(0, 1, head_dim // 2, dtype=torch.float64, device=positions.device)
    phase = positions.to(torch.float64).unsqueeze(-1) * angle.repeat_interleave(2)
    sign = torch.tensor([-1.0, 1.0], dtype=torch.float64, device=positions.device).repeat(head_dim // 2)
    return phase.cos().to(dtype), (phase.sin() * sign).to(dtype)


class RotaryCache:
    """:func:`rotary_tables` for positions ``0 .. size - 1``, made once and kept across
    forward passes (an imagination step is a forward pass: without the cache every step
    rebuilds its tables from float64 trigonometry). A range of positions is a slice of
    the table, other positions an index into it; the table doubles when a position
    passes its end. Entries are the same values :func:`rotary_tables` makes."""

    def __init__(self, head_dim: int):
        self.head_dim = head_dim
        self._tables: dict[tuple, tuple[torch.Tensor, torch.Tensor]] = {}

    def _table(self, end: int, dtype: torch.dtype, device: torch.device):
        key = (dtype, device)
        table = self._tables.get(key)
        if table is None or table[0].shape[0] < end:
            size = max(1024, 1 << max(0, end - 1).bit_length())
            with torch.inference_mode(False), torch.no_grad():  # usable by training afterwards
                table = self._tables[key] = rotary_tables(torch.arange(size, device=device), self.head_dim, dtype)
        return table

    def range(self, start: int, stop: int, dtype: torch.dtype, device: torch.device):
        """Tables of positions ``start .. stop - 1``: (stop - start, head_dim) each."""
        cos, signed_sin = self._table(stop, dtype, device)
        return cos[start:stop], signed_sin[start:stop]

    def at(self, positions: torch.Tensor, end: int, dtype: torch.dtype):
        """Tables of ``positions`` (1-D, every entry below ``end``): (n, head_dim) each."""
        cos, signed_sin = self._table(end, dtype, positions.device)
        return cos[positions], signed_sin[positions]


def _swap_pairs(x: torch.Tensor) -> torch.Tensor:
    """``(x_0, x_1, x_2, x_3, ...) -> (x_1, x_0, x_3, x_2, ...)`` over the last dimension
    (two strided views and one stack: on a CPU 3-6x faster than ``flip``)."""
    pairs = x.unflatten(-1, (-1, 2))
    return torch.stack((pairs[..., 1], pairs[..., 0]), -1).flatten(-2)


class _Rotate(torch.autograd.Function):
    """``x cos + swap(x) signed_sin``, and its backward in the same form:
    ``grad cos + swap(grad signed_sin)`` (the swap is its own inverse and transpose).
    Autograd's own backward of the swap would fill two zero tensors and add them."""

    @staticmethod
    def forward(x, cos, signed_sin):
        return x * cos + _swap_pairs(x) * signed_sin

    @staticmethod
    def setup_context(ctx, inputs, output):
        _, cos, signed_sin = inputs
        ctx.save_for_backward(cos, signed_sin)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad):
        cos, signed_sin = ctx.saved_tensors
        return grad * cos + _swap_pairs(grad * signed_sin), None, None


def rotate(x: torch.Tensor, cos: torch.Tensor, signed_sin: torch.Tensor) -> torch.Tensor:
    """Rotate consecutive pairs (x_2i, x_2i+1) of the last dimension by the tabled angles:
    ``(x_2i cos - x_2i+1 sin, x_2i+1 cos + x_2i sin)``, as ``x cos + swap(x) signed_sin``.
    The tables take no gradient (they are functions of positions only)."""
    if cos.requires_grad or signed_sin.requires_grad:
        raise ValueError("rotary tables must not require gradients: they are functions of positions")
    return _Rotate.apply(x, cos, signed_sin)


# ------------------------------------------------------------------ retention algebra


def _powers(log_eta: torch.Tensor, exponents: torch.Tensor) -> torch.Tensor:
    """``eta_h ** e`` for every head: (H, *exponents.shape); exponents >= 0 or masked."""
    return torch.exp(log_eta.view(-1, *([1] * exponents.dim())) * exponents)


def causal_decay_matrix(log_eta: torch.Tensor, length: int) -> torch.Tensor:
    """``D[h, i, j] = eta_h^(i - j)`` for ``j <= i``, else 0: (H, L, L)."""
    idx = torch.arange(length, device=log_eta.device)
    diff = (idx[:, None] - idx[None, :]).to(log_eta.dtype)
    d = _powers(log_eta, diff.clamp_min(0))
    return d * (diff >= 0)


class DecayTables:
    """Decay factors ``eta_h ** n``, made once and shared by every layer (all layers of a
    RetNet have the same decays) and by every forward pass (:class:`RetNet` keeps one
    across passes, remade when its decays move to another device): each table is built
    the first time a layer asks for it and memoised by its name, lengths and dtype. The
    retention functions make their own when given none."""

    MAX_TABLES = 256
    """A bound on the memo (a long-lived one, :class:`RetNet`'s, sees one set of shapes
    per kind of call): past it, the memo starts over."""

    def __init__(self, log_eta: torch.Tensor):
        self.log_eta = log_eta
        self._memo: dict[tuple, torch.Tensor] = {}

    def get(self, key: tuple, make) -> torch.Tensor:
        table = self._memo.get(key)
        if table is None:
            if len(self._memo) >= self.MAX_TABLES:
                self._memo.clear()
            # outside inference mode, so that a table made while evaluating can be saved
            # for a later training backward; tables are functions of the decays only
            with torch.inference_mode(False), torch.no_grad():
                table = self._memo[key] = make()
        return table

    def causal(self, length: int, dtype: torch.dtype) -> torch.Tensor:
        """:func:`causal_decay_matrix` (H, L, L)."""
        return self.get(("causal", length, dtype), lambda: causal_decay_matrix(self.log_eta, length).to(dtype))

    def rising(self, length: int, dtype: torch.dtype) -> torch.Tensor:
        """``xi[h, i] = eta_h^(i + 1)``, i < L: (H, L)."""
        return self.get(("rising", length, dtype), lambda: _powers(
            self.log_eta, torch.arange(1, length + 1, device=self.log_eta.device, dtype=self.log_eta.dtype)).to(dtype))

    def falling(self, length: int, dtype: torch.dtype) -> torch.Tensor:
        """``zeta[h, j] = eta_h^(L - 1 - j)``, j < L: (H, L)."""
        return self.get(("falling", length, dtype), lambda: _powers(
            self.log_eta, torch.arange(length - 1, -1, -1, device=self.log_eta.device, dtype=self.log_eta.dtype)).to(dtype))

    def shaped(self, name: str, length: int, dtype: torch.dtype, shape: tuple[int, ...]) -> torch.Tensor:
        """Table ``name`` (``causal``, ``rising``, ``falling``) viewed as ``shape`` to broadcast
        against (B, H, ...) operands: the view is kept with the table, so a layer's call adds
        no view ops."""
        return self.get((name, length, dtype, shape), lambda: getattr(self, name)(length, dtype).view(shape))


def _tables(log_eta: torch.Tensor, tables: DecayTables | None) -> DecayTables:
    return DecayTables(log_eta) if tables is None else tables


def _bmm(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``a @ b`` for operands with the same leading (batch) shape, as one ``bmm`` over the
    flattened leading dims: the same kernel call that ``torch.matmul`` makes, without its
    broadcasting ``expand`` ops (two per product, and per layer a dozen products)."""
    lead = a.shape[:-2]
    return torch.bmm(a.reshape(-1, *a.shape[-2:]), b.reshape(-1, *b.shape[-2:])).view(*lead, a.shape[-2], b.shape[-1])


def retention_recurrent(q, k, v, log_eta, state=None):
    """Token-by-token retention. q, k, v: (B, H, N, d); returns (out, final state)."""
    b, h, n, dk = q.shape
    s = q.new_zeros(b, h, dk, v.shape[-1]) if state is None else state
    eta = log_eta.exp().to(q.dtype).view(1, h, 1, 1)
    outs = []
    for i in range(n):
        s = eta * s + k[:, :, i, :, None] * v[:, :, i, None, :]
        outs.append(torch.einsum("bhd,bhde->bhe", q[:, :, i], s))
    return torch.stack(outs, 2), s


def _segment_states(k, v, log_eta, length: int, state=None, tables: DecayTables | None = None):
    """States at the end of every length-``L`` segment of a sequence whose length is a
    multiple of L, plus the initial one: (B, H, n_seg + 1, dk, dv).

    ``U_c = sum_j eta^(L - 1 - j) k_j^T v_j`` per segment and
    ``S_c = sum_(c' <= c) eta^(L (c - c')) U_c' + eta^(L c) S_0``, as one product per head.
    """
    b, h, n, dk = k.shape
    n_seg = n // length
    tables = _tables(log_eta, tables)
    zeta = tables.get(("zeta", length, n_seg, k.dtype),
                      lambda: tables.falling(length, k.dtype).repeat(1, n_seg).view(1, h, n, 1))
    ks = (k * zeta).view(b, h, n_seg, length, dk)
    u = _bmm(ks.transpose(-1, -2), v.view(b, h, n_seg, length, v.shape[-1]))  # (B, H, C, dk, dv)

    def seg():
        return torch.arange(1, n_seg + 1, device=k.device, dtype=log_eta.dtype)

    def mix():
        diff = seg()[:, None] - seg()[None, :]
        return (_powers(log_eta, length * diff.clamp_min(0)) * (diff >= 0)).to(k.dtype)  # (H, C, C)

    # the mix over segments as one bmm per head: (H, C, C) @ (H, C, B dk dv)
    dv = u.shape[-1]
    per_head = u.permute(1, 2, 0, 3, 4).reshape(h, n_seg, b * dk * dv)
    mixed = torch.bmm(tables.get(("mix", length, n_seg, k.dtype), mix), per_head)
    states = mixed.view(h, n_seg, b, dk, dv).permute(2, 0, 1, 3, 4)  # (B, H, C, dk, dv)
    if state is not None:
        carried = tables.get(("carried", length, n_seg, k.dtype),
                             lambda: _powers(log_eta, length * seg()).to(k.dtype).view(1, h, n_seg, 1, 1))
        states = states + carried * state[:, :, None]
        first = state[:, :, None]
    else:
        first = torch.zeros_like(states[:, :, :1])
    return torch.cat([first, states], 2)


def block_states(k, v, log_eta, tokens_per_block: int, state=None, tables: DecayTables | None = None):
    """State after every block (index 0 = the state carried in): (B, H, T + 1, dk, dv)."""
    if k.shape[2] % tokens_per_block:
        raise ValueError(f"sequence of {k.shape[2]} tokens is not a whole number of {tokens_per_block}-token blocks")
    return _segment_states(k, v, log_eta, tokens_per_block, state, tables)


def retention_chunkwise(q, k, v, log_eta, chunk: int, state=None, tables: DecayTables | None = None,
                        starts: torch.Tensor | None = None):
    """Chunkwise retention, any chunk length. Returns (out (B, H, N, dv), final state).
    ``starts``: the states at the chunk boundaries when the caller has them already
    (POP's block states, when a chunk is one block)."""
    b, h, n, dk = q.shape
    chunk = min(chunk, n)  # a short input (one imagination block) is one chunk, not a padded one
    n_chunks = -(-n // chunk)
    pad = n_chunks * chunk - n
    if pad:
        q, k, v = (F.pad(t, (0, 0, 0, pad)) for t in (q, k, v))
    tables = _tables(log_eta, tables)
    if starts is None and n_chunks > 1:  # (B, H, nC + 1, dk, dv); zero-padded k, v add nothing
        starts = _segment_states(k, v, log_eta, chunk, state, tables)
    # The state entering each chunk. One chunk (an imagination or acting step) enters with
    # the carried state, if any: the states past it are not needed (the final state is made
    # below either way).
    if starts is not None:
        entering = starts[:, :, :-1]
    elif state is not None:
        entering = state[:, :, None]
    else:
        entering = None
    qc, kc, vc = (t.unflatten(2, (n_chunks, chunk)) for t in (q, k, v))
    intra = _bmm(qc, kc.transpose(-1, -2)) * tables.shaped("causal", chunk, q.dtype, (1, h, 1, chunk, chunk))
    out = _bmm(intra, vc)
    if entering is not None:
        out = out + _bmm(qc, entering) * tables.shaped("rising", chunk, q.dtype, (1, h, 1, chunk, 1))
    out = out.flatten(2, 3)[:, :, :n]
    # The final state: padded tokens decay the last chunk's state, so take the
    # state at the start of the last chunk and add its real tokens only.
    real = chunk - pad
    tail_k = kc[:, :, -1, :real] * tables.shaped("falling", real, q.dtype, (1, h, real, 1))
    final = _bmm(tail_k.transpose(-1, -2), vc[:, :, -1, :real])
    if entering is not None:
        through = tables.get(("through", real, q.dtype), lambda: tables.rising(real, q.dtype)[:, real - 1].view(1, h, 1, 1))
        final = through * entering[:, :, -1] + final
    return out, final


def retention_on_states(q, k, v, log_eta, states, tables: DecayTables | None = None):
    """POP: ``P`` independent chunks, chunk ``p`` starting from ``states[:, :, p]``.

    q, k, v: (B, H, P, L, d); states: (B, H, P, dk, dv). No state is returned:
    prediction tokens never update it.
    """
    length = q.shape[3]
    tables = _tables(log_eta, tables)
    h = q.shape[1]
    out = _bmm(_bmm(q, k.transpose(-1, -2)) * tables.shaped("causal", length, q.dtype, (1, h, 1, length, length)), v)
    return out + _bmm(q, states) * tables.shaped("rising", length, q.dtype, (1, h, 1, length, 1))


# ----------------------------------------------------------------------------- layers


class HeadNorm(nn.Module):
    """Per-head normalisation of retention outputs (a GroupNorm with one group per
    head), applied in the (B, H, N, d_head) layout without reshaping."""

    def __init__(self, num_heads: int, head_dim: int, eps: float = 1e-5):
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(num_heads, 1, head_dim))
        self.bias = nn.Parameter(torch.zeros(num_heads, 1, head_dim))

    def forward(self, o: torch.Tensor) -> torch.Tensor:
        return F.layer_norm(o, o.shape[-1:], eps=self.eps) * self.weight + self.bias


class MultiScaleRetention(nn.Module):
    def __init__(self, d_model: int, num_heads: int, log_eta: torch.Tensor):
        super().__init__()
        if d_model % num_heads:
            raise ValueError(f"d_model {d_model} is not divisible by {num_heads} heads")
        self.num_heads = num_heads
        self.head_dim = d_model // num_heads
        self.qkv_proj = nn.Linear(d_model, 3 * d_model)
        self.g_proj = nn.Linear(d_model, d_model, bias=False)
        self.out_proj = nn.Linear(d_model, d_model, bias=False)
        self.head_norm = HeadNorm(num_heads, self.head_dim)
        self.register_buffer("log_eta", log_eta.clone(), persistent=False)
        self.scale = 1.0 / math.sqrt(self.head_dim)

    def _qkv(self, projected, rot):
        """The projection (B, N, 3 d) -> q, k, v (B, H, N, dh), contiguous, q and k rotated, k scaled."""
        qkv = projected.unflatten(-1, (3, self.num_heads, self.head_dim))  # (B, N, 3, H, dh)
        q, k, v = qkv.permute(2, 0, 3, 1, 4).unbind(0)  # (B, H, N, dh) views
        # q and k rotate as one stack, v is copied once into the layout the matmuls read; the
        # backward then joins the three gradients with one stack (slicing one contiguous qkv
        # instead made two zero-filled full-size gradients and added them)
        q, k = rotate(torch.stack((q, k)), *rot).unbind(0)
        return q, k * self.scale, v.contiguous()

    def _finish(self, x, o):
        """x: (B N, d) rows, o: (B, H, N, dh) -> (B N, d)."""
        o = self.head_norm(o).transpose(1, 2).reshape(x.shape)
        return self.out_proj(F.silu(self.g_proj(x)) * o)

    def forward(self, x, rot, state=None, chunk: int | None = None, tokens_per_block: int | None = None,
                pop: tuple[int, int] | None = None, pop_on: Literal["blocks", "last"] = "blocks",
                recurrent: bool = False, tables: DecayTables | None = None, real_out: bool = True,
                batch: int | None = None, pop_from: int = 0):
        """x: (B, N + P K_obs, d), or the same flattened to rows (B (N + P K_obs), d) with
        ``batch`` = B (the RetNet's residual stream: its linear layers then run on rows, with
        no reshape around each; the output is in x's layout). ``rot``: x's rotary tables
        (N + P K_obs, dh): N real tokens,
        then, when ``pop = (P, K_obs)``, P groups of K_obs prediction tokens. The projections,
        the gate and the norm run on all of them at once; the retention splits them: the
        real tokens update the state, and group p of prediction tokens runs on block state
        S_(pop_from + p) (``pop_on="blocks"``: P = T + 1 - pop_from states S_pop_from..S_T)
        or on the final state only (``"last"``: P = 1), never updating it. Returns (out (B, N + P K_obs, d), final
        state); ``real_out=False``: the real tokens' outputs are not wanted (only their
        state), and ``out`` holds the prediction tokens' alone (B, P K_obs, d).
        ``tables``: the pass's decay tables, shared with the other layers."""
        tables = _tables(self.log_eta, tables)
        rows = x.dim() == 2
        b = batch if rows else x.shape[0]
        x = x if rows else x.reshape(-1, x.shape[-1])
        total = x.shape[0] // b
        n_pop = pop[0] * pop[1] if pop else 0
        n = total - n_pop
        # One projection for all tokens; split (not sliced: the backward concatenates the two
        # gradients instead of zero-filling and adding them) so that the real and the prediction
        # tokens' q, k, v are each contiguous for the retention's matmuls.
        projected = self.qkv_proj(x).view(b, total, -1).split([n, n_pop], 1)
        rot_parts = list(zip(*(table.split([n, n_pop]) for table in rot)))
        qr, kr, vr = self._qkv(projected[0], rot_parts[0])  # (B, H, N, dh)
        states = None
        if pop and pop_on == "blocks":
            states = block_states(kr, vr, self.log_eta, tokens_per_block, state, tables)
        if recurrent:
            o, final = retention_recurrent(qr, kr, vr, self.log_eta, state)
        else:
            chunk = min(chunk or n, n)
            # with one-block chunks, the chunk boundaries are the block boundaries: one computation
            starts = states if states is not None and chunk == tokens_per_block else None
            o, final = retention_chunkwise(qr, kr, vr, self.log_eta, chunk, state, tables, starts)
        if pop:
            if states is None:  # "last": the final state only
                states = final[:, :, None]
            elif pop_from:  # the block states the prediction tokens run on
                states = states[:, :, pop_from:]
            qp, kp, vp = (t.unflatten(2, pop) for t in self._qkv(projected[1], rot_parts[1]))  # (B, H, P, K_obs, dh)
            op = retention_on_states(qp, kp, vp, self.log_eta, states, tables).flatten(2, 3)
            o = torch.cat([o, op], 2) if real_out else op
        if not real_out:
            x = x.view(b, total, -1)[:, n:].reshape(-1, x.shape[-1])
            o = o[:, :, n:] if not pop else o
        out = self._finish(x, o)
        return (out if rows else out.view(b, -1, out.shape[-1])), final


class RetNetLayer(nn.Module):
    def __init__(self, cfg: RetNetConfig, log_eta: torch.Tensor):
        super().__init__()
        d = cfg.d_model
        self.ln1 = nn.LayerNorm(d)
        self.retention = MultiScaleRetention(d, cfg.num_heads, log_eta)
        self.ln2 = nn.LayerNorm(d)
        self.ffn = nn.Sequential(nn.Linear(d, cfg.ffn_mult * d), nn.SiLU(), nn.Linear(cfg.ffn_mult * d, d))
        self.dropout = nn.Dropout(cfg.dropout)

    def _ffn(self, x):
        return x + self.dropout(self.ffn(self.ln2(x)))

    def forward(self, x, rot, state, batch: int, **kw):
        """x: rows (B (N + P K_obs), d) of ``batch`` = B sequences, real tokens and then
        prediction tokens (see MultiScaleRetention; with ``real_out=False`` the output holds the
        prediction tokens' rows only)."""
        r, final = self.retention(self.ln1(x), rot, state, batch=batch, **kw)
        if r.shape[0] != x.shape[0]:  # the prediction tokens' rows only: the residual's last ones
            total, keep = x.shape[0] // batch, r.shape[0] // batch
            x = x.view(batch, total, x.shape[-1])[:, total - keep:]
            return self._ffn((x + self.dropout(r).view(x.shape)).view(r.shape)), final
        return self._ffn(x + self.dropout(r)), final


@dataclass
class RetNetOutput:
    hidden: torch.Tensor | None  # (B, N, d); None when the caller asked for no hidden states
    pop: torch.Tensor | None  # (B, P, K_obs, d)
    states: list[torch.Tensor]  # per layer (B, H, dk, dv), after the last real token


class RetNet(nn.Module):
    """A stack of retention layers over blocks of ``tokens_per_block`` tokens, with
    ``obs_tokens`` learned POP prediction tokens."""

    def __init__(self, cfg: RetNetConfig, tokens_per_block: int, obs_tokens: int):
        super().__init__()
        self.cfg = cfg
        self.tokens_per_block = tokens_per_block
        self.obs_tokens = obs_tokens
        log_eta = retention_decays(tokens_per_block, cfg.decay_blocks, cfg.num_heads).log()
        self.layers = nn.ModuleList(RetNetLayer(cfg, log_eta) for _ in range(cfg.num_layers))
        self.ln_f = nn.LayerNorm(cfg.d_model)
        self.prediction_tokens = nn.Parameter(torch.randn(obs_tokens, cfg.d_model) * 0.02)
        self._rotary = RotaryCache(cfg.d_model // cfg.num_heads)
        self._decay_tables: DecayTables | None = None

    def decay_tables(self) -> DecayTables:
        """The decay tables every layer and pass shares (remade when the decays were moved)."""
        log_eta = self.layers[0].retention.log_eta
        if self._decay_tables is None or self._decay_tables.log_eta is not log_eta:
            self._decay_tables = DecayTables(log_eta)
        return self._decay_tables

    @property
    def decays(self) -> torch.Tensor:
        return self.layers[0].retention.log_eta.exp()

    def forward(self, x: torch.Tensor, states: list[torch.Tensor] | None = None, start: int = 0,
                pop: Literal["blocks", "last", "none"] = "blocks", chunk_tokens: int | None = None,
                recurrent: bool = False, hidden: bool = True, pop_from: int = 0) -> RetNetOutput:
        """Run real tokens ``x`` (B, N, d) that start at absolute index ``start`` after
        ``states``. ``pop="blocks"`` (N a multiple of K) predicts for every block
        boundary from ``pop_from`` on, S_pop_from .. S_T (S_0: before x; the world model
        trains from 1: no loss reads S_0's predictions); ``"last"`` only after the final
        token, which must end a block. ``hidden=False``: the real tokens' outputs are not wanted (the
        world model reads only the prediction tokens and the states), so the last layer
        computes them no further than its retention state, and ``hidden`` is None."""
        b, n, _ = x.shape
        K = self.tokens_per_block
        rot = self._rotary.range(start, start + n, x.dtype, x.device)
        groups = None
        if pop != "none":
            if (start + n) % K:
                raise ValueError(f"POP needs whole blocks: tokens {start}..{start + n} do not end a {K}-token block")
            first_block = start // K
            if pop == "blocks":
                if start % K:
                    raise ValueError("POP over all blocks needs the input to start at a block boundary")
                if not 0 <= pop_from <= n // K:
                    raise ValueError(f"pop_from ({pop_from}) must name one of the {n // K + 1} block states")
                block_ids = torch.arange(first_block + pop_from, first_block + n // K + 1, device=x.device)
            else:
                block_ids = torch.tensor([(start + n) // K], device=x.device)
            groups = (block_ids.numel(), self.obs_tokens)
            # Prediction tokens for block t sit where the real tokens of block t do. They
            # follow the real tokens in one stream, so that every token-wise layer (norms,
            # projections, gate, feed-forward, dropout) runs once on both.
            pop_positions = block_ids[:, None] * K + torch.arange(self.obs_tokens, device=x.device)
            pop_rot = self._rotary.at(pop_positions.flatten(), start + n + K, x.dtype)  # (P K_obs, dh)
            rot = tuple(torch.cat([real, predicted]) for real, predicted in zip(rot, pop_rot))
            x = torch.cat([x, self.prediction_tokens.repeat(groups[0], 1).expand(b, -1, -1)], 1)
        kw = dict(chunk=chunk_tokens or self.cfg.chunk_blocks * K, tokens_per_block=K, pop=groups,
                  pop_on="blocks" if pop == "blocks" else "last", recurrent=recurrent,
                  tables=self.decay_tables(), batch=b,  # every layer has the same decays
                  pop_from=pop_from if pop == "blocks" else 0)
        checkpoint = self.cfg.activation_checkpointing and self.training and torch.is_grad_enabled()
        x = x.reshape(-1, x.shape[-1])  # the residual stream as rows: (B tokens, d)
        new_states = []
        for i, layer in enumerate(self.layers):
            state = None if states is None else states[i]
            layer_kw = kw if hidden or i < len(self.layers) - 1 else {**kw, "real_out": False}
            if checkpoint:
                x, s = torch.utils.checkpoint.checkpoint(
                    lambda x_, layer=layer, state=state, kw_=layer_kw: layer(x_, rot, state, **kw_), x,
                    use_reentrant=False)
            else:
                x, s = layer(x, rot, state, **layer_kw)
            new_states.append(s)
        x = self.ln_f(x).view(b, -1, x.shape[-1])
        if not hidden:  # the last layer output the prediction tokens only
            return RetNetOutput(None, None if groups is None else x.unflatten(1, groups), new_states)
        return RetNetOutput(x[:, :n], None if groups is None else x[:, n:].unflatten(1, groups), new_states)
