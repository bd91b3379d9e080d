"""The layers of ``src/icil``: no import cycle among its modules and no module importing a layer above
its own. Every import counts: at module level, inside functions, and those for type checking only.

Layers, lowest first, one per package: the base modules (``errors``, ``io``, ``version``), the runtime
(CPU backend, compilation cache, worker processes), data, environments, experts, suites, methods,
engine, policy, evaluation, Minari import and export, experiments, the API (``icil.api`` and the
package ``icil``, which exports it) and the CLI. A module imports its own layer or those below.
"""

from __future__ import annotations

import ast
import itertools
from collections import deque
from pathlib import Path

SRC = Path(__file__).parents[1] / "src"
LAYERS = (
    "base",
    "runtime",
    "data",
    "envs",
    "experts",
    "suites",
    "methods",
    "engine",
    "policy",
    "evaluation",
    "minari_io",
    "experiments",
    "api",
    "cli",
)
BASE_MODULES = ("icil.errors", "icil.io", "icil.version")


def module_paths() -> dict[str, Path]:
    """Every module under ``src/`` by its dotted name (a package by its own name)."""
    paths = {}
    for path in SRC.rglob("*.py"):
        parts = path.relative_to(SRC).with_suffix("").parts
        paths[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return paths


def imports_of(name: str, source: str, is_package: bool, modules: set[str]) -> dict[str, int]:
    """The modules among ``modules`` other than itself that module ``name`` imports anywhere in
    ``source``, each with the line of its first import (``from a import b`` imports ``a``, and ``a.b``
    where that is a module)."""
    package = name if is_package else name.rpartition(".")[0]
    found: dict[str, int] = {}
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            parts = package.split(".")
            base = parts[: len(parts) - node.level + 1] if node.level else []
            origin = ".".join([*base, *([node.module] if node.module else [])])
            targets = [origin, *(f"{origin}.{alias.name}" for alias in node.names)]
        else:
            continue
        for target in targets:
            if target in modules and target != name:
                found.setdefault(target, node.lineno)
    return found


def import_graph() -> dict[str, dict[str, int]]:
    paths = module_paths()
    return {
        name: imports_of(name, path.read_text(), path.name == "__init__.py", set(paths))
        for name, path in paths.items()
    }


GRAPH = import_graph()


def cycle_through(start: str) -> list[str] | None:
    """The shortest import cycle from ``start`` back to it, or None."""
    previous: dict[str, str] = {}
    queue = deque([start])
    while queue:
        module = queue.popleft()
        for target in GRAPH[module]:
            if target == start:
                path = [module]
                while path[-1] != start:
                    path.append(previous[path[-1]])
                return [start, *reversed(path[:-1]), start]
            if target not in previous:
                previous[target] = module
                queue.append(target)
    return None


def described(cycle: list[str]) -> str:
    """``a:3 -> b:10 -> a``: each module and the line where it imports the next."""
    steps = [f"{module}:{GRAPH[module][target]}" for module, target in itertools.pairwise(cycle)]
    return " -> ".join([*steps, cycle[-1]])


def layer(module: str) -> str:
    if module == "icil":
        return "api"
    if module in BASE_MODULES:
        return "base"
    package = module.split(".")[1]
    assert package in LAYERS, f"{module}: a package of no layer (add it to LAYERS)"
    return package


def test_the_graph_counts_imports_inside_functions_relative_and_for_type_checking():
    source = (
        "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from icil.b import B\n"
        "def f():\n    from . import c\n    import icil.d\n    from icil.a import x\n"
    )
    modules = {"icil", "icil.a", "icil.b", "icil.c", "icil.d"}
    assert imports_of("icil.a", source, False, modules) == {"icil.b": 3, "icil": 5, "icil.c": 5, "icil.d": 6}
    assert "icil.experiments.spec.grid" in GRAPH["icil.experiments.run.runner"]


def test_no_import_cycle_among_icils_modules():
    cycles = {frozenset(c): c for m in sorted(GRAPH) if (c := cycle_through(m))}
    assert not cycles, "import cycles:\n" + "\n".join(described(c) for c in cycles.values())


def test_no_module_imports_a_layer_above_its_own():
    upward = [
        f"{module} ({layer(module)}) imports {target} ({layer(target)}) at line {line}"
        for module, targets in sorted(GRAPH.items())
        for target, line in targets.items()
        if LAYERS.index(layer(target)) > LAYERS.index(layer(module))
    ]
    assert not upward, "\n".join(upward)
