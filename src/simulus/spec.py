"""Plain descriptions of observation and action spaces.

Everything below the environment layer (tokenizers, world model, controller)
sees observations only through these specs, never through gymnasium. An
observation is a ``dict`` keyed by modality kind, at most one entry per kind,
always in the fixed order of the kinds (:func:`simulus.modalities.modality_order`).
The kinds are the records of the modality registry (:mod:`simulus.modalities`),
which also validates each kind's ``ModalitySpec`` and gives its array shape; the
built-in ones:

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

from .modalities import get_modality, modality_order

MODALITY_ORDER: tuple[str, ...] = modality_order()
"""The kinds registered when this module was imported (the built-in ones), in order.
Code reads :func:`simulus.modalities.modality_order`, which sees later registrations."""
ModalityKind = str  # a kind of the modality registry (simulus.modalities)


@dataclass(frozen=True)
class ModalitySpec:
    kind: ModalityKind
    shape: tuple[int, ...]
    vocab: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        get_modality(self.kind).check(self)  # an unknown kind: ValueError naming the known ones
        if any(v < 1 for v in self.vocab):
            raise ValueError(f"vocab sizes must be positive, got {self.vocab}")

    @property
    def array_shape(self) -> tuple[int, ...]:
        """Shape of one time step's array for this modality."""
        return get_modality(self.kind).array_shape(self)


@dataclass(frozen=True)
class ObsSpec:
    modalities: tuple[ModalitySpec, ...]

    def __post_init__(self) -> None:
        kinds = [m.kind for m in self.modalities]
        if not kinds:
            raise ValueError("an observation needs at least one modality")
        if len(set(kinds)) != len(kinds):
            raise ValueError(f"at most one modality per kind, got {kinds}")
        if kinds != sorted(kinds, key=lambda kind: get_modality(kind).order):
            raise ValueError(f"modalities must follow the order {modality_order()}, got {kinds}")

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
