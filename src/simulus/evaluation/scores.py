"""Score normalisation and the published baseline scores shipped with the package.

Normalised scores, per benchmark (the values every aggregate is computed on):

- **Atari 100K**: human-normalised score ``(score - random) / (human - random)``
  with the per-game references in ``baselines/atari/HUMAN.json`` and
  ``RANDOM.json``. 0 is random play, 1 is human level; it is negative when the
  agent does worse than random.
- **DMC proprioception 500K**: ``return / 1000`` (the maximum episode return of
  every task is 1000).
- **Craftax-1M**: ``return / 226``, the fraction of the maximum reward of
  ``Craftax-Symbolic-v1`` (67 achievements worth 1, 3, 5 or 8 points: 226 in
  all). The paper plots raw returns; its reference (the Craftax benchmark)
  reports the same numbers as a percentage of the maximum reward, i.e. 100 times
  this fraction. A fraction keeps the optimality gap's threshold (gamma = 1) at
  the maximum reward, as for the other benchmarks. The report also lists the raw
  mean returns.
- **gym** (any other environment): raw returns, not normalised.

Published baselines live in ``baselines/<benchmark>/<Method>.json`` (package
data, loaded with :mod:`importlib.resources`): Atari and DMC files map a task to
its per-seed final scores; Craftax files hold training curves, whose last point
is the run's final score. A ``<Method>_curves.json`` beside an Atari or DMC file
(DreamerV3 on DMC) holds that method's evaluation curves, task -> list of
``{"seed", "env_steps", "score"}``: the report draws them as sample-efficiency
curves; it is not a method of its own.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from importlib import resources
from typing import Any

import numpy as np

from .. import benchmarks as _registry
from ..benchmarks import CRAFTAX_MAX_REWARD, CRAFTAX_TASK, DMC_MAX_RETURN

__all__ = [
    "BENCHMARKS",
    "CRAFTAX_MAX_REWARD",
    "CRAFTAX_TASK",
    "DMC_MAX_RETURN",
    "NORMALIZATION",
    "Curve",
    "MethodScores",
    "atari_reference",
    "benchmark_tasks",
    "canonical_task",
    "human_normalized_score",
    "list_baselines",
    "load_baseline",
    "normalize_score",
    "resolve_baseline",
]

BENCHMARKS = tuple(_registry.BENCHMARKS)
"""Names of the benchmarks the evaluation code knows (:data:`simulus.benchmarks.BENCHMARKS`,
whose records this module reads); only the first three ship baselines."""

CRAFTAX_STEPS_PER_EPOCH = 100
"""Environment steps per Simulus epoch on Craftax (turns published epochs into steps)."""

CRAFTAX_BUDGET = 1_000_000
"""Interaction budget of Craftax-1M."""

NORMALIZATION = {name: b.normalization for name, b in _registry.BENCHMARKS.items()}
"""Human-readable description of each benchmark's normalisation (its record's ``normalization``)."""

_REFERENCE_STEMS = {"HUMAN", "RANDOM"}
_CRAFTAX_MULTI = "craftax_baselines"
_CURVES_SUFFIX = "_curves"


@dataclass
class Curve:
    """One run's evaluation curve: raw mean returns at increasing env steps."""

    env_steps: np.ndarray
    returns: np.ndarray


@dataclass
class MethodScores:
    """Raw (un-normalised) scores of one method on one benchmark.

    Attributes:
        name: Method name as shown in reports.
        benchmark: One of :data:`BENCHMARKS`.
        kind: ``"published"`` for shipped baselines, ``"runs"`` for result files.
        final: Task -> per-seed final scores (raw returns).
        seeds: Task -> the seed of each entry of ``final`` (same order).
        curves: Task -> per-seed evaluation curves (may be empty).
        sources: Task -> the file of each entry of ``final`` (runs only).
    """

    name: str
    benchmark: str
    kind: str
    final: dict[str, list[float]] = field(default_factory=dict)
    seeds: dict[str, list[int]] = field(default_factory=dict)
    curves: dict[str, list[Curve]] = field(default_factory=dict)
    sources: dict[str, list[str]] = field(default_factory=dict)


def _check_benchmark(benchmark: str) -> _registry.Benchmark:
    return _registry.benchmark(benchmark)  # ValueError naming the known ones


def _baseline_dir(benchmark: str):
    return resources.files("simulus.evaluation").joinpath("baselines", benchmark)


@lru_cache(maxsize=None)
def _baseline_stems(benchmark: str) -> tuple[str, ...]:
    directory = _baseline_dir(benchmark)
    if not directory.is_dir():
        return ()
    return tuple(sorted(p.name[: -len(".json")] for p in directory.iterdir() if p.name.endswith(".json")))


