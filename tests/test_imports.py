"""twin's modules import one another without a cycle, and twin does not build on the controllers.

The graph is read from the source with :mod:`ast`, not by importing: every ``import`` and
``from ... import`` of a ``twin`` module, at module level and inside functions alike (an
import moved into a function to dodge a cycle is still a dependency, and it is the cycle the
test is for). Left out: imports under ``if TYPE_CHECKING:`` (annotations only, never run) and
names resolved at run time by a registry (``twin.control.BUILTIN``,
``twin.schema.COMPONENT_MODELS``: strings handed to :func:`importlib.import_module`).
"""

from __future__ import annotations

import ast
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).parents[1]

FUNCTION_LEVEL_CONTROLLERS = {
    "twin.training.loop": "the training stages build and save the ddpg agent (torch is optional)",
    "twin.clone": "behaviour cloning trains the ddpg agent's networks (torch is optional)",
    "twin.sb3_policy": "the SB3 features extractor is the ddpg encoder and normaliser",
    "twin.study.drl": "the DRL study trains ddpg agents and SB3 models on the ddpg encoders",
    "twin.study.attention": "the attention study reads a ddpg policy file's encoder",
}
"""twin modules that import the ``twin.controllers`` package inside a function, and why. None may at
module level: twin is what the controllers build on."""


@dataclass(frozen=True)
class Import:
    target: str
    """The module imported (``from twin.grid import solve`` imports ``twin.grid``)."""
    line: int
    level: str
    """``module``, ``function`` or ``type-checking``."""


def modules(package: str = "twin") -> dict[str, Path]:
    """Every module of ``package`` by dotted name (a package by its ``__init__``)."""
    out = {}
    for path in sorted((ROOT / package).rglob("*.py")):
        parts = list(path.relative_to(ROOT).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts.pop()
        out[".".join(parts)] = path
    return out


def imports(name: str, path: Path, known: set[str]) -> list[Import]:
    """The imports of module ``name``; ``from a import b`` is of ``a.b`` where that is a
    module of ``known``, else of ``a``."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: list[Import] = []

    def visit(node: ast.AST, level: str) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
                visit(child, "function" if level == "module" else level)
            elif isinstance(child, ast.If) and "TYPE_CHECKING" in ast.unparse(child.test):
                visit(ast.Module(body=child.body, type_ignores=[]), "type-checking")
                visit(ast.Module(body=child.orelse, type_ignores=[]), level)
            elif isinstance(child, ast.Import):
                found.extend(Import(a.name, child.lineno, level) for a in child.names)
            elif isinstance(child, ast.ImportFrom):
                if child.level:
                    base = package.split(".")[:len(package.split(".")) - child.level + 1]
                    source = ".".join(base + ([child.module] if child.module else []))
                else:
                    source = child.module or ""
                for a in child.names:
                    sub = f"{source}.{a.name}"
                    found.append(Import(sub if sub in known else source, child.lineno, level))
            else:
                visit(child, level)

    visit(ast.parse(path.read_text(encoding="utf-8"), filename=str(path)), "module")
    return found


def import_graph() -> tuple[dict[str, set[str]], dict[tuple[str, str], str]]:
    """twin -> twin edges of the imports that run, and where each edge is written."""
    mods = modules()
    graph: dict[str, set[str]] = {m: set() for m in mods}
    where: dict[tuple[str, str], str] = {}
    for name, path in mods.items():
        for imp in imports(name, path, set(mods)):
            if imp.level != "type-checking" and imp.target in mods and imp.target != name:
                graph[name].add(imp.target)
                where.setdefault((name, imp.target),
                                 f"{path.relative_to(ROOT)}:{imp.line} ({imp.level} level)")
    return graph, where


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """A cycle of ``graph`` as a path that ends where it starts, or None."""
    state: dict[str, int] = {}          # 1: on the current path, 2: done
    path: list[str] = []

    def walk(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return path[path.index(nxt):] + [nxt]
            if nxt not in state:
                cycle = walk(nxt)
                if cycle:
                    return cycle
        path.pop()
        state[node] = 2
        return None

    for start in sorted(graph):
        if start not in state:
            cycle = walk(start)
            if cycle:
                return cycle
    return None


def test_the_cycle_finder_finds_a_cycle_and_only_a_cycle():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b", "c"}, "b": {"c"}, "c": set()}) is None


def test_the_walk_sees_module_function_and_annotation_imports():
    graph, where = import_graph()
    # a sample of edges of each kind, so that a walk that misses a kind cannot pass unseen
    assert "twin.scenario" in graph["twin.build"] or "twin.schema" in graph["twin.build"]
    assert "twin.grid.powerflow" in graph["twin.grid.systems"]     # inside a function
    assert "twin.grid._radial" in graph["twin.grid.results"]       # from twin.grid import _radial
    assert "twin.metrics" in graph["twin.hour"]                    # from twin import metrics
    hour = imports("twin.hour", ROOT / "twin/hour.py", set(modules()))
    assert any(i.target == "twin.control" and i.level == "type-checking" for i in hour)


def test_twin_imports_without_a_cycle():
    graph, where = import_graph()
    cycle = find_cycle(graph)
    if cycle:
        steps = "\n".join(f"  {a} -> {b}   {where[a, b]}" for a, b in zip(cycle, cycle[1:]))
        pytest.fail(f"import cycle: {' -> '.join(cycle)}\n{steps}")


@pytest.mark.parametrize("module, allowed", [
    # the scenario's schema: what build, checks and the hour model read a scenario with
    ("twin.schema", {"twin.errors"}),
    # the hour's steps: the components and the hour model both build on them
    ("twin.plant", {"twin.grid", "twin.arrays"}),     # twin.arrays: numpy helpers, a leaf
])
def test_the_modules_others_build_on_import_little(module, allowed):
    graph, where = import_graph()
    extra = graph[module] - allowed
    assert not extra, [where[module, m] for m in sorted(extra)]


def test_twin_does_not_import_the_controllers_at_module_level():
    mods = modules()
    at_module, in_function = [], {}
    for name, path in mods.items():
        for imp in imports(name, path, set(mods)):
            if imp.target == "twin.controllers" or imp.target.startswith("twin.controllers."):
                where = f"{path.relative_to(ROOT)}:{imp.line} imports {imp.target}"
                if imp.level == "function":
                    in_function.setdefault(name, []).append(where)
                else:
                    at_module.append(f"{where} ({imp.level} level)")
    assert not at_module, "twin imports the controllers package:\n" + "\n".join(at_module)
    unlisted = {m: w for m, w in in_function.items() if m not in FUNCTION_LEVEL_CONTROLLERS}
    assert not unlisted, ("twin imports the controllers package in a function, not listed in "
                          f"FUNCTION_LEVEL_CONTROLLERS with its reason: {unlisted}")
    # the list stays true: an entry whose imports are gone is taken out
    assert set(in_function) == set(FUNCTION_LEVEL_CONTROLLERS), sorted(in_function)
