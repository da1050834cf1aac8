"""Plain descriptions of observation and action spaces.

Everything below the environment layer (tokenizers, world model, controller)
sees observations only through these specs, never through gymnasium. An
observation is a ``dict`` keyed by modality kind, at most one entry per kind,
always in the order of :data:`MODALITY_ORDER`:

==============  ======================  =================================
kind            array (one time step)   ``ModalitySpec`` fields
==============  ======================  =================================
``image``       uint8 ``(H, W, 3)``     ``shape=(H, W, 3)``
``vector``      float32 ``(n,)``        ``shape=(n,)``
``categorical`` int64 ``(n,)``          ``shape=(n,)``, ``vocab`` one size per variable
``grid``        int64 ``(m, n, C)``     ``shape=(m, n)``, ``vocab`` one size per channel
==============  ======================  =================================

Actions are either ``discrete`` (one integer in ``[0, n)``) or ``continuous``
(``n`` floats in ``[-1, 1]``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

MODALITY_ORDER: tuple[str, ...] = ("image", "vector", "categorical", "grid")
ModalityKind = Literal["image", "vector", "categorical", "grid"]


@dataclass(frozen=True)
class ModalitySpec:
    kind: ModalityKind
    shape: tuple[int, ...]
    vocab: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        if self.kind not in MODALITY_ORDER:
            raise ValueError(f"unknown modality kind {self.kind!r}; expected one of {MODALITY_ORDER}")
        if self.kind == "image" and (len(self.shape) != 3 or self.shape[2] != 3):
            raise ValueError(f"image modality needs shape (H, W, 3), got {self.shape}")
        if self.kind in ("vector", "categorical") and len(self.shape) != 1:
            raise ValueError(f"{self.kind} modality needs a 1-D shape, got {self.shape}")
        if self.kind == "categorical" and len(self.vocab) != self.shape[0]:
            raise ValueError(f"categorical modality needs one vocab size per variable: shape {self.shape}, vocab {self.vocab}")
        if self.kind == "grid" and (len(self.shape) != 2 or not self.vocab):
            raise ValueError(f"grid modality needs shape (m, n) and one vocab size per channel, got {self.shape}, {self.vocab}")
        if any(v < 1 for v in self.vocab):
            raise ValueError(f"vocab sizes must be positive, got {self.vocab}")

    @property
    def array_shape(self) -> tuple[int, ...]:
        """Shape of one time step's array for this modality."""
        if self.kind == "grid":
            return (*self.shape, len(self.vocab))
        return self.shape


@dataclass(frozen=True)
class ObsSpec:
    modalities: tuple[ModalitySpec, ...]

    def __post_init__(self) -> None:
        kinds = [m.kind for m in self.modalities]
        if not kinds:
            raise ValueError("an observation needs at least one modality")
        if len(set(kinds)) != len(kinds):
            raise ValueError(f"at most one modality per kind, got {kinds}")
        if kinds != sorted(kinds, key=MODALITY_ORDER.index):
            raise ValueError(f"modalities must follow the order {MODALITY_ORDER}, got {kinds}")

    @property
    def kinds(self) -> tuple[str, ...]:
        return tuple(m.kind for m in self.modalities)

    def __getitem__(self, kind: str) -> ModalitySpec:
        for m in self.modalities:
            if m.kind == kind:
                return m
        raise KeyError(kind)

    def __contains__(self, kind: object) -> bool:
        return any(m.kind == kind for m in self.modalities)


@dataclass(frozen=True)
class ActionSpec:
    kind: Literal["discrete", "continuous"]
    n: int  # number of actions (discrete) or action dimensions (continuous)

    def __post_init__(self) -> None:
        if self.kind not in ("discrete", "continuous"):
            raise ValueError(f"unknown action kind {self.kind!r}")
        if self.n < 1:
            raise ValueError(f"action size must be positive, got {self.n}")
