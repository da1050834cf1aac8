"""LPIPS perceptual distance on a frozen VGG16 backbone, in plain torch.

This is an independent implementation of the "learned perceptual image patch
similarity" (Zhang et al., 2018, v0.1, VGG variant) used as the perceptual term of
the image tokenizer's loss. It needs two sets of pretrained weights that are not
shipped with this package:

* the torchvision VGG16 ImageNet weights (``vgg16-397923af.pth``, a state dict whose
  ``features.N.weight`` / ``features.N.bias`` keys load directly into
  :attr:`LPIPS.features`), and
* the LPIPS v0.1 linear calibration layers for VGG (the ``lpips`` package's
  ``weights/v0.1/vgg.pth``, keys ``lin0.model.1.weight`` .. ``lin4.model.1.weight``).

:meth:`LPIPS.from_pretrained` finds them on disk (never on the network) and raises
:class:`PerceptualWeightsNotFoundError` with instructions when they are absent;
``simulus fetch-weights`` downloads them on a connected machine.
:meth:`LPIPS.random_init` builds an untrained instance for tests and timing.

Everything here is frozen: parameters have ``requires_grad=False`` and the module
stays in eval mode even when a parent calls ``.train()``. Gradients still flow to
the *inputs*, which is what a perceptual loss needs.
"""

from __future__ import annotations

import importlib.util
import os
from collections.abc import Iterable, Mapping
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

__all__ = [
    "LPIPS",
    "LPIPS_LIN_ALT_FILENAME",
    "LPIPS_LIN_FILENAME",
    "LPIPS_LIN_URL",
    "PerceptualWeightsNotFoundError",
    "VGG16_FILENAME",
    "VGG16_URL",
    "WEIGHTS_DIR_ENV",
    "default_weights_dir",
    "vgg16_features",
]

#: File name of the torchvision VGG16 ImageNet weights (as cached by ``torch.hub``).
VGG16_FILENAME = "vgg16-397923af.pth"
#: Where torchvision publishes that file; the name's suffix is a SHA-256 prefix.
VGG16_URL = f"https://download.pytorch.org/models/{VGG16_FILENAME}"
#: File name under which the LPIPS v0.1 VGG linear layers are looked up and stored.
LPIPS_LIN_FILENAME = "lpips_vgg_v0.1.pth"
#: Other accepted name for that file inside a weights folder (its upstream name).
LPIPS_LIN_ALT_FILENAME = "vgg.pth"
#: Upstream location of the LPIPS v0.1 VGG linear layers.
LPIPS_LIN_URL = "https://raw.githubusercontent.com/richzhang/PerceptualSimilarity/master/lpips/weights/v0.1/vgg.pth"
#: Environment variable naming a folder that holds both weight files.
WEIGHTS_DIR_ENV = "SIMULUS_WEIGHTS_DIR"

# VGG16 "D" configuration: output channels per conv, "M" for a 2x2 max-pool.
_VGG16_CFG: tuple[int | str, ...] = (64, 64, "M", 128, 128, "M", 256, 256, 256, "M", 512, 512, 512, "M", 512, 512, 512, "M")
# Indices in ``features`` of the ReLUs LPIPS taps: relu1_2, relu2_2, relu3_3, relu4_3, relu5_3.
_TAP_INDICES: tuple[int, ...] = (3, 8, 15, 22, 29)
_TAP_CHANNELS: tuple[int, ...] = (64, 128, 256, 512, 512)
# LPIPS "ScalingLayer": maps [-1, 1] images to the statistics VGG was trained on.
_SHIFT = (-0.030, -0.088, -0.188)
_SCALE = (0.458, 0.448, 0.450)


class PerceptualWeightsNotFoundError(FileNotFoundError):
    """Pretrained LPIPS / VGG16 weights are required but not available locally."""


def default_weights_dir() -> Path:
    """The torch hub checkpoint folder (``$TORCH_HOME/hub/checkpoints``, by default
    ``~/.cache/torch/hub/checkpoints``), where torchvision caches VGG16 too."""
    return Path(torch.hub.get_dir()) / "checkpoints"


