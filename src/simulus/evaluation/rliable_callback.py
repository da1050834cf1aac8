"""A Lightning callback that keeps an rliable report of all finished runs up to date.

At the end of ``fit`` (and, with ``every_eval=True``, after each validation
loop) :class:`RliableCallback` aggregates every ``results.json`` under its runs
root with the same code as ``simulus report`` (:func:`~.report.build_report`),
rewrites ``<runs_root>/report/`` and logs each run variant's IQM and optimality
gap (with their CI bounds) to the trainer's loggers.

Place it after the callback that writes the run's own ``results.json`` so that
this run is part of the aggregate (callbacks' ``on_fit_end`` hooks run in list
order). An evaluation callback that evaluates outside the validation loop can
call :meth:`RliableCallback.refresh` itself after writing its results.
"""

from __future__ import annotations

import logging
import re
from collections.abc import Sequence
from pathlib import Path
from lightning.pytorch import Callback, LightningModule, Trainer

from simulus.evaluation.report import Report, ReportError, build_report, write_report

__all__ = ["RliableCallback"]

logger = logging.getLogger(__name__)


def _slug(name: str) -> str:
    return re.sub(r"[^0-9A-Za-z_.-]+", "_", name).strip("_") or "method"


class RliableCallback(Callback):
    """Aggregate all finished runs under a root directory with rliable.

    Args:
        runs_root: Directory searched recursively for ``results.json`` files;
            the report goes to ``runs_root/report``. Default: the parent of the
            trainer's log directory (``trainer.log_dir``), i.e. the directory
            holding this run and its siblings.
        benchmark: Benchmark to report; inferred from the results when None.
        reps: Bootstrap replications (2000 keeps a refresh to seconds).
        every_eval: Also refresh after every validation loop (not the sanity check).
        baselines: Published methods to include in the report.
        seed: Bootstrap seed.
        figures: Whether to write the PNG figures.
    """

    def __init__(
        self,
        runs_root: str | None = None,
        benchmark: str | None = None,
        reps: int = 2000,
        every_eval: bool = False,
        baselines: Sequence[str] = (),
        seed: int = 0,
        figures: bool = True,
    ) -> None:
        super().__init__()
        self.runs_root = runs_root
        self.benchmark = benchmark
        self.reps = reps
        self.every_eval = every_eval
        self.baselines = list(baselines)
        self.seed = seed
        self.figures = figures
        self.last_report: Report | None = None

    def resolve_runs_root(self, trainer: Trainer) -> Path:
        """The directory whose runs are aggregated.

        Note: ``trainer.log_dir`` broadcasts from rank 0, so under DDP every rank
        must call this (as every rank runs the hooks).
        """
        if self.runs_root is not None:
            return Path(self.runs_root)
        log_dir = trainer.log_dir or trainer.default_root_dir
        return Path(log_dir).resolve().parent

    def refresh(self, trainer: Trainer, pl_module: LightningModule | None = None) -> Report | None:
        """Rebuild and rewrite the report and log its metrics (rank zero only).

        Call it on every rank (see :meth:`resolve_runs_root`); ranks other than
        zero return None. A report that cannot be built (no finished run yet) is
        logged and skipped, never raised: it must not end a training run.

        Returns:
            The new report, or None.
        """
        root = self.resolve_runs_root(trainer)
        if not trainer.is_global_zero:
            return None
        try:
            report = build_report([root], self.benchmark, self.baselines, reps=self.reps, seed=self.seed)
        except ReportError as err:
            logger.warning("RliableCallback: no report for %s: %s", root, err)
            return None
        write_report(report, root / "report", figures=self.figures)
        self._log_metrics(trainer, report)
        self.last_report = report
        return report

    @staticmethod
    def metrics_of(report: Report) -> dict[str, float]:
        """Logger metrics of the report: IQM and optimality gap of each run variant.

        Keys are ``rliable/<variant>/<metric>`` plus ``_ci_low`` / ``_ci_high``;
        with a single variant also the plain ``rliable/iqm`` and
        ``rliable/optimality_gap``.
        """
        metrics: dict[str, float] = {}
        variants = [m for m in report.methods.values() if m.kind == "runs"]
        for method in variants:
            for metric in ("iqm", "optimality_gap"):
                est = method.estimates[metric]
                prefix = f"rliable/{_slug(method.name)}/{metric}"
                metrics[prefix] = est.value
                metrics[f"{prefix}_ci_low"] = est.low
                metrics[f"{prefix}_ci_high"] = est.high
        if len(variants) == 1:
            for metric in ("iqm", "optimality_gap"):
                metrics[f"rliable/{metric}"] = variants[0].estimates[metric].value
        return metrics

    def _log_metrics(self, trainer: Trainer, report: Report) -> None:
        metrics = self.metrics_of(report)
        if not metrics:
            return
        # self.log is unavailable in on_fit_end: write to the loggers directly.
        for trainer_logger in trainer.loggers:
            trainer_logger.log_metrics(metrics, step=trainer.global_step)
            trainer_logger.save()

    def on_fit_end(self, trainer: Trainer, pl_module: LightningModule) -> None:
        """Aggregate all finished runs once training is over."""
        self.refresh(trainer, pl_module)

    def on_validation_end(self, trainer: Trainer, pl_module: LightningModule) -> None:
        """With ``every_eval``, refresh after every (non sanity-check) validation."""
        if self.every_eval and not trainer.sanity_checking:
            self.refresh(trainer, pl_module)
