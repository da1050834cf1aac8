"""``simulus report``: aggregate run results and published baselines into a report.

The report collects every ``results.json`` under the given run directories
(recursively), groups the runs into methods by their ``variant`` field, adds the
requested published baselines, normalises the scores (:mod:`.scores`), computes
the rliable aggregates (:mod:`.aggregate`) and writes into the output directory:

- ``report.json``: every number (per method: ``iqm``, ``median``, ``mean``,
  ``optimality_gap`` and their CIs as ``<metric>_ci: [low, high]``, the number
  of superhuman games on Atari, coverage, per-task means, and ``own_tasks``:
  the same over all of the method's tasks where they differ from the shared
  set; the shared task set; ``probability_of_improvement``; performance
  profiles; sample-efficiency curves; warnings; inputs);
- ``report.md``: the same as tables, with the figures and the warnings;
- ``aggregates.png``, ``performance_profile.png``, ``probability_of_improvement.png``
  and, when evaluation curves exist, ``sample_efficiency.png``.

**The shared task set.** Methods are compared on the same tasks: the tasks
every run variant has (with no runs: the benchmark's tasks). Every aggregate of
the main table, the figures and the curves are computed on it, a baseline of 18
tasks next to a run of one is cut to that one task, and the report names the
set. A method's aggregates over all of its own tasks are listed separately. A
method with none of the shared tasks is left out, with a warning.

**Probability of improvement.** ``P(X > Y)`` (rliable) with its stratified
bootstrap CI, for every run variant against every other method (with no runs:
the first baseline against the others), computed on the tasks the two share.

The optimality gap of the ``gym`` benchmark (raw returns, not normalised) has
no meaning and is not reported (``null`` in ``report.json``).

Bad inputs never stop the report: an unreadable, truncated or foreign JSON file,
a result of another benchmark or of an unknown task, duplicate seeds, unequal
seed counts and missing tasks each produce a warning that names the file or the
method; the warnings are logged and collected into both report files.

Example::

    simulus report runs/ --benchmark atari --baselines Simulus dreamerv3 REM --out report/
    simulus report --benchmark atari --baselines Simulus dreamerv3 REM --out paper_table/
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import sys
from collections import Counter
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from simulus import benchmarks as _registry
from simulus.evaluation import aggregate as agg
from simulus.atomic import write_text_atomic
from simulus.evaluation.results import ResultError, find_result_files, load_result
from simulus.evaluation.scores import (
    Curve,
    MethodScores,
    benchmark_tasks,
    canonical_task,
    list_baselines,
    load_baseline,
    normalize_score,
    resolve_baseline,
)

__all__ = [
    "REPORT_FORMAT",
    "Aggregate",
    "Improvement",
    "MethodReport",
    "Report",
    "ReportError",
    "build_report",
    "collect_runs",
    "main",
    "write_report",
]

logger = logging.getLogger(__name__)

REPORT_FORMAT = "simulus-report/1"
"""Format marker of ``report.json``."""

CURVE_MAX_REPS = 2000
"""Bootstrap replications for profiles and curves are capped at this (rliable's default)."""

BENCHMARK_TITLES = {name: b.title for name, b in _registry.BENCHMARKS.items()}
"""Title of each benchmark (its record's ``title``; the report reads the records)."""

SCORE_LABELS = {name: b.score_label for name, b in _registry.BENCHMARKS.items()}
"""Short axis labels of the normalised score of each benchmark (its record's ``score_label``)."""


def _title(benchmark: str) -> str:
    return _registry.benchmark(benchmark).title


class ReportError(RuntimeError):
    """Nothing to report (no usable run and no baseline)."""


@dataclass
class TaskSummary:
    """A method's mean scores on one task, over all its seeds."""

    raw_mean: float
    normalized_mean: float
    n_seeds: int
    seeds: list[int]


@dataclass
class Aggregate:
    """A method's aggregates over one set of tasks."""

    tasks: list[str]
    runs_per_task: int
    dropped_seeds: dict[str, list[int]]
    estimates: dict[str, agg.Estimate]
    superhuman: int | None

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for metric, est in self.estimates.items():
            out[metric] = est.value
            out[f"{metric}_ci"] = [est.low, est.high]
        out.update(
            superhuman=self.superhuman,
            n_tasks=len(self.tasks),
            tasks=self.tasks,
            runs_per_task=self.runs_per_task,
            dropped_seeds=self.dropped_seeds,
        )
        return out


@dataclass
class MethodReport:
    """Aggregates of one method (a run variant or a published baseline).

    ``tasks``, ``runs_per_task``, ``dropped_seeds``, ``estimates`` and
    ``superhuman`` are on the report's shared task set (the tasks of it that the
    method has: ``shared_missing`` lists the others); ``own`` holds the same over
    all of the method's tasks when those differ; ``tasks_missing`` lists the
    benchmark's tasks the method lacks altogether.
    """

    name: str
    kind: str
    tasks: list[str]
    tasks_missing: list[str]
    runs_per_task: int
    dropped_seeds: dict[str, list[int]]
    estimates: dict[str, agg.Estimate]
    superhuman: int | None
    per_task: dict[str, TaskSummary]
    sources: list[str] = field(default_factory=list)
    shared_missing: list[str] = field(default_factory=list)
    own: Aggregate | None = None

    @property
    def complete(self) -> bool:
        """Whether the method covers every task of the benchmark."""
        return not self.tasks_missing

    def to_json(self) -> dict[str, Any]:
        """The JSON entry of the method in ``report.json``."""
        out: dict[str, Any] = {"kind": self.kind}
        out.update(
            Aggregate(self.tasks, self.runs_per_task, self.dropped_seeds, self.estimates, self.superhuman).to_json()
        )
        out.update(
            complete=self.complete,
            tasks_missing=self.tasks_missing,
            shared_tasks_missing=self.shared_missing,
            own_tasks=None if self.own is None else self.own.to_json(),
            per_task={
                task: {"raw_mean": s.raw_mean, "normalized_mean": s.normalized_mean, "n_seeds": s.n_seeds, "seeds": s.seeds}
                for task, s in self.per_task.items()
            },
            sources=self.sources,
        )
        return out


@dataclass
class Improvement:
    """``P(x > y)`` with its CI, on the tasks the two methods share."""

    x: str
    y: str
    estimate: agg.Estimate
    tasks: list[str]
    runs_x: int
    runs_y: int

    def to_json(self) -> dict[str, Any]:
        return {
            "x": self.x,
            "y": self.y,
            "probability": self.estimate.value,
            "ci": [self.estimate.low, self.estimate.high],
            "n_tasks": len(self.tasks),
            "tasks": self.tasks,
            "runs_per_task": [self.runs_x, self.runs_y],
        }


def _task_list(tasks: Sequence[str], limit: int = 30) -> str:
    names = ", ".join(tasks[:limit])
    return names + (f", ... ({len(tasks) - limit} more)" if len(tasks) > limit else "")


def _plural(n: int, word: str) -> str:
    return f"{n} {word}{'' if n == 1 else 's'}"


def _cell(est: agg.Estimate) -> str:
    if not math.isfinite(est.value):
        return "n/a"
    return f"{est.value:.3f} [{est.low:.3f}, {est.high:.3f}]"


@dataclass
class Report:
    """Everything ``report.json`` and ``report.md`` contain."""

    benchmark: str
    methods: dict[str, MethodReport]
    settings: dict[str, Any]
    warnings: list[str]
    inputs: dict[str, list[str]]
    taus: np.ndarray | None = None
    profiles: dict[str, np.ndarray] = field(default_factory=dict)
    profile_cis: dict[str, np.ndarray] = field(default_factory=dict)
    curves: dict[str, agg.CurveEstimate] = field(default_factory=dict)
    shared_tasks: list[str] = field(default_factory=list)
    shared_rule: str = ""
    improvements: list[Improvement] = field(default_factory=list)

    @property
    def tasks(self) -> tuple[str, ...]:
        """The tasks of a complete report of this benchmark."""
        return benchmark_tasks(self.benchmark)

    @property
    def spec(self) -> _registry.Benchmark:
        """The benchmark's record."""
        return _registry.benchmark(self.benchmark)

    @property
    def metrics(self) -> tuple[str, ...]:
        """The metrics the report shows: all but the optimality gap for raw returns (``gym``)."""
        return tuple(m for m in agg.METRICS if self.spec.normalised or m != "optimality_gap")

    def to_json(self) -> dict[str, Any]:
        """The content of ``report.json``."""
        return {
            "format": REPORT_FORMAT,
            "benchmark": self.benchmark,
            "normalization": self.spec.normalization,
            "settings": self.settings,
            "tasks": list(self.tasks),
            "shared_tasks": {"tasks": self.shared_tasks, "n_tasks": len(self.shared_tasks), "rule": self.shared_rule},
            "methods": {name: m.to_json() for name, m in self.methods.items()},
            "probability_of_improvement": [imp.to_json() for imp in self.improvements],
            "performance_profile": None
            if self.taus is None
            else {
                "tau": self.taus.tolist(),
                "methods": {
                    name: {
                        "fraction": self.profiles[name].tolist(),
                        "ci_low": self.profile_cis[name][0].tolist(),
                        "ci_high": self.profile_cis[name][1].tolist(),
                    }
                    for name in self.profiles
                },
            },
            "curves": {
                name: {
                    "env_steps": c.env_steps.tolist(),
                    "iqm": c.iqm.tolist(),
                    "iqm_ci_low": c.low.tolist(),
                    "iqm_ci_high": c.high.tolist(),
                    "runs_per_task": c.runs_per_task,
                    "tasks": c.tasks,
                }
                for name, c in self.curves.items()
            },
            "warnings": self.warnings,
            "inputs": self.inputs,
        }

    def to_markdown(self, figures: Sequence[str] = ()) -> str:
        """The content of ``report.md`` (``figures``: PNG file names to embed)."""
        s = self.settings
        n_shared = len(self.shared_tasks)
        lines = [
            f"# Simulus report: {self.spec.title}",
            "",
            f"- Normalised score: {self.spec.normalization}.",
            f"- **Shared task set: {_plural(n_shared, 'task')}** ({self.shared_rule}): {_task_list(self.shared_tasks)}. "
            "Every method is compared on these tasks: the aggregates table, the probability of improvement "
            "(on the tasks each pair shares) and the figures.",
            f"- {s['confidence']:.0%} stratified bootstrap CIs ({s['reps']} replications, seed {s['seed']}); "
            + ("IQM and optimality gap (gamma = 1)" if self.spec.normalised else "IQM")
            + " over all run x task scores, median and mean of per-task means.",
            f"- Unequal seed counts: {s['unequal_seeds']}.",
            f"- Inputs: {len(self.inputs['used'])} result file(s) used, {len(self.inputs['skipped'])} skipped.",
        ]
        if not self.spec.normalised:
            lines.append("- Scores are raw returns: the optimality gap (gamma = 1) has no meaning here and is not reported.")
        show_superhuman = self.spec.reference_scores is not None
        lines += ["", f"## Aggregates on the shared tasks ({_plural(n_shared, 'task')})", ""]
        lines += self._aggregate_table(
            {name: (m.tasks, m.runs_per_task, m.estimates, m.superhuman) for name, m in self.methods.items()},
            total=n_shared,
            show_superhuman=show_superhuman,
        )
        partial = [name for name, m in self.methods.items() if m.shared_missing]
        if partial:
            lines += ["", f"**Partial coverage of the shared set** (aggregated over the shared tasks present only): "
                      f"{', '.join(partial)}."]
        lines += self._improvement_table()
        own = {name: m.own for name, m in self.methods.items() if m.own is not None}
        if own:
            lines += [
                "",
                "## Aggregates on each method's own tasks",
                "",
                "Over every task the method has, where those differ from the shared set: not comparable "
                "across methods with different tasks.",
                "",
            ]
            lines += self._aggregate_table(
                {name: (a.tasks, a.runs_per_task, a.estimates, a.superhuman) for name, a in own.items()},
                total=len(self.tasks) or None,
                show_superhuman=show_superhuman,
                kinds={name: self.methods[name].kind for name in own},
            )
        lines += self._task_table()
        if figures:
            lines += [
                "",
                "## Figures",
                "",
                f"On the shared tasks. The sample-efficiency curves (IQM at each evaluation point every run of a "
                f"method has; a run's final evaluation is its last point) are drawn where curves exist.",
                "",
            ]
            lines += [f"![{Path(f).stem}]({f})" for f in figures]
        lines += ["", "## Warnings", ""]
        lines += [f"- {w}" for w in self.warnings] if self.warnings else ["None."]
        return "\n".join(lines) + "\n"

    def _aggregate_table(self, rows, total: int | None, show_superhuman: bool, kinds=None) -> list[str]:
        metrics = self.metrics
        header = ["Method", "Kind", "Tasks", "Runs/task"] + [agg.METRIC_LABELS[m] for m in metrics]
        if show_superhuman:
            header.append("#Superhuman")
        lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
        for name, (tasks, runs, estimates, superhuman) in rows.items():
            coverage = f"{len(tasks)}/{total}" if total else str(len(tasks))
            if total and len(tasks) < total:
                coverage += " (partial)"
            kind = (kinds or {}).get(name) or self.methods[name].kind
            cells = [name, kind, coverage, str(runs)] + [_cell(estimates[m]) for m in metrics]
            if show_superhuman:
                cells.append(str(superhuman))
            lines.append("| " + " | ".join(cells) + " |")
        return lines

    def _improvement_table(self) -> list[str]:
        if not self.improvements:
            return []
        conf = self.settings["confidence"]
        lines = [
            "",
            "## Probability of improvement",
            "",
            f"P(X > Y): the probability that a run of X scores higher than a run of Y on a task (ties count one "
            f"half), averaged over the tasks the two share, with its {conf:.0%} CI (rliable; runs resampled "
            "within each task, independently for X and Y). 0.5 is no difference; a CI above 0.5 means X is "
            "better than Y on most of those tasks.",
            "",
            "| X | Y | P(X > Y) | Tasks | Runs/task (X, Y) |",
            "|---|---|---|---|---|",
        ]
        for imp in self.improvements:
            if imp.tasks == self.shared_tasks:
                where = f"{len(imp.tasks)} (the shared set)"
            else:
                where = f"{len(imp.tasks)}: {_task_list(imp.tasks, 8)}"
            lines.append(f"| {imp.x} | {imp.y} | {_cell(imp.estimate)} | {where} | {imp.runs_x}, {imp.runs_y} |")
        return lines

    def _task_table(self) -> list[str]:
        names = list(self.methods)
        tasks = list(self.tasks) or sorted({t for m in self.methods.values() for t in m.per_task})
        extra = sorted({t for m in self.methods.values() for t in m.per_task} - set(tasks))
        rows = [t for t in tasks + extra if any(t in m.per_task for m in self.methods.values())] or tasks + extra
        references = self.spec.reference_scores  # (random, human) per task: Atari
        mark_shared = set(self.shared_tasks) != set(rows)
        header = ["Task"] + (["Shared"] if mark_shared else []) + (["Random", "Human"] if references else []) + names
        lines = [
            "",
            "## Per-task mean scores",
            "",
            "Raw mean return over all seeds of each task (normalised mean in parentheses; "
            "n = seeds when not every task has the same count)"
            + ("; Shared: the task is in the shared set." if mark_shared else "."),
            "",
            "| " + " | ".join(header) + " |",
            "|" + "---|" * len(header),
        ]
        shared = set(self.shared_tasks)
        for task in rows:
            cells = [task] + (["yes" if task in shared else ""] if mark_shared else [])
            if references:
                random, human = _registry.resolve(references)(task)
                cells += [f"{random:.1f}", f"{human:.1f}"]
            for name in names:
                method = self.methods[name]
                summary = method.per_task.get(task)
                if summary is None:
                    cells.append("-")
                    continue
                cell = f"{summary.raw_mean:.1f} ({summary.normalized_mean:.3f})"
                counts = {s.n_seeds for s in method.per_task.values()}
                if len(counts) > 1:
                    cell += f" n={summary.n_seeds}"
                cells.append(cell)
            lines.append("| " + " | ".join(cells) + " |")
        return lines


# --------------------------------------------------------------------------- inputs


def _warn(warnings: list[str], message: str) -> None:
    logger.warning(message)
    warnings.append(message)


def collect_runs(
    run_dirs: Iterable[str | os.PathLike[str]],
    benchmark: str | None = None,
    warnings: list[str] | None = None,
) -> tuple[str | None, dict[str, MethodScores], dict[str, list[str]]]:
    """Load the results under ``run_dirs`` and group them into methods by variant.

    Args:
        run_dirs: Directories searched recursively for ``results.json`` (or files).
        benchmark: Keep only results of this benchmark; inferred (the most
            common one) when None.
        warnings: List the warnings are appended to (they are also logged).

    Returns:
        The benchmark (None if unknown), variant -> :class:`MethodScores`, and
        ``{"used": [...], "skipped": [...]}`` file lists.
    """
    warnings = [] if warnings is None else warnings
    run_dirs = [Path(d) for d in run_dirs]
    for d in run_dirs:
        if not d.exists():
            _warn(warnings, f"{d}: no such run directory")
    files = find_result_files(run_dirs)
    if run_dirs and not files:
        _warn(warnings, f"no results.json found under {', '.join(str(d) for d in run_dirs)}")
    loaded: list[tuple[Path, dict[str, Any]]] = []
    skipped: list[str] = []
    for path in files:
        try:
            loaded.append((path, load_result(path)))
        except ResultError as err:
            _warn(warnings, f"skipped {err}")
            skipped.append(str(path))
    if benchmark is None and loaded:
        counts = Counter(r["benchmark"] for _, r in loaded)
        benchmark = counts.most_common(1)[0][0]
        if len(counts) > 1:
            _warn(warnings, f"results of several benchmarks ({dict(counts)}): reporting {benchmark}; pass --benchmark to choose")
    chosen: dict[tuple[str, str, int], tuple[Path, dict[str, Any]]] = {}
    for path, result in loaded:
        if result["benchmark"] != benchmark:
            _warn(warnings, f"skipped {path}: benchmark {result['benchmark']!r}, not {benchmark!r}")
            skipped.append(str(path))
            continue
        task = canonical_task(benchmark, result["env_id"])
        if task is None:
            _warn(warnings, f"skipped {path}: {result['env_id']!r} is not a known {benchmark} task")
            skipped.append(str(path))
            continue
        key = (result["variant"], task, result["seed"])
        if key in chosen:
            # Two results of the same run (e.g. a resumed run writing again): the
            # most recently written one wins.
            other = chosen[key][0]
            keep, drop = (path, other) if path.stat().st_mtime >= other.stat().st_mtime else (other, path)
            _warn(warnings, f"duplicate result for {key[0]} / {task} / seed {key[2]}: using {keep}, skipped {drop}")
            skipped.append(str(drop))
            if keep == other:
                continue
        chosen[key] = (path, result)
    methods: dict[str, MethodScores] = {}
    for (variant, task, seed), (path, result) in sorted(chosen.items(), key=lambda kv: kv[0]):
        method = methods.setdefault(variant, MethodScores(name=variant, benchmark=benchmark, kind="runs"))
        method.final.setdefault(task, []).append(float(result["final_mean_return"]))
        method.seeds.setdefault(task, []).append(seed)
        method.sources.setdefault(task, []).append(str(path))
        method.curves.setdefault(task, []).append(_curve_of(result))
    used = [str(path) for path, _ in chosen.values()]
    for method in methods.values():
        _check_budgets(method, loaded, warnings)
    return benchmark, methods, {"used": sorted(used), "skipped": sorted(set(skipped))}


def _curve_of(result: dict[str, Any]) -> Curve | None:
    """The run's evaluation curve: its periodic evaluations, ending with the final one.

    The final evaluation (``final_mean_return`` at ``env_steps``) is the last
    point unless a periodic evaluation already lies at or after those steps.
    """
    points = sorted(result.get("eval_curve") or [], key=lambda p: p["env_steps"])
    steps = [float(p["env_steps"]) for p in points]
    returns = [float(p["mean_return"]) for p in points]
    final_steps = result.get("env_steps")
    if final_steps is not None and (not steps or steps[-1] < final_steps):
        steps.append(float(final_steps))
        returns.append(float(result["final_mean_return"]))
    if not steps:
        return None
    return Curve(env_steps=np.array(steps, dtype=float), returns=np.array(returns, dtype=float))


def _check_budgets(method: MethodScores, loaded: list[tuple[Path, dict[str, Any]]], warnings: list[str]) -> None:
    sources = {s for files in method.sources.values() for s in files}
    budgets = Counter(r.get("env_steps") for p, r in loaded if str(p) in sources)
    if len(budgets) > 1:
        _warn(warnings, f"{method.name}: runs trained for different env_steps {dict(budgets)}; they are aggregated together")


def _select_baselines(benchmark: str, names: Sequence[str], warnings: list[str]) -> list[str]:
    if any(n.lower() == "all" for n in names):
        return list_baselines(benchmark)
    selected: list[str] = []
    for name in names:
        try:
            canonical = resolve_baseline(benchmark, name)
        except KeyError as err:
            _warn(warnings, str(err.args[0]))
            continue
        if canonical not in selected:
            selected.append(canonical)
    return selected


# --------------------------------------------------------------------------- report


@dataclass
class _Prepared:
    """A method's normalised scores, task by task (benchmark order)."""

    scores: MethodScores
    normalised: dict[str, np.ndarray]
    per_task: dict[str, TaskSummary]

    @property
    def tasks(self) -> list[str]:
        return list(self.normalised)


def _prepare(method: MethodScores, benchmark: str, expected: Sequence[str], warnings: list[str]) -> _Prepared:
    normalised = {t: np.atleast_1d(normalize_score(benchmark, t, v)) for t, v in method.final.items() if v}
    order = [t for t in expected if t in normalised] + sorted(t for t in normalised if t not in expected)
    missing = [t for t in expected if t not in normalised]
    if missing:
        _warn(
            warnings,
            f"{method.name}: {len(missing)} of {len(expected)} {benchmark} tasks missing ({_task_list(missing, 8)}); "
            f"it has {_plural(len(order), 'task')}: not a complete {_title(benchmark)} result",
        )
    per_task = {
        t: TaskSummary(
            raw_mean=float(np.mean(method.final[t])),
            normalized_mean=float(np.mean(normalised[t])),
            n_seeds=len(method.final[t]),
            seeds=list(method.seeds[t]),
        )
        for t in order
    }
    return _Prepared(method, {t: normalised[t] for t in order}, per_task)


def _matrix(prep: _Prepared, tasks: Sequence[str]) -> tuple[list[str], np.ndarray, dict[str, list[int]]]:
    """The method's rectangular ``(runs x tasks)`` matrix on ``tasks`` (which it must all have)."""
    return agg.rectangular_matrix({t: prep.normalised[t] for t in tasks}, {t: prep.scores.seeds[t] for t in tasks})


def _warn_dropped(warnings: list[str], name: str, where: str, prep: _Prepared, tasks, matrix, dropped) -> None:
    if not dropped:
        return
    counts = ", ".join(f"{t}: {len(prep.normalised[t])}" for t in tasks)
    left_out = "; ".join(f"{t} seeds {s}" for t, s in dropped.items())
    _warn(
        warnings,
        f"{name}: unequal seed counts ({counts}); {where} use the {matrix.shape[0]} lowest seed(s) "
        f"of every task, leaving out {left_out} (the per-task table uses all seeds)",
    )


def _shared_task_set(
    prepared: Mapping[str, _Prepared], expected: Sequence[str], benchmark: str, warnings: list[str]
) -> tuple[list[str], str]:
    """The tasks every method is compared on, and the rule that chose them.

    With runs: the tasks every run variant has (if the variants share none, every
    task of a run, with a warning). Without: the benchmark's tasks.
    """
    runs = [name for name, p in prepared.items() if p.scores.kind == "runs"]

    def ordered(tasks: set[str]) -> list[str]:
        return [t for t in expected if t in tasks] + sorted(tasks - set(expected))

    if not runs:
        return list(expected), f"no runs: the {_title(benchmark)} tasks"
    common = set.intersection(*(set(prepared[n].tasks) for n in runs))
    if common:
        return ordered(common), "the tasks of the runs" if len(runs) == 1 else "the tasks every run variant has"
    union = set().union(*(prepared[n].tasks for n in runs))
    _warn(
        warnings,
        f"the run variants share no task ({'; '.join(f'{n}: {_task_list(prepared[n].tasks, 5)}' for n in runs)}): "
        "the shared set is every task of a run, and each method is aggregated on the part of it that it has",
    )
    return ordered(union), "every task of a run (the run variants share none)"


def _improvement_pairs(prepared: Mapping[str, _Prepared]) -> list[tuple[str, str]]:
    """Every run variant against every other method (each pair of variants once); with no runs,
    the first method against the others."""
    names = list(prepared)
    refs = [n for n in names if prepared[n].scores.kind == "runs"] or names[:1]
    pairs = []
    for i, x in enumerate(refs):
        for y in names:
            if y != x and not (y in refs and refs.index(y) < i):
                pairs.append((x, y))
    return pairs


def _curve_data(method: MethodScores, benchmark: str, tasks: Sequence[str], warnings: list[str]):
    per_task: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}
    for task in tasks:
        curves = method.curves.get(task) or []
        runs = sorted(
            ((seed, c) for seed, c in zip(method.seeds[task], curves) if c is not None), key=lambda sc: sc[0]
        )
        if runs:
            per_task[task] = [(c.env_steps, np.atleast_1d(normalize_score(benchmark, task, c.returns))) for _, c in runs]
    if not per_task:
        return None
    steps, data, curve_tasks = agg.align_curves(per_task)
    if steps.size < 2:
        if any(len(c[0]) > 1 for runs in per_task.values() for c in runs):
            _warn(
                warnings,
                f"{method.name}: the evaluation curves share {_plural(int(steps.size), 'env-step value')}; "
                "no sample-efficiency curve",
            )
        return None
    return steps, data, curve_tasks


