"""The import graph of the aifpong package, read from its source with ``ast``.

An edge A -> B means that running A can import B: an ``import`` or ``from ... import``
statement anywhere in A (at module level, or inside a function, run when it is called),
or a call ``importlib.import_module("B")`` with the name written out. Importing a
submodule also runs its packages' ``__init__``, so ``import aifpong.x.y`` is an edge to
``aifpong.x`` too. Imports by a computed name (``cli``'s LAZY_COMMANDS, ``services.<name>``)
are not seen; only ``cli`` makes them, and nothing may import ``cli``.

The rules: no circle among the module-level edges (what Python runs when a module is
first imported); no circle among all edges either, but for the one listed below; nothing
imports the composition root ``aifpong.cli``; ``aifpong.options``, what the commands
share, imports nothing of aifpong's.
"""

from __future__ import annotations

import ast
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = ROOT / "aifpong"
# Circles through function-level imports that stay, each with why. A match's vision runs
# train the default model first (vision.ensure_default_model) and the training gathers
# its frames by playing lockstep segments under a match's seeds (match.with_seed): the two
# call each other at run time, never while either is being imported.
KNOWN_RUNTIME_CIRCLES = [{"aifpong.match", "aifpong.vision"}]


@dataclass(frozen=True)
class Edge:
    source: str
    target: str
    line: int
    module_level: bool


