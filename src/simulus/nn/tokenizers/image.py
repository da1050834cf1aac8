"""VQ-VAE image tokenizer (SPEC section 2; paper appendix, "Image Observations").

A 64x64 RGB frame becomes 8x8 = 64 discrete tokens from a 512-entry codebook:

* Encoder: conv3x3 3->64; three blocks [GroupNorm(8, eps 1e-6), SiLU, conv3x3
  stride 2 with asymmetric padding (one row/column of zeros on the bottom/right
  only), channels x2] down to 512x8x8; GroupNorm, SiLU, conv3x3 512->256.
* Quantiser: nearest codebook vector in L2 (computed in fp32), straight-through
  gradient to the encoder.
* Decoder (mirror of the encoder): BatchNorm(256), conv3x3 256->512; three blocks
  [GroupNorm, SiLU, nearest-exact x2 upsample, conv3x3 halving channels]
  512->256->128->64; GroupNorm, SiLU, conv3x3 64->3.
* Loss: MSE(x, x_hat) + codebook + commitment_weight * commitment
  + perceptual_weight * LPIPS(x, x_hat), everything on images scaled to [-1, 1].
* Optional (not in the paper; off by default): a reconstruction loss weighted towards
  the pixels that differ from the batch's median frame (``foreground_weight``), and codebook-entry restarts
  (``restart_unused_codes``, :meth:`ImageTokenizer.restart_unused_codes`). A plain
  VQ-VAE lets most entries die: the suite's CartPole frames use 15-30 of 512 entries,
  and a pole tilted by 0..16 degrees then gets one and the same 16 tokens.

The codebook (:attr:`ImageTokenizer.embedding_table`) is the image-token embedding
of the world model, and :meth:`ImageTokenizer.latents` gives the controller its
image input. At the default shape there are 5,596,931 trainable parameters, the
authors' count; the frozen LPIPS network is not among them.

Speed (CPU training): the model runs in ``channels_last`` memory format, which is
what an ``(B, H, W, 3)`` frame batch already is after a permute, and each decoder
block's "nearest x2 upsample then conv3x3" is evaluated as one equivalent
stride-2 transposed convolution whose 4x4 kernel is folded from the 3x3 one
(:func:`upsample_conv`): the same function of the same parameters at 4/9 of the
multiply-adds. ``fused_upsample=False`` runs the literal upsample + conv.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from simulus.nn.perceptual import LPIPS
from simulus.nn.outputs import StepOutput
from simulus.nn.tokenizers.base import ModalityTokenizer

__all__ = [
    "ImageTokenizer",
    "ImageTokenizerConfig",
    "ImageTokenizerForward",
    "upsample_conv",
]


@dataclass
class ImageTokenizerConfig:
    """Shape and loss settings of the image VQ-VAE (SPEC 2)."""

    image_size: int = 64
    """Height and width of the (square) input frames, in pixels (SPEC 2: 64)."""
    in_channels: int = 3
    """Colour channels of a frame (3 for RGB)."""
    base_channels: int = 64
    """Channels after the encoder's first conv (SPEC 2: 64)."""
    channel_mult: tuple[int, ...] = (1, 2, 4, 8)
    """Channel multipliers per resolution level; one stride-2
    block (and one x2 decoder block) per step between levels, so
    ``(1, 2, 4, 8)`` gives 64->128->256->512 with three downsamples (SPEC 2)."""
    embed_dim: int = 256
    """Dimension of a latent / codebook vector; must equal the world model's d_model (SPEC 2: 256)."""
    codebook_size: int = 512
    """Number of codebook entries, the image-token vocabulary (SPEC 2: 512)."""
    commitment_weight: float = 1.0
    """Weight of the commitment loss ``||z - sg(e)||^2`` (SPEC 2: 1)."""
    perceptual_weight: float = 1.0
    """Weight of the LPIPS term (SPEC 2: 1); 0 disables it and the
    pretrained VGG16 / LPIPS weights are then not needed."""
    perceptual_weights_path: str | None = None
    """Folder (or combined file) holding the LPIPS weights (null: $SIMULUS_WEIGHTS_DIR
    and the torch hub cache); see :meth:`simulus.nn.perceptual.LPIPS.from_pretrained`."""
    num_groups: int = 8
    """GroupNorm groups (SPEC 2: 8)."""
    norm_eps: float = 1e-6
    """GroupNorm epsilon (SPEC 2: 1e-6)."""
    fused_upsample: bool = True
    """Evaluate "upsample x2 + conv3x3" as one folded
    transposed convolution (identical function, fewer FLOPs)."""
    channels_last: bool = True
    """Keep weights and activations in channels-last layout."""
    restart_unused_codes: float = 0.0
    """Codebook-entry restarts, not in the paper (0, the default, disables them: the
    paper's VQ-VAE). After each update, an entry chosen fewer than this many times per
    update on average (a running mean, decay ``usage_decay``) is moved onto one of that
    update's encoder outputs, drawn at random, and its running mean starts again at the
    uniform share. 1.0 restarts an entry used less than once per batch."""
    restart_draw: str = "uniform"
    """How a restarted entry's new vector is drawn from the update's encoder outputs:
    ``"uniform"`` (the default), or ``"error"``: in proportion to each output's squared
    distance to its nearest entry (k-means++'s draw), so that restarts land where the
    codebook fits worst rather than on the most frequent content. Where most patches
    are one background (CartPole's white screen, patch-local encoding) uniform draws
    put nearly every restarted entry on that background, where it dies again."""
    usage_decay: float = 0.99
    """Decay of the per-entry running mean of assignments that ``restart_unused_codes`` reads."""
    foreground_weight: float = 0.0
    """Weights the reconstruction error of pixels that stand out from the batch's
    background, not in the paper (0, the default: the paper's plain MSE). Each pixel's
    squared error is weighted by ``1 + foreground_weight * d``, where ``d`` is the pixel's
    mean absolute difference over the colour channels (in ``[-1, 1]`` units, so at most 2)
    from the batch's per-pixel median frame, and the weighted mean is divided by the mean
    weight. A static background gets weight 1 and small moving objects (CartPole's pole:
    0.5% of a 64x64 frame) many times more. The logged ``recon`` stays the plain MSE.
    On pixel CartPole (weight 10, two seeds) it did not raise the final returns
    (docs/learning_suite.md, CartPole from pixels)."""
    patch_local: bool = False
    """Encode each token's patch alone, not in the paper (False, the default: the paper's
    encoder, whose receptive field spans the frame). True cuts the frame into the latent
    grid's ``2^k x 2^k`` patches (k downsamplings) and runs the encoder on each by itself,
    zero-padded at its borders, so that a token depends on its own patch's pixels only: a
    patch whose pixels do not change keeps its token. The decoder still sees the whole
    grid. With the frame-wide encoder, moving CartPole's cart changes tokens in patches
    where no pixel changed (docs/learning_suite.md, CartPole from pixels)."""

    def __post_init__(self) -> None:
        self.channel_mult = tuple(int(m) for m in self.channel_mult)
        if len(self.channel_mult) < 1 or any(m < 1 for m in self.channel_mult):
            raise ValueError(f"channel_mult must be non-empty positive integers, got {self.channel_mult}")
        factor = 2 ** (len(self.channel_mult) - 1)
        if self.image_size < factor or self.image_size % factor:
            raise ValueError(f"image_size {self.image_size} must be a multiple of the downsampling factor {factor}")
        for c in self.channels:
            if c % self.num_groups:
                raise ValueError(f"channel count {c} is not divisible by num_groups={self.num_groups}")
        if self.codebook_size < 1 or self.embed_dim < 1:
            raise ValueError("codebook_size and embed_dim must be positive")
        if self.perceptual_weight < 0 or self.commitment_weight < 0:
            raise ValueError("loss weights must be non-negative")
        if not self.restart_unused_codes >= 0:
            raise ValueError(f"restart_unused_codes must be >= 0 (0 disables restarts), got {self.restart_unused_codes}")
        if self.restart_draw not in ("uniform", "error"):
            raise ValueError(f"restart_draw must be 'uniform' or 'error', got {self.restart_draw!r}")
        if not self.foreground_weight >= 0:
            raise ValueError(f"foreground_weight must be >= 0 (0: the paper's plain MSE), got {self.foreground_weight}")
        if not 0.0 < self.usage_decay < 1.0:
            raise ValueError(f"usage_decay must lie in (0, 1), got {self.usage_decay}")
        if self.perceptual_weight > 0 and self.in_channels != 3:
            raise ValueError("the perceptual (LPIPS) loss needs RGB frames; set perceptual_weight: 0")

    @property
    def channels(self) -> tuple[int, ...]:
        """Channels per resolution level, e.g. ``(64, 128, 256, 512)``."""
        return tuple(self.base_channels * m for m in self.channel_mult)

    @property
    def latent_size(self) -> int:
        """Side of the latent grid (8 for 64x64 frames)."""
        return self.image_size // 2 ** (len(self.channel_mult) - 1)

    @property
    def tokens_per_obs(self) -> int:
        """Tokens per frame: the latent grid flattened row-major (64)."""
        return self.latent_size**2


