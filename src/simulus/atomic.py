"""Atomic file writes, for everything a run or a sweep writes (standard library only).

:func:`atomic_write` writes through a temporary file in the target's own directory
(so that the rename is atomic), fsyncs it, gives it the permissions ``open()`` would
(not mkstemp's 0600), renames it over the target and fsyncs the directory. A reader
sees the old file or the new one, never half of one; a kill leaves at most a
temporary file ``.<name>.tmp-*``, which :func:`simulus.checkpointing.clean_orphans`
recognises.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path
from typing import IO, Iterator

TMP_MARK = ".tmp-"  # temporary files: ``.<name>.tmp-<random>``


def public_file_mode() -> int:
    """0644 under the usual umask 022: what ``open(..., "w")`` would give, not mkstemp's 0600."""
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask


def fsync_dir(path: str | os.PathLike) -> None:
    """fsync a directory (a rename in it is durable after this); a no-op where directories have no fds."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:  # pragma: no cover - platforms without directory fds
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike, mode: str = "w") -> Iterator[IO]:
    """``with atomic_write(path, "wb") as f: ...``: ``f`` is the temporary file (opened by
    its path, so ``f.name`` names it); ``path`` is replaced only when the block succeeds."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}{TMP_MARK}", dir=path.parent)
    os.close(fd)
    try:
        os.chmod(tmp, public_file_mode())  # mkstemp's 0600 would hide the file from other users of a cluster
        with open(tmp, mode, **({} if "b" in mode else {"encoding": "utf-8"})) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)


def write_text_atomic(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` to ``path`` with :func:`atomic_write`; returns the path."""
    with atomic_write(path) as f:
        f.write(text)
    return Path(path)