def module_name(path: Path, root: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def modules(package: Path = PACKAGE) -> dict[str, Path]:
    return {module_name(p, package.parent): p for p in sorted(package.rglob("*.py"))}


def _resolve(name: str, known: set[str]) -> str | None:
    """The longest prefix of a dotted name that is one of our modules."""
    parts = name.split(".")
    while parts:
        candidate = ".".join(parts)
        if candidate in known:
            return candidate
        parts.pop()
    return None


def _with_packages(target: str, known: set[str]) -> list[str]:
    """A module and the packages above it that importing it runs (theirs only)."""
    parts = target.split(".")
    return [".".join(parts[:i]) for i in range(len(parts), 0, -1) if ".".join(parts[:i]) in known]


class _Imports(ast.NodeVisitor):
    """Every import of one module, each with its line and whether it runs at import time."""

    def __init__(self, name: str, is_package: bool, known: set[str]) -> None:
        self.name = name
        self.package = name if is_package else name.rpartition(".")[0]
        self.known = known
        self.depth = 0  # function bodies entered
        self.edges: list[Edge] = []

    def _add(self, imported: str, line: int) -> None:
        target = _resolve(imported, self.known)
        if target is None:
            return
        for each in _with_packages(target, self.known):
            if each != self.name:
                self.edges.append(Edge(self.name, each, line, self.depth == 0))

    def _function(self, node: ast.AST) -> None:
        self.depth += 1
        self.generic_visit(node)
        self.depth -= 1

    visit_FunctionDef = visit_AsyncFunctionDef = visit_Lambda = _function

    def visit_Import(self, node: ast.Import) -> None:
        for alias in node.names:
            self._add(alias.name, node.lineno)

    def visit_ImportFrom(self, node: ast.ImportFrom) -> None:
        if node.level:
            base = self.package.split(".")
            base = base[: len(base) - node.level + 1]
            origin = ".".join([*base, *([node.module] if node.module else [])])
        else:
            origin = node.module or ""
        for alias in node.names:  # `from pkg import mod` imports the module pkg.mod
            full = f"{origin}.{alias.name}"
            self._add(full if full in self.known else origin, node.lineno)

    def visit_Call(self, node: ast.Call) -> None:
        func = node.func
        if (
            isinstance(func, ast.Attribute)
            and func.attr == "import_module"
            and isinstance(func.value, ast.Name)
            and func.value.id == "importlib"
            and node.args
            and isinstance(node.args[0], ast.Constant)
            and isinstance(node.args[0].value, str)
        ):
            self._add(node.args[0].value, node.lineno)
        self.generic_visit(node)


def import_edges(package: Path = PACKAGE) -> list[Edge]:
    found = modules(package)
    known = set(found)
    edges = []
    for name, path in found.items():
        visitor = _Imports(name, path.name == "__init__.py", known)
        visitor.visit(ast.parse(path.read_text(), filename=str(path)))
        edges.extend(visitor.edges)
    return edges


def circles(edges: list[Edge]) -> list[set[str]]:
    """The strongly connected components of more than one module (Tarjan's algorithm)."""
    graph: dict[str, set[str]] = {}
    for edge in edges:
        graph.setdefault(edge.source, set()).add(edge.target)
        graph.setdefault(edge.target, set())
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[set[str]] = []

    def visit(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for nxt in sorted(graph[node]):
            if nxt not in index:
                visit(nxt)
                low[node] = min(low[node], low[nxt])
            elif nxt in on_stack:
                low[node] = min(low[node], index[nxt])
        if low[node] == index[node]:
            component = set()
            while True:
                member = stack.pop()
                on_stack.discard(member)
                component.add(member)
                if member == node:
                    break
            if len(component) > 1:
                found.append(component)

    for node in sorted(graph):
        if node not in index:
            visit(node)
    return found


def _describe(component: set[str], edges: list[Edge]) -> str:
    inside = [e for e in edges if e.source in component and e.target in component]
    return "; ".join(
        f"{e.source}:{e.line} -> {e.target}" + ("" if e.module_level else " (in a function)")
        for e in sorted(inside, key=lambda e: (e.source, e.line))
    )


# --- the graph reader itself -------------------------------------------------------------


def test_the_reader_sees_every_kind_of_import(tmp_path: Path) -> None:
    """A made-up package: a module-level, a function-level, a relative, a from-package and
    an importlib import are each an edge, and a circle among them is found."""
    pkg = tmp_path / "aifpong"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "sub" / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from aifpong.sub import b\n")
    (pkg / "sub" / "b.py").write_text("def f():\n    from . import c\n")
    (pkg / "sub" / "c.py").write_text(
        "import importlib\n\ndef g():\n    return importlib.import_module('aifpong.a')\n"
    )
    edges = import_edges(pkg)
    pairs = {(e.source, e.target, e.module_level) for e in edges}
    assert ("aifpong.a", "aifpong.sub.b", True) in pairs
    assert ("aifpong.a", "aifpong.sub", True) in pairs  # the package's __init__ runs too
    assert ("aifpong.sub.b", "aifpong.sub.c", False) in pairs
    assert ("aifpong.sub.c", "aifpong.a", False) in pairs
    assert circles(edges) == [{"aifpong.a", "aifpong.sub.b", "aifpong.sub.c"}]
    assert circles([e for e in edges if e.module_level]) == []


# --- the rules -----------------------------------------------------------------------------


def test_no_circle_among_module_level_imports() -> None:
    edges = [e for e in import_edges() if e.module_level]
    found = circles(edges)
    assert not found, "\n".join(_describe(c, edges) for c in found)


def test_no_circle_among_all_imports_but_the_known_one() -> None:
    edges = import_edges()
    found = [c for c in circles(edges) if c not in KNOWN_RUNTIME_CIRCLES]
    assert not found, "\n".join(_describe(c, edges) for c in found)
    still = [c for c in KNOWN_RUNTIME_CIRCLES if c in circles(edges)]
    assert still == KNOWN_RUNTIME_CIRCLES, "a known circle is gone: take it off the list"


def test_nothing_imports_the_composition_root() -> None:
    importers = [e for e in import_edges() if e.target == "aifpong.cli"]
    assert not importers, [f"{e.source}:{e.line}" for e in importers]


def test_the_shared_options_import_nothing_of_ours() -> None:
    edges = [e for e in import_edges() if e.source == "aifpong.options"]
    assert not edges, [f"{e.target} (line {e.line})" for e in edges]


def test_every_module_is_read() -> None:
    """The walk finds the packages and their modules (a sanity check of module_name)."""
    found = modules()
    for name in ("aifpong.cli", "aifpong.options", "aifpong.recording.files", "aifpong.bench.run"):
        assert name in found
