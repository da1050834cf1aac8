"""Layering guards (issue 15): rules on who imports whom in ``src/simulus``, read from the
source with ``ast`` (no import is executed, except in the runtime checks of the light modules).

Every ``import`` / ``from ... import`` statement is collected with its file and line,
relative imports resolved to module names. An import inside a function (or under
``if TYPE_CHECKING:`` or ``if __name__ == "__main__":``) is *lazy*: it does not run when
the module is imported, so it does not count for import cycles nor for what importing a
module costs, but it does count for the rules on what a layer may use at all
(``simulus.nn``, ``simulus.envs``, ``simulus.data``).
"""

from __future__ import annotations

import ast
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from helpers.tiny import ROOT

SRC = ROOT / "src"

# What simulus.nn, the pure-torch model library, never imports (at module level or lazily).
NN_FORBIDDEN = ("lightning", "pytorch_lightning", "gymnasium", "dm_control", "ale_py", "craftax", "jax")
# The simulus modules outside simulus.nn that simulus.nn may import: the observation / action
# specs and the modality registry, which import only the standard library (and each other) at
# module level, and lazily at most torch, numpy and simulus.nn (checked below).
NN_ALLOWED_OUTSIDE = ("simulus.spec", "simulus.modalities")
# The import-light modules (the `simulus` command's --help, configs and sweep; results.json handling)
# and what none of them may import at module level, directly or through simulus modules.
LIGHT_MODULES = ("simulus.entry", "simulus.sweep", "simulus.atomic", "simulus.evaluation.results")
LIGHT_OPTIONAL = ("simulus.benchmarks",)  # checked when it exists
HEAVY = ("torch", "torchmetrics", "lightning", "pytorch_lightning", "lightning_fabric", "gymnasium", "numpy",
         "jax", "dm_control", "ale_py", "craftax", "mujoco", "tensorboard")
LIGHTNING = ("lightning", "pytorch_lightning", "lightning_fabric")


@dataclass(frozen=True)
class Import:
    importer: str  # the module that imports
    path: Path
    line: int
    target: str  # the module imported, absolute
    lazy: bool  # inside a function, under `if TYPE_CHECKING:` or `if __name__ == "__main__":`
    text: str  # the statement as written

    def where(self) -> str:
        try:
            shown = self.path.relative_to(ROOT)
        except ValueError:
            shown = self.path
        return f"{shown}:{self.line}: {self.text}" + (" (lazy)" if self.lazy else "")


@dataclass
class Module:
    name: str
    path: Path
    is_package: bool
    imports: list[Import] = field(default_factory=list)


def _module_name(path: Path, src: Path) -> tuple[str, bool]:
    parts = list(path.relative_to(src).with_suffix("").parts)
    is_package = parts[-1] == "__init__"
    if is_package:
        parts = parts[:-1]
    return ".".join(parts), is_package


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _is_main_guard(test: ast.expr) -> bool:
    return (isinstance(test, ast.Compare) and isinstance(test.left, ast.Name) and test.left.id == "__name__"
            and any(isinstance(c, ast.Constant) and c.value == "__main__" for c in test.comparators))


def _walk_imports(node: ast.AST, lazy: bool = False):
    """(statement, lazy) for every import under ``node``; lazy: it does not run when the module is
    imported (in a function, under ``if TYPE_CHECKING:`` or ``if __name__ == "__main__":``)."""
    for child in ast.iter_child_nodes(node):
        if isinstance(child, (ast.Import, ast.ImportFrom)):
            yield child, lazy
        elif isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
            yield from _walk_imports(child, True)
        elif isinstance(child, ast.If) and (_is_type_checking(child.test) or _is_main_guard(child.test)):
            for stmt in child.body:
                yield from _walk_imports(ast.Module(body=[stmt], type_ignores=[]), True)
            for stmt in child.orelse:
                yield from _walk_imports(ast.Module(body=[stmt], type_ignores=[]), lazy)
        else:
            yield from _walk_imports(child, lazy)


def collect(src: Path, package: str = "simulus") -> dict[str, Module]:
    """Every module of ``package`` under ``src`` with the imports it makes."""
    modules: dict[str, Module] = {}
    for path in sorted((src / package).rglob("*.py")):
        name, is_package = _module_name(path, src)
        modules[name] = Module(name, path, is_package)
    for mod in modules.values():
        source = mod.path.read_text()
        lines = source.splitlines()
        for stmt, lazy in _walk_imports(ast.parse(source, str(mod.path))):
            text = " ".join(line.strip() for line in lines[stmt.lineno - 1: (stmt.end_lineno or stmt.lineno)])
            if isinstance(stmt, ast.Import):
                targets = [alias.name for alias in stmt.names]
            else:
                if stmt.level:
                    base = mod.name.split(".") if mod.is_package else mod.name.split(".")[:-1]
                    base = base[: len(base) - (stmt.level - 1)]
                    prefix = ".".join(base + ([stmt.module] if stmt.module else []))
                else:
                    prefix = stmt.module or ""
                targets = [prefix]
                # `from pkg import sub` imports the submodule pkg.sub when there is one
                targets += [f"{prefix}.{alias.name}" for alias in stmt.names if f"{prefix}.{alias.name}" in modules]
            for target in targets:
                mod.imports.append(Import(mod.name, mod.path, stmt.lineno, target, lazy, text))
    return modules


