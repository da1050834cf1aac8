"""Tests of the VQ-VAE image tokenizer and the LPIPS perceptual loss."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F

from simulus.nn.perceptual import (
    LPIPS,
    LPIPS_LIN_ALT_FILENAME,
    LPIPS_LIN_FILENAME,
    VGG16_FILENAME,
    WEIGHTS_DIR_ENV,
    PerceptualWeightsNotFoundError,
)
from simulus.nn.tokenizers.base import ModalityTokenizer
from simulus.nn.tokenizers.image import ImageTokenizer, ImageTokenizerConfig, upsample_conv

AUTHORS_PARAM_COUNT = 5_596_931
REPO_ROOT = Path(__file__).resolve().parents[1]


def _frames(batch: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (batch, 64, 64, 3), dtype=torch.uint8, generator=g)


def _smooth_frames(batch: int, seed: int = 0) -> torch.Tensor:
    """Low-frequency images (learnable in a few steps, unlike pure noise)."""
    g = torch.Generator().manual_seed(seed)
    coarse = torch.rand(batch, 3, 4, 4, generator=g)
    return F.interpolate(coarse, size=(64, 64), mode="bilinear", align_corners=False).permute(0, 2, 3, 1)


def _tokenizer(**overrides) -> ImageTokenizer:
    torch.manual_seed(0)
    overrides.setdefault("perceptual_weight", 0.0)
    return ImageTokenizer(ImageTokenizerConfig(**overrides))


@pytest.fixture(scope="module")
def tokenizer() -> ImageTokenizer:
    return _tokenizer()


@pytest.fixture(scope="module")
def lpips() -> LPIPS:
    return LPIPS.random_init(seed=0)


@pytest.fixture
def no_weights_anywhere(tmp_path, monkeypatch):
    """An empty torch hub cache, no $SIMULUS_WEIGHTS_DIR, no lpips package."""
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch_home"))
    monkeypatch.delenv(WEIGHTS_DIR_ENV, raising=False)
    monkeypatch.setattr("simulus.nn.perceptual._lpips_package_lin_file", lambda: None)
    return tmp_path


def _save_upstream_format(model: LPIPS, folder: Path, lin_name: str = LPIPS_LIN_FILENAME) -> None:
    """Write a torchvision-format VGG16 file and an lpips-format linear-layer file."""
    folder.mkdir(parents=True, exist_ok=True)
    state = model.state_dict()
    vgg = {k: v.clone() for k, v in state.items() if k.startswith("features.")}
    vgg["classifier.0.weight"] = torch.zeros(4, 2)  # torchvision files carry the classifier too
    vgg["classifier.0.bias"] = torch.zeros(4)
    lin = {k: v.clone() for k, v in state.items() if k.startswith("lin")}
    torch.save(vgg, folder / VGG16_FILENAME)
    torch.save(lin, folder / lin_name)


def _assert_same_weights(a: LPIPS, b: LPIPS) -> None:
    sa, sb = a.state_dict(), b.state_dict()
    assert sa.keys() == sb.keys()
    for k in sa:
        assert torch.equal(sa[k], sb[k]), k


# ---------------------------------------------------------------------- architecture


def test_interface_attributes(tokenizer):
    assert isinstance(tokenizer, ModalityTokenizer)
    assert tokenizer.kind == "image"
    assert tokenizer.tokens_per_obs == 64
    assert tokenizer.vocab_sizes == (512,)
    assert tokenizer.trainable is True


def test_trainable_parameter_count_matches_authors(lpips):
    model = ImageTokenizer(ImageTokenizerConfig(perceptual_weight=1.0), perceptual=lpips)
    n = sum(p.numel() for p in model.parameters() if p.requires_grad)
    assert abs(n - AUTHORS_PARAM_COUNT) / AUTHORS_PARAM_COUNT < 0.03, n
    assert n == AUTHORS_PARAM_COUNT, f"{n} != {AUTHORS_PARAM_COUNT} (within 3%, but no longer exact)"
    assert sum(p.numel() for p in model.trainable_parameters()) == n


def test_encoder_output_and_token_shapes(tokenizer):
    x = _frames(3)
    z = tokenizer.encoder_features(x)
    assert z.shape == (3, 256, 8, 8)
    tokens = tokenizer.encode(x)
    assert tokens.shape == (3, 64)
    assert tokens.dtype == torch.int64
    assert int(tokens.min()) >= 0 and int(tokens.max()) < 512


def test_encode_accepts_extra_batch_dims_and_floats(tokenizer):
    x = _frames(6).view(2, 3, 64, 64, 3)
    tokens = tokenizer.encode(x)
    assert tokens.shape == (2, 3, 64)
    assert torch.equal(tokens.view(6, 64), tokenizer.encode(x.view(6, 64, 64, 3)))
    assert torch.equal(tokenizer.encode(x.float() / 255.0), tokens)


def test_encode_rejects_wrong_layout(tokenizer):
    with pytest.raises(ValueError, match="expected frames"):
        tokenizer.encode(torch.zeros(2, 3, 64, 64, dtype=torch.uint8))  # CHW instead of HWC


def test_decode_shape_and_range(tokenizer):
    tokens = torch.randint(0, 512, (2, 3, 64))
    with torch.no_grad():
        frames = tokenizer.decode(tokens)
    assert frames.shape == (2, 3, 64, 64, 3)
    assert frames.dtype == torch.float32
    assert float(frames.min()) >= 0.0 and float(frames.max()) <= 1.0


def test_codebook_vectors_equal_latents(tokenizer):
    x = _frames(2)
    tokens = tokenizer.encode(x)
    latents = tokenizer.latents(tokens)
    assert latents.shape == (2, 256, 8, 8)
    assert latents.is_contiguous()
    table = tokenizer.embedding_table
    assert table.shape == (512, 256)
    assert table is tokenizer.codebook.weight
    for b in range(2):
        for i in range(8):
            for j in range(8):
                assert torch.equal(latents[b, :, i, j], table[tokens[b, i * 8 + j]])
    # The quantiser's output is the same grid of codebook vectors.
    _, z_q = tokenizer.quantize(tokenizer.encoder_features(x))
    assert torch.equal(z_q, latents)


def test_tokens_are_nearest_codebook_entries(tokenizer):
    x = _frames(2, seed=3)
    z = tokenizer.encoder_features(x).permute(0, 2, 3, 1).reshape(-1, 256)
    brute = torch.cdist(z.double(), tokenizer.embedding_table.double()).argmin(dim=1)
    assert torch.equal(tokenizer.encode(x).flatten(), brute)


def test_fused_upsample_conv_equals_upsample_then_conv():
    torch.manual_seed(0)
    x = torch.randn(2, 16, 5, 7, dtype=torch.float64)
    weight = torch.randn(8, 16, 3, 3, dtype=torch.float64)
    bias = torch.randn(8, dtype=torch.float64)
    literal = F.conv2d(F.interpolate(x, scale_factor=2.0, mode="nearest-exact"), weight, bias, padding=1)
    fused = upsample_conv(x, weight, bias)
    assert fused.shape == literal.shape == (2, 8, 10, 14)
    assert torch.allclose(fused, literal, atol=1e-10)


def test_fused_and_literal_decoders_agree(tokenizer):
    literal = _tokenizer(fused_upsample=False, channels_last=False)
    literal.load_state_dict(tokenizer.state_dict())
    tokenizer.eval()
    literal.eval()
    try:
        tokens = torch.randint(0, 512, (2, 64))
        assert torch.allclose(tokenizer.decode(tokens), literal.decode(tokens), atol=1e-5)
    finally:
        tokenizer.train()


# ---------------------------------------------------------------------- training


def test_straight_through_gradients_reach_encoder():
    model = _tokenizer()
    out = model(_frames(2))
    # Forward values come from the quantised vectors ...
    with torch.no_grad():
        assert torch.allclose(out.reconstruction, model.decoder(out.z_q), atol=1e-3)
    # ... while the gradient skips the quantiser.
    F.mse_loss(out.reconstruction, out.inputs).backward()
    encoder_grad = model.encoder.conv_in.weight.grad
    assert encoder_grad is not None and float(encoder_grad.abs().sum()) > 0
    # The reconstruction path passes through the straight-through estimator only:
    # the codebook gets no gradient from it.
    assert model.codebook.weight.grad is None or float(model.codebook.weight.grad.abs().sum()) == 0.0


def test_loss_terms_and_logs():
    model = _tokenizer()
    out = model.loss(_frames(2))
    assert out.loss.dim() == 0 and torch.isfinite(out.loss)
    for key in ("recon", "codebook", "commitment", "perceptual", "codebook_usage", "codebook_perplexity"):
        assert key in out.logs and not out.logs[key].requires_grad
    logs = out.logs
    expected = logs["recon"] + logs["codebook"] + model.config.commitment_weight * logs["commitment"]
    assert torch.allclose(out.loss.detach(), expected)
    assert 0 < float(logs["codebook_usage"]) <= 1
    assert 1 <= float(logs["codebook_perplexity"]) <= 128  # at most the number of tokens
    out.loss.backward()
    assert model.codebook.weight.grad is not None and float(model.codebook.weight.grad.abs().sum()) > 0


def test_few_optimisation_steps_reduce_loss():
    # At the paper's learning rate the reconstruction improves at once, while the
    # VQ terms grow slowly as the (tiny-initialised) codebook chases the encoder.
    model = _tokenizer()
    x = _smooth_frames(4)
    opt = torch.optim.AdamW(model.trainable_parameters(), lr=1e-4, weight_decay=0.01)
    losses, recons = [], []
    for _ in range(5):
        opt.zero_grad(set_to_none=True)
        out = model.loss(x)
        out.loss.backward()
        opt.step()
        losses.append(float(out.loss.detach()))
        recons.append(float(out.logs["recon"]))
    assert losses[-1] < 0.85 * losses[0], losses
    assert recons[-1] < 0.5 * recons[0], recons


def test_bf16_autocast_loss_is_finite():
    model = _tokenizer()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = model.loss(_frames(2))
    out.loss.backward()
    assert out.loss.dtype == torch.float32 and torch.isfinite(out.loss)


# ---------------------------------------------------------------------- perceptual loss


def test_lpips_is_frozen_and_zero_for_identical_images(lpips):
    assert all(not p.requires_grad for p in lpips.parameters())
    lpips.train()
    assert not lpips.training and not any(m.training for m in lpips.modules())
    x = torch.rand(2, 3, 64, 64) * 2 - 1
    d = lpips(x, x.clone())
    assert d.shape == (2,)
    assert torch.equal(d, torch.zeros(2))


def test_lpips_positive_for_different_images_and_gradients_reach_input_only(lpips):
    x = torch.rand(2, 3, 64, 64) * 2 - 1
    y = (torch.rand(2, 3, 64, 64) * 2 - 1).requires_grad_()
    d = lpips(x, y)
    assert bool((d > 0).all())
    d.sum().backward()
    assert y.grad is not None and torch.isfinite(y.grad).all() and float(y.grad.abs().sum()) > 0
    assert all(p.grad is None for p in lpips.parameters())


def test_tokenizer_with_perceptual_loss(lpips):
    torch.manual_seed(0)
    model = ImageTokenizer(ImageTokenizerConfig(perceptual_weight=1.0), perceptual=lpips)
    model.train()
    assert model.perceptual is lpips and not lpips.training
    out = model.loss(_frames(2))
    assert float(out.logs["perceptual"]) > 0
    logs = out.logs
    expected = logs["recon"] + logs["codebook"] + logs["commitment"] + logs["perceptual"]
    assert torch.allclose(out.loss.detach(), expected, rtol=1e-5)
    out.loss.backward()
    assert all(p.grad is None for p in lpips.parameters())
    assert model.encoder.conv_in.weight.grad is not None
    # Checkpoints leave the frozen network out, and load back strictly.
    state = model.state_dict()
    assert not any(k.startswith("perceptual.") for k in state)
    fresh = ImageTokenizer(ImageTokenizerConfig(perceptual_weight=1.0), perceptual=LPIPS.random_init(seed=1))
    fresh.load_state_dict(state)
    assert torch.equal(fresh.embedding_table, model.embedding_table)
    # ... and a state dict that does carry LPIPS weights does not overwrite the module's own.
    before = fresh.perceptual.features[0].weight.clone()
    fresh.load_state_dict({**state, "perceptual.features.0.weight": torch.zeros_like(before)})
    assert torch.equal(fresh.perceptual.features[0].weight, before)


def test_perceptual_weight_zero_builds_no_network(no_weights_anywhere):
    model = ImageTokenizer(ImageTokenizerConfig(perceptual_weight=0.0))
    assert model.perceptual is None
    assert float(model.loss(_frames(1)).logs["perceptual"]) == 0.0


# ---------------------------------------------------------------------- weight loading


def test_load_torchvision_and_lpips_format_files(tmp_path, lpips, no_weights_anywhere):
    folder = tmp_path / "weights"
    _save_upstream_format(lpips, folder)
    loaded = LPIPS.from_pretrained(folder)
    _assert_same_weights(loaded, lpips)
    assert all(not p.requires_grad for p in loaded.parameters()) and not loaded.training
    x, y = torch.rand(2, 1, 3, 32, 32) * 2 - 1
    assert torch.allclose(loaded(x, y), lpips(x, y))


def test_load_from_env_dir_with_upstream_lin_name(tmp_path, lpips, no_weights_anywhere, monkeypatch):
    folder = tmp_path / "env_weights"
    _save_upstream_format(lpips, folder, lin_name=LPIPS_LIN_ALT_FILENAME)
    monkeypatch.setenv(WEIGHTS_DIR_ENV, str(folder))
    _assert_same_weights(LPIPS.from_pretrained(), lpips)


def test_load_from_torch_hub_cache(tmp_path, lpips, no_weights_anywhere):
    _save_upstream_format(lpips, Path(torch.hub.get_dir()) / "checkpoints")
    _assert_same_weights(LPIPS.from_pretrained(None), lpips)


def test_load_combined_file_and_tokenizer_config_path(tmp_path, lpips, no_weights_anywhere):
    combined = tmp_path / "lpips_full.pth"
    torch.save(lpips.state_dict(), combined)
    _assert_same_weights(LPIPS.from_pretrained(combined), lpips)
    model = ImageTokenizer(ImageTokenizerConfig(perceptual_weights_path=str(combined)))
    assert model.perceptual is not None
    _assert_same_weights(model.perceptual, lpips)


def test_mismatched_weight_file_is_rejected(tmp_path, lpips, no_weights_anywhere):
    folder = tmp_path / "bad"
    _save_upstream_format(lpips, folder)
    vgg = torch.load(folder / VGG16_FILENAME, weights_only=True)
    del vgg["features.28.weight"]
    torch.save(vgg, folder / VGG16_FILENAME)
    with pytest.raises(ValueError, match="features.28.weight|28.weight"):
        LPIPS.from_pretrained(folder)


def test_missing_weights_give_actionable_error(no_weights_anywhere):
    with pytest.raises(FileNotFoundError) as info:
        LPIPS.from_pretrained()
    assert isinstance(info.value, PerceptualWeightsNotFoundError)
    message = str(info.value)
    assert "simulus fetch-weights" in message and "pip install --no-deps lpips" in message
    assert "perceptual_weight 0" in message
    assert VGG16_FILENAME in message and LPIPS_LIN_FILENAME in message
    assert WEIGHTS_DIR_ENV in message


def test_tokenizer_construction_fails_early_without_weights(no_weights_anywhere):
    with pytest.raises(PerceptualWeightsNotFoundError, match="perceptual_weight 0"):
        ImageTokenizer(ImageTokenizerConfig(perceptual_weight=1.0))
    with pytest.raises(PerceptualWeightsNotFoundError, match="does not exist"):
        ImageTokenizer(ImageTokenizerConfig(perceptual_weights_path=str(no_weights_anywhere / "nowhere")))


def test_fetch_script_verifies_local_files(tmp_path, lpips, no_weights_anywhere, monkeypatch):
    from simulus import fetch_weights as script

    folder = tmp_path / "fetched"
    _save_upstream_format(lpips, folder)

    def no_network(url, dest, timeout=60.0):  # the files exist: nothing may be downloaded
        raise AssertionError(f"unexpected download of {url}")

    monkeypatch.setattr(script, "download", no_network)
    # A random VGG file cannot carry torchvision's hash: verification must say so.
    with pytest.raises(RuntimeError, match="SHA-256"):
        script.main(["--dir", str(folder)])
    monkeypatch.setattr(script, "VGG16_SHA256_PREFIX", script.sha256_of(folder / VGG16_FILENAME)[:8])
    assert script.main(["--dir", str(folder)]) == 0


def test_multimodal_image_encoding_in_chunks_matches_one_batch():
    from simulus.nn.tokenizers.multimodal import MultiModalTokenizer, TokenizerConfig
    from simulus.spec import ModalitySpec, ObsSpec

    torch.manual_seed(0)
    spec = ObsSpec((ModalitySpec("image", (64, 64, 3)),))
    cfg = TokenizerConfig(image={"base_channels": 8, "embed_dim": 16, "codebook_size": 32, "perceptual_weight": 0.0},
                          encode_chunk=5)
    tok = MultiModalTokenizer(spec, cfg).eval()
    frames = torch.randint(0, 256, (3, 4, 64, 64, 3), dtype=torch.uint8)
    chunked = tok.encode({"image": frames})["image"]
    assert chunked.shape == (3, 4, 64)
    torch.testing.assert_close(chunked, tok.tokenizers["image"].encode(frames))


def test_simulus_fit_without_weights_says_one_paragraph_and_exits_2(no_weights_anywhere, capsys):
    """Issue 14: no traceback, both ways out named."""
    from simulus.cli import main

    with pytest.raises(SystemExit) as info:
        main(["fit", "--config", "tiny", "--data.env.id", "Breakout", "--model.tokenizer.image.perceptual_weight", "1",
              "--trainer.default_root_dir", str(no_weights_anywhere / "run")])
    err = capsys.readouterr().err
    assert info.value.code == 2
    assert "\nsimulus: The perceptual (LPIPS) loss needs pretrained weights" in "\n" + err and "Traceback" not in err
    assert "simulus fetch-weights" in err and "perceptual_weight 0" in err


# ---------------------------------------------------------------------- codebook restarts (not in SPEC 2)
def _small(**overrides) -> ImageTokenizer:
    """A 4x4-token tokenizer as the learning suite's (16 tokens a frame)."""
    cfg = dict(base_channels=16, channel_mult=(1, 2, 4, 4, 4), embed_dim=16, codebook_size=64)
    return _tokenizer(**{**cfg, **overrides})


