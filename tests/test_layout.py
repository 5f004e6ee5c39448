"""The package layout: wpe's modules import one another without cycles, keep their private names
to their own subpackage, and the evaluation side never depends on the training code.

The rules read every import statement of every module under src/wpe with ``ast``, without
importing anything. How a statement becomes edges of the module graph:

* Every ``import`` counts, at module level and inside functions alike: a lazy import defers a
  dependency but does not remove it. Imports under ``if TYPE_CHECKING:`` are skipped (they never
  run), as are dynamic ones (``importlib``).
* ``from wpe.pkg import name`` is an edge to ``wpe.pkg.name`` when that is a module, else to
  ``wpe.pkg`` (its ``__init__``); relative imports are resolved first.
* Importing ``wpe.a.b`` also runs ``wpe.a/__init__``, so it is an edge to ``wpe.a`` as well, unless
  the importer lies inside ``wpe.a``: its own package is initialised before it, and a package
  ``__init__`` importing its submodules is how it exposes them, not a cycle.
* A module importing itself (an ``__init__`` re-reading its own names) is no edge.
"""

from __future__ import annotations

import ast
from dataclasses import dataclass
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src"
# Subpackages that must not import wpe.training (all that sampling and evaluation load), and the
# ones wpe.training must not import.
WITHOUT_TRAINING = (
    "wpe.rollout", "wpe.sim", "wpe.evaluation", "wpe.model", "wpe.reward", "wpe.policies", "wpe.data", "wpe.improve",
)  # fmt: skip
ABOVE_TRAINING = ("wpe.evaluation", "wpe.studies", "wpe.improve")


@dataclass(frozen=True)
class Import:
    """One edge: ``module`` imports ``target``; ``names`` are those a ``from`` import takes of it.
    ``implied``: the statement names a module inside the package ``target``, whose ``__init__`` runs first."""

    module: str
    target: str
    where: str  # path:line of the statement
    names: tuple[str, ...] = ()
    implied: bool = False

    def __str__(self) -> str:
        taken = f" ({', '.join(self.names)})" if self.names else ""
        return f"{self.where}: {self.module} -> {self.target}{taken}{' (its __init__)' if self.implied else ''}"


