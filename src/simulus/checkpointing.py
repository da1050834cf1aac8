"""Crash-safe checkpoints: atomic writes in the checkpoint directory, a ``last.ckpt``
that never dangles, a checkpoint after every epoch (also epochs without updates),
and ``--ckpt_path last`` resolved to the newest complete, CRC-verified checkpoint.

* :class:`AtomicCheckpointIO` writes a checkpoint to a temporary file *in the
  checkpoint's own directory* (so the rename is atomic), streams it there with
  ``torch.save`` (no second in-memory copy), fsyncs it, renames it over the target
  and fsyncs the directory. A kill leaves either the old file or the new one, plus
  at most a temporary file that :func:`clean_orphans` removes at the next start.
* :class:`RunCheckpoint` is Lightning's ``ModelCheckpoint`` with three changes:
  the previous checkpoint is deleted only after ``last.ckpt`` points to the new
  one, ``last.ckpt`` is replaced atomically (a new link renamed over the old), and
  an epoch is saved even when it took no optimizer step (collection-only epochs).
  It never adds ``-v1`` suffixes: a run directory holds one run.
* :func:`resolve_last` finds the newest checkpoint of a run directory whose zip
  archive passes its CRC check, skipping (and naming) broken ones.
"""

from __future__ import annotations

import os
import re
import time
import zipfile
from pathlib import Path
from typing import Any

import torch
from lightning.pytorch.callbacks import ModelCheckpoint
from lightning.pytorch.plugins.io import TorchCheckpointIO
from lightning.pytorch.utilities import rank_zero_info, rank_zero_warn

from .atomic import TMP_MARK, atomic_write, fsync_dir
from .logger import stage_time


def atomic_torch_save(obj: Any, path: str | os.PathLike) -> None:
    """``torch.save`` to ``path`` through a temporary file beside it (:func:`simulus.atomic.atomic_write`)."""
    with atomic_write(path, "wb") as f:
        torch.save(obj, f)


class AtomicCheckpointIO(TorchCheckpointIO):
    """Lightning checkpoint IO that writes atomically in the checkpoint directory."""

    def save_checkpoint(self, checkpoint: dict[str, Any], path, storage_options: Any | None = None) -> None:
        if storage_options is not None:
            raise TypeError(f"AtomicCheckpointIO takes no storage_options, got {storage_options!r}")
        atomic_torch_save(checkpoint, path)


def clean_orphans(directory: str | os.PathLike) -> list[Path]:
    """Remove the temporary files that a killed save left in ``directory``; returns them."""
    directory = Path(directory)
    if not directory.is_dir():
        return []
    orphans = [p for p in directory.iterdir() if p.name.startswith(".") and TMP_MARK in p.name]
    for p in orphans:
        p.unlink(missing_ok=True)
    return orphans


def verify_checkpoint(path: str | os.PathLike) -> str | None:
    """None when ``path`` is a complete torch checkpoint whose every member passes its
    CRC check; otherwise what is wrong with it."""
    path = Path(path)
    if not path.is_file():
        return "missing" if not path.is_symlink() else f"a link to {os.readlink(path)}, which is missing"
    try:
        with zipfile.ZipFile(path) as archive:
            bad = archive.testzip()
            names = archive.namelist()
    except (zipfile.BadZipFile, OSError, EOFError) as err:
        return f"not a complete torch.save archive ({err})"
    if bad is not None:
        return f"corrupt: member {bad} fails its CRC check"
    if not any(name.endswith("/data.pkl") for name in names):
        return f"a zip archive, but not one written by torch.save (no <name>/data.pkl among {names[:3]})"
    return None


_EPOCH_STEP = re.compile(r"epoch=(\d+)-step=(\d+)")


def _order(path: Path) -> tuple:
    match = _EPOCH_STEP.search(path.name)
    epoch_step = (int(match.group(1)), int(match.group(2))) if match else (-1, -1)
    return epoch_step + (path.stat().st_mtime,)


