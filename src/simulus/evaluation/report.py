"""``simulus report``: aggregate run results and published baselines into a report.

The report collects every ``results.json`` under the given run directories
(recursively), groups the runs into methods by their ``variant`` field, adds the
requested published baselines, normalises the scores (:mod:`.scores`), computes
the rliable aggregates (:mod:`.aggregate`) and writes into the output directory:

- ``report.json``: every number (per method: ``iqm``, ``median``, ``mean``,
  ``optimality_gap`` and their CIs as ``<metric>_ci: [low, high]``, the number
  of superhuman games on Atari, coverage, per-task means; performance profiles;
  sample-efficiency curves; warnings; inputs);
- ``report.md``: the same as tables, with the figures and the warnings;
- ``aggregates.png``, ``performance_profile.png`` and, when evaluation curves
  are available, ``sample_efficiency.png``.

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
import tempfile
from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from simulus.evaluation import aggregate as agg
from simulus.evaluation.results import ResultError, find_result_files, load_result, public_file_mode
from simulus.evaluation.scores import (
    BENCHMARKS,
    NORMALIZATION,
    Curve,
    MethodScores,
    benchmark_tasks,
    atari_reference,
    canonical_task,
    list_baselines,
    load_baseline,
    normalize_score,
    resolve_baseline,
)

__all__ = [
    "REPORT_FORMAT",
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

BENCHMARK_TITLES = {"atari": "Atari 100K", "dmc": "DMC proprioception 500K", "craftax": "Craftax-1M", "gym": "gym"}

SCORE_LABELS = {
    "atari": "human-normalised score",
    "dmc": "return / 1000",
    "craftax": "return / 226 (fraction of max)",
    "gym": "raw return",
}
"""Short axis labels of the normalised score of each benchmark."""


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
class MethodReport:
    """Aggregates of one method (a run variant or a published baseline)."""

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

    @property
    def complete(self) -> bool:
        """Whether the method covers every task of the benchmark."""
        return not self.tasks_missing

    def to_json(self) -> dict[str, Any]:
        """The JSON entry of the method in ``report.json``."""
        out: dict[str, Any] = {"kind": self.kind}
        for metric, est in self.estimates.items():
            out[metric] = est.value
            out[f"{metric}_ci"] = [est.low, est.high]
        out.update(
            superhuman=self.superhuman,
            complete=self.complete,
            n_tasks=len(self.tasks),
            tasks=self.tasks,
            tasks_missing=self.tasks_missing,
            runs_per_task=self.runs_per_task,
            dropped_seeds=self.dropped_seeds,
            per_task={
                task: {"raw_mean": s.raw_mean, "normalized_mean": s.normalized_mean, "n_seeds": s.n_seeds, "seeds": s.seeds}
                for task, s in self.per_task.items()
            },
            sources=self.sources,
        )
        return out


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

    @property
    def tasks(self) -> tuple[str, ...]:
        """The tasks of a complete report of this benchmark."""
        return benchmark_tasks(self.benchmark)

    def to_json(self) -> dict[str, Any]:
        """The content of ``report.json``."""
        return {
            "format": REPORT_FORMAT,
            "benchmark": self.benchmark,
            "normalization": NORMALIZATION[self.benchmark],
            "settings": self.settings,
            "tasks": list(self.tasks),
            "methods": {name: m.to_json() for name, m in self.methods.items()},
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
        lines = [
            f"# Simulus report: {BENCHMARK_TITLES[self.benchmark]}",
            "",
            f"- Normalised score: {NORMALIZATION[self.benchmark]}.",
            f"- {s['confidence']:.0%} stratified bootstrap CIs ({s['reps']} replications, seed {s['seed']}); "
            "IQM and optimality gap (gamma = 1) over all run x task scores, median and mean of per-task means.",
            f"- Unequal seed counts: {s['unequal_seeds']}.",
            f"- Inputs: {len(self.inputs['used'])} result file(s) used, {len(self.inputs['skipped'])} skipped.",
        ]
        if self.benchmark == "gym":
            lines.append("- Scores are raw returns: the optimality gap (gamma = 1) is not meaningful here.")
        lines += ["", "## Aggregates", ""]
        show_superhuman = self.benchmark == "atari"
        header = ["Method", "Kind", "Tasks", "Runs/task"] + [agg.METRIC_LABELS[m] for m in agg.METRICS]
        if show_superhuman:
            header.append("#Superhuman")
        lines += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
        for name, m in self.methods.items():
            coverage = f"{len(m.tasks)}/{len(self.tasks)}" if self.tasks else str(len(m.tasks))
            if not m.complete:
                coverage += " (partial)"
            cells = [name, m.kind, coverage, str(m.runs_per_task)]
            cells += [f"{m.estimates[k].value:.3f} [{m.estimates[k].low:.3f}, {m.estimates[k].high:.3f}]" for k in agg.METRICS]
            if show_superhuman:
                cells.append(str(m.superhuman))
            lines.append("| " + " | ".join(cells) + " |")
        partial = [name for name, m in self.methods.items() if not m.complete]
        if partial:
            lines += ["", f"**Partial coverage** (aggregated over the tasks present only): {', '.join(partial)}."]
        lines += self._task_table()
        if figures:
            lines += ["", "## Figures", ""] + [f"![{Path(f).stem}]({f})" for f in figures]
        lines += ["", "## Warnings", ""]
        lines += [f"- {w}" for w in self.warnings] if self.warnings else ["None."]
        return "\n".join(lines) + "\n"

    def _task_table(self) -> list[str]:
        names = list(self.methods)
        tasks = list(self.tasks) or sorted({t for m in self.methods.values() for t in m.per_task})
        extra = sorted({t for m in self.methods.values() for t in m.per_task} - set(tasks))
        atari = self.benchmark == "atari"
        header = ["Task"] + (["Random", "Human"] if atari else []) + names
        lines = [
            "",
            "## Per-task mean scores",
            "",
            "Raw mean return over all seeds of each task (normalised mean in parentheses; "
            "n = seeds when not every task has the same count).",
            "",
            "| " + " | ".join(header) + " |",
            "|" + "---|" * len(header),
        ]
        for task in tasks + extra:
            cells = [task]
            if atari:
                random, human = atari_reference(task)
                cells += [f"{random:.1f}", f"{human:.1f}"]
            for name in names:
                summary = self.methods[name].per_task.get(task)
                if summary is None:
                    cells.append("-")
                    continue
                cell = f"{summary.raw_mean:.1f} ({summary.normalized_mean:.3f})"
                if self.methods[name].dropped_seeds or summary.n_seeds != self.methods[name].runs_per_task:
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
    points = result.get("eval_curve") or []
    if not points:
        return None
    points = sorted(points, key=lambda p: p["env_steps"])
    return Curve(
        env_steps=np.array([p["env_steps"] for p in points], dtype=float),
        returns=np.array([p["mean_return"] for p in points], dtype=float),
    )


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


def _summarise(method: MethodScores, benchmark: str, expected: Sequence[str], warnings: list[str]):
    normalised = {t: np.atleast_1d(normalize_score(benchmark, t, v)) for t, v in method.final.items() if v}
    order = [t for t in expected if t in normalised] + sorted(t for t in normalised if t not in expected)
    columns = {t: normalised[t] for t in order}
    tasks, matrix, dropped = agg.rectangular_matrix(columns, {t: method.seeds[t] for t in order})
    missing = [t for t in expected if t not in normalised]
    if missing:
        _warn(
            warnings,
            f"{method.name}: {len(missing)} of {len(expected)} {benchmark} tasks missing ({', '.join(missing)}); "
            f"its aggregates cover the {len(tasks)} task(s) present",
        )
    if dropped:
        counts = ", ".join(f"{t}: {len(method.final[t])}" for t in order)
        left_out = "; ".join(f"{t} seeds {s}" for t, s in dropped.items())
        _warn(
            warnings,
            f"{method.name}: unequal seed counts ({counts}); aggregates use the {matrix.shape[0]} lowest seed(s) "
            f"of every task, leaving out {left_out} (the per-task table uses all seeds)",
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
    return tasks, matrix, dropped, missing, per_task


def _curve_data(method: MethodScores, benchmark: str, warnings: list[str]):
    per_task: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}
    for task, curves in method.curves.items():
        runs = sorted(
            ((seed, c) for seed, c in zip(method.seeds[task], curves) if c is not None), key=lambda sc: sc[0]
        )
        if runs:
            per_task[task] = [(c.env_steps, np.atleast_1d(normalize_score(benchmark, task, c.returns))) for _, c in runs]
    if not per_task:
        return None
    steps, data, tasks = agg.align_curves(per_task)
    if steps.size == 0:
        _warn(warnings, f"{method.name}: the evaluation curves share no env-step value; no sample-efficiency curve")
        return None
    return steps, data, tasks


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
        reps: Bootstrap replications of the aggregate CIs (profiles and curves
            use at most :data:`CURVE_MAX_REPS`).
        seed: Seed of every bootstrap, for reproducible intervals.
        confidence: Coverage of the intervals.

    Raises:
        ReportError: If the benchmark is unknown or there is nothing to report.
    """
    warnings: list[str] = []
    benchmark, run_methods, inputs = collect_runs(run_dirs, benchmark, warnings)
    if benchmark is None:
        raise ReportError("no usable run results; pass --benchmark to report published baselines alone")
    if benchmark not in BENCHMARKS:
        raise ReportError(f"unknown benchmark {benchmark!r}; expected one of {', '.join(BENCHMARKS)}")
    methods: dict[str, MethodScores] = dict(sorted(run_methods.items()))
    if baselines and benchmark == "gym":
        _warn(warnings, "no published baselines exist for gym environments")
    for name in _select_baselines(benchmark, baselines, warnings) if benchmark != "gym" else []:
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
    matrices: dict[str, np.ndarray] = {}
    summaries = {}
    curve_inputs = {}
    for name, scores in methods.items():
        if not any(scores.final.values()):
            _warn(warnings, f"{name}: no scores; left out")
            continue
        summaries[name] = _summarise(scores, benchmark, expected, warnings)
        matrices[name] = summaries[name][1]
        curve = _curve_data(scores, benchmark, warnings)
        if curve is not None:
            curve_inputs[name] = curve
    if not matrices:
        raise ReportError(f"nothing to report for {benchmark}: no method has any score")

    estimates = agg.interval_estimates(matrices, reps=reps, seed=seed, confidence=confidence)
    side_reps = min(reps, CURVE_MAX_REPS)
    taus, profiles, profile_cis = agg.performance_profiles(matrices, reps=side_reps, seed=seed)
    curves = agg.sample_efficiency_curves(curve_inputs, reps=side_reps, seed=seed, confidence=confidence)

    method_reports = {}
    for name, (tasks, matrix, dropped, missing, per_task) in summaries.items():
        method_reports[name] = MethodReport(
            name=name,
            kind=methods[name].kind,
            tasks=tasks,
            tasks_missing=missing,
            runs_per_task=int(matrix.shape[0]),
            dropped_seeds=dropped,
            estimates=estimates[name],
            superhuman=agg.superhuman_count({t: s.normalized_mean for t, s in per_task.items()})
            if benchmark == "atari"
            else None,
            per_task=per_task,
            sources=sorted({f for files in methods[name].sources.values() for f in files}),
        )
    settings = {
        "reps": reps,
        "profile_and_curve_reps": side_reps,
        "seed": seed,
        "confidence": confidence,
        "gamma": agg.GAMMA,
        "unequal_seeds": "aggregates keep the k lowest-numbered seeds of every task, k = the smallest seed count",
        "missing_tasks": "each method is aggregated over the tasks it has; partial coverage is flagged",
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
    )