def _internal(target: str, modules: dict[str, Module]) -> str | None:
    """The package module that an import of ``target`` names (``a.b.C`` -> ``a.b`` when C is no module)."""
    parts = target.split(".")
    while parts:
        name = ".".join(parts)
        if name in modules:
            return name
        parts.pop()
    return None


def _with_parents(name: str, modules: dict[str, Module]) -> list[str]:
    """Importing ``a.b.c`` runs ``a/__init__``, ``a/b/__init__`` and then ``a.b.c``."""
    parts = name.split(".")
    return [p for p in (".".join(parts[: i + 1]) for i in range(len(parts))) if p in modules]


def module_graph(modules: dict[str, Module]) -> dict[str, dict[str, Import]]:
    """Module-level import edges between the package's modules (one statement per edge)."""
    graph: dict[str, dict[str, Import]] = {name: {} for name in modules}
    for mod in modules.values():
        for imp in mod.imports:
            target = _internal(imp.target, modules)
            if not imp.lazy and target is not None:
                graph[mod.name].setdefault(target, imp)
    return graph


def find_cycles(modules: dict[str, Module]) -> list[list[Import]]:
    """One import cycle (its edges in order) per strongly connected component of the
    module-level import graph that has more than one module or imports itself."""
    graph = module_graph(modules)
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    components: list[list[str]] = []

    def strongconnect(v: str) -> None:  # Tarjan
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
            if w not in index:
                strongconnect(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            components.append(component)

    for v in sorted(graph):
        if v not in index:
            strongconnect(v)
    cycles = []
    for component in components:
        members = set(component)
        start = min(component)
        if len(component) == 1 and start not in graph[start]:
            continue
        # shortest path start -> ... -> start inside the component
        paths = {start: []}
        frontier = [start]
        found = None
        while frontier and found is None:
            nxt = []
            for v in frontier:
                for w, imp in sorted(graph[v].items()):
                    if w == start:
                        found = paths[v] + [imp]
                        break
                    if w in members and w not in paths:
                        paths[w] = paths[v] + [imp]
                        nxt.append(w)
                if found is not None:
                    break
            frontier = nxt
        cycles.append(found)
    return cycles


def forbidden_imports(modules: dict[str, Module], layer: str, forbidden_external: tuple[str, ...] = (),
                      forbidden_internal: tuple[str, ...] = (), only_internal: tuple[str, ...] | None = None,
                      ) -> list[Import]:
    """Imports (module-level or lazy) made by ``layer`` and its submodules of a top-level package in
    ``forbidden_external``, of a module in (or under) ``forbidden_internal``, or, with
    ``only_internal``, of a package module outside those prefixes."""

    def under(name: str, prefixes) -> bool:
        return any(name == p or name.startswith(p + ".") for p in prefixes)

    bad: dict[tuple[Path, int], Import] = {}  # one report per statement
    for mod in modules.values():
        if not under(mod.name, (layer,)):
            continue
        for imp in mod.imports:
            internal = _internal(imp.target, modules)
            if internal is None:
                if imp.target.split(".")[0] in forbidden_external:
                    bad.setdefault((imp.path, imp.line), imp)
            elif under(internal, forbidden_internal) or (only_internal is not None
                                                         and not under(internal, only_internal)):
                bad.setdefault((imp.path, imp.line), imp)
    return list(bad.values())


def heavy_at_import(modules: dict[str, Module], root: str, heavy: tuple[str, ...],
                    forbidden_internal: tuple[str, ...] = ()) -> list[tuple[list[str], Import]]:
    """What importing ``root`` imports at module level, following the package's own modules
    transitively: each import of a ``heavy`` top-level package (or of a module under
    ``forbidden_internal``), with the chain of modules that leads to it."""
    graph = module_graph(modules)
    chains = {name: [name] for name in _with_parents(root, modules)}
    order = list(chains)
    def forbidden(name: str) -> bool:
        return any(name == p or name.startswith(p + ".") for p in forbidden_internal)

    for v in order:  # breadth first: the shortest chain to each module
        if forbidden(v):
            continue  # reported where it is imported
        for w in graph[v]:
            for u in _with_parents(w, modules):
                if u not in chains:
                    chains[u] = chains[v] + [u]
                    order.append(u)
    bad = []
    for v in order:
        for imp in modules[v].imports:
            if imp.lazy:
                continue
            internal = _internal(imp.target, modules)
            if internal is None and imp.target.split(".")[0] in heavy:
                bad.append((chains[v], imp))
            elif internal is not None and forbidden(internal) and not forbidden(v):
                bad.append((chains[v], imp))
    return bad


def _report(bad: list[Import]) -> str:
    return "\n".join(imp.where() for imp in bad)


def _report_chains(bad) -> str:
    return "\n".join(f"{' -> '.join(chain)}: {imp.where()}" for chain, imp in bad)


@pytest.fixture(scope="module")
def modules() -> dict[str, Module]:
    found = collect(SRC)
    assert {"simulus", "simulus.entry", "simulus.nn.world_model", "simulus.data.datamodule"} <= found.keys()
    return found


def _light_modules(modules) -> list[str]:
    return [*LIGHT_MODULES, *(m for m in LIGHT_OPTIONAL if m in modules)]


def test_relative_imports_resolve_to_package_modules(modules):
    """The resolution the other rules rest on: every relative import names a module that exists."""
    unresolved = [imp for mod in modules.values() for imp in mod.imports
                  if imp.text.startswith("from .") and imp.target not in modules]
    assert not unresolved, "relative imports of no module:\n" + _report(unresolved)
    edges = module_graph(modules)
    assert "simulus.spec" in edges["simulus.nn.tokenizers.multimodal"]  # from ...spec import
    assert "simulus.nn.hl_gauss" in edges["simulus.nn.tokenizers.vector"]  # from ..hl_gauss import


def test_no_import_cycles_at_module_level(modules):
    cycles = find_cycles(modules)
    assert not cycles, "module-level import cycles:\n" + "\n\n".join(
        " -> ".join([c[0].importer] + [imp.target for imp in c]) + "\n" + _report(c) for c in cycles)


def test_nn_uses_neither_lightning_nor_environments_nor_other_layers(modules):
    bad = forbidden_imports(modules, "simulus.nn", forbidden_external=NN_FORBIDDEN,
                            only_internal=("simulus.nn", *NN_ALLOWED_OUTSIDE))
    assert not bad, "simulus.nn is the pure-torch model library; these imports break that:\n" + _report(bad)


def leaf_violations(modules: dict[str, Module], leaves: tuple[str, ...]) -> list[Import]:
    """Imports of the ``leaves`` other than the standard library and each other at module level,
    and lazily (in functions, for type checking) also torch, numpy and simulus.nn."""
    bad = []
    for name in leaves:
        for imp in modules[name].imports if name in modules else ():
            internal = _internal(imp.target, modules)
            if internal is None:
                top = imp.target.split(".")[0]
                ok = top in sys.stdlib_module_names or (imp.lazy and top in ("torch", "numpy"))
            else:
                ok = internal in leaves or (imp.lazy and internal.startswith("simulus.nn."))
            if not ok:
                bad.append(imp)
    return bad


def test_what_nn_may_import_from_outside_stays_a_leaf(modules):
    bad = leaf_violations(modules, NN_ALLOWED_OUTSIDE)
    assert not bad, f"{', '.join(NN_ALLOWED_OUTSIDE)} must stay leaves of the import graph:\n" + _report(bad)


def test_light_modules_import_nothing_heavy_at_module_level(modules):
    bad = [found for name in _light_modules(modules) for found in heavy_at_import(modules, name, HEAVY)]
    assert not bad, "import-light modules that import heavy packages at module level:\n" + _report_chains(bad)


@pytest.mark.parametrize("name", [*LIGHT_MODULES, *LIGHT_OPTIONAL])
def test_light_modules_import_nothing_heavy_at_runtime(modules, name):
    if name in LIGHT_OPTIONAL and name not in modules:
        pytest.skip(f"{name} does not exist")
    code = (f"import sys, {name}\n"
            f"heavy = sorted({{m.split('.')[0] for m in sys.modules}} & set({HEAVY!r}))\n"
            f"assert not heavy, heavy")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, f"import {name} imports heavy modules:\n{proc.stderr[-2000:]}"


def test_envs_do_not_use_lightning(modules):
    """Not in simulus.envs (module level or lazily), nor at module level through the simulus modules it imports."""
    bad = forbidden_imports(modules, "simulus.envs", forbidden_external=LIGHTNING)
    chains = [found for name in modules if name.startswith("simulus.envs.")  # beyond the direct ones
              for found in heavy_at_import(modules, name, LIGHTNING) if len(found[0]) > 1]
    assert not bad and not chains, ("simulus.envs imports Lightning:\n" + _report(bad) + "\n"
                                    + _report_chains(chains)).strip()


def test_data_does_not_use_the_agent_or_its_modules(modules):
    """Not in simulus.data (module level or lazily), nor at module level through the simulus modules it imports."""
    layers = ("simulus.agent", "simulus.modules")
    bad = forbidden_imports(modules, "simulus.data", forbidden_internal=layers)
    chains = [found for name in modules if name.startswith("simulus.data.")  # beyond the direct ones
              for found in heavy_at_import(modules, name, (), forbidden_internal=layers) if len(found[0]) > 1]
    assert not bad and not chains, ("simulus.data imports the agent layer:\n" + _report(bad) + "\n"
                                    + _report_chains(chains)).strip()


def _write(root: Path, files: dict[str, str]) -> None:
    for rel, text in files.items():
        path = root / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)


