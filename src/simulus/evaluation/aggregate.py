"""rliable aggregation of normalised scores: point estimates, bootstrap CIs, plots.

Conventions (those of Agarwal et al., 2021, and of the paper's Atari table):

- A method's scores form a ``(runs x tasks)`` matrix of normalised final scores.
- **IQM** is the 25%-trimmed mean of *all* run x task scores pooled;
  **median** and **mean** are the median and mean of the per-task mean scores;
  the **optimality gap** is ``gamma - mean(min(score, gamma))`` over all scores,
  with ``gamma = 1``. These are :mod:`rliable.metrics`' ``aggregate_*`` functions.
- **CIs** are 95% percentile intervals of the stratified bootstrap of
  :func:`rliable.library.get_interval_estimates`: runs are resampled with
  replacement within each task. rliable 1.2 draws those resamples from NumPy's
  *global* random state (its ``random_state`` argument does not reach them), so
  every estimate here runs under :func:`seeded_numpy_rng`, which seeds that state
  and restores it afterwards: the same seed gives the same intervals, and a
  training process that calls this keeps its own random stream. Every method is
  bootstrapped from the same seed, so its interval does not depend on which other
  methods share the report.
- **Unequal seed counts** (rliable needs a rectangular matrix): the matrix keeps
  the ``k`` lowest-numbered seeds of every task, ``k`` being the smallest seed
  count over the tasks; the others are reported as dropped. Nothing is imputed
  or resampled, so each task still enters with equal weight and only observed
  scores, at the price of the extra seeds (the per-task table still uses them).
- **Missing tasks** are the caller's business: a method is aggregated over the
  tasks it is given (the report gives every method the shared task set), and
  the report flags the ones it lacks.
- **Probability of improvement** ``P(X > Y)`` is rliable's
  :func:`rliable.metrics.probability_of_improvement`: the Mann-Whitney
  probability that a run of ``X`` beats a run of ``Y`` on a task (ties count
  one half), averaged over the tasks the two share. ``X`` and ``Y`` may have
  different run counts (each still rectangular); the CI resamples the runs of
  each method independently within each task (rliable's
  ``StratifiedIndependentBootstrap``, which ``get_interval_estimates`` uses for
  a pair of score matrices).

Figures are drawn on matplotlib's Agg canvas without pyplot, so nothing here
touches the global matplotlib backend or state.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from rliable import library as rly
from rliable import metrics as rly_metrics

__all__ = [
    "METRICS",
    "METRIC_LABELS",
    "CurveEstimate",
    "Estimate",
    "align_curves",
    "default_taus",
    "figure_interval_estimates",
    "figure_performance_profiles",
    "figure_probability_of_improvement",
    "figure_sample_efficiency",
    "improvement_estimates",
    "interval_estimates",
    "method_colors",
    "padded_limits",
    "performance_profiles",
    "plot_interval_estimates",
    "plot_performance_profiles",
    "plot_probability_of_improvement",
    "plot_sample_efficiency",
    "point_estimates",
    "probability_of_improvement",
    "rectangular_matrix",
    "sample_efficiency_curves",
    "seeded_numpy_rng",
    "superhuman_count",
]

METRICS = ("iqm", "median", "mean", "optimality_gap")
"""Aggregate metrics, in the order the estimators return them."""

METRIC_LABELS = {"iqm": "IQM", "median": "Median", "mean": "Mean", "optimality_gap": "Optimality gap"}

GAMMA = 1.0
"""Threshold of the optimality gap (human level / maximum return)."""


@dataclass(frozen=True)
class Estimate:
    """A point estimate with its confidence interval."""

    value: float
    low: float
    high: float


@dataclass
class CurveEstimate:
    """IQM of normalised evaluation scores at increasing env steps, with CIs."""

    env_steps: np.ndarray
    iqm: np.ndarray
    low: np.ndarray
    high: np.ndarray
    runs_per_task: int
    tasks: list[str] = field(default_factory=list)


@contextlib.contextmanager
def seeded_numpy_rng(seed: int | None) -> Iterator[None]:
    """Seed NumPy's global random state for the block, then restore it.

    rliable's stratified bootstrap samples with ``np.random.choice``. With
    ``seed=None`` the global state is used as is (not reproducible).
    """
    if seed is None:
        yield
        return
    state = np.random.get_state()
    np.random.seed(seed)
    try:
        yield
    finally:
        np.random.set_state(state)


def rectangular_matrix(
    columns: Mapping[str, Sequence[float]],
    seeds: Mapping[str, Sequence[int]] | None = None,
) -> tuple[list[str], np.ndarray, dict[str, list[int]]]:
    """Stack per-task score lists into a ``(runs x tasks)`` matrix.

    Tasks with different numbers of scores are cut to the smallest count,
    keeping the lowest-numbered seeds of each task (list order when ``seeds`` is
    not given).

    Args:
        columns: Task -> scores of its runs (tasks without scores are skipped).
        seeds: Task -> seed of each score, in the same order.

    Returns:
        The tasks (columns, in input order), the matrix, and task -> seeds left out.
    """
    tasks = [t for t, v in columns.items() if len(v) > 0]
    if not tasks:
        return [], np.zeros((0, 0)), {}
    k = min(len(columns[t]) for t in tasks)
    matrix = np.empty((k, len(tasks)))
    dropped: dict[str, list[int]] = {}
    for j, task in enumerate(tasks):
        values = np.asarray(columns[task], dtype=float)
        task_seeds = list(seeds[task]) if seeds is not None and task in seeds else list(range(len(values)))
        order = sorted(range(len(values)), key=lambda i: task_seeds[i])
        matrix[:, j] = values[order[:k]]
        if len(values) > k:
            dropped[task] = sorted(task_seeds[i] for i in order[k:])
    return tasks, matrix, dropped


def _trimmed_mean(values: np.ndarray, proportion: float = 0.25) -> float:
    """``scipy.stats.trim_mean`` of a 1-D array, without its per-call overhead.

    Cuts ``int(proportion * n)`` values from each end of the sorted array, as
    scipy does; rliable's IQM is this with ``proportion = 0.25`` on all scores.
    """
    n = values.size
    cut = int(proportion * n)
    return float(np.sort(values)[cut : n - cut].mean())


def _all_metrics(scores: np.ndarray) -> np.ndarray:
    """The four metrics of a ``(runs x tasks)`` matrix, in :data:`METRICS` order.

    Numerically the ``rliable.metrics.aggregate_*`` functions (the tests check
    it); evaluated once per bootstrap replication, so the IQM skips scipy's
    wrapper, which costs more than the trimmed mean itself.
    """
    task_means = scores.mean(axis=0)
    return np.array(
        [
            _trimmed_mean(scores.ravel()),
            float(np.median(task_means)),
            float(task_means.mean()),
            float(GAMMA - np.minimum(scores, GAMMA).mean()),
        ]
    )


def _rliable_metrics(scores: np.ndarray) -> np.ndarray:
    """The four metrics computed by :mod:`rliable.metrics` itself."""
    return np.array(
        [
            rly_metrics.aggregate_iqm(scores),
            rly_metrics.aggregate_median(scores),
            rly_metrics.aggregate_mean(scores),
            rly_metrics.aggregate_optimality_gap(scores, gamma=GAMMA),
        ]
    )


def point_estimates(scores: np.ndarray) -> dict[str, float]:
    """IQM, median, mean and optimality gap of a ``(runs x tasks)`` matrix (rliable's)."""
    return dict(zip(METRICS, (float(v) for v in _rliable_metrics(np.asarray(scores, dtype=float)))))


def interval_estimates(
    matrices: Mapping[str, np.ndarray],
    reps: int = 50_000,
    seed: int | None = 0,
    confidence: float = 0.95,
) -> dict[str, dict[str, Estimate]]:
    """Point estimates and stratified-bootstrap CIs of every metric, per method.

    All four metrics are computed on the same bootstrap resamples (one rliable
    call per method with a vector-valued statistic).

    Args:
        matrices: Method -> ``(runs x tasks)`` normalised score matrix.
        reps: Bootstrap replications.
        seed: Seed of the bootstrap (see :func:`seeded_numpy_rng`).
        confidence: Coverage of the intervals.

    Returns:
        Method -> metric -> :class:`Estimate`.
    """
    out: dict[str, dict[str, Estimate]] = {}
    for name, scores in matrices.items():
        scores = np.asarray(scores, dtype=float)
        with seeded_numpy_rng(seed):
            _, intervals = rly.get_interval_estimates(
                {name: scores}, _all_metrics, reps=reps, confidence_interval_size=confidence
            )
        point, ci = _rliable_metrics(scores), intervals[name]
        out[name] = {
            metric: Estimate(float(point[i]), float(ci[0, i]), float(ci[1, i])) for i, metric in enumerate(METRICS)
        }
    return out


def superhuman_count(task_means: Mapping[str, float], threshold: float = 1.0) -> int:
    """Number of tasks whose mean normalised score exceeds ``threshold``."""
    return int(sum(1 for v in task_means.values() if v > threshold))


def probability_of_improvement(scores_x: np.ndarray, scores_y: np.ndarray) -> float:
    """``P(X > Y)`` of two ``(runs x tasks)`` matrices over the same tasks.

    Numerically :func:`rliable.metrics.probability_of_improvement` (the
    Mann-Whitney U statistic of each task divided by ``runs_x * runs_y``, ties
    counting one half, averaged over tasks; the tests check it), without a
    scipy call per task: the bootstrap evaluates it once per replication.
    """
    x = np.asarray(scores_x, dtype=float)
    y = np.asarray(scores_y, dtype=float)
    if x.ndim != 2 or y.ndim != 2 or x.shape[1] != y.shape[1]:
        raise ValueError(f"probability of improvement needs (runs x tasks) matrices over the same tasks, "
                         f"got shapes {x.shape} and {y.shape}")
    diff = x[:, None, :] - y[None, :, :]
    per_task = (diff > 0).mean(axis=(0, 1)) + 0.5 * (diff == 0).mean(axis=(0, 1))
    return float(per_task.mean())


def improvement_estimates(
    pairs: Mapping[tuple[str, str], tuple[np.ndarray, np.ndarray]],
    reps: int = 50_000,
    seed: int | None = 0,
    confidence: float = 0.95,
) -> dict[tuple[str, str], Estimate]:
    """``P(X > Y)`` with its stratified-bootstrap CI, for each pair of methods.

    Args:
        pairs: ``(X, Y)`` -> their ``(runs x tasks)`` matrices on the tasks they
            share (same columns in the same order; run counts may differ).
        reps: Bootstrap replications.
        seed: Seed of the bootstrap (see :func:`seeded_numpy_rng`); every pair
            starts from it, so a pair's interval does not depend on the others.
        confidence: Coverage of the intervals.
    """

    def statistic(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return np.array([probability_of_improvement(x, y)])

    out: dict[tuple[str, str], Estimate] = {}
    for key, (x, y) in pairs.items():
        x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
        with seeded_numpy_rng(seed):
            _, intervals = rly.get_interval_estimates(
                {"pair": [x, y]}, statistic, reps=reps, confidence_interval_size=confidence
            )
        ci = np.asarray(intervals["pair"]).reshape(2)
        out[key] = Estimate(float(rly_metrics.probability_of_improvement(x, y)), float(ci[0]), float(ci[1]))
    return out


def default_taus(matrices: Mapping[str, np.ndarray], num: int = 101) -> np.ndarray:
    """Thresholds from 0 (or the lowest score, if negative) to just past the highest score.

    Sized to the scores: a benchmark whose scores all lie below 0.08 gets a
    profile over ``[0, 0.08...]``, not over ``[0, 1]``; the last threshold
    lies past every score, so every profile reaches 0.
    """
    values = [np.asarray(m, dtype=float).ravel() for m in matrices.values() if np.size(m)]
    pooled = np.concatenate(values) if values else np.zeros(0)
    pooled = pooled[np.isfinite(pooled)]
    if pooled.size == 0:
        return np.linspace(0.0, 1.0, num)
    low = min(0.0, float(pooled.min()))
    high = float(pooled.max())
    if high <= low:  # every score is the same non-positive value
        high = low + max(abs(low), 1.0) * 0.1
    return np.linspace(low, high + 0.02 * (high - low), num)


def performance_profiles(
    matrices: Mapping[str, np.ndarray],
    taus: np.ndarray | None = None,
    reps: int = 2000,
    seed: int | None = 0,
) -> tuple[np.ndarray, dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Score distributions (fraction of runs with score > tau) with CIs.

    Returns:
        The thresholds, method -> profile, and method -> ``(2 x len(taus))`` CIs.
    """
    taus = default_taus(matrices) if taus is None else np.asarray(taus, dtype=float)

    def fraction_above(scores: np.ndarray, tau_list: np.ndarray) -> np.ndarray:
        return (scores.reshape(-1, 1) > tau_list.reshape(1, -1)).mean(axis=0)

    profiles: dict[str, np.ndarray] = {}
    cis: dict[str, np.ndarray] = {}
    for name, scores in matrices.items():
        with seeded_numpy_rng(seed):
            profile, ci = rly.create_performance_profile(
                {name: np.asarray(scores, dtype=float)}, taus, custom_profile_func=fraction_above, reps=reps
            )
        profiles[name], cis[name] = profile[name], ci[name]
    return taus, profiles, cis


def align_curves(
    curves: Mapping[str, Sequence[tuple[np.ndarray, np.ndarray]]],
) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Put per-task, per-run curves on their common evaluation points.

    Only the env-step values at which *every* run has a finite score are kept
    (no interpolation); runs are cut to the smallest per-task count as in
    :func:`rectangular_matrix` (the first ones are kept: callers order them by seed).

    Args:
        curves: Task -> list of ``(env_steps, normalised_scores)`` per run.

    Returns:
        The common env steps, an array ``(runs x tasks x points)`` and the tasks.
        The steps array is empty when the runs share no evaluation point.
    """
    tasks = [t for t, runs in curves.items() if runs]
    if not tasks:
        return np.zeros(0), np.zeros((0, 0, 0)), []
    k = min(len(curves[t]) for t in tasks)
    common: set[float] | None = None
    for task in tasks:
        for steps, values in curves[task][:k]:
            finite = {float(s) for s, v in zip(steps, values) if np.isfinite(v)}
            common = finite if common is None else common & finite
    grid = np.array(sorted(common or ()))
    data = np.empty((k, len(tasks), grid.size))
    for j, task in enumerate(tasks):
        for i, (steps, values) in enumerate(curves[task][:k]):
            lookup = {float(s): float(v) for s, v in zip(steps, values) if np.isfinite(v)}
            data[i, j] = [lookup[s] for s in grid]
    return grid, data, tasks


def sample_efficiency_curves(
    curves: Mapping[str, tuple[np.ndarray, np.ndarray, list[str]]],
    reps: int = 2000,
    seed: int | None = 0,
    max_points: int = 100,
    confidence: float = 0.95,
) -> dict[str, CurveEstimate]:
    """IQM with stratified-bootstrap CIs at each common evaluation point.

    Args:
        curves: Method -> output of :func:`align_curves`.
        reps: Bootstrap replications.
        seed: Seed of the bootstrap.
        max_points: Curves with more points are thinned evenly (the last kept).
        confidence: Coverage of the intervals.
    """
    from scipy.stats import trim_mean

    out: dict[str, CurveEstimate] = {}
    for name, (steps, data, tasks) in curves.items():
        if steps.size == 0 or data.size == 0:
            continue
        if steps.size > max_points:
            keep = np.unique(np.linspace(0, steps.size - 1, max_points).round().astype(int))
            steps, data = steps[keep], data[:, :, keep]

        def iqm_per_point(scores: np.ndarray) -> np.ndarray:
            return trim_mean(scores.reshape(-1, scores.shape[-1]), proportiontocut=0.25, axis=0)

        with seeded_numpy_rng(seed):
            points, intervals = rly.get_interval_estimates(
                {name: data}, iqm_per_point, reps=reps, confidence_interval_size=confidence
            )
        out[name] = CurveEstimate(
            env_steps=steps,
            iqm=np.asarray(points[name]),
            low=np.asarray(intervals[name][0]),
            high=np.asarray(intervals[name][1]),
            runs_per_task=data.shape[0],
            tasks=list(tasks),
        )
    return out


# --------------------------------------------------------------------------- plots
#
# Every axis is sized to what it shows: its limits are the data's range plus a
# margin, so no marker, bar end or line sits on the axis edge, and a single
# method's interval does not fill its panel. The ``figure_*`` functions return
# the matplotlib Figure (the tests read its axes); ``plot_*`` save it as PNG.


def _new_figure(width: float, height: float, ncols: int = 1):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, ncols, squeeze=False)[0]
    return fig, axes


def method_colors(names: Sequence[str]) -> dict[str, object]:
    """A colour per method (tab10, in order): pass the same mapping to every figure of a report."""
    from matplotlib import colormaps

    cmap = colormaps["tab10"]
    return {name: cmap(i % 10) for i, name in enumerate(names)}


def _colors(names: Sequence[str], colors: Mapping[str, object] | None = None) -> dict[str, object]:
    own = method_colors(names)
    return {name: (colors or {}).get(name, own[name]) for name in names}


def _save(fig, path: str | os.PathLike[str]) -> Path:
    """Write the figure as PNG atomically (:func:`simulus.atomic.atomic_write`), readable by all (0644 under umask 022)."""
    from simulus.atomic import atomic_write

    path = Path(path)
    with atomic_write(path, "wb") as f:
        fig.savefig(f, dpi=120, format="png")
    return path


def padded_limits(values: Sequence[float] | np.ndarray, margin: float = 0.06) -> tuple[float, float]:
    """``(low, high)`` axis limits holding every finite value with ``margin`` of the span on each side.

    A zero span (one value, or a zero-width interval) gets a margin relative to
    the value's magnitude, so the value still sits inside the axis.
    """
    v = np.asarray(values, dtype=float).ravel()
    v = v[np.isfinite(v)]
    if v.size == 0:
        return 0.0, 1.0
    low, high = float(v.min()), float(v.max())
    span = high - low
    if span <= 0:
        span = max(abs(low), 1.0) * 0.2
    return low - margin * span, high + margin * span


def _label_width(names: Sequence[str]) -> float:
    """Inches the longest y tick label takes (about 0.075 in per character at 10 pt)."""
    return 0.3 + 0.075 * max((len(n) for n in names), default=0)


def figure_interval_estimates(
    estimates: Mapping[str, Mapping[str, Estimate]],
    xlabel: str = "Normalised score",
    metrics: Sequence[str] = METRICS,
    colors: Mapping[str, object] | None = None,
):
    """One panel per metric: each method's CI as a bar and its point estimate as a black tick.

    Metrics without a finite value for any method (the optimality gap of raw
    returns) get no panel.
    """
    names = list(estimates)
    metrics = [m for m in metrics if any(np.isfinite(estimates[n][m].value) for n in names)] or list(metrics[:1])
    colors = _colors(names, colors)
    # A lone interval would fill its panel: it gets a wider margin.
    margin = 0.5 if len(names) == 1 else 0.15
    fig, axes = _new_figure(_label_width(names) + 2.8 * len(metrics), 0.42 * len(names) + 1.3, ncols=len(metrics))
    for ax, metric in zip(axes, metrics):
        shown: list[float] = []
        for row, name in enumerate(names):
            est = estimates[name][metric]
            ax.barh(row, est.high - est.low, left=est.low, height=0.6, color=colors[name], alpha=0.75)
            ax.plot([est.value], [row], marker="|", markersize=16, markeredgewidth=2, color="black", linestyle="none")
            shown += [est.low, est.value, est.high]
        ax.set_xlim(*padded_limits(shown, margin))
        ax.set_ylim(len(names) - 0.4, -0.6)  # rows top to bottom, half a row of margin
        ax.set_yticks(range(len(names)), names if ax is axes[0] else [""] * len(names))
        ax.set_title(METRIC_LABELS[metric])
        ax.grid(axis="x", alpha=0.3)
    fig.supxlabel(xlabel)
    return fig


def plot_interval_estimates(
    estimates: Mapping[str, Mapping[str, Estimate]],
    path: str | os.PathLike[str],
    xlabel: str = "Normalised score",
    metrics: Sequence[str] = METRICS,
    colors: Mapping[str, object] | None = None,
) -> Path:
    """Save :func:`figure_interval_estimates` as ``path``."""
    return _save(figure_interval_estimates(estimates, xlabel, metrics, colors), path)


def figure_performance_profiles(
    taus: np.ndarray,
    profiles: Mapping[str, np.ndarray],
    cis: Mapping[str, np.ndarray],
    xlabel: str = r"Normalised score ($\tau$)",
    colors: Mapping[str, object] | None = None,
):
    """Fraction of runs with a score above tau, with pointwise CIs, over the thresholds' range."""
    colors = _colors(list(profiles), colors)
    fig, (ax,) = _new_figure(7, 4.5)
    for name, profile in profiles.items():
        ax.plot(taus, profile, label=name, color=colors[name], linewidth=2)
        ax.fill_between(taus, cis[name][0], cis[name][1], color=colors[name], alpha=0.15)
    ax.set_xlim(*padded_limits([taus[0], taus[-1]], 0.02))
    ax.set_ylim(-0.03, 1.03)  # profiles start at 1 and end at 0: neither on the edge
    ax.set_xlabel(xlabel)
    ax.set_ylabel(r"Fraction of runs with score $> \tau$")
    ax.grid(alpha=0.3)
    ax.legend()
    return fig


def plot_performance_profiles(
    taus: np.ndarray,
    profiles: Mapping[str, np.ndarray],
    cis: Mapping[str, np.ndarray],
    path: str | os.PathLike[str],
    xlabel: str = r"Normalised score ($\tau$)",
    colors: Mapping[str, object] | None = None,
) -> Path:
    """Save :func:`figure_performance_profiles` as ``path``."""
    return _save(figure_performance_profiles(taus, profiles, cis, xlabel, colors), path)


def figure_sample_efficiency(
    curves: Mapping[str, CurveEstimate],
    ylabel: str = "IQM normalised score",
    colors: Mapping[str, object] | None = None,
):
    """IQM against environment steps, with CIs, one line per method (with markers up to 50 points)."""
    colors = _colors(list(curves), colors)
    fig, (ax,) = _new_figure(7, 4.5)
    xs: list[float] = []
    ys: list[float] = []
    for name, curve in curves.items():
        marker = "o" if curve.env_steps.size <= 50 else None
        label = f"{name} ({len(curve.tasks)} task{'s' if len(curve.tasks) != 1 else ''} x {curve.runs_per_task} runs)"
        ax.plot(curve.env_steps, curve.iqm, label=label, color=colors[name], linewidth=2, marker=marker, markersize=4)
        ax.fill_between(curve.env_steps, curve.low, curve.high, color=colors[name], alpha=0.15)
        xs += list(curve.env_steps)
        ys += list(curve.low) + list(curve.high) + list(curve.iqm)
    ax.set_xlim(*padded_limits(xs, 0.03))
    ax.set_ylim(*padded_limits(ys, 0.06))
    ax.set_xlabel("Environment steps")
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.legend()
    return fig


def plot_sample_efficiency(
    curves: Mapping[str, CurveEstimate],
    path: str | os.PathLike[str],
    ylabel: str = "IQM normalised score",
    colors: Mapping[str, object] | None = None,
) -> Path:
    """Save :func:`figure_sample_efficiency` as ``path``."""
    return _save(figure_sample_efficiency(curves, ylabel, colors), path)


def figure_probability_of_improvement(
    improvements: Mapping[tuple[str, str], Estimate], colors: Mapping[str, object] | None = None
):
    """One row per pair ``(X, Y)``: ``P(X > Y)`` and its CI (in Y's colour), with 0.5 (no difference) marked."""
    labels = [f"P({x} > {y})" for x, y in improvements]
    names = list(dict.fromkeys(n for pair in improvements for n in pair))
    colors = _colors(names, colors)
    fig, (ax,) = _new_figure(_label_width(labels) + 4.5, 0.42 * len(labels) + 1.2)
    shown = [0.5]
    for row, ((_, y), est) in enumerate(improvements.items()):
        ax.barh(row, est.high - est.low, left=est.low, height=0.6, color=colors[y], alpha=0.75)
        ax.plot([est.value], [row], marker="|", markersize=16, markeredgewidth=2, color="black", linestyle="none")
        shown += [est.low, est.value, est.high]
    ax.axvline(0.5, color="gray", linestyle="--", linewidth=1)
    low, high = padded_limits(shown, 0.15)
    ax.set_xlim(max(low, -0.05), min(high, 1.05))
    ax.set_ylim(len(labels) - 0.4, -0.6)
    ax.set_yticks(range(len(labels)), labels)
    ax.set_xlabel("Probability of improvement")
    ax.grid(axis="x", alpha=0.3)
    return fig


def plot_probability_of_improvement(
    improvements: Mapping[tuple[str, str], Estimate],
    path: str | os.PathLike[str],
    colors: Mapping[str, object] | None = None,
) -> Path:
    """Save :func:`figure_probability_of_improvement` as ``path``."""
    return _save(figure_probability_of_improvement(improvements, colors), path)
