"""The import rules of docs/ARCHITECTURE.md, checked on the source: no import circle (every
import counted, function-level ones too), nothing inside the package imports the public API,
and imports point down the layers."""

from __future__ import annotations

import ast
from pathlib import Path

import dynmap

SRC = Path(dynmap.__file__).resolve().parent
#: the algorithm modules: pure, arrays in and arrays out
ALGORITHMS = ("dynmap.projection", "dynmap.segments", "dynmap.backprojection", "dynmap.model",
              "dynmap.mapping", "dynmap.evaluation", "dynmap.sim", "dynmap.geometry")
#: the io records (and atomic saves) the algorithm modules may use
IO_RECORDS = {"dynmap.io.frame", "dynmap.io.kitti", "dynmap.io.atomic"}


def _modules() -> dict[str, Path]:
    out = {}
    for f in SRC.rglob("*.py"):
        parts = f.relative_to(SRC.parent).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        out[name] = f
    return out


def import_graph() -> dict[str, set[str]]:
    """Module → the dynmap modules it imports anywhere in its source."""
    mods = _modules()
    graph: dict[str, set[str]] = {m: set() for m in mods}
    for name, path in mods.items():
        package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
        for node in ast.walk(ast.parse(path.read_text())):
            targets = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    up = package.split(".")[: len(package.split(".")) - node.level + 1]
                    base = ".".join(up + ([node.module] if node.module else []))
                targets = [base] + [f"{base}.{a.name}" for a in node.names]
            graph[name] |= {t for t in targets if t in mods and t != name}
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in graph:
        if v not in index:
            visit(v)
    return out


def test_the_import_graph_has_no_circle():
    assert _cycles(import_graph()) == []


def test_the_cycle_finder_finds_a_circle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_nothing_inside_imports_the_api_and_imports_point_down():
    graph = import_graph()
    assert {m for m, deps in graph.items() if "dynmap.api" in deps} <= {"dynmap"}
    for module, deps in graph.items():
        if module.startswith("dynmap.pipeline"):
            assert not {d for d in deps if d.startswith(("dynmap.cli", "dynmap.api"))}, module
        if module.startswith("dynmap.io"):
            assert not {d for d in deps if d.startswith(("dynmap.pipeline", "dynmap.cli",
                                                         "dynmap.api"))}, module
        if module.startswith(ALGORITHMS):
            up = {d for d in deps if d.startswith(("dynmap.io", "dynmap.pipeline",
                                                   "dynmap.cli", "dynmap.api"))}
            assert up <= IO_RECORDS, (module, up - IO_RECORDS)