def test_codebook_restarts_are_off_by_default_as_in_the_paper():
    model = _small()
    assert model.config.restart_unused_codes == 0.0
    assert not hasattr(model, "code_usage") and "code_usage" not in model.state_dict()
    before = model.codebook.weight.detach().clone()
    model.loss(_smooth_frames(2))
    assert model.restart_unused_codes() is None
    assert torch.equal(model.codebook.weight, before)


def test_restart_moves_unused_entries_onto_the_batch_encoder_outputs():
    model = _small(restart_unused_codes=1.0, usage_decay=0.5)
    x = _smooth_frames(4)  # 4 frames x 16 tokens = 64 assignments, a uniform share of 1 per entry
    out = model(x)
    candidates = out.z.detach().permute(0, 2, 3, 1).reshape(-1, model.config.embed_dim)
    counts = torch.bincount(out.tokens.flatten(), minlength=64).float()
    before = model.codebook.weight.detach().clone()
    model.loss(x)
    dead = model.restart_unused_codes()
    assert dead is not None and dead.dtype == torch.bool and dead.shape == (64,)
    # running mean after one update: 0.5 * 1 (the uniform start) + 0.5 * count; below 1 <=> unused
    assert torch.equal(dead, counts == 0) and 0 < int(dead.sum()) < 64
    after = model.codebook.weight.detach()
    assert torch.equal(after[~dead], before[~dead])
    assert torch.cdist(after[dead], candidates, compute_mode="donot_use_mm_for_euclid_dist").min(dim=1).values.max() < 1e-5  # each is one of the outputs
    assert torch.allclose(model.code_usage[dead], torch.ones(int(dead.sum())))  # starts again at the share
    assert model.restart_unused_codes() is None  # one restart per training loss
    model.eval()
    model.loss(x)
    assert model.restart_unused_codes() is None  # evaluation losses restart nothing
    state = model.state_dict()
    assert torch.equal(state["code_usage"], model.code_usage)
    fresh = _small(restart_unused_codes=1.0, usage_decay=0.5)
    fresh.load_state_dict(state)
    assert torch.equal(fresh.code_usage, model.code_usage)


