"""The import structure of ``fsbench/`` and ``cli/``: no import cycles, and the layers import downwards.

The graph is read from the source with :mod:`ast` (nothing is imported). Its nodes are the modules
of ``fsbench/`` and ``cli/`` (a package is its ``__init__``); an edge A -> B is an import statement
in A that names B:

- ``import a.b.c`` names ``a.b.c``;
- ``from a.b import c`` names the package ``a.b`` (its ``__init__`` runs and ``c`` is read from its
  namespace) and also ``a.b.c`` when that is a module; relative imports are resolved first;
- every import statement counts, wherever it stands: at module level, under ``if TYPE_CHECKING:``
  and inside functions. An import inside a function is lazy: it postpones the cost of loading a
  module (torch, a model package), not the dependency, and two modules that need each other, at
  whatever time, are one concept split in two or a shared piece living in the wrong place.
  The same holds for a type-only import: the loop is in the design even when it never runs.

The parents that Python imports implicitly (``fsbench`` and ``fsbench.eval`` before
``fsbench.eval.score``) are no edges: every module would otherwise depend on its package's
``__init__``. A submodule that reads a sibling through its package (``from fsbench.formats import
base`` in ``fsbench/formats/uniad.py``) does name the package and makes a loop with an ``__init__``
that imports its submodules; it names the sibling module itself instead (``import
fsbench.formats.base as base``).

A strongly connected component of more than one module is an import cycle; the test names one
cycle through each. The layer rules below say which parts of the package never import which.
"""

from __future__ import annotations

import ast
from collections import deque
from collections.abc import Iterable, Mapping
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("fsbench", "cli")

Graph = dict[str, dict[str, int]]
"""module -> {imported module: line of the first import statement naming it}."""


def module_files(root: Path = ROOT) -> dict[str, Path]:
    """Every module of :data:`PACKAGES` under ``root``: dotted name -> source file."""
    out: dict[str, Path] = {}
    for pkg in PACKAGES:
        for path in sorted((root / pkg).rglob("*.py")):
            parts = list(path.relative_to(root).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join(parts)] = path
    return out


def imports_of(name: str, tree: ast.Module, is_package: bool, modules: Iterable[str]) -> dict[str, int]:
    """The in-package modules that the import statements of module ``name`` name (see the module
    docstring), with the line of the first statement naming each."""
    known = set(modules)
    package = name if is_package else name.rpartition(".")[0]

    def resolve(dotted: str) -> str | None:
        while dotted and dotted not in known:
            dotted = dotted.rpartition(".")[0]
        return dotted or None

    out: dict[str, int] = {}
    for node in ast.walk(tree):
        named: list[str] = []
        if isinstance(node, ast.Import):
            named = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                source = ".".join(base + ([node.module] if node.module else []))
            else:
                source = node.module or ""
            named = [source] + [f"{source}.{a.name}" for a in node.names if f"{source}.{a.name}" in known]
        for dotted in named:
            if dotted.split(".")[0] not in PACKAGES:
                continue
            target = resolve(dotted)
            if target is not None and target != name:
                out.setdefault(target, node.lineno)
    return out


def import_graph(root: Path = ROOT) -> Graph:
    """The import graph of :data:`PACKAGES` under ``root``."""
    files = module_files(root)
    return {name: imports_of(name, ast.parse(path.read_text(), str(path)), path.name == "__init__.py", files)
            for name, path in files.items()}