@lru_cache(maxsize=None)
def _read_baseline_file(benchmark: str, stem: str) -> Any:
    text = _baseline_dir(benchmark).joinpath(f"{stem}.json").read_text(encoding="utf-8")
    return json.loads(text)  # the Craftax curves contain NaN, which json accepts


@lru_cache(maxsize=None)
def _atari_references() -> tuple[dict[str, float], dict[str, float]]:
    human = {g: float(v[0]) for g, v in _read_baseline_file("atari", "HUMAN").items()}
    random = {g: float(v[0]) for g, v in _read_baseline_file("atari", "RANDOM").items()}
    return human, random


def atari_reference(game: str) -> tuple[float, float]:
    """The ``(random, human)`` reference scores of an Atari game.

    Raises:
        KeyError: If ``game`` has no reference.
    """
    human, random = _atari_references()
    if game not in human:
        raise KeyError(f"no human/random reference for Atari game {game!r}")
    return random[game], human[game]


def benchmark_tasks(benchmark: str) -> tuple[str, ...]:
    """The tasks a complete report of ``benchmark`` covers (empty for ``gym``).

    Atari: the 26 games of Atari 100K; DMC: the 18 proprioception tasks;
    Craftax: :data:`CRAFTAX_TASK` (the record's ``tasks``, else the sorted keys of
    its ``tasks_file``).
    """
    spec = _check_benchmark(benchmark)
    if spec.tasks:
        return tuple(spec.tasks)
    if spec.tasks_file is not None:
        return tuple(sorted(_read_baseline_file(benchmark, spec.tasks_file)))
    return ()


def _squash(name: str) -> str:
    return re.sub(r"[^0-9a-z]", "", name.lower())


def canonical_task(benchmark: str, env_id: str) -> str | None:
    """Map an environment id to the benchmark's task name, or None if unknown.

    Matching ignores case and punctuation and strips the usual gymnasium
    decorations, so ``ALE/MsPacman-v5``, ``MsPacmanNoFrameskip-v4`` and
    ``ms_pacman`` all give ``MsPacman``; ``walker_walk`` gives ``walker-walk``.
    For ``gym`` every id is its own task.
    """
    spec = _check_benchmark(benchmark)
    if not spec.has_tasks:
        return env_id
    tasks = benchmark_tasks(benchmark)
    name = env_id.strip()
    prefixes = "|".join(re.escape(p) for b in _registry.BENCHMARKS.values() for p in b.id_prefixes)
    if prefixes:
        name = re.sub(rf"^({prefixes})[/:]", "", name, flags=re.IGNORECASE)
    name = re.sub(r"-v\d+$", "", name)
    name = re.sub(r"(NoFrameskip|Deterministic)$", "", name)
    lookup = {_squash(t): t for t in tasks}
    lookup.update({_squash(alias): task for alias, task in spec.task_aliases})
    return lookup.get(_squash(name)) or lookup.get(_squash(env_id))


def human_normalized_score(game: str, score: float | np.ndarray | Sequence[float]) -> float | np.ndarray:
    """Human-normalised Atari score ``(score - random) / (human - random)``.

    Works element-wise on arrays; scores below random play give negative values.

    Raises:
        KeyError: If ``game`` has no human/random reference.
    """
    random, human = atari_reference(game)
    value = (np.asarray(score, dtype=float) - random) / (human - random)
    return float(value) if value.ndim == 0 else value


def normalize_score(benchmark: str, task: str, score: float | np.ndarray | Sequence[float]) -> float | np.ndarray:
    """Normalise raw returns of ``task`` as described in :data:`NORMALIZATION` (with the
    record's ``normaliser``: a function, a divisor, or None for raw returns)."""
    normaliser = _check_benchmark(benchmark).normaliser
    if normaliser is not None and not isinstance(normaliser, (int, float)):
        return _registry.resolve(normaliser)(task, score)
    value = np.asarray(score, dtype=float)
    if normaliser is not None:
        value = value / normaliser
    return float(value) if value.ndim == 0 else value


def list_baselines(benchmark: str) -> list[str]:
    """Names of the published methods shipped for ``benchmark`` (sorted)."""
    spec = _check_benchmark(benchmark)
    if spec.baselines is None:
        return []
    names = [
        s
        for s in _baseline_stems(benchmark)
        if s not in _REFERENCE_STEMS and s != _CRAFTAX_MULTI and not s.endswith(_CURVES_SUFFIX)
    ]
    if spec.baselines == "curves" and _CRAFTAX_MULTI in _baseline_stems(benchmark):
        names.extend(_read_baseline_file(benchmark, _CRAFTAX_MULTI))
    return sorted(names, key=str.lower)