def vgg16_features() -> nn.Sequential:
    """The convolutional ``features`` stack of VGG16, laid out exactly like
    torchvision's (same module indices), so its state-dict keys match."""
    layers: list[nn.Module] = []
    in_channels = 3
    for v in _VGG16_CFG:
        if v == "M":
            layers.append(nn.MaxPool2d(kernel_size=2, stride=2))
        else:
            layers.append(nn.Conv2d(in_channels, int(v), kernel_size=3, padding=1))
            layers.append(nn.ReLU(inplace=True))
            in_channels = int(v)
    return nn.Sequential(*layers)


class _LinLayer(nn.Module):
    """LPIPS per-layer calibration: a 1x1 conv to one channel, no bias.

    ``model`` is ``Sequential(Dropout, Conv2d)`` so the state-dict key is
    ``model.1.weight``, as in the upstream weight files. The dropout is inert
    because :class:`LPIPS` is always in eval mode.
    """

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.model = nn.Sequential(nn.Dropout(p=0.5), nn.Conv2d(channels, 1, kernel_size=1, bias=False))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.model(x)


def _unit_normalize(x: torch.Tensor) -> torch.Tensor:
    """Scale every spatial feature vector (dim 1) to unit L2 norm.

    ``torch.linalg.vector_norm`` has a zero-safe backward (an all-zero ReLU
    feature vector gets gradient 0, not NaN); the ``1e-10`` matches LPIPS.
    """
    return x / (torch.linalg.vector_norm(x, dim=1, keepdim=True) + 1e-10)


def _load_file(path: Path) -> dict[str, torch.Tensor]:
    state = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(state, Mapping):
        raise ValueError(f"{path} does not hold a state dict (got {type(state).__name__})")
    # Strip a DataParallel prefix, should a file carry one.
    return {k.removeprefix("module."): v for k, v in state.items()}


def _lpips_package_lin_file() -> Path | None:
    """The VGG v0.1 linear weights shipped in the ``lpips`` wheel, if installed.

    Located via ``importlib.util.find_spec`` so that ``lpips`` (which imports
    torchvision) is never imported.
    """
    try:
        spec = importlib.util.find_spec("lpips")
    except (ImportError, ValueError):
        return None
    if spec is None or not spec.submodule_search_locations:
        return None
    for root in spec.submodule_search_locations:
        candidate = Path(root) / "weights" / "v0.1" / "vgg.pth"
        if candidate.is_file():
            return candidate
    return None