def _write_text_atomic(path: Path, text: str) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}-", suffix=".tmp", dir=path.parent)
    os.chmod(tmp, public_file_mode())
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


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
        label = SCORE_LABELS[report.benchmark]
        estimates = {name: m.estimates for name, m in report.methods.items()}
        written["aggregates"] = agg.plot_interval_estimates(estimates, out / "aggregates.png", xlabel=label)
        if report.taus is not None and report.profiles:
            written["performance_profile"] = agg.plot_performance_profiles(
                report.taus, report.profiles, report.profile_cis, out / "performance_profile.png",
                xlabel=rf"{label} ($\tau$)",
            )
        if report.curves:
            written["sample_efficiency"] = agg.plot_sample_efficiency(
                report.curves, out / "sample_efficiency.png", ylabel=f"IQM {label}"
            )
    data = report.to_json()
    data["figures"] = {name: path.name for name, path in written.items()}
    path = out / "report.json"
    _write_text_atomic(path, json.dumps(_json_safe(data), indent=2) + "\n")
    written["json"] = path
    path = out / "report.md"
    _write_text_atomic(path, report.to_markdown([p.name for p in written.values() if p.suffix == ".png"]))
    written["markdown"] = path
    return written


# --------------------------------------------------------------------------- CLI


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="simulus report",
        description="Aggregate run results (results.json files) and published baselines with rliable: "
        "IQM, median, mean and optimality gap with stratified bootstrap CIs, per-task tables, "
        "performance profiles and sample-efficiency curves.",
    )
    parser.add_argument("run_dirs", nargs="*", metavar="RUN_DIR", help="directories searched recursively for results.json")
    parser.add_argument("--benchmark", choices=BENCHMARKS, help="benchmark to report (default: inferred from the runs)")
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
        for benchmark in (args.benchmark,) if args.benchmark else BENCHMARKS[:3]:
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
    print(f"{BENCHMARK_TITLES[report.benchmark]}: {len(report.methods)} method(s)")
    for name, m in report.methods.items():
        est = m.estimates
        print(
            f"  {name}: IQM {est['iqm'].value:.3f} [{est['iqm'].low:.3f}, {est['iqm'].high:.3f}]  "
            f"median {est['median'].value:.3f}  mean {est['mean'].value:.3f}  "
            f"optimality gap {est['optimality_gap'].value:.3f}  ({len(m.tasks)} tasks x {m.runs_per_task} runs)"
        )
    if report.warnings:
        print(f"{len(report.warnings)} warning(s); see {written['markdown']}")
    print(f"wrote {', '.join(str(p) for p in written.values())}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