def resolve_baseline(benchmark: str, name: str) -> str:
    """The shipped method name matching ``name`` case-insensitively.

    Raises:
        KeyError: If no shipped method of ``benchmark`` has that name; the
            message lists the available ones.
    """
    available = list_baselines(benchmark)
    for candidate in available:
        if candidate.lower() == name.strip().lower():
            return candidate
    raise KeyError(f"no published {benchmark} baseline named {name!r}; available: {', '.join(available) or 'none'}")


def _last_finite(values: np.ndarray) -> float | None:
    finite = np.flatnonzero(np.isfinite(values))
    return float(values[finite[-1]]) if finite.size else None


def _craftax_runs(benchmark: str, name: str) -> list[Curve]:
    """The runs of a ``"curves"`` baseline (the Craftax layout: evaluation epochs of
    :data:`CRAFTAX_STEPS_PER_EPOCH` steps, or curves spread over :data:`CRAFTAX_BUDGET`)."""
    if name in _baseline_stems(benchmark):
        runs = _read_baseline_file(benchmark, name)
        return [
            Curve(
                env_steps=np.asarray(run["eval_epochs"], dtype=float) * CRAFTAX_STEPS_PER_EPOCH,
                returns=np.asarray(run["eval_scores"], dtype=float),
            )
            for run in runs
        ]
    # The Craftax paper's curves carry no x axis: their points are taken to be
    # evenly spaced over the 1M-step budget, the last one at 1M.
    runs = _read_baseline_file(benchmark, _CRAFTAX_MULTI)[name]
    curves = []
    for run in runs:
        returns = np.asarray([math.nan if v is None else v for v in run["scores"]], dtype=float)
        steps = np.arange(1, returns.size + 1, dtype=float) * (CRAFTAX_BUDGET / returns.size)
        curves.append(Curve(env_steps=steps, returns=returns))
    return curves


def load_baseline(benchmark: str, name: str) -> MethodScores:
    """Load a published method's raw per-seed scores.

    Tasks with no published score (``Simulus-A`` only reports Breakout) are left
    out of ``final``. For Craftax the final score of a run is the last finite
    point of its curve.
    """
    canonical = resolve_baseline(benchmark, name)
    scores = MethodScores(name=canonical, benchmark=benchmark, kind="published")
    if _check_benchmark(benchmark).baselines == "curves":  # Craftax: curves of its one task
        task = benchmark_tasks(benchmark)[0]
        curves = _craftax_runs(benchmark, canonical)
        finals = [_last_finite(c.returns) for c in curves]
        kept = [(i, f, c) for i, (f, c) in enumerate(zip(finals, curves)) if f is not None]
        scores.final[task] = [f for _, f, _ in kept]
        scores.seeds[task] = [i for i, _, _ in kept]
        scores.curves[task] = [c for _, _, c in kept]
        return scores
    data: Mapping[str, Sequence[float]] = _read_baseline_file(benchmark, canonical)
    for task, values in data.items():
        values = [float(v) for v in values if v is not None and math.isfinite(v)]
        if values:
            scores.final[task] = values
            scores.seeds[task] = list(range(len(values)))
    curves = _published_curves(benchmark, canonical)
    for task, seeds in scores.seeds.items():
        by_seed = curves.get(task, {})
        if by_seed:
            scores.curves[task] = [by_seed.get(seed) for seed in seeds]
    return scores


def _published_curves(benchmark: str, name: str) -> dict[str, dict[int, Curve]]:
    """Task -> seed -> curve of ``baselines/<benchmark>/<name>_curves.json`` (empty without that file)."""
    stem = f"{name}{_CURVES_SUFFIX}"
    if stem not in _baseline_stems(benchmark):
        return {}
    out: dict[str, dict[int, Curve]] = {}
    for task, runs in _read_baseline_file(benchmark, stem).items():
        for i, run in enumerate(runs):
            returns = np.asarray([math.nan if v is None else v for v in run["score"]], dtype=float)
            steps = np.asarray(run["env_steps"], dtype=float)
            if steps.shape != returns.shape:
                raise ValueError(f"baselines/{benchmark}/{stem}.json: {task} run {i} has {steps.size} env steps "
                                 f"but {returns.size} scores")
            out.setdefault(task, {})[int(run.get("seed", i))] = Curve(env_steps=steps, returns=returns)
    return out
