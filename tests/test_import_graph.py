"""No import cycle in the package, counting the imports inside functions (a lazy import that dodges a
cycle is still a cycle: the shared part belongs a floor lower).

The graph is read with :mod:`ast` from every ``.py`` file: an edge ``a -> b`` for each ``import b`` or
``from b import name`` in module ``a``, at module level, inside ``if TYPE_CHECKING:`` or inside a
function alike; ``from p import m`` with ``p.m`` a module is an edge to ``p.m``. A package's own import
of its parent packages while it loads is Python's, not an edge.
"""

from __future__ import annotations

import ast
from pathlib import Path

import workbench

PACKAGE = Path(workbench.__file__).parent


def import_graph(package: Path) -> dict[str, dict[str, int]]:
    """``{module: {imported module of the package: line}}`` for every module under ``package``."""
    modules: dict[str, Path] = {}
    for path in sorted(package.rglob("*.py")):
        parts = list(path.relative_to(package.parent).with_suffix("").parts)
        modules[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    graph: dict[str, dict[str, int]] = {}
    for name, path in modules.items():
        edges = graph.setdefault(name, {})
        here = name if path.name == "__init__.py" else name.rpartition(".")[0]
        for node in ast.walk(ast.parse(path.read_text())):
            targets: list[str] = []
            if isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    anchor = here.split(".")[: len(here.split(".")) - node.level + 1]
                    base = ".".join([*anchor, *([base] if base else [])])
                targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names]
            for target in targets:
                if target in modules:
                    edges.setdefault(target, node.lineno)
    return graph


def find_cycle(graph: dict[str, dict[str, int]]) -> list[str] | None:
    """One cycle of ``graph`` as ``[a, b, ..., a]``, or None."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    for start in sorted(graph):
        if start in state:
            continue
        path = [start]
        stack = [iter(sorted(graph[start]))]
        state[start] = 1
        while stack:
            nxt = next(stack[-1], None)
            if nxt is None:
                state[path.pop()] = 2
                stack.pop()
            elif state.get(nxt) == 1:
                return [*path[path.index(nxt) :], nxt]
            elif nxt not in state:
                state[nxt] = 1
                path.append(nxt)
                stack.append(iter(sorted(graph.get(nxt, {}))))
    return None


def test_the_package_has_no_import_cycle() -> None:
    graph = import_graph(PACKAGE)
    cycle = find_cycle(graph)
    where = [f"{a} -> {b} (line {graph[a][b]})" for a, b in zip(cycle or [], (cycle or [])[1:], strict=False)]
    assert cycle is None, where


def test_a_lazy_import_that_closes_a_cycle_is_found(tmp_path: Path) -> None:
    package = tmp_path / "pkg"
    package.mkdir()
    (package / "__init__.py").write_text("")
    (package / "low.py").write_text("def f():\n    from pkg.high import g\n    return g\n")
    (package / "high.py").write_text("from pkg import low\n\ndef g():\n    return low\n")
    graph = import_graph(package)
    assert graph["pkg.low"] == {"pkg.high": 2} and graph["pkg.high"] == {"pkg.low": 1}
    assert find_cycle(graph) in (["pkg.high", "pkg.low", "pkg.high"], ["pkg.low", "pkg.high", "pkg.low"])
    (package / "low.py").write_text("def f():\n    return 1\n")
    assert find_cycle(import_graph(package)) is None