def build_report(
    run_dirs: Iterable[str | os.PathLike[str]] = (),
    benchmark: str | None = None,
    baselines: Sequence[str] = (),
    reps: int = 50_000,
    seed: int | None = 0,
    confidence: float = 0.95,
) -> Report:
    """Collect runs and baselines and compute every number of the report.

    Args:
        run_dirs: Directories searched recursively for ``results.json`` files.
        benchmark: Benchmark to report; inferred from the runs when None.
        baselines: Published methods to include (case-insensitive; ``all``).
        reps: Bootstrap replications of the aggregate and probability-of-improvement
            CIs (profiles and curves use at most :data:`CURVE_MAX_REPS`).
        seed: Seed of every bootstrap, for reproducible intervals.
        confidence: Coverage of the intervals.

    Raises:
        ReportError: If the benchmark is unknown or there is nothing to report.
    """
    warnings: list[str] = []
    benchmark, run_methods, inputs = collect_runs(run_dirs, benchmark, warnings)
    if benchmark is None:
        raise ReportError("no usable run results; pass --benchmark to report published baselines alone")
    try:
        spec = _registry.benchmark(benchmark)
    except ValueError as err:
        raise ReportError(str(err)) from None
    methods: dict[str, MethodScores] = dict(sorted(run_methods.items()))
    if baselines and spec.baselines is None:
        _warn(warnings, f"no published baselines exist for {benchmark} environments")
    for name in _select_baselines(benchmark, baselines, warnings) if spec.baselines is not None else []:
        scores = load_baseline(benchmark, name)
        key = name
        if any(key.lower() == m.lower() for m in methods):
            key = f"{name} (published)"
            _warn(warnings, f"a run variant is also named {name!r}: the published baseline is shown as {key!r}")
        scores.name = key
        methods[key] = scores
    if not methods:
        raise ReportError(f"nothing to report for {benchmark}: no usable run results and no baseline selected")

    expected = benchmark_tasks(benchmark)
    prepared: dict[str, _Prepared] = {}
    for name, scores in methods.items():
        if not any(scores.final.values()):
            _warn(warnings, f"{name}: no scores; left out")
            continue
        prepared[name] = _prepare(scores, benchmark, expected, warnings)
    if not prepared:
        raise ReportError(f"nothing to report for {benchmark}: no method has any score")

    shared, rule = _shared_task_set(prepared, expected, benchmark, warnings)
    for name in list(prepared):
        if not any(t in prepared[name].normalised for t in shared):
            _warn(
                warnings,
                f"{name}: none of its tasks ({_task_list(prepared[name].tasks, 8)}) is in the shared task set "
                f"({_task_list(shared, 8)}); left out",
            )
            del prepared[name]

    shared_sets: dict[str, tuple[list[str], np.ndarray, dict[str, list[int]]]] = {}
    own_sets: dict[str, tuple[list[str], np.ndarray, dict[str, list[int]]]] = {}
    for name, prep in prepared.items():
        on_shared = [t for t in shared if t in prep.normalised]
        shared_sets[name] = _matrix(prep, on_shared)
        _warn_dropped(warnings, name, "its aggregates", prep, *shared_sets[name])
        if on_shared != prep.tasks:
            own_sets[name] = _matrix(prep, prep.tasks)
            _warn_dropped(warnings, name, "its aggregates over all its tasks", prep, *own_sets[name])
    mixed = [name for name, (tasks, _, _) in shared_sets.items() if len(tasks) > 1]
    if not spec.normalised and mixed:
        _warn(
            warnings,
            f"{benchmark} scores are raw returns, on a different scale for every task: the aggregates of {', '.join(mixed)} "
            "mix those scales; read the per-task table",
        )
    cut = [name for name in own_sets]
    if cut:
        _warn(
            warnings,
            f"compared on the {_plural(len(shared), 'shared task')} ({_task_list(shared, 8)}): "
            + "; ".join(f"{n} has {len(prepared[n].tasks)}" for n in cut)
            + ". Their aggregates over all their tasks are listed apart (report.json: own_tasks)",
        )
    for name, prep in prepared.items():
        lacking = [t for t in shared if t not in prep.normalised]
        if lacking:
            _warn(
                warnings,
                f"{name}: lacks {len(lacking)} of the {_plural(len(shared), 'shared task')} ({_task_list(lacking, 8)}); "
                f"its aggregates cover the {_plural(len(shared) - len(lacking), 'task')} it has",
            )

    matrices = {name: m for name, (_, m, _) in shared_sets.items()}
    estimates = agg.interval_estimates(matrices, reps=reps, seed=seed, confidence=confidence)
    own_estimates = agg.interval_estimates(
        {name: m for name, (_, m, _) in own_sets.items()}, reps=reps, seed=seed, confidence=confidence
    )
    if not spec.normalised:  # raw returns: min(score, 1) is meaningless
        nan = agg.Estimate(math.nan, math.nan, math.nan)
        for table in (estimates, own_estimates):
            for est in table.values():
                est["optimality_gap"] = nan

    pair_data: dict[tuple[str, str], tuple[np.ndarray, np.ndarray]] = {}
    pair_tasks: dict[tuple[str, str], list[str]] = {}
    for x, y in _improvement_pairs(prepared):
        common = [t for t in prepared[x].tasks if t in prepared[y].normalised]
        if not common:
            _warn(warnings, f"P({x} > {y}) not computed: the two methods share no task")
            continue
        pair_tasks[(x, y)] = common
        pair_data[(x, y)] = (_matrix(prepared[x], common)[1], _matrix(prepared[y], common)[1])
    improvement_est = agg.improvement_estimates(pair_data, reps=reps, seed=seed, confidence=confidence)
    improvements = [
        Improvement(x, y, improvement_est[(x, y)], pair_tasks[(x, y)], pair_data[(x, y)][0].shape[0],
                    pair_data[(x, y)][1].shape[0])
        for x, y in pair_data
    ]

    side_reps = min(reps, CURVE_MAX_REPS)
    taus, profiles, profile_cis = agg.performance_profiles(matrices, reps=side_reps, seed=seed)
    curve_inputs = {}
    for name, prep in prepared.items():
        curve = _curve_data(prep.scores, benchmark, shared_sets[name][0], warnings)
        if curve is not None:
            curve_inputs[name] = curve
    curves = agg.sample_efficiency_curves(curve_inputs, reps=side_reps, seed=seed, confidence=confidence)

    def superhuman(tasks: Sequence[str], prep: _Prepared) -> int | None:
        if spec.reference_scores is None:  # not human-normalised
            return None
        return agg.superhuman_count({t: prep.per_task[t].normalized_mean for t in tasks})

    method_reports = {}
    for name, prep in prepared.items():
        tasks, matrix, dropped = shared_sets[name]
        own = None
        if name in own_sets:
            own_tasks, own_matrix, own_dropped = own_sets[name]
            own = Aggregate(own_tasks, int(own_matrix.shape[0]), own_dropped, own_estimates[name],
                            superhuman(own_tasks, prep))
        method_reports[name] = MethodReport(
            name=name,
            kind=prep.scores.kind,
            tasks=tasks,
            tasks_missing=[t for t in expected if t not in prep.normalised],
            runs_per_task=int(matrix.shape[0]),
            dropped_seeds=dropped,
            estimates=estimates[name],
            superhuman=superhuman(tasks, prep),
            per_task=prep.per_task,
            sources=sorted({f for files in prep.scores.sources.values() for f in files}),
            shared_missing=[t for t in shared if t not in prep.normalised],
            own=own,
        )
    settings = {
        "reps": reps,
        "profile_and_curve_reps": side_reps,
        "seed": seed,
        "confidence": confidence,
        "gamma": agg.GAMMA,
        "unequal_seeds": "aggregates keep the k lowest-numbered seeds of every task, k = the smallest seed count",
        "shared_tasks": "every method is aggregated on the shared task set: the tasks every run variant has "
        "(without runs, the benchmark's tasks); a method's aggregates over all its tasks are listed apart",
        "missing_tasks": "a method lacking some shared tasks is aggregated over those it has, flagged partial",
        "probability_of_improvement": "P(X > Y) on the tasks X and Y share; every run variant against every other "
        "method (without runs, the first baseline against the others)",
    }
    return Report(
        benchmark=benchmark,
        methods=method_reports,
        settings=settings,
        warnings=warnings,
        inputs=inputs,
        taus=taus,
        profiles=profiles,
        profile_cis=profile_cis,
        curves=curves,
        shared_tasks=shared,
        shared_rule=rule,
        improvements=improvements,
    )


