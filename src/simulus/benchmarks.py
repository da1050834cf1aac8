"""The benchmarks Simulus knows, one :class:`Benchmark` record each: the one place a
benchmark's name, title, env ids, task list, score normalisation, report labels and
maker are written down.

:data:`BENCHMARKS` (``atari``, ``dmc``, ``craftax``, ``gym``, in that order) is read by
the env registry (:func:`simulus.envs.registry.make_env` dispatches on it), the score
code (:mod:`simulus.evaluation.scores`), result validation
(:mod:`simulus.evaluation.results`), the report and the sweep; adding a benchmark is
adding one record here (and its baseline files under ``evaluation/baselines/<name>/``,
if it ships any).

This module is import-light (standard library only, as :mod:`simulus.sweep` and
:mod:`simulus.evaluation.results` import it): a record names its functions (env-id
recogniser, maker, normaliser, ...) as ``"module:function"`` strings, imported only
when called (:func:`resolve`); a callable works too.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import Any, Callable

__all__ = [
    "BENCHMARKS",
    "CRAFTAX_MAX_REWARD",
    "CRAFTAX_TASK",
    "DMC_MAX_RETURN",
    "FALLBACK",
    "Benchmark",
    "benchmark",
    "benchmark_of",
    "env_kind",
    "resolve",
    "resolve_env",
]

DMC_MAX_RETURN = 1000.0
"""Maximum episode return of a DMC task: the DMC normaliser."""

CRAFTAX_MAX_REWARD = 226.0
"""Maximum episode reward of ``Craftax-Symbolic-v1``: the Craftax normaliser."""

CRAFTAX_TASK = "Craftax-Symbolic-v1"
"""The single Craftax task; the published Craftax runs are filed under it."""


@dataclass(frozen=True)
class Benchmark:
    """One benchmark. Functions are ``"module:function"`` names (or callables), imported
    only when called, so that the registry stays import-light."""

    name: str
    """Key everywhere: ``results.json``'s ``benchmark``, ``--benchmark``, ``baselines/<name>/``,
    the run directory ``runs/<name>/`` of the envs its maker builds."""
    title: str
    """How reports name it: ``Atari 100K``."""
    normalization: str
    """Long description of the normalised score (``report.json``'s ``normalization``, report.md)."""
    score_label: str
    """Short axis label of the normalised score in the report's figures."""
    normaliser: float | str | Callable[..., Any] | None = None
    """How a raw return becomes the normalised score: a number to divide it by (DMC: 1000),
    a function ``(task, score) -> normalised`` (Atari: human-normalised), or None for raw
    returns (then the report shows no optimality gap)."""
    tasks: tuple[str, ...] = ()
    """The tasks of a complete result, when written out (Craftax)."""
    tasks_file: str | None = None
    """Else the stem of the shipped ``baselines/<name>/<stem>.json`` whose keys (sorted) are
    the tasks (Atari: ``HUMAN``, DMC: ``Simulus``). With neither, the benchmark has no task
    list: every env id is its own task (``gym``)."""
    task_aliases: tuple[tuple[str, str], ...] = ()
    """``(spelling, task)`` pairs that name a task besides its own name (matched like task
    names: case and punctuation ignored)."""
    id_prefixes: tuple[str, ...] = ()
    """Namespaces stripped from an env id (``ALE/Pong-v5``) before it is matched to a task."""
    resolve_id: str | Callable[[str], str | None] | None = None
    """Function ``env_id -> canonical id | None``: the id as runs name it when this benchmark's
    maker builds ``env_id``, else None. None for the fallback (:data:`FALLBACK`)."""
    resolve_rank: int = 0
    """Order in which :func:`env_kind` asks the records' ``resolve_id`` (lowest first, ties in
    registry order): Atari's comes last, as it may import ale-py."""
    scored: str | Callable[[str], bool] | None = None
    """Function ``env_id -> bool``: whether a run of an id this maker builds is scored in this
    benchmark; the others report raw returns under :data:`FALLBACK` (the ALE games outside
    Atari 100K). None: all of them."""
    maker: str | Callable[..., Any] | None = None
    """Function ``(cfg: EnvConfig, *, train: bool, seed: int | None) -> gymnasium.Env`` that
    builds its envs (with canonical dict observations)."""
    baselines: str | None = None
    """Layout of the published baselines shipped in ``baselines/<name>/``: ``"finals"``
    (``<Method>.json``: task -> per-seed final scores, optional ``<Method>_curves.json``),
    ``"curves"`` (Craftax: training curves of its one task), or None: none shipped."""
    reference_scores: str | Callable[[str], tuple[float, float]] | None = None
    """Function ``task -> (random, human)`` when the normalised score is human-normalised:
    the report then lists both per task and counts the tasks above human level."""

    @property
    def normalised(self) -> bool:
        """Whether scores are normalised (not raw returns)."""
        return self.normaliser is not None

    @property
    def has_tasks(self) -> bool:
        """Whether the benchmark has a task list (``simulus sweep --tasks all``)."""
        return bool(self.tasks) or self.tasks_file is not None


BENCHMARKS: dict[str, Benchmark] = {
    b.name: b
    for b in (
        Benchmark(
            name="atari",
            title="Atari 100K",
            normalization="human-normalised score (score - random) / (human - random)",
            score_label="human-normalised score",
            normaliser="simulus.evaluation.scores:human_normalized_score",
            tasks_file="HUMAN",
            id_prefixes=("ALE",),
            resolve_id="simulus.envs.registry:_atari_game",
            resolve_rank=1,
            scored="simulus.envs.atari:is_atari_100k_game",
            maker="simulus.envs.registry:_make_atari",
            baselines="finals",
            reference_scores="simulus.evaluation.scores:atari_reference",
        ),
        Benchmark(
            name="dmc",
            title="DMC proprioception 500K",
            normalization=f"return / {DMC_MAX_RETURN:g}",
            score_label=f"return / {DMC_MAX_RETURN:g}",
            normaliser=DMC_MAX_RETURN,
            tasks_file="Simulus",
            id_prefixes=("dmc", "dm_control"),
            resolve_id="simulus.envs.registry:_dmc_task",
            maker="simulus.envs.registry:_make_dmc",
            baselines="finals",
        ),
        Benchmark(
            name="craftax",
            title="Craftax-1M",
            normalization=f"return / {CRAFTAX_MAX_REWARD:g} (fraction of the maximum reward; x100 = % of max)",
            score_label=f"return / {CRAFTAX_MAX_REWARD:g} (fraction of max)",
            normaliser=CRAFTAX_MAX_REWARD,
            tasks=(CRAFTAX_TASK,),
            task_aliases=(("Craftax-Symbolic", CRAFTAX_TASK), ("Craftax", CRAFTAX_TASK)),
            id_prefixes=("craftax",),
            resolve_id="simulus.envs.registry:_craftax_id",
            maker="simulus.envs.registry:_make_craftax",
            baselines="curves",
        ),
        Benchmark(
            name="gym",
            title="gym",
            normalization="raw return (not normalised)",
            score_label="raw return",
            maker="simulus.envs.registry:_make_gymnasium",
        ),
    )
}
"""Every benchmark, by name, in the order reports and help texts list them."""

FALLBACK = "gym"
"""The benchmark (and maker) of every env id no record's ``resolve_id`` claims, and of those
its ``scored`` turns away: raw returns of any gymnasium environment."""


def benchmark(name: str) -> Benchmark:
    """The record of ``name``.

    Raises:
        ValueError: If no benchmark has that name; the message lists the known ones.
    """
    try:
        return BENCHMARKS[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown benchmark {name!r}; expected one of {', '.join(BENCHMARKS)}") from None


def resolve(ref: str | Callable[..., Any]) -> Callable[..., Any]:
    """The function a record names: ``"package.module:function"`` is imported; a callable is itself."""
    if callable(ref):
        return ref
    module, sep, attr = ref.partition(":")
    if not sep or not module or not attr:
        raise ValueError(f"bad function reference {ref!r}: expected 'package.module:function'")
    return getattr(importlib.import_module(module), attr)


def resolve_env(env_id: str) -> tuple[str, str]:
    """``(benchmark whose maker builds env_id, the id as runs name it)``; :data:`FALLBACK`
    and ``env_id`` itself when no record claims it."""
    claiming = sorted((b for b in BENCHMARKS.values() if b.resolve_id is not None), key=lambda b: b.resolve_rank)
    for record in claiming:
        canonical = resolve(record.resolve_id)(env_id)
        if canonical is not None:
            return record.name, canonical
    return FALLBACK, env_id


def env_kind(env_id: str) -> str:
    """Which benchmark's maker builds ``env_id``: ``atari`` (every game ale-py ships, any
    spelling: ``Breakout``, ``space_invaders``, ``ALE/Pong-v5``), ``dmc``, ``craftax`` or ``gym``."""
    return resolve_env(env_id)[0]


def benchmark_of(env_id: str) -> str:
    """The benchmark whose scores a run of ``env_id`` reports: ``atari`` (the 26 games
    of Atari 100K, human-normalised), ``dmc``, ``craftax``, or ``gym`` (raw returns:
    every other env, other ALE games included)."""
    kind = env_kind(env_id)
    scored = BENCHMARKS[kind].scored
    if scored is not None and not resolve(scored)(env_id):
        return FALLBACK
    return kind