def _square_frames(batch: int, seed: int = 1) -> torch.Tensor:
    """White frames with one small coloured square each: mostly the same patch, as a
    rendered CartPole frame is, where a plain VQ-VAE's codebook collapses."""
    g = torch.Generator().manual_seed(seed)
    x = torch.full((batch, 64, 64, 3), 255, dtype=torch.uint8)
    for i in range(batch):
        r, c = torch.randint(0, 56, (2,), generator=g).tolist()
        x[i, r:r + 8, c:c + 8] = torch.randint(0, 200, (3,), generator=g).to(torch.uint8)
    return x


def test_restarts_keep_more_of_the_codebook_in_use():
    def perplexity_after_training(restart: float) -> float:
        model = _small(restart_unused_codes=restart, usage_decay=0.8)  # a short memory for a short test
        opt = torch.optim.AdamW(model.trainable_parameters(), lr=3e-4, weight_decay=0.01)
        x = _square_frames(16)
        for _ in range(60):
            opt.zero_grad(set_to_none=True)
            model.loss(x).loss.backward()
            opt.step()
            model.restart_unused_codes()
        return float(model.loss(x).logs["codebook_perplexity"])

    plain, restarted = perplexity_after_training(0.0), perplexity_after_training(1.0)
    assert plain < 10 and restarted > 4 * plain, (plain, restarted)  # measured: 5.1 and 43.1 of 64