def cycles(graph: Mapping[str, Mapping[str, int]]) -> list[list[str]]:
    """The strongly connected components of more than one node (Tarjan's algorithm, iterative),
    each as its sorted node names, sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []
    for start in graph:
        if start in index:
            continue
        work = [(start, iter(graph[start]))]
        index[start] = low[start] = len(index)
        stack.append(start)
        on_stack.add(start)
        while work:
            node, targets = work[-1]
            for nxt in targets:
                if nxt not in graph:
                    continue
                if nxt not in index:
                    index[nxt] = low[nxt] = len(index)
                    stack.append(nxt)
                    on_stack.add(nxt)
                    work.append((nxt, iter(graph[nxt])))
                    break
                if nxt in on_stack:
                    low[node] = min(low[node], index[nxt])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[node])
                if low[node] == index[node]:
                    component = []
                    while True:
                        member = stack.pop()
                        on_stack.discard(member)
                        component.append(member)
                        if member == node:
                            break
                    if len(component) > 1:
                        found.append(sorted(component))
    return sorted(found)


def one_cycle(graph: Mapping[str, Mapping[str, int]], component: list[str]) -> list[str]:
    """A shortest cycle through the first module of ``component`` inside it: [a, b, ..., a]."""
    members, start = set(component), component[0]
    parent: dict[str, str] = {}
    queue = deque([start])
    while queue:
        node = queue.popleft()
        for nxt in graph[node]:
            if nxt == start:
                path = [node]
                while path[-1] != start:
                    path.append(parent[path[-1]])
                return [*reversed(path), start]
            if nxt in members and nxt not in parent:
                parent[nxt] = node
                queue.append(nxt)
    raise AssertionError(f"{component} is no strongly connected component")


GRAPH = import_graph()


def test_the_graph_sees_every_kind_of_import() -> None:
    """Module level, relative, ``from package import module``, lazy (in a function) and type-only
    imports all make edges (a reader that missed one would pass any code)."""
    tree = ast.parse("from typing import TYPE_CHECKING\n"
                     "import fsbench.eval.detection.algo\n"
                     "from . import filters\n"
                     "from fsbench.formats import base\n"
                     "if TYPE_CHECKING:\n    from fsbench.runs.workspace import Workspace\n"
                     "def f():\n    from fsbench.predict.models import load_model\n")
    edges = imports_of("fsbench.eval.score", tree, False, module_files())
    assert edges == {"fsbench.eval.detection.algo": 2, "fsbench.eval": 3, "fsbench.eval.filters": 3,
                     "fsbench.formats": 4, "fsbench.formats.base": 4, "fsbench.runs.workspace": 6,
                     "fsbench.predict.models": 8}
    assert "fsbench.eval.detection.algo" in GRAPH["fsbench.eval.detection.evaluate"]
    assert len(GRAPH) > 100


def test_cycle_finder_on_a_hand_made_graph() -> None:
    """a -> b -> c -> a is one cycle, d -> e -> d another; f hangs off the first, self-edges
    are not cycles."""
    graph = {"a": {"b": 1}, "b": {"c": 1}, "c": {"a": 1, "f": 1}, "d": {"e": 1}, "e": {"d": 1, "e": 1},
             "f": {}}
    assert cycles(graph) == [["a", "b", "c"], ["d", "e"]]
    assert one_cycle(graph, ["a", "b", "c"]) == ["a", "b", "c", "a"]
    assert cycles({"a": {"b": 1}, "b": {}}) == []


def test_no_import_cycles() -> None:
    found = cycles(GRAPH)
    lines = []
    for component in found:
        path = one_cycle(GRAPH, component)
        steps = [f"{a} (line {GRAPH[a][b]})" for a, b in zip(path, path[1:])]
        lines.append(f"{len(component)} modules ({', '.join(component)}); one cycle: " + " -> ".join(steps)
                     + f" -> {path[0]}")
    assert not found, "import cycles:\n" + "\n".join(lines)


LAYERS = [
    # (importers, what they never import, why)
    ("fsbench", ("cli",), "the CLI is the top layer: the library never calls it"),
    ("fsbench.eval", ("fsbench.models", "fsbench.predict", "fsbench.ablate", "fsbench.demo", "fsbench.render"),
     "scoring reads runs and ground truth; it knows no model"),
    ("fsbench.formats", ("fsbench.models", "fsbench.predict", "fsbench.ablate", "fsbench.demo", "fsbench.render"),
     "importers and exporters convert files; they know no model"),
    ("fsbench.runs", ("fsbench.eval", "fsbench.formats", "fsbench.models", "fsbench.predict", "fsbench.ablate"),
     "a run is data: it is read by scoring and written by models, never the other way"),
    ("fsbench.models", ("fsbench.ablate", "fsbench.demo", "fsbench.render", "fsbench.compare"),
     "a model package is used by the drivers above it"),
    ("fsbench.predict", ("fsbench.ablate", "fsbench.demo", "fsbench.render", "fsbench.compare", "fsbench.eval"),
     "predicting writes runs; scoring them is another step"),
]
FOUNDATION = ("fsbench.errors", "fsbench.typing", "fsbench.geometry", "fsbench.threads", "fsbench.timing",
              "fsbench.io", "fsbench.nuscenes", "fsbench.presets")
"""The bottom layer: these import nothing of fsbench but each other (and the package version)."""


def _within(module: str, prefix: str) -> bool:
    return module == prefix or module.startswith(prefix + ".")


@pytest.mark.parametrize(("importers", "forbidden", "why"), LAYERS, ids=[layer[0] for layer in LAYERS])
def test_layers_import_downwards(importers: str, forbidden: tuple[str, ...], why: str) -> None:
    bad = [f"{m} line {line} imports {t}" for m, edges in GRAPH.items() if _within(m, importers)
           for t, line in edges.items() if any(_within(t, f) for f in forbidden)]
    assert not bad, f"{why}:\n" + "\n".join(bad)


def test_foundation_imports_only_foundation() -> None:
    bad = [f"{m} line {line} imports {t}" for m, edges in GRAPH.items() if any(_within(m, f) for f in FOUNDATION)
           for t, line in edges.items() if t != "fsbench" and not any(_within(t, f) for f in FOUNDATION)]
    assert not bad, "the bottom layer imports from above it:\n" + "\n".join(bad)