def test_the_checks_report_a_synthetic_package_s_faults(tmp_path):
    """Each rule fails where it should: a small package with a cycle, nn -> lightning, nn -> another
    layer, a light module that imports torch through another module, and data -> agent."""
    _write(tmp_path, {
        "simulus/__init__.py": "",
        "simulus/a.py": "from . import b\n",
        "simulus/b.py": "import os\nfrom .c import thing\n",
        "simulus/c.py": "from simulus.a import x\n\ndef later():\n    from . import agent\n",
        "simulus/agent.py": "import torch\n",
        "simulus/spec.py": "from dataclasses import dataclass\nfrom .heavy import y\n\ndef f():\n    import torch\n",
        "simulus/entry.py": "import sys\nfrom .heavy import y\n\ndef run():\n    import lightning\n",
        "simulus/heavy.py": "import numpy as np\n\nif __name__ == '__main__':\n    from . import entry\n",
        "simulus/nn/__init__.py": "",
        "simulus/nn/net.py": "import torch\nfrom ..spec import S\n\n\ndef f():\n    import lightning.pytorch as pl\n",
        "simulus/nn/sub/__init__.py": "",
        "simulus/nn/sub/deep.py": "from ...agent import Agent\nfrom .. import net\n",
        "simulus/data/__init__.py": "",
        "simulus/data/dm.py": "def g():\n    from simulus.agent import A\n",
        "simulus/envs/__init__.py": "",
        "simulus/envs/e.py": "from ..c import thing\n",
    })
    mods = collect(tmp_path)

    cycles = find_cycles(mods)
    assert len(cycles) == 1
    assert [imp.importer for imp in cycles[0]] == ["simulus.a", "simulus.b", "simulus.c"]
    assert [imp.line for imp in cycles[0]] == [1, 2, 1]
    assert "simulus.agent" not in {imp.target for imp in cycles[0]}  # the lazy import does not count

    nn_bad = forbidden_imports(mods, "simulus.nn", forbidden_external=NN_FORBIDDEN,
                               only_internal=("simulus.nn", *NN_ALLOWED_OUTSIDE))
    assert [(imp.path.name, imp.line, imp.target, imp.lazy) for imp in nn_bad] == [
        ("net.py", 6, "lightning.pytorch", True), ("deep.py", 1, "simulus.agent", False)]
    assert "simulus/nn/net.py:6: import lightning.pytorch as pl (lazy)" in _report(nn_bad)

    heavy = heavy_at_import(mods, "simulus.entry", HEAVY)
    assert [(chain, imp.target) for chain, imp in heavy] == [(["simulus.entry", "simulus.heavy"], "numpy")]
    assert _report_chains(heavy).startswith("simulus.entry -> simulus.heavy: ")
    assert _report_chains(heavy).endswith("simulus/heavy.py:1: import numpy as np")
    assert heavy_at_import(mods, "simulus.a", HEAVY) == []  # a -> b -> c -> a; agent only lazily

    assert [(imp.path.name, imp.line) for imp in leaf_violations(mods, NN_ALLOWED_OUTSIDE)] == [("spec.py", 2)]

    data_bad = forbidden_imports(mods, "simulus.data", forbidden_internal=("simulus.agent", "simulus.modules"))
    assert [(imp.path.name, imp.line, imp.lazy) for imp in data_bad] == [("dm.py", 2, True)]
    assert heavy_at_import(mods, "simulus.envs.e", LIGHTNING) == []
    _write(tmp_path, {"simulus/c.py": "import lightning\nfrom simulus.a import x\n"})
    chains = heavy_at_import(collect(tmp_path), "simulus.envs.e", LIGHTNING)
    assert [chain for chain, _ in chains] == [["simulus.envs.e", "simulus.c"]]