def test_error_weighted_restarts_land_where_the_codebook_fits_worst():
    """restart_draw: error draws a restarted entry's vector in proportion to the output's
    squared distance to its nearest entry: with one entry on the white background that most
    patches show (patch-local encoding gives them one and the same vector), no restart lands
    there, where uniform draws put most of them."""
    def restarted_on_background(draw: str) -> tuple[int, int]:
        torch.manual_seed(0)
        model = _small(restart_unused_codes=1.0, usage_decay=0.5, patch_local=True, restart_draw=draw)
        x = _square_frames(4)  # 64 patches, 4 of them (or a few more) not white
        with torch.no_grad():
            background = model(torch.full((1, 64, 64, 3), 255, dtype=torch.uint8)).z[0, :, 0, 0]
            model.codebook.weight[0] = background
        model.loss(x)
        dead = model.restart_unused_codes()
        on_background = (model.codebook.weight[dead] - background).abs().amax(1) < 1e-6
        return int(on_background.sum()), int(dead.sum())

    uniform, error = restarted_on_background("uniform"), restarted_on_background("error")
    assert uniform[1] > 30 and uniform[0] > uniform[1] // 2, uniform
    assert error[1] > 30 and error[0] == 0, error
    assert _small().config.restart_draw == "uniform"


@pytest.mark.parametrize("bad", [dict(restart_unused_codes=-1.0), dict(usage_decay=1.0), dict(usage_decay=0.0),
                                 dict(restart_draw="kmeans")])