def resolve_last(run_dir: str | os.PathLike) -> Path | None:
    """The newest verified checkpoint in ``<run_dir>/checkpoints`` (by epoch and step,
    then time), or None when the run has no checkpoint. Broken ones are skipped with
    a warning; a run whose checkpoints are all broken is an error."""
    directory = Path(run_dir) / "checkpoints"
    if not directory.is_dir():
        return None
    candidates = sorted((p for p in directory.glob("*.ckpt") if not p.is_symlink() and p.name != "last.ckpt"),
                        key=_order, reverse=True)
    last = directory / "last.ckpt"
    if last.is_file() and not last.is_symlink():  # a copied last.ckpt (no links on this filesystem)
        candidates.append(last)
    broken = []
    for path in candidates:
        problem = verify_checkpoint(path)
        if problem is None:
            for name, why in broken:
                rank_zero_warn(f"skipped checkpoint {name}: {why}")
            return path
        broken.append((path, problem))
    if broken:
        raise RuntimeError(f"no usable checkpoint in {directory}: " + "; ".join(f"{p.name}: {w}" for p, w in broken))
    return None


class RunCheckpoint(ModelCheckpoint):
    """``ModelCheckpoint(save_last="link", save_top_k=1, every_n_epochs=1)`` made crash-safe
    (see the module docstring)."""

    def __init__(self, **kwargs):
        kwargs.setdefault("save_last", "link")
        kwargs.setdefault("save_top_k", 1)
        kwargs.setdefault("every_n_epochs", 1)
        kwargs.setdefault("enable_version_counter", False)
        super().__init__(**kwargs)
        self._deferred: list[str] = []
        self._saved_epoch: int | None = None

    def setup(self, trainer, pl_module, stage: str) -> None:
        super().setup(trainer, pl_module, stage)
        if trainer.is_global_zero and self.dirpath:
            for orphan in clean_orphans(self.dirpath):
                rank_zero_info(f"removed {orphan.name}, the temporary file of an interrupted checkpoint save")

    # the previous checkpoint goes only once last.ckpt names the new one
    def _remove_checkpoint(self, trainer, filepath: str) -> None:
        self._deferred.append(filepath)

    def _flush_removals(self, trainer) -> None:
        pending, self._deferred = self._deferred, []
        keep = {os.path.abspath(p) for p in (self.best_model_path, self.last_model_path) if p}
        for path in pending:
            if os.path.abspath(path) not in keep:
                super()._remove_checkpoint(trainer, path)

    def on_train_epoch_end(self, trainer, pl_module) -> None:
        super().on_train_epoch_end(trainer, pl_module)
        self._flush_removals(trainer)

    def on_validation_end(self, trainer, pl_module) -> None:
        super().on_validation_end(trainer, pl_module)
        self._flush_removals(trainer)

    def on_train_batch_end(self, trainer, *args, **kwargs) -> None:
        super().on_train_batch_end(trainer, *args, **kwargs)
        self._flush_removals(trainer)

    @staticmethod
    def _link_checkpoint(trainer, filepath: str, linkpath: str) -> None:
        if trainer.is_global_zero and os.path.abspath(filepath) != os.path.abspath(linkpath):
            tmp = f"{os.path.join(os.path.dirname(linkpath), '.' + os.path.basename(linkpath))}{TMP_MARK}{os.getpid()}"
            if os.path.lexists(tmp):
                os.remove(tmp)
            try:
                os.symlink(os.path.relpath(filepath, os.path.dirname(linkpath)), tmp)
            except OSError:  # no symbolic links here: a copy, written atomically
                atomic_torch_save(torch.load(filepath, map_location="cpu", weights_only=True), linkpath)
            else:
                os.replace(tmp, linkpath)
                fsync_dir(Path(linkpath).parent)
        trainer.strategy.barrier()

    def _should_skip_saving_checkpoint(self, trainer) -> bool:
        from lightning.pytorch.trainer.states import TrainerFn

        # an epoch with no optimizer step (collection only) still gets its checkpoint
        return (bool(trainer.fast_dev_run) or trainer.state.fn != TrainerFn.FITTING or trainer.sanity_checking
                or self._saved_epoch == (trainer.current_epoch, trainer.global_step))

    def _save_checkpoint(self, trainer, filepath: str) -> None:
        started = time.perf_counter()
        super()._save_checkpoint(trainer, filepath)
        self._saved_epoch = (trainer.current_epoch, trainer.global_step)
        stage_time(trainer, "checkpoint", time.perf_counter() - started)
