"""Issue 14 part 6 / issue 15: every setting says what it is in ``simulus fit --help``.

The settings' descriptions are the config dataclasses' attribute docstrings (the string
under each field) and the ``Args:`` sections of the classes whose arguments are settings.
These tests walk the classes (``dataclasses.fields``, ``inspect.signature``), so a field
added without a docstring fails here.
"""

from __future__ import annotations

import ast
import dataclasses
import inspect
import re
import textwrap
import typing

import pytest

from simulus.agent import OptimizersConfig, SimulusAgent
from simulus.cli import main
from simulus.data.buffer import PriorityConfig
from simulus.data.datamodule import ReplayDataModule
from simulus.envs.registry import EnvConfig
from simulus.evaluation.callback import EvaluationCallback
from simulus.evaluation.rliable_callback import RliableCallback
from simulus.logger import SimulusTensorBoardLogger
from simulus.modules.controller import ImaginationConfig
from simulus.nn.controller import ControllerConfig
from simulus.nn.tokenizers.image import ImageTokenizerConfig
from simulus.nn.tokenizers.multimodal import TokenizerConfig
from simulus.nn.world_model import WorldModelConfig
from simulus.schedule import Schedule
from simulus.visualize import ImageLoggingCallback

# the config dataclass behind each ``--<key>.help <Class>`` of ``simulus fit``
CONFIGS = {
    "model.schedule": Schedule,
    "model.tokenizer": TokenizerConfig,
    "model.world_model": WorldModelConfig,
    "model.controller": ControllerConfig,
    "model.imagination": ImaginationConfig,
    "model.optim": OptimizersConfig,
    "data.env": EnvConfig,
    "data.priority": PriorityConfig,
}
CALLBACKS = (EvaluationCallback, RliableCallback, ImageLoggingCallback)  # the shipped configs' callbacks
TYPE_TRAILER = re.compile(r"\s*\(type: .*$", re.S)  # what jsonargparse appends to every option's help


def help_text(capsys, *args: str) -> str:
    with pytest.raises(SystemExit) as exit_info:
        main(["fit", *args])
    assert exit_info.value.code in (0, None)
    return capsys.readouterr().out


def parse_help(text: str) -> tuple[dict[str, str], dict[str, list[str]]]:
    """``--option`` -> its description (without the ``(type: ..., default: ...)`` trailer),
    and each group heading -> the options under it."""
    options: dict[str, str] = {}
    groups: dict[str, list[str]] = {}
    option = heading = None
    for line in text.splitlines():
        if line.startswith("  --"):
            fields = re.split(r"\s{2,}", line.strip(), maxsplit=1)
            option = fields[0].split()[0].rstrip(",")
            options[option] = fields[1] if len(fields) > 1 else ""
            if heading is not None:
                groups[heading].append(option)
        elif option is not None and line.startswith(" " * 24):
            options[option] += " " + line.strip()
        else:
            option = None
            heading = line[:-1] if line and not line[0].isspace() and line.endswith(":") else None
            if heading is not None:
                groups.setdefault(heading, [])
    return {k: TYPE_TRAILER.sub("", v).strip() for k, v in options.items()}, groups


def walk(cls: type, prefix: str):
    """(dotted key, field type) of every field of a config dataclass, nested ones included."""
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        key, kind = f"{prefix}.{f.name}", hints[f.name]
        yield key, kind
        if dataclasses.is_dataclass(kind):
            yield from walk(kind, key)


def first_doc_line(cls: type) -> str:
    return (cls.__doc__ or "").strip().splitlines()[0].rstrip(".:")


def undescribed_fields(text: str, cls: type, prefix: str) -> list[str]:
    """The fields of ``cls`` whose help shows no description of their own. A nested
    dataclass field is a group: its heading must be the field's docstring, not the
    nested class's own docstring or the signature a dataclass gets as ``__doc__``."""
    options, groups = parse_help(text)
    missing = []
    for key, kind in walk(cls, prefix):
        if dataclasses.is_dataclass(kind):
            headings = [h for h, opts in groups.items() if opts and all(o.rsplit(".", 1)[0] == f"--{key}" for o in opts)]
            assert len(headings) == 1, f"no group of its own for {key} in:\n{text}"
            heading = headings[0]
            if heading.startswith(f"{kind.__name__}(") or heading.rstrip(".:") == first_doc_line(kind):
                missing.append(key)
        else:
            assert f"--{key}" in options, f"--{key} is not in the help:\n{text}"
            if not options[f"--{key}"]:
                missing.append(key)
    return missing


@pytest.mark.parametrize("prefix", sorted(CONFIGS))
def test_every_config_field_has_a_description(capsys, prefix):
    cls = CONFIGS[prefix]
    text = help_text(capsys, f"--{prefix}.help", cls.__name__)
    assert not text.startswith(f"{cls.__name__}("), "the config class has no docstring"
    assert not undescribed_fields(text, cls, prefix), f"fields without a description in --{prefix}.help"
    assert f"\n{cls.__name__}(" not in text, "a (nested) config class has no docstring"