def test_restart_settings_are_checked(bad):
    with pytest.raises(ValueError, match=next(iter(bad))):
        ImageTokenizerConfig(perceptual_weight=0.0, **bad)


# ---------------------------------------------------------------------- patch-local encoder (not in SPEC 2)
def test_patch_local_encoding_is_off_by_default_as_in_the_paper():
    """The paper's encoder sees the whole frame: a change in one corner moves the encoder
    features of patches far from it (which is what makes static patches' tokens change)."""
    model = _small()
    assert model.config.patch_local is False
    x = _square_frames(1)
    y = x.clone()
    y[0, :8, :8] = 0  # top-left patch only
    with torch.no_grad():
        far = (model.encoder_features(x) - model.encoder_features(y))[0, :, 2:, 2:]
    assert far.abs().max() > 1e-4


def test_patch_local_tokens_of_a_patch_depend_on_its_pixels_only():
    model = _small(patch_local=True)
    x = _square_frames(3)
    y = x.clone()
    y[:, 20:28, 36:44] = torch.tensor([10, 200, 30], dtype=torch.uint8)  # inside patch (row 1, col 2)
    with torch.no_grad():
        diff = (model.encoder_features(x) - model.encoder_features(y)).abs().amax(dim=(0, 1))  # (4, 4)
    changed = diff > 0
    assert changed[1, 2] and changed.sum() == 1, diff


