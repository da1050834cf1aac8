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
  tasks it has, and the report flags the ones it lacks.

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
    "interval_estimates",
    "performance_profiles",
    "plot_interval_estimates",
    "plot_performance_profiles",
    "plot_sample_efficiency",
    "point_estimates",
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


def default_taus(matrices: Mapping[str, np.ndarray], num: int = 101) -> np.ndarray:
    """Thresholds spanning every score of every method (at least ``[0, 1]``)."""
    values = [np.asarray(m, dtype=float).ravel() for m in matrices.values() if np.size(m)]
    pooled = np.concatenate(values) if values else np.zeros(1)
    low = min(0.0, float(pooled.min()))
    high = max(1.0, float(pooled.max()))
    return np.linspace(low, high, num)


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


def _new_figure(width: float, height: float, ncols: int = 1):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, ncols, squeeze=False)[0]
    return fig, axes


def _colors(names: Sequence[str]) -> dict[str, object]:
    from matplotlib import colormaps

    cmap = colormaps["tab10"]
    return {name: cmap(i % 10) for i, name in enumerate(names)}


def _save(fig, path: str | os.PathLike[str]) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    return path


def plot_interval_estimates(
    estimates: Mapping[str, Mapping[str, Estimate]],
    path: str | os.PathLike[str],
    xlabel: str = "Normalised score",
) -> Path:
    """One panel per metric: each method's point estimate and CI as a bar."""
    names = list(estimates)
    colors = _colors(names)
    fig, axes = _new_figure(3.2 * len(METRICS), 0.45 * len(names) + 1.4, ncols=len(METRICS))
    for ax, metric in zip(axes, METRICS):
        for row, name in enumerate(names):
            est = estimates[name][metric]
            ax.barh(row, est.high - est.low, left=est.low, height=0.6, color=colors[name], alpha=0.75)
            ax.vlines(est.value, row - 0.3, row + 0.3, color="black", linewidth=1.5)
        ax.set_yticks(range(len(names)), names if ax is axes[0] else [""] * len(names))
        ax.invert_yaxis()
        ax.set_title(METRIC_LABELS[metric])
        ax.grid(axis="x", alpha=0.3)
    fig.supxlabel(xlabel)
    return _save(fig, path)


def plot_performance_profiles(
    taus: np.ndarray,
    profiles: Mapping[str, np.ndarray],
    cis: Mapping[str, np.ndarray],
    path: str | os.PathLike[str],
    xlabel: str = r"Normalised score ($\tau$)",
) -> Path:
    """Fraction of runs with a score above tau, with pointwise CIs."""
    colors = _colors(list(profiles))
    fig, (ax,) = _new_figure(7, 4.5)
    for name, profile in profiles.items():
        ax.plot(taus, profile, label=name, color=colors[name], linewidth=2)
        ax.fill_between(taus, cis[name][0], cis[name][1], color=colors[name], alpha=0.15)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(r"Fraction of runs with score $> \tau$")
    ax.set_ylim(0, 1.02)
    ax.grid(alpha=0.3)
    ax.legend()
    return _save(fig, path)


def plot_sample_efficiency(
    curves: Mapping[str, CurveEstimate],
    path: str | os.PathLike[str],
    ylabel: str = "IQM normalised score",
) -> Path:
    """IQM against environment steps, with CIs, one line per method."""
    colors = _colors(list(curves))
    fig, (ax,) = _new_figure(7, 4.5)
    for name, curve in curves.items():
        ax.plot(curve.env_steps, curve.iqm, label=name, color=colors[name], linewidth=2)
        ax.fill_between(curve.env_steps, curve.low, curve.high, color=colors[name], alpha=0.15)
    ax.set_xlabel("Environment steps")
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.legend()
    return _save(fig, path)
