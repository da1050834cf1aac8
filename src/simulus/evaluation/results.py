"""The per-run result file shared by the trainer (writer) and the report (reader).

Every finished run leaves one ``results.json`` somewhere under its run directory::

    {
      "format": "simulus-result/1",
      "benchmark": "atari",            # atari | dmc | craftax | gym
      "env_id": "Breakout",
      "seed": 0,
      "variant": "Simulus (this repo)", # groups runs into methods (ablations)
      "env_steps": 100000,
      "final_returns": [...],          # returns of the final evaluation episodes
      "final_mean_return": 123.4,      # the run's score (mean of final_returns)
      "eval_curve": [{"epoch": 20, "env_steps": 4000,
                      "mean_return": 1.0, "returns": [...]}, ...],
      "wall_time_s": 3600.0,
      "version": "0.1.0",
      "config": {...}
    }

:func:`write_result` fills in the format marker, the version and the mean return,
validates the fields and writes the file atomically (a report aggregating runs
while another run finishes never sees half a file). :func:`load_result` reads and
validates a file and raises :class:`ResultError`, whose message names the file,
for anything that is not a well-formed result of this format.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import time
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from .. import benchmarks as _registry
from ..atomic import atomic_write

__all__ = [
    "BENCHMARKS",
    "DEFAULT_VARIANT",
    "RESULT_FILENAME",
    "RESULT_FORMAT",
    "ResultError",
    "find_result_files",
    "load_result",
    "validate_result",
    "write_result",
]

RESULT_FORMAT = "simulus-result/1"
"""Format marker every result file carries in its ``format`` field."""

RESULT_FILENAME = "results.json"
"""Name of the result file; the report searches run directories recursively for it."""

BENCHMARKS = tuple(_registry.BENCHMARKS)
"""Benchmarks a result may belong to (``gym``: any other gymnasium environment): the names of
:data:`simulus.benchmarks.BENCHMARKS`, which validation reads."""

DEFAULT_VARIANT = "Simulus (this repo)"
"""Method name for runs whose result does not name a ``variant``."""

_REQUIRED = ("format", "benchmark", "env_id", "seed")


class ResultError(ValueError):
    """A result file is unreadable, truncated, foreign or fails validation."""


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _is_finite_number(value: Any) -> bool:
    return _is_number(value) and math.isfinite(value)


def _check_returns(values: Any, field: str) -> list[float]:
    if not isinstance(values, list) or not all(_is_finite_number(v) for v in values):
        raise ValueError(f"'{field}' must be a list of finite numbers")
    return [float(v) for v in values]


def _check_curve(curve: Any) -> list[dict[str, Any]]:
    if not isinstance(curve, list):
        raise ValueError("'eval_curve' must be a list of points")
    points = []
    for i, point in enumerate(curve):
        if not isinstance(point, Mapping):
            raise ValueError(f"eval_curve[{i}] must be an object")
        for key in ("env_steps", "mean_return"):
            if key not in point:
                raise ValueError(f"eval_curve[{i}] lacks '{key}'")
        if not _is_number(point["env_steps"]) or point["env_steps"] < 0:
            raise ValueError(f"eval_curve[{i}].env_steps must be a non-negative number")
        if not _is_finite_number(point["mean_return"]):
            raise ValueError(f"eval_curve[{i}].mean_return must be a finite number")
        if "epoch" in point and not isinstance(point["epoch"], int):
            raise ValueError(f"eval_curve[{i}].epoch must be an integer")
        if "returns" in point:
            _check_returns(point["returns"], f"eval_curve[{i}].returns")
        points.append(dict(point))
    return points


def validate_result(data: Any, source: str | os.PathLike[str] | None = None) -> dict[str, Any]:
    """Check that ``data`` is a result of format :data:`RESULT_FORMAT`.

    Args:
        data: The decoded JSON content.
        source: Where the data came from, used in error messages.

    Returns:
        A shallow copy of ``data`` with ``variant`` defaulted to
        :data:`DEFAULT_VARIANT` and ``final_mean_return`` filled in from
        ``final_returns`` when absent.

    Raises:
        ResultError: If the format marker is missing or foreign, a required field
            is absent, or a field has the wrong type. The message names ``source``.
    """
    where = f"{source}: " if source is not None else ""
    if not isinstance(data, Mapping):
        raise ResultError(f"{where}not a simulus result (top level is not a JSON object)")
    marker = data.get("format")
    if marker != RESULT_FORMAT:
        found = "no 'format' field" if marker is None else f"format {marker!r}"
        raise ResultError(f"{where}not a simulus result ({found}; expected {RESULT_FORMAT!r})")
    missing = [key for key in _REQUIRED if key not in data]
    if missing:
        raise ResultError(f"{where}missing required field(s): {', '.join(missing)}")
    result = dict(data)
    try:
        if not isinstance(result["benchmark"], str) or result["benchmark"] not in _registry.BENCHMARKS:
            raise ValueError(f"unknown benchmark {result['benchmark']!r} (expected one of {tuple(_registry.BENCHMARKS)})")
        if not isinstance(result["env_id"], str) or not result["env_id"]:
            raise ValueError("'env_id' must be a non-empty string")
        if not isinstance(result["seed"], int) or isinstance(result["seed"], bool):
            raise ValueError("'seed' must be an integer")
        variant = result.get("variant")
        if variant is None:
            result["variant"] = DEFAULT_VARIANT
        elif not isinstance(variant, str) or not variant.strip():
            raise ValueError("'variant' must be a non-empty string")
        if "final_returns" in result:
            result["final_returns"] = _check_returns(result["final_returns"], "final_returns")
        if result.get("final_mean_return") is None:
            returns = result.get("final_returns")
            if not returns:
                raise ValueError("needs 'final_mean_return' or a non-empty 'final_returns'")
            result["final_mean_return"] = math.fsum(returns) / len(returns)
        if not _is_finite_number(result["final_mean_return"]):
            raise ValueError("'final_mean_return' must be a finite number")
        if "eval_curve" in result and result["eval_curve"] is not None:
            result["eval_curve"] = _check_curve(result["eval_curve"])
        for key in ("env_steps", "wall_time_s"):
            if result.get(key) is not None and not _is_number(result[key]):
                raise ValueError(f"'{key}' must be a number")
        if result.get("config") is not None and not isinstance(result["config"], Mapping):
            raise ValueError("'config' must be an object")
    except ValueError as err:
        raise ResultError(f"{where}{err}") from None
    return result


def load_result(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Read and validate one result file.

    Raises:
        ResultError: If the file cannot be read, is not valid JSON (for instance
            truncated), or is not a valid result; the message names the file.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        raise ResultError(f"{path}: cannot read ({err})") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as err:
        raise ResultError(f"{path}: malformed or truncated JSON ({err})") from None
    return validate_result(data, source=path)


def write_result(path: str | os.PathLike[str], **fields: Any) -> Path:
    """Validate ``fields`` as a result and write them to ``path`` atomically.

    ``format`` and ``version`` are filled in when not given, and
    ``final_mean_return`` is computed from ``final_returns`` when absent. An
    existing file is never lost: it is kept as ``results.<its UTC mtime>.json``
    (which reports do not collect) and the new result takes its name. A
    ``path`` that is a directory or does not end in ``.json`` is taken as the run
    directory: the file is written as ``path/results.json``.

    Returns:
        The path of the written file.

    Raises:
        ResultError: If the fields do not form a valid result (nothing is written).
    """
    from simulus import __version__

    path = Path(path)
    if path.is_dir() or path.suffix.lower() != ".json":
        path = path / RESULT_FILENAME
    fields.setdefault("format", RESULT_FORMAT)
    fields.setdefault("version", __version__)
    result = validate_result(fields, source=path)
    with atomic_write(path) as f:
        # default=str: a config value JSON cannot encode (a Path, an enum) must
        # not lose the result of a finished run.
        json.dump(result, f, indent=2, default=str)
        f.write("\n")
        if path.exists():  # a newer evaluation of the run: keep the earlier one beside it
            stamp = time.strftime("%Y%m%dT%H%M%S", time.gmtime(path.stat().st_mtime))
            kept = path.with_name(f"{path.stem}.{stamp}{path.suffix}")
            n = 1
            while kept.exists():
                kept, n = path.with_name(f"{path.stem}.{stamp}-{n}{path.suffix}"), n + 1
            try:
                os.link(path, kept)
            except OSError:  # a filesystem without hard links
                shutil.copy2(path, kept)
    return path


def find_result_files(roots: Iterable[str | os.PathLike[str]]) -> list[Path]:
    """All ``results.json`` files under ``roots`` (searched recursively), sorted.

    A root may itself be a result file. Roots that do not exist are skipped;
    the caller reports them.
    """
    found: set[Path] = set()
    for root in roots:
        root = Path(root)
        if root.is_file():
            found.add(root.resolve())
        elif root.is_dir():
            found.update(p.resolve() for p in root.rglob(RESULT_FILENAME) if p.is_file())
    return sorted(found)