def test_patch_local_features_equal_encoding_each_patch_alone():
    model = _small(patch_local=True)
    x = _square_frames(2)
    with torch.no_grad():
        z = model.encoder_features(x)                        # (2, D, 4, 4)
        for r, c in [(0, 0), (1, 3), (3, 2)]:
            patch = x[:, 16 * r:16 * r + 16, 16 * c:16 * c + 16]
            h = patch.permute(0, 3, 1, 2).float().mul(2 / 255).sub(1)
            alone = model.encoder.local(h)                    # (2, D, 1, 1)
            torch.testing.assert_close(z[:, :, r, c], alone[:, :, 0, 0], rtol=1e-5, atol=1e-5)
    tokens = model.encode(x)
    out = model(x)
    assert torch.equal(out.tokens, tokens) and out.reconstruction.shape == (2, 3, 64, 64)


# ---------------------------------------------------------------------- foreground-weighted reconstruction (not in SPEC 2)
def test_foreground_weight_is_off_by_default_and_then_the_loss_is_the_papers():
    model = _small()
    assert model.config.foreground_weight == 0.0
    x = _square_frames(4)
    torch.manual_seed(0)
    plain = model.loss(x)
    weighted = _small(foreground_weight=0.0)
    weighted.load_state_dict(model.state_dict())
    torch.manual_seed(0)
    again = weighted.loss(x)
    assert torch.equal(plain.loss, again.loss)
    out = model(x)
    expected = (F.mse_loss(out.reconstruction.float(), out.inputs) + F.mse_loss(out.z_q, out.z)
                + F.mse_loss(out.z, out.z_q))
    assert torch.allclose(plain.loss, expected)