def find_modules(root: Path, package: str) -> dict[str, Path]:
    """Dotted module name -> file, for every module of ``package`` (a directory under ``root``)."""
    modules = {}
    for path in sorted((root / package).rglob("*.py")):
        parts = path.relative_to(root).with_suffix("").parts
        modules[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return modules


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _statements(tree: ast.AST) -> list[ast.Import | ast.ImportFrom]:
    """Every import statement of ``tree`` that can run (not under ``if TYPE_CHECKING:``)."""
    found: list[ast.Import | ast.ImportFrom] = []

    def walk(node: ast.AST) -> None:
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            found.append(node)
        for child in ast.iter_child_nodes(node):
            if isinstance(node, ast.If) and _is_type_checking(node.test) and child in node.body:
                continue
            walk(child)

    walk(tree)
    return found


def _ancestors(name: str) -> list[str]:
    parts = name.split(".")
    return [".".join(parts[:i]) for i in range(1, len(parts))]


def import_graph(root: Path, package: str) -> dict[str, list[Import]]:
    """module -> its imports of other modules of ``package`` (rules in the module docstring)."""
    modules = find_modules(root, package)
    graph: dict[str, list[Import]] = {m: [] for m in modules}
    for module, path in modules.items():
        is_package = path.name == "__init__.py"
        for node in _statements(ast.parse(path.read_text(), str(path))):
            where = f"{path.relative_to(root.parent)}:{node.lineno}"
            if isinstance(node, ast.Import):
                targets = [(alias.name, ()) for alias in node.names]
            else:
                base = node.module or ""
                if node.level:  # relative: from the importer's package, one level up per extra dot
                    here = module.split(".") if is_package else module.split(".")[:-1]
                    base = ".".join(here[: len(here) - node.level + 1] + ([base] if base else []))
                names = [a.name for a in node.names]
                targets = [(f"{base}.{n}", ()) for n in names if f"{base}.{n}" in modules]
                if rest := tuple(n for n in names if f"{base}.{n}" not in modules):
                    targets.append((base, rest))
            for target, taken in targets:
                if target != package and not target.startswith(package + "."):
                    continue
                if target != module and target in modules:
                    graph[module].append(Import(module, target, where, taken))
                for parent in _ancestors(target):
                    if parent != module and parent in modules and not module.startswith(parent + "."):
                        graph[module].append(Import(module, parent, where, implied=True))
    return graph


def find_cycles(graph: dict[str, list[Import]]) -> list[list[Import]]:
    """One cycle (as its edges) through each strongly connected group of modules (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    groups: list[set[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for e in graph[v]:
            if e.target not in index:
                visit(e.target)
                low[v] = min(low[v], low[e.target])
            elif e.target in stack:
                low[v] = min(low[v], index[e.target])
        if low[v] == index[v]:
            group = set()
            while (w := stack.pop()) != v:
                group.add(w)
            groups.append(group | {v})

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return [_shortest_cycle(min(g), g, graph) for g in groups if len(g) > 1]


def _shortest_cycle(start: str, group: set[str], graph: dict[str, list[Import]]) -> list[Import]:
    """Breadth-first from ``start`` inside its strongly connected ``group`` until an edge leads back."""
    paths: dict[str, list[Import]] = {start: []}
    frontier = [start]
    while True:
        reached = []
        for v in frontier:
            for e in graph[v]:
                if e.target == start:
                    return paths[v] + [e]
                if e.target in group and e.target not in paths:
                    paths[e.target] = paths[v] + [e]
                    reached.append(e.target)
        frontier = reached


def _under(module: str, packages: tuple[str, ...]) -> bool:
    return any(module == p or module.startswith(p + ".") for p in packages)


def _subpackage(module: str) -> str:
    return ".".join(module.split(".")[:2])


GRAPH = import_graph(SRC, "wpe")
STATEMENTS = [e for edges in GRAPH.values() for e in edges if not e.implied]  # one edge per imported module


def test_the_graph_sees_every_kind_of_import():
    assert len(GRAPH) > 50
    edges = {(e.module, e.target) for edges in GRAPH.values() for e in edges}
    assert ("wpe.cli.main", "wpe.cli.demo") in edges  # from wpe.cli import demo: a submodule
    assert ("wpe.policies.factory", "wpe.policies.bc") in edges  # lazy, inside make_policy
    assert ("wpe.suite", "wpe.policies") in edges  # importing wpe.policies.suite runs wpe/policies/__init__


def test_graph_rules(tmp_path):
    pkg = tmp_path / "pkg"
    (pkg / "sub").mkdir(parents=True)
    files = {
        "__init__.py": "",
        "a.py": "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from pkg import b\n"
        "def f():\n    from pkg.sub import c, NAME\n",
        "b.py": "import os\nimport pkg.a\nfrom . import a\n",
        "sub/__init__.py": "from pkg.sub import c\nNAME = 1\n",
        "sub/c.py": "from ..b import _x\nfrom .. import b\n",
    }
    for name, text in files.items():
        (pkg / name).write_text(text)
    graph = import_graph(tmp_path, "pkg")
    edges = {(e.module, e.target, e.names, e.implied) for edges in graph.values() for e in edges}
    assert edges == {
        ("pkg.a", "pkg.sub.c", (), False),  # not pkg.b: TYPE_CHECKING only
        ("pkg.a", "pkg.sub", (), True),
        ("pkg.a", "pkg.sub", ("NAME",), False),
        ("pkg.b", "pkg.a", (), False),  # not os: outside the package
        ("pkg.sub", "pkg.sub.c", (), False),  # an __init__ importing its own submodule: no edge back
        ("pkg.sub.c", "pkg.b", ("_x",), False),
        ("pkg.sub.c", "pkg.b", (), False),
    }
    cycle = find_cycles(graph)
    assert [[e.module for e in c] for c in cycle] == [["pkg.a", "pkg.sub.c", "pkg.b"]]


def test_no_import_cycles():
    cycles = find_cycles(GRAPH)
    assert not cycles, "import cycles:\n" + "\n".join(
        " -> ".join([c[0].module] + [e.target for e in c]) + "".join(f"\n    {e}" for e in c) for c in cycles
    )


def test_no_private_names_across_subpackages():
    bad = [
        e
        for e in STATEMENTS
        if _subpackage(e.module) != _subpackage(e.target)
        and any(n.startswith("_") and not n.startswith("__") for n in (*e.names, *e.target.split(".")))
    ]
    assert not bad, "private names imported from another subpackage:\n" + "\n".join(map(str, bad))


def test_evaluation_side_does_not_import_training():
    bad = [e for e in STATEMENTS if _under(e.module, WITHOUT_TRAINING) and _under(e.target, ("wpe.training",))]
    assert not bad, f"{', '.join(WITHOUT_TRAINING)} must not import wpe.training:\n" + "\n".join(map(str, bad))


def test_training_does_not_import_evaluation():
    bad = [e for e in STATEMENTS if _under(e.module, ("wpe.training",)) and _under(e.target, ABOVE_TRAINING)]
    assert not bad, f"wpe.training must not import {', '.join(ABOVE_TRAINING)}:\n" + "\n".join(map(str, bad))


def test_subpackages_form_layers():
    """Collapsed to subpackages and top-level modules (wpe.data, wpe.collect, ...), the graph has no
    cycle either: the README's layout lists them in an order where each imports only those above."""
    units: dict[str, list[Import]] = {_subpackage(m): [] for m in GRAPH}
    for e in STATEMENTS:
        a, b = _subpackage(e.module), _subpackage(e.target)
        if a != b and b != "wpe":
            units[a].append(Import(a, b, e.where))
    cycles = find_cycles(units)
    assert not cycles, "subpackage cycles:\n" + "\n".join(
        " -> ".join([c[0].module] + [e.target for e in c]) + "".join(f"\n    {e}" for e in c) for c in cycles
    )