def test_image_tokenizer_fields_have_descriptions():
    """``model.tokenizer.image`` is a mapping of ImageTokenizerConfig's fields: their help is
    the one a parser of that class shows, under the settings simulus.cli makes."""
    from jsonargparse import ArgumentParser

    parser = ArgumentParser(prog="simulus")
    parser.add_class_arguments(ImageTokenizerConfig, "model.tokenizer.image")
    assert not undescribed_fields(parser.format_help(), ImageTokenizerConfig, "model.tokenizer.image")


LINKED = {("data", "seed"), ("data", "schedule"), ("data", "segments"), ("model", "specs")}


def test_fit_help_describes_the_model_and_data_arguments(capsys):
    options, _ = parse_help(help_text(capsys, "--help"))
    for prefix, cls in (("model", SimulusAgent), ("data", ReplayDataModule)):
        for name in inspect.signature(cls.__init__).parameters:
            if name == "self" or (prefix, name) in LINKED:  # set by simulus.cli's links, not configured
                continue
            assert options.get(f"--{prefix}.{name}"), f"--{prefix}.{name} has no description"


@pytest.mark.parametrize("callback", CALLBACKS, ids=lambda c: c.__name__)
def test_callback_arguments_have_descriptions(capsys, callback):
    path = f"{callback.__module__}.{callback.__name__}"
    options, _ = parse_help(help_text(capsys, "--trainer.callbacks.help", path))
    for name in inspect.signature(callback.__init__).parameters:
        if name != "self":
            assert options.get(f"--trainer.callbacks.{name}"), f"{callback.__name__}({name}) has no description"


def attribute_docstring(cls: type, name: str) -> str:
    """The string literal right under the field ``name`` in the source of ``cls``."""
    body = ast.parse(textwrap.dedent(inspect.getsource(cls))).body[0].body
    for stmt, after in zip(body, body[1:]):
        if (isinstance(stmt, ast.AnnAssign) and stmt.target.id == name and isinstance(after, ast.Expr)
                and isinstance(after.value, ast.Constant) and isinstance(after.value.value, str)):
            return after.value.value
    raise AssertionError(f"{cls.__name__}.{name} has no attribute docstring")


def _same_text(a: str, b: str) -> bool:
    """Equal but for whitespace (the help wraps lines, at spaces and after hyphens)."""
    return re.sub(r"\s+", "", a) == re.sub(r"\s+", "", b)


@pytest.mark.parametrize("prefix, cls, name", [
    ("model.schedule", Schedule, "env_steps_per_epoch"),
    ("model.world_model", WorldModelConfig, "context"),  # a docstring of two lines
    ("data.priority", PriorityConfig, "alpha"),
], ids=lambda v: v if isinstance(v, str) else "")
def test_fit_help_shows_the_fields_attribute_docstring(capsys, prefix, cls, name):
    """A field's help is its attribute docstring, word for word (not the class docstring, not a comment)."""
    options, _ = parse_help(help_text(capsys, f"--{prefix}.help", cls.__name__))
    doc = attribute_docstring(cls, name)
    assert _same_text(options[f"--{prefix}.{name}"], doc), (options[f"--{prefix}.{name}"], doc)


def test_fit_help_shows_the_args_sections_of_the_data_module_and_the_logger(capsys):
    """Arguments documented in an ``Args:`` section: the data module's (in ``fit --help``) and
    the logger's own ``step_axis`` (its docstring must parse as a Google-style one)."""
    options, _ = parse_help(help_text(capsys, "--help"))
    assert options["--data.epsilon"] == "probability of a uniformly random action while collecting."
    path = f"{SimulusTensorBoardLogger.__module__}.{SimulusTensorBoardLogger.__name__}"
    options, _ = parse_help(help_text(capsys, "--trainer.logger.help", path))
    assert options["--trainer.logger.step_axis"] == "``env_steps`` (default) or ``lightning`` (Lightning's own step)."
    assert options["--trainer.logger.save_dir"]  # TensorBoardLogger's own arguments keep their help


def test_parse_help_tells_a_bare_option_from_a_described_one():
    text = ("Group:\n"
            "  --a.x X               (type: int, default: 1)\n"
            "  --a.y Y               what y is, in\n"
            "                        steps. (type: int, default: 2)\n"
            "  --a.z [ITEM,...]\n"
            "                        (type: tuple[float, float], default: (4.0, 16.0))\n")
    options, groups = parse_help(text)
    assert options == {"--a.x": "", "--a.y": "what y is, in steps.", "--a.z": ""}
    assert groups == {"Group": ["--a.x", "--a.y", "--a.z"]}