def test_foreground_weight_weighs_the_pixels_that_differ_from_the_batch_median():
    """The same squared error costs more on a pixel of a frame's small square (away from the
    batch's median, the white background) than on a background pixel; the weighted mean
    divides by the mean weight, so a uniform error costs what plain MSE charges."""
    model = _small(foreground_weight=10.0)
    target, _ = model._preprocess(_square_frames(4))  # (N, C, H, W) in [-1, 1], as loss() sees frames
    square = (target[0] < 0.99).any(0)  # frame 0's square
    r, c = [int(i[0]) for i in torch.nonzero(square, as_tuple=True)]
    on_square, on_background = target.clone(), target.clone()
    on_square[0, :, r, c] += 0.5
    on_background[0, :, 63 if r < 32 else 0, 63 if c < 32 else 0] += 0.5
    assert model._foreground_mse(on_square, target) > 10 * model._foreground_mse(on_background, target)
    uniform = target + 0.1
    assert torch.allclose(model._foreground_mse(uniform, target), F.mse_loss(uniform, target))
    # the logged recon stays the plain MSE
    x = _square_frames(4)
    out = model(x)
    assert torch.allclose(model.loss(x).logs["recon"], F.mse_loss(out.reconstruction.float(), out.inputs))


def test_foreground_weight_is_checked():
    with pytest.raises(ValueError, match="foreground_weight"):
        ImageTokenizerConfig(perceptual_weight=0.0, foreground_weight=-1.0)