@functools.lru_cache(maxsize=8)
def _fold_matrix(device: torch.device, dtype: torch.dtype) -> torch.Tensor:
    """``(16, 9)`` matrix taking a flattened 3x3 kernel to the flattened 4x4
    transposed-conv kernel of :func:`upsample_conv` (the Kronecker square of the
    1-D fold)."""
    fold_1d = torch.tensor([[0, 0, 1], [0, 1, 1], [1, 1, 0], [1, 0, 0]], dtype=dtype, device=device)
    return torch.kron(fold_1d, fold_1d)


def upsample_conv(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
    """``conv2d(interpolate(x, scale_factor=2, mode="nearest-exact"), weight, bias, padding=1)``
    computed as a single stride-2 transposed convolution (4/9 of the multiply-adds).

    For a 3x3 kernel with rows ``w0, w1, w2``, output row ``2m`` sees input rows
    ``m-1`` (through ``w0``) and ``m`` (``w1 + w2``); row ``2m+1`` sees ``m``
    (``w0 + w1``) and ``m+1`` (``w2``). A transposed conv with stride 2 and
    padding 1 puts kernel tap ``k`` of input row ``i`` at output row
    ``2i - 1 + k``, so the folded 1-D kernel is ``[w2, w1 + w2, w0 + w1, w0]``, and
    the same along columns. Zero padding of the upsampled image is zero padding
    of the input, so the borders agree as well. The fold is one small matmul, done
    in the weight's precision even under autocast; autograd carries its gradient
    back to ``weight``.
    """
    out_ch, in_ch = weight.shape[:2]
    if weight.shape[2:] != (3, 3):
        raise ValueError(f"upsample_conv needs a 3x3 kernel, got {tuple(weight.shape)}")
    with torch.autocast(device_type=weight.device.type, enabled=False):
        fold = _fold_matrix(weight.device, weight.dtype)
        kernel = (weight.reshape(out_ch * in_ch, 9) @ fold.t()).view(out_ch, in_ch, 4, 4)
    # conv_transpose2d wants (in, out, kh, kw); the transposed view is used as is.
    return F.conv_transpose2d(x, kernel.transpose(0, 1), bias, stride=2, padding=1)


def _to_channels_last(module: nn.Module) -> None:
    """Put the weights of convolutions that run as convolutions in channels-last
    layout; fused upsample convs keep theirs contiguous (they are only folded)."""
    folded = {id(m.conv) for m in module.modules() if isinstance(m, _UpBlock) and m.fused}
    for m in module.modules():
        if isinstance(m, nn.Conv2d) and id(m) not in folded:
            m.to(memory_format=torch.channels_last)


class _DownBlock(nn.Module):
    """GroupNorm, SiLU, conv3x3 stride 2 with one row/column of zero padding on
    the bottom/right (``h x w`` -> ``h/2 x w/2``)."""

    def __init__(self, in_channels: int, out_channels: int, num_groups: int, eps: float) -> None:
        super().__init__()
        self.norm = nn.GroupNorm(num_groups, in_channels, eps=eps)
        self.conv = nn.Conv2d(in_channels, out_channels, kernel_size=3, stride=2, padding=0)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = F.silu(self.norm(x))
        return self.conv(F.pad(h, (0, 1, 0, 1)))


class _UpBlock(nn.Module):
    """GroupNorm, SiLU, nearest-exact x2 upsample, conv3x3 (padding 1)."""

    def __init__(self, in_channels: int, out_channels: int, num_groups: int, eps: float, fused: bool) -> None:
        super().__init__()
        self.norm = nn.GroupNorm(num_groups, in_channels, eps=eps)
        self.conv = nn.Conv2d(in_channels, out_channels, kernel_size=3, padding=1)
        self.fused = fused

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = F.silu(self.norm(x))
        if self.fused:
            return upsample_conv(h, self.conv.weight, self.conv.bias)
        return self.conv(F.interpolate(h, scale_factor=2.0, mode="nearest-exact"))


class _Encoder(nn.Module):
    def __init__(self, cfg: ImageTokenizerConfig) -> None:
        super().__init__()
        chs = cfg.channels
        self.conv_in = nn.Conv2d(cfg.in_channels, chs[0], kernel_size=3, padding=1)
        self.blocks = nn.ModuleList(
            _DownBlock(chs[i], chs[i + 1], cfg.num_groups, cfg.norm_eps) for i in range(len(chs) - 1)
        )
        self.norm_out = nn.GroupNorm(cfg.num_groups, chs[-1], eps=cfg.norm_eps)
        self.conv_out = nn.Conv2d(chs[-1], cfg.embed_dim, kernel_size=3, padding=1)

        self.patch_local = cfg.patch_local
        self.patch = 2 ** (len(chs) - 1)

    def local(self, x: torch.Tensor) -> torch.Tensor:
        """The conv stack on ``x`` ``(N, C, H, W)`` as one picture: ``(N, D, H / p, W / p)``."""
        h = self.conv_in(x)
        for block in self.blocks:
            h = block(h)
        return self.conv_out(F.silu(self.norm_out(h)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.patch_local:
            return self.local(x)
        n, c, height, width = x.shape
        p = self.patch
        rows, cols = height // p, width // p
        patches = x.reshape(n, c, rows, p, cols, p).permute(0, 2, 4, 1, 3, 5).reshape(n * rows * cols, c, p, p)
        if x.is_contiguous(memory_format=torch.channels_last):
            patches = patches.contiguous(memory_format=torch.channels_last)
        z = self.local(patches)  # (n * rows * cols, D, 1, 1)
        return z.reshape(n, rows, cols, -1).permute(0, 3, 1, 2)


class _Decoder(nn.Module):
    def __init__(self, cfg: ImageTokenizerConfig) -> None:
        super().__init__()
        chs = cfg.channels
        self.norm_in = nn.BatchNorm2d(cfg.embed_dim)
        self.conv_in = nn.Conv2d(cfg.embed_dim, chs[-1], kernel_size=3, padding=1)
        self.blocks = nn.ModuleList(
            _UpBlock(chs[i], chs[i - 1], cfg.num_groups, cfg.norm_eps, cfg.fused_upsample)
            for i in range(len(chs) - 1, 0, -1)
        )
        self.norm_out = nn.GroupNorm(cfg.num_groups, chs[0], eps=cfg.norm_eps)
        self.conv_out = nn.Conv2d(chs[0], cfg.in_channels, kernel_size=3, padding=1)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        h = self.conv_in(self.norm_in(z))
        for block in self.blocks:
            h = block(h)
        return self.conv_out(F.silu(self.norm_out(h)))


class ImageTokenizerForward(NamedTuple):
    """Intermediate tensors of one differentiable pass (model space, NCHW).

    Attributes:
        inputs: the frames scaled to ``[-1, 1]``, ``(N, C, H, W)``.
        z: encoder output before quantisation, ``(N, D, h, w)``.
        z_q: the selected codebook vectors (gradient flows to the codebook only).
        tokens: codebook indices, ``(N, h * w)`` int64, row-major over the grid.
        reconstruction: decoder output from the straight-through latents,
            ``(N, C, H, W)``, nominally in ``[-1, 1]`` (not clamped).
    """

    inputs: torch.Tensor
    z: torch.Tensor
    z_q: torch.Tensor
    tokens: torch.Tensor
    reconstruction: torch.Tensor


class ImageTokenizer(ModalityTokenizer):
    """VQ-VAE that maps ``(*batch, H, W, 3)`` frames to ``(*batch, 64)`` tokens.

    Frames are uint8 in ``[0, 255]`` (as environments give them) or floats in
    ``[0, 1]``, channels last (HWC). Tokens enumerate the 8x8 latent grid
    row-major.

    Args:
        config: shape and loss settings; defaults are the paper's.
        perceptual: the LPIPS module to use when ``config.perceptual_weight > 0``.
            By default it is built with :meth:`LPIPS.from_pretrained` from
            ``config.perceptual_weights_path``, which raises
            :class:`~simulus.nn.perceptual.PerceptualWeightsNotFoundError` right
            here if the weights are not on disk. Pass
            ``LPIPS.random_init()`` for tests and timing. Ignored when the
            weight is 0.

    The frozen perceptual network is left out of :meth:`state_dict` (and
    ignored by :meth:`load_state_dict`): its weights are an external, fixed
    resource, not part of the trained model.
    """

    kind = "image"
    trainable = True

    def __init__(self, config: ImageTokenizerConfig | None = None, *, perceptual: LPIPS | None = None) -> None:
        super().__init__()
        self.config = cfg = config if config is not None else ImageTokenizerConfig()
        self.tokens_per_obs = cfg.tokens_per_obs
        self.vocab_sizes = (cfg.codebook_size,)
        self.encoder = _Encoder(cfg)
        self.codebook = nn.Embedding(cfg.codebook_size, cfg.embed_dim)
        nn.init.uniform_(self.codebook.weight, -1.0 / cfg.codebook_size, 1.0 / cfg.codebook_size)
        self.decoder = _Decoder(cfg)
        if cfg.channels_last:
            _to_channels_last(self.encoder)
            _to_channels_last(self.decoder)
        if cfg.restart_unused_codes > 0:
            # running mean of assignments per update; < 0: no update seen yet
            self.register_buffer("code_usage", torch.full((cfg.codebook_size,), -1.0))
        self._restart_pool: tuple[torch.Tensor, torch.Tensor, torch.Tensor | None] | None = None

        self.perceptual: LPIPS | None = None
        if cfg.perceptual_weight > 0:
            self.perceptual = perceptual if perceptual is not None else LPIPS.from_pretrained(cfg.perceptual_weights_path)
        self.register_state_dict_post_hook(_drop_perceptual_keys)
        self.register_load_state_dict_pre_hook(_keep_own_perceptual_weights)

    # ------------------------------------------------------------------ properties
    @property
    def embedding_table(self) -> torch.Tensor:
        """The codebook, ``(codebook_size, embed_dim)``: the image-token embeddings."""
        return self.codebook.weight

    def trainable_parameters(self) -> list[nn.Parameter]:
        """Parameters the optimiser should update (excludes the frozen LPIPS)."""
        return [p for p in self.parameters() if p.requires_grad]

    # ------------------------------------------------------------------ layout helpers
    def _preprocess(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Size]:
        """``(*batch, H, W, C)`` uint8/float -> ``(N, C, H, W)`` float in ``[-1, 1]``."""
        cfg = self.config
        expected = (cfg.image_size, cfg.image_size, cfg.in_channels)
        if x.dim() < 3 or tuple(x.shape[-3:]) != expected:
            raise ValueError(f"expected frames of shape (*batch, {expected[0]}, {expected[1]}, {expected[2]}), got {tuple(x.shape)}")
        batch_shape = x.shape[:-3]
        x = x.reshape(-1, *expected).permute(0, 3, 1, 2)  # NCHW view with channels-last strides
        if not cfg.channels_last:
            x = x.contiguous()
        dtype = self.codebook.weight.dtype
        if x.dtype == torch.uint8:
            x = x.to(dtype).mul_(2.0 / 255.0).sub_(1.0)
        elif x.is_floating_point():
            x = x.to(dtype).mul(2.0).sub(1.0)
        else:
            raise TypeError(f"frames must be uint8 or floating point, got {x.dtype}")
        return x, batch_shape

    def _postprocess(self, y: torch.Tensor, batch_shape: torch.Size) -> torch.Tensor:
        """``(N, C, H, W)`` in ``[-1, 1]`` -> ``(*batch, H, W, C)`` float in ``[0, 1]``."""
        y = y.float().add(1.0).mul_(0.5).clamp_(0.0, 1.0).permute(0, 2, 3, 1)
        return y.reshape(*batch_shape, *y.shape[1:])

    def _grid(self, tokens: torch.Tensor) -> tuple[torch.Tensor, torch.Size]:
        if tokens.dim() < 1 or tokens.shape[-1] != self.tokens_per_obs:
            raise ValueError(f"expected tokens of shape (*batch, {self.tokens_per_obs}), got {tuple(tokens.shape)}")
        if tokens.dtype not in (torch.int64, torch.int32, torch.int16, torch.uint8):
            raise TypeError(f"tokens must be integers, got {tokens.dtype}")
        return tokens.long(), tokens.shape[:-1]

    # ------------------------------------------------------------------ core
    def encoder_features(self, x: torch.Tensor) -> torch.Tensor:
        """Encoder output before quantisation, ``(*batch, embed_dim, 8, 8)``."""
        h, batch_shape = self._preprocess(x)
        z = self.encoder(h)
        return z.reshape(*batch_shape, *z.shape[1:])

    def quantize(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Nearest codebook entries of ``z`` ``(N, D, h, w)``.

        Returns ``(tokens (N, h*w) int64, z_q (N, D, h, w))`` where ``z_q`` are the
        raw codebook vectors (differentiable w.r.t. the codebook only). Distances
        are computed in fp32 even under autocast, so token choice does not depend
        on the compute precision.
        """
        n, d, h, w = z.shape
        with torch.autocast(device_type=z.device.type, enabled=False):
            flat = z.detach().float().permute(0, 2, 3, 1).reshape(-1, d)
            table = self.codebook.weight.float()
            # argmin ||z - e||^2 = argmin (||e||^2 - 2 z.e); ||z||^2 is constant per row.
            scores = torch.addmm(table.detach().square().sum(1), flat, table.detach().t(), alpha=-2.0)
            tokens = scores.argmin(dim=1).view(n, h * w)
            z_q = F.embedding(tokens.view(n, h, w), table).permute(0, 3, 1, 2)
        return tokens, z_q

    def forward(self, x: torch.Tensor) -> ImageTokenizerForward:
        """Differentiable encode-quantise-decode pass with the straight-through
        estimator; ``x`` as for :meth:`encode` (batch dims flattened in the output)."""
        inputs, _ = self._preprocess(x)
        z = self.encoder(inputs)
        tokens, z_q = self.quantize(z)
        z_st = z + (z_q.to(z.dtype) - z).detach()
        reconstruction = self.decoder(z_st)
        return ImageTokenizerForward(inputs, z, z_q, tokens, reconstruction)

    # ------------------------------------------------------------------ tokenizer API
    @torch.no_grad()
    def encode(self, x: torch.Tensor) -> torch.Tensor:
        """Frames ``(*batch, H, W, 3)`` -> int64 tokens ``(*batch, 64)``."""
        h, batch_shape = self._preprocess(x)
        tokens, _ = self.quantize(self.encoder(h))
        return tokens.reshape(*batch_shape, self.tokens_per_obs)

    def decode(self, tokens: torch.Tensor) -> torch.Tensor:
        """Tokens ``(*batch, 64)`` -> frames ``(*batch, H, W, 3)``, float in ``[0, 1]``.

        The decoder's BatchNorm uses batch statistics in training mode and its
        running statistics in eval mode, as usual.
        """
        z_q = self.latents(tokens)
        batch_shape = z_q.shape[:-3]
        z_q = z_q.reshape(-1, *z_q.shape[-3:])
        if self.config.channels_last:
            z_q = z_q.contiguous(memory_format=torch.channels_last)
        return self._postprocess(self.decoder(z_q), batch_shape)

    def latents(self, tokens: torch.Tensor) -> torch.Tensor:
        """Codebook vectors of ``tokens`` ``(*batch, 64)`` as a contiguous grid
        ``(*batch, embed_dim, 8, 8)``: the controller's image input."""
        tokens, batch_shape = self._grid(tokens)
        s = self.config.latent_size
        vectors = F.embedding(tokens, self.codebook.weight)  # (*batch, h*w, D)
        return vectors.reshape(*batch_shape, s, s, -1).movedim(-1, -3).contiguous()

    def loss(self, x: torch.Tensor) -> StepOutput:
        """Training loss on a batch of frames ``(*batch, H, W, 3)``.

        ``loss = MSE(x, x_hat) + ||sg(z) - e||^2 + commitment_weight ||z - sg(e)||^2
        + perceptual_weight * LPIPS(x, x_hat)``, with images in ``[-1, 1]`` and
        means over all elements. Logs hold each term (unweighted) plus codebook
        usage (fraction of entries chosen in this batch) and perplexity.
        """
        cfg = self.config
        out = self(x)
        target = out.inputs
        recon = out.reconstruction.float()
        z = out.z.float()
        recon_loss = F.mse_loss(recon, target)
        codebook_loss = F.mse_loss(out.z_q, z.detach())
        commitment_loss = F.mse_loss(z, out.z_q.detach())
        recon_term = recon_loss if cfg.foreground_weight == 0 else self._foreground_mse(recon, target)
        loss = recon_term + codebook_loss + cfg.commitment_weight * commitment_loss
        if self.perceptual is not None:
            perceptual_loss = self.perceptual(target, out.reconstruction).mean()
            loss = loss + cfg.perceptual_weight * perceptual_loss
        else:
            perceptual_loss = recon_loss.new_zeros(())
        with torch.no_grad():
            # per-code counts: bincount's output size depends on the data (a host sync on a GPU),
            # this sum into a fixed-size table does not; integer adds, so the counts are exact
            tokens = out.tokens.flatten()
            counts = tokens.new_zeros(cfg.codebook_size).index_add_(0, tokens, torch.ones_like(tokens)).float()
            if cfg.restart_unused_codes > 0 and self.training:
                # what restart_unused_codes needs after the optimiser step
                candidates = z.detach().permute(0, 2, 3, 1).reshape(-1, z.shape[1])
                error = None
                if cfg.restart_draw == "error":
                    error = (z.detach() - out.z_q.detach().float()).pow(2).sum(1).reshape(-1)
                self._restart_pool = (counts, candidates, error)
            probs = counts / counts.sum()
            entropy = -(probs * torch.log(probs.clamp_min(1e-12))).sum()
            logs = {
                "recon": recon_loss.detach(),
                "codebook": codebook_loss.detach(),
                "commitment": commitment_loss.detach(),
                "perceptual": perceptual_loss.detach(),
                "codebook_usage": (counts > 0).float().mean(),
                "codebook_perplexity": entropy.exp(),
            }
        return StepOutput(loss=loss, logs=logs)

    def _foreground_mse(self, recon: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """The squared error of ``(N, C, H, W)`` frames weighted towards the pixels that
        differ from the batch's per-pixel median (``config.foreground_weight``)."""
        with torch.no_grad():
            background = target.median(dim=0, keepdim=True).values
            weight = 1.0 + self.config.foreground_weight * (target - background).abs().mean(1, keepdim=True)
        return ((recon - target).pow(2) * weight).mean() / weight.mean()

    @torch.no_grad()
    def restart_unused_codes(self) -> torch.Tensor | None:
        """After an optimiser step on :meth:`loss`: update each entry's running mean of
        assignments with that batch's counts, and move every entry whose mean is below
        ``config.restart_unused_codes`` onto one of the batch's encoder outputs (drawn
        with replacement, uniformly or, with ``restart_draw: error``, in proportion to
        the output's squared distance to its nearest entry). Returns the restarted
        entries as a bool mask ``(codebook_size,)``, or None when restarts are off or no
        training loss ran since the last call. Reads no value back to the host (no device sync)."""
        pool, self._restart_pool = self._restart_pool, None
        cfg = self.config
        if cfg.restart_unused_codes <= 0 or pool is None:
            return None
        counts, candidates, error = pool
        usage, weight = self.code_usage, self.codebook.weight
        share = counts.sum() / cfg.codebook_size
        usage.copy_(torch.where(usage < 0, share, usage).mul_(cfg.usage_decay).add_(counts, alpha=1 - cfg.usage_decay))
        dead = usage < cfg.restart_unused_codes
        if error is None:
            drawn = torch.randint(candidates.shape[0], (cfg.codebook_size,), device=candidates.device)
        else:  # a floor keeps the draw defined when every output sits on an entry
            drawn = torch.multinomial(error.clamp_min(1e-12), cfg.codebook_size, replacement=True)
        pick = candidates[drawn]
        weight.copy_(torch.where(dead[:, None], pick.to(weight.dtype), weight))
        usage.copy_(torch.where(dead, share, usage))
        return dead


# ---------------------------------------------------------------------- state-dict hooks
_PERCEPTUAL = "perceptual."


def _drop_perceptual_keys(module: nn.Module, state_dict: dict, prefix: str, local_metadata: dict) -> None:
    """State-dict post-hook: leave the frozen LPIPS weights out of checkpoints."""
    for key in [k for k in state_dict if k.startswith(prefix + _PERCEPTUAL)]:
        del state_dict[key]


def _keep_own_perceptual_weights(
    module: nn.Module,
    state_dict: dict,
    prefix: str,
    local_metadata: dict,
    strict: bool,
    missing_keys: list,
    unexpected_keys: list,
    error_msgs: list,
) -> None:
    """Load pre-hook: discard any incoming ``perceptual.*`` entries and substitute
    the module's own LPIPS weights, so loading never touches (or misses) them."""
    for key in [k for k in state_dict if k.startswith(prefix + _PERCEPTUAL)]:
        del state_dict[key]
    perceptual = getattr(module, "perceptual", None)
    if perceptual is not None:
        for name, tensor in perceptual.state_dict().items():
            state_dict[prefix + _PERCEPTUAL + name] = tensor