def _json_safe(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_json_safe(v) for v in value]
    return value


def write_report(report: Report, out_dir: str | os.PathLike[str], figures: bool = True) -> dict[str, Path]:
    """Write ``report.json``, ``report.md`` and (unless ``figures=False``) the PNGs.

    Returns:
        Name -> path of every file written.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written: dict[str, Path] = {}
    if figures:
        label = report.spec.score_label
        where = f"{_plural(len(report.shared_tasks), 'shared task')}"
        colors = agg.method_colors(list(report.methods))
        estimates = {name: m.estimates for name, m in report.methods.items()}
        written["aggregates"] = agg.plot_interval_estimates(
            estimates, out / "aggregates.png", xlabel=f"{label} ({where})", metrics=report.metrics, colors=colors
        )
        if report.taus is not None and report.profiles:
            written["performance_profile"] = agg.plot_performance_profiles(
                report.taus, report.profiles, report.profile_cis, out / "performance_profile.png",
                xlabel=rf"{label} ($\tau$; {where})", colors=colors,
            )
        if report.improvements:
            written["probability_of_improvement"] = agg.plot_probability_of_improvement(
                {(imp.x, imp.y): imp.estimate for imp in report.improvements}, out / "probability_of_improvement.png",
                colors=colors,
            )
        if report.curves:
            written["sample_efficiency"] = agg.plot_sample_efficiency(
                report.curves, out / "sample_efficiency.png", ylabel=f"IQM {label} ({where})", colors=colors
            )
    data = report.to_json()
    data["figures"] = {name: path.name for name, path in written.items()}
    path = out / "report.json"
    write_text_atomic(path, json.dumps(_json_safe(data), indent=2) + "\n")
    written["json"] = path
    path = out / "report.md"
    write_text_atomic(path, report.to_markdown([p.name for p in written.values() if p.suffix == ".png"]))
    written["markdown"] = path
    return written


# --------------------------------------------------------------------------- CLI


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="simulus report",
        description="Aggregate run results (results.json files) and published baselines with rliable: "
        "IQM, median, mean and optimality gap with stratified bootstrap CIs, the probability of improvement "
        "of each run variant over each baseline, per-task tables, performance profiles and sample-efficiency "
        "curves, all on the tasks the runs share (named in the report).",
    )
    parser.add_argument("run_dirs", nargs="*", metavar="RUN_DIR", help="directories searched recursively for results.json")
    parser.add_argument("--benchmark", choices=tuple(_registry.BENCHMARKS),
                        help="benchmark to report (default: inferred from the runs)")
    parser.add_argument(
        "--baselines",
        nargs="+",
        default=[],
        metavar="NAME",
        help="published methods to compare with (case-insensitive, e.g. Simulus dreamerv3 REM; 'all')",
    )
    parser.add_argument("--reps", type=int, default=50_000, help="bootstrap replications (default: 50000)")
    parser.add_argument("--seed", type=int, default=0, help="bootstrap seed (default: 0)")
    parser.add_argument("--out", default=None, help="output directory (default: RUN_DIR/report, or ./report without runs)")
    parser.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    parser.add_argument("--list-baselines", action="store_true", help="list the published methods and exit")
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``simulus report``; returns the process exit status."""
    args = _parser().parse_args(argv)
    if args.list_baselines:
        shipping = [name for name, b in _registry.BENCHMARKS.items() if b.baselines is not None]
        for benchmark in (args.benchmark,) if args.benchmark else shipping:
            print(f"{benchmark}: {', '.join(list_baselines(benchmark))}")
        return 0
    if args.reps < 1:
        print("simulus report: error: --reps must be positive", file=sys.stderr)
        return 2
    if not logging.getLogger().handlers:
        logging.basicConfig(level=logging.WARNING, format="simulus report: warning: %(message)s", stream=sys.stderr)
    try:
        report = build_report(args.run_dirs, args.benchmark, args.baselines, reps=args.reps, seed=args.seed)
    except ReportError as err:
        print(f"simulus report: error: {err}", file=sys.stderr)
        return 1
    out = Path(args.out) if args.out else (Path(args.run_dirs[0]) / "report" if args.run_dirs else Path("report"))
    written = write_report(report, out, figures=not args.no_figures)
    print(f"{report.spec.title}: {len(report.methods)} method(s)")
    print(f"shared task set ({report.shared_rule}): {_plural(len(report.shared_tasks), 'task')}: "
          f"{_task_list(report.shared_tasks, 8)}")
    for name, m in report.methods.items():
        est = m.estimates
        gap = f"  optimality gap {est['optimality_gap'].value:.3f}" if "optimality_gap" in report.metrics else ""
        print(
            f"  {name}: IQM {est['iqm'].value:.3f} [{est['iqm'].low:.3f}, {est['iqm'].high:.3f}]  "
            f"median {est['median'].value:.3f}  mean {est['mean'].value:.3f}{gap}  "
            f"({len(m.tasks)} tasks x {m.runs_per_task} runs)"
        )
    for imp in report.improvements:
        print(f"  P({imp.x} > {imp.y}) = {_cell(imp.estimate)}  ({_plural(len(imp.tasks), 'task')})")
    if report.warnings:
        print(f"{len(report.warnings)} warning(s); see {written['markdown']}")
    print(f"wrote {', '.join(str(p) for p in written.values())}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
