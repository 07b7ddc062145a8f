"""The package's layers point down: no module imports a layer above its own.

Layers, top to bottom: ``cli``; ``figures`` and ``bench``; ``studies``; ``agents`` and ``controller``;
``baselines``; ``envs``; ``powertrain`` and ``data``; the leaves (every module at the top level of
``workbench/``: ``config``, ``cycles``, ``metrics``, ``stats``, ``tags``, ``paths``, ``progress``, ...).
Imports within a layer are free (the import-cycle test keeps them acyclic). Every import counts, read
with :mod:`ast`: at module level, under ``if TYPE_CHECKING:`` and inside functions alike (a lazy upward
import is still a floor that leans on the one above). A new subpackage must be given its layer here.
"""

from __future__ import annotations

import ast
from pathlib import Path

import workbench

PACKAGE = Path(workbench.__file__).parent

# Subpackage of workbench/ -> its layer (higher imports lower); top-level modules are LEAVES.
LAYERS: dict[str, int] = {
    "cli": 7,
    "figures": 6,
    "bench": 6,
    "studies": 5,
    "agents": 4,
    "controller": 4,  # the exported policy in onnxruntime: beside agents, outside its torch imports
    "baselines": 3,
    "envs": 2,
    "powertrain": 1,
    "data": 1,
    "config": 0,  # the configuration (its schema and its loading) is a leaf like the top-level modules
}
LEAVES = 0
NAMES = {7: "cli", 6: "figures/bench", 5: "studies", 4: "agents", 3: "baselines", 2: "envs"}
NAMES |= {1: "powertrain/data", LEAVES: "leaves"}

# Upward edges that are right, each with why; each must still exist (so an entry goes with its edge).
EXCEPTIONS: dict[tuple[str, str], str] = {
    ("workbench.__main__", "workbench.cli"): "`python -m workbench` is the CLI's entry point",
}


def imports(package: Path) -> dict[str, dict[str, int]]:
    """``{module: {imported module of the package: first line}}`` for every module under ``package``.

    ``from p import m`` with ``p.m`` a module is an import of ``p.m``; relative imports are resolved.
    """
    modules: dict[str, Path] = {}
    for path in sorted(package.rglob("*.py")):
        parts = list(path.relative_to(package.parent).with_suffix("").parts)
        modules[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    out: dict[str, dict[str, int]] = {}
    for name, path in modules.items():
        edges = out.setdefault(name, {})
        here = name if path.name == "__init__.py" else name.rpartition(".")[0]
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if not isinstance(node, ast.Import | ast.ImportFrom):
                continue
            if isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            else:
                base = node.module or ""
                if node.level:
                    anchor = here.split(".")[: len(here.split(".")) - node.level + 1]
                    base = ".".join([*anchor, *([base] if base else [])])
                targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names]
            for target in targets:
                while target and target not in modules:  # ``import workbench.agents.x.y`` -> its module
                    target = target.rpartition(".")[0]
                if target:
                    edges.setdefault(target, node.lineno)
    return out


def layer(module: str, package: Path) -> int:
    """The layer of ``module`` (``workbench.<sub>...``); a subpackage without one is an error."""
    parts = module.split(".")
    if len(parts) < 2 or not (package / parts[1]).is_dir():
        return LEAVES
    if parts[1] not in LAYERS:
        raise AssertionError(
            f"{module}: subpackage workbench.{parts[1]} has no layer; give it one in tests/test_layers.py"
        )
    return LAYERS[parts[1]]


def violations(package: Path, allowed: dict[tuple[str, str], str]) -> list[str]:
    """Every import of a higher layer than the importer's, as a sentence naming both and their layers."""
    out = []
    for module, edges in sorted(imports(package).items()):
        mine = layer(module, package)
        for target, line in sorted(edges.items()):
            theirs = layer(target, package)
            if theirs > mine and (module, target) not in allowed:
                out.append(
                    f"{module} (layer {NAMES[mine]}) imports {target} (layer {NAMES[theirs]}, above it) "
                    f"at line {line}"
                )
    return out


def test_no_module_imports_a_layer_above_its_own() -> None:
    found = violations(PACKAGE, EXCEPTIONS)
    assert not found, "\n".join(found)


def test_every_exception_is_still_an_upward_import() -> None:
    graph = imports(PACKAGE)
    stale = [
        f"{a} -> {b}"
        for a, b in EXCEPTIONS
        if b not in graph.get(a, {}) or layer(b, PACKAGE) <= layer(a, PACKAGE)
    ]
    assert not stale, f"exceptions without their upward import (delete them): {stale}"


def test_an_upward_import_inside_a_function_is_found(tmp_path: Path) -> None:
    package = tmp_path / "workbench"
    for sub in ("agents", "studies"):
        (package / sub).mkdir(parents=True)
        (package / sub / "__init__.py").write_text("")
    (package / "__init__.py").write_text("")
    (package / "config.py").write_text("X = 1\n")
    (package / "studies" / "board.py").write_text("from workbench.agents import low\nfrom .. import config\n")
    (package / "agents" / "low.py").write_text("def f():\n    from workbench.studies.board import g\n")
    assert violations(package, {}) == [
        "workbench.agents.low (layer agents) imports workbench.studies.board (layer studies, above it) "
        "at line 2"
    ]
    (package / "config.py").write_text("import workbench.agents.low\n")
    assert len(violations(package, {})) == 2
    (package / "agents" / "low.py").write_text("def f():\n    return 1\n")
    (package / "config.py").write_text("X = 1\n")
    assert violations(package, {}) == []
    (package / "ui").mkdir()
    (package / "ui" / "__init__.py").write_text("")
    try:
        violations(package, {})
    except AssertionError as exc:
        assert "workbench.ui has no layer" in str(exc)
    else:
        raise AssertionError("a subpackage without a layer passed")