class LPIPS(nn.Module):
    """LPIPS distance (VGG16, v0.1) between two image batches in ``[-1, 1]``.

    ``forward(x, y)`` takes ``(B, 3, H, W)`` tensors and returns ``(B,)``: for each
    of the five taps (relu1_2 .. relu5_3) the features of both images are
    unit-normalised along channels, their squared difference is weighted by the
    1x1 linear layer ``lin{i}``, averaged over space, and the five values summed.
    Identical inputs give exactly 0.

    Construct with :meth:`from_pretrained` (real weights from disk) or
    :meth:`random_init` (untrained, for tests and benchmarks).
    """

    def __init__(self) -> None:
        super().__init__()
        self.register_buffer("shift", torch.tensor(_SHIFT).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("scale", torch.tensor(_SCALE).view(1, 3, 1, 1), persistent=False)
        self.features = vgg16_features()
        self.lin0 = _LinLayer(_TAP_CHANNELS[0])
        self.lin1 = _LinLayer(_TAP_CHANNELS[1])
        self.lin2 = _LinLayer(_TAP_CHANNELS[2])
        self.lin3 = _LinLayer(_TAP_CHANNELS[3])
        self.lin4 = _LinLayer(_TAP_CHANNELS[4])
        self._reset_parameters()
        self._freeze()

    # ------------------------------------------------------------------ construction
    @classmethod
    def random_init(cls, seed: int | None = None) -> LPIPS:
        """An LPIPS with untrained weights: VGG convs Kaiming-initialised like
        torchvision's, linear layers positive (so distinct images score > 0).
        Meaningless as a perceptual metric, fine for tests and timing."""
        if seed is None:
            return cls()
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            return cls()

    @classmethod
    def from_pretrained(cls, path: str | os.PathLike[str] | None = None) -> LPIPS:
        """Build an LPIPS with the pretrained VGG16 and LPIPS v0.1 weights.

        Nothing is downloaded. ``path`` may be

        * a folder holding ``vgg16-397923af.pth`` and ``lpips_vgg_v0.1.pth``
          (or the upstream name ``vgg.pth``), or
        * one file holding a full :class:`LPIPS` state dict (both key sets),
          e.g. written by ``torch.save(lpips.state_dict(), file)``.

        Without ``path``, and for anything ``path`` lacks, the folders
        ``$SIMULUS_WEIGHTS_DIR`` and the torch hub cache
        (:func:`default_weights_dir`) are searched, and for the linear layers
        finally the installed ``lpips`` package (optional).

        Raises:
            PerceptualWeightsNotFoundError: a required file is absent; the
                message says how to fetch or place the files, or how to train
                without the perceptual loss.
        """
        model = cls()
        vgg_state: Mapping[str, torch.Tensor] | None = None
        lin_state: Mapping[str, torch.Tensor] | None = None
        folders: list[Path] = []
        if path is not None:
            p = Path(path).expanduser()
            if p.is_file():
                combined = _load_file(p)
                if any(k.startswith("features.") for k in combined):
                    vgg_state = combined
                if any(k.startswith("lin") for k in combined):
                    lin_state = combined
                if vgg_state is None and lin_state is None:
                    raise ValueError(f"{p} holds neither VGG16 (features.*) nor LPIPS (lin*) weights")
            elif p.is_dir():
                folders.append(p)
            else:
                raise PerceptualWeightsNotFoundError(
                    f"perceptual weights path {str(p)!r} does not exist.\n" + _how_to_fix(default_weights_dir())
                )
        env_dir = os.environ.get(WEIGHTS_DIR_ENV)
        if env_dir:
            folders.append(Path(env_dir).expanduser())
        folders.append(default_weights_dir())

        searched_vgg: list[str] = []
        searched_lin: list[str] = []
        if vgg_state is None:
            vgg_file = _first_existing(folders, (VGG16_FILENAME,), searched_vgg)
            vgg_state = _load_file(vgg_file) if vgg_file is not None else None
        if lin_state is None:
            lin_file = _first_existing(folders, (LPIPS_LIN_FILENAME, LPIPS_LIN_ALT_FILENAME), searched_lin)
            if lin_file is None:
                lin_file = _lpips_package_lin_file()
                searched_lin.append("the installed `lpips` package (weights/v0.1/vgg.pth)")
            lin_state = _load_file(lin_file) if lin_file is not None else None

        missing = []
        if vgg_state is None:
            missing.append(f"  - VGG16 ImageNet backbone {VGG16_FILENAME!r}; looked in: {', '.join(searched_vgg)}")
        if lin_state is None:
            missing.append(f"  - LPIPS v0.1 VGG linear layers {LPIPS_LIN_FILENAME!r}; looked in: {', '.join(searched_lin)}")
        if missing:
            raise PerceptualWeightsNotFoundError(
                "The perceptual (LPIPS) loss needs pretrained weights that were not found locally:\n"
                + "\n".join(missing)
                + "\n"
                + _how_to_fix(default_weights_dir())
            )
        assert vgg_state is not None and lin_state is not None
        model.load_vgg_state_dict(vgg_state)
        model.load_lin_state_dict(lin_state)
        return model

    def load_vgg_state_dict(self, state_dict: Mapping[str, torch.Tensor]) -> None:
        """Load torchvision-format VGG16 weights (``features.N.weight/bias``).

        Other keys (``classifier.*``, ``lin*``) are ignored; every conv of
        :attr:`features` must be present with the right shape.
        """
        sub = {k[len("features.") :]: v for k, v in state_dict.items() if k.startswith("features.")}
        self._strict_load(self.features, sub, "VGG16 features")

    def load_lin_state_dict(self, state_dict: Mapping[str, torch.Tensor]) -> None:
        """Load lpips-format linear layers (``lin0.model.1.weight`` .. ``lin4``)."""
        for i in range(len(_TAP_CHANNELS)):
            prefix = f"lin{i}."
            sub = {k[len(prefix) :]: v for k, v in state_dict.items() if k.startswith(prefix)}
            self._strict_load(getattr(self, f"lin{i}"), sub, f"LPIPS lin{i}")

    @staticmethod
    def _strict_load(module: nn.Module, state: Mapping[str, torch.Tensor], what: str) -> None:
        expected = set(module.state_dict())
        missing = sorted(expected - set(state))
        unexpected = sorted(set(state) - expected)
        if missing or unexpected:
            raise ValueError(f"{what}: weight file does not match (missing {missing}, unexpected {unexpected})")
        with torch.no_grad():
            for name, tensor in module.state_dict().items():
                if tensor.shape != state[name].shape:
                    raise ValueError(f"{what}: {name} has shape {tuple(state[name].shape)}, expected {tuple(tensor.shape)}")
                tensor.copy_(state[name])

    def _reset_parameters(self) -> None:
        for m in self.features:
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
                nn.init.zeros_(m.bias)
        for i, c in enumerate(_TAP_CHANNELS):
            nn.init.uniform_(getattr(self, f"lin{i}").model[1].weight, 0.0, 2.0 / c)

    def _freeze(self) -> None:
        for p in self.parameters():
            p.requires_grad_(False)
        super().train(False)

    def train(self, mode: bool = True) -> LPIPS:
        """Always stays in eval mode: the network is a fixed metric."""
        return super().train(False)

    # ------------------------------------------------------------------ computation
    def _taps(self, x: torch.Tensor) -> list[torch.Tensor]:
        h = (x - self.shift) / self.scale
        taps = []
        last = _TAP_INDICES[-1]
        for i, layer in enumerate(self.features):
            h = layer(h)
            if i in _TAP_INDICES:
                taps.append(h)
            if i == last:
                break
        return taps

    def forward(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """Per-sample LPIPS distance ``(B,)`` between ``x`` and ``y`` in ``[-1, 1]``."""
        if x.shape != y.shape or x.dim() != 4 or x.shape[1] != 3:
            raise ValueError(f"LPIPS expects two (B, 3, H, W) tensors of equal shape, got {tuple(x.shape)} and {tuple(y.shape)}")
        total = x.new_zeros(x.shape[0], dtype=torch.float32)
        for i, (fx, fy) in enumerate(zip(self._taps(x), self._taps(y), strict=True)):
            diff = (_unit_normalize(fx.float()) - _unit_normalize(fy.float())).square()
            weight = getattr(self, f"lin{i}").model[1].weight
            # The 1x1 conv followed by a spatial mean equals a weighted channel sum of
            # the spatially averaged difference; computing it that way is cheaper.
            total = total + F.linear(diff.mean(dim=(2, 3)), weight.flatten(1).float()).squeeze(1)
        return total


def _first_existing(folders: Iterable[Path], names: Iterable[str], searched: list[str]) -> Path | None:
    names = tuple(names)
    for folder in folders:
        searched.append(str(folder))
        for name in names:
            candidate = folder / name
            if candidate.is_file():
                return candidate
    return None


def _how_to_fix(cache_dir: Path) -> str:
    return (
        "Two ways out: run `simulus fetch-weights` on a machine with internet access (it puts both files in "
        f"{cache_dir}; copy that folder to offline machines, or name it by ${WEIGHTS_DIR_ENV} or the tokenizer's "
        "`perceptual_weights_path`; `pip install --no-deps lpips` also provides the LPIPS layers), or train without "
        "the perceptual loss: --model.tokenizer.image.perceptual_weight 0."
    )
