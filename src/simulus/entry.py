"""The ``simulus`` command: answers ``--help``, ``configs``, ``sweep`` and ``fetch-weights``
without importing torch or Lightning, and hands ``fit`` / ``validate`` / ``test`` /
``report`` to the modules that need them. Also the config files' own handling, light
for the same reason (``simulus sweep`` reads configs): shipped configs by name and
``_base_`` inheritance.

    simulus --help | configs | fit | validate | test | report | sweep | fetch-weights
"""

from __future__ import annotations

import os
import sys
import textwrap
from pathlib import Path

CONFIG_DIR = Path(__file__).resolve().parent / "configs"
SIGTERM_EXIT = 143  # 128 + SIGTERM: what a scheduler expects of a process it terminated (fit, test, sweep jobs)

DESCRIPTION = ("Simulus: a token-based world-model agent (RetNet world model with parallel observation "
               "prediction, LSTM actor-critic trained in imagination) on PyTorch Lightning. Subcommands: fit "
               "(train; --config NAME or FILE; --ckpt_path last resumes), validate and test (a short / the final "
               "evaluation of --ckpt_path FILE), report (rliable tables and plots of finished runs), configs (the "
               "shipped configs), sweep (games x seeds campaigns, local or SLURM) and fetch-weights (the perceptual "
               "loss's weights); `simulus SUBCOMMAND --help` for each.")

USAGE = f"""usage: simulus {{fit,validate,test,report,configs,sweep,fetch-weights}} ...

{textwrap.fill(DESCRIPTION, 88)}

subcommands:
  fit            train an agent: simulus fit --config atari --data.env.id Breakout
  validate       a short evaluation of a checkpoint (--ckpt_path FILE or last)
  test           the final evaluation of a checkpoint (--ckpt_path FILE or last)
  report         rliable tables and plots of finished runs: simulus report runs/ --benchmark atari
  configs        list the shipped configs (simulus fit --config NAME)
  sweep          a campaign of tasks x seeds, local or on SLURM (simulus sweep --help)
  fetch-weights  download the perceptual loss's VGG16 / LPIPS weights

`simulus SUBCOMMAND --help` describes each; `simulus fit --config NAME --help` lists
every setting of a config with its help."""


def shipped_configs() -> dict[str, Path]:
    """The configs that ship in the package, by name (``atari``, ``suite/cartpole``, ...)."""
    return {str(p.relative_to(CONFIG_DIR).with_suffix("")): p for p in sorted(CONFIG_DIR.rglob("*.yaml"))}


def resolve_config(value: str) -> str:
    """A ``--config`` value: an existing file as it is; else the name of a shipped config
    (``atari``, ``suite/cartpole``, ``configs/atari.yaml`` from any directory, or a unique
    prefix such as ``suite/minigrid``); anything else (jsonargparse's inline YAML) as it is."""
    if os.path.isfile(value) or "\n" in value or ":" in value or "{" in value:
        return value
    shipped = shipped_configs()
    name = value[: -len(".yaml")] if value.endswith(".yaml") else value
    name = name[len("configs/"):] if name.startswith("configs/") else name
    if name in shipped:
        return str(shipped[name])
    matches = [n for n in shipped if n.startswith(name)]
    if len(matches) == 1:
        return str(shipped[matches[0]])
    hint = f"it could be any of {', '.join(matches)}" if matches else f"shipped configs: {', '.join(shipped)}"
    raise FileNotFoundError(f"--config {value}: no such file, and no shipped config of that name ({hint}); "
                            "`simulus configs` lists them")


def list_configs(argv: list[str]) -> int:
    """``simulus configs``: every shipped config with the first line of its header comment."""
    import argparse

    argparse.ArgumentParser(prog="simulus configs", description="List the configs that ship with Simulus; use "
                            "one with `simulus fit --config NAME`.").parse_args(argv)
    shipped = shipped_configs()
    width = max(map(len, shipped))
    for name, path in shipped.items():
        first = next((line.lstrip("# ").strip() for line in path.read_text().splitlines() if line.startswith("#")), "")
        print(f"{name.ljust(width)}  {first}")
    print(f"\n({len(shipped)} configs in {CONFIG_DIR}; simulus fit --config NAME)")
    return 0


BASE_KEY = "_base_"


def _merge(base: dict, override: dict) -> dict:
    """``override`` on top of ``base``: mappings merge key by key, anything else replaces."""
    out = dict(base)
    for key, value in override.items():
        out[key] = _merge(out[key], value) if isinstance(value, dict) and isinstance(out.get(key), dict) else value
    return out


def load_config_file(path, _seen: tuple = ()) -> dict:
    """Read a YAML config, with its ``_base_`` chain merged in.

    ``_base_: base.yaml`` (or a list of files, merged in order) names configs,
    relative to this file, that this one extends: its own keys win, mappings merge
    key by key, lists and other values replace. A YAML error names the file."""
    import yaml

    path = Path(path).resolve()
    if path in _seen:
        raise ValueError(f"config {path}: its {BASE_KEY} chain loops back to itself ({' -> '.join(map(str, _seen))})")
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as err:
        raise ValueError(f"config {path} is not valid YAML: {err}") from None
    if not isinstance(data, dict):
        raise ValueError(f"config {path} must be a mapping of keys (fit's --config), not a {type(data).__name__}")
    bases = data.pop(BASE_KEY, None)
    if bases is None:
        return data
    merged: dict = {}
    for base in [bases] if isinstance(bases, str) else list(bases):
        base_path = Path(base) if Path(base).is_absolute() else path.parent / base
        if not base_path.is_file():
            raise FileNotFoundError(f"config {path}: {BASE_KEY} names {base_path}, which does not exist")
        merged = _merge(merged, load_config_file(base_path, (*_seen, path)))
    return _merge(merged, data)


LIGHT_COMMANDS = ("-h", "--help", "configs", "sweep", "fetch-weights", "report")  # answered here, not by LightningCLI


def main(argv: list[str] | None = None) -> None:
    from_command_line = argv is None
    argv = sys.argv[1:] if argv is None else list(argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(USAGE)
        raise SystemExit(0 if argv else 2)
    command, rest = argv[0], argv[1:]
    if command == "configs":
        raise SystemExit(list_configs(rest))
    if command == "sweep":
        from .sweep import main as sweep_main

        raise SystemExit(sweep_main(rest))
    if command == "fetch-weights":
        from .fetch_weights import main as fetch_main

        raise SystemExit(fetch_main(rest))
    if command == "report":
        from .evaluation.report import main as report_main

        raise SystemExit(report_main(rest))
    from .cli import main as cli_main

    cli_main(None if from_command_line else argv)


if __name__ == "__main__":
    main()
