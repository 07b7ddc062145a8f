"""The tag registry: every MLflow tag and Optuna attribute read in the package is written by some writer,
and no tag name is spelled as a string literal outside :mod:`workbench.tags`.

Both checks read the package source with :mod:`ast`. A use of a registry name counts as a *write* where
it names the key being set: a dict-literal key (the ``tags=`` of ``create_run``, ``user_attrs=`` of an
enqueued trial, the tags of ``end_trial_run``), a subscript assignment target (``tags[SEED] = ...``) or
the key argument of ``set_tag``, ``set_user_attr``, ``set_trial_user_attr`` and ``RunTag``. Every other
use (``.get(KEY)``, ``attrs[KEY]``, ``KEY in attrs``, a search filter) counts as a *read*.
"""

from __future__ import annotations

import ast
import functools
import re
from collections.abc import Iterator
from pathlib import Path

import workbench
from workbench import tags

PACKAGE = Path(workbench.__file__).parent
REGISTRY = {name for name, value in vars(tags).items() if name.isupper() and isinstance(value, str)}
FUNCTIONS = {
    "evaluated_tag": "EVALUATED_PREFIX",
    "factor_tag": "FACTOR_PREFIX",
    "claimant_attr": "CLAIMANT",
}  # prefix + a name
WRITE_CALLS = {"set_tag": 1, "set_user_attr": 0, "set_trial_user_attr": 1, "RunTag": 0}  # key position
MODULES = {p.stem for p in PACKAGE.iterdir() if p.suffix == ".py" or (p / "__init__.py").exists()}


def _sources() -> Iterator[tuple[str, str]]:
    for path in sorted(PACKAGE.rglob("*.py")):
        yield str(path.relative_to(PACKAGE.parent)), path.read_text()


def _role(ref: ast.AST, parents: dict[ast.AST, ast.AST]) -> str:
    parent = parents.get(ref)
    if isinstance(parent, ast.Dict) and any(key is ref for key in parent.keys):
        return "write"
    if isinstance(parent, ast.Subscript) and parent.slice is ref and isinstance(parent.ctx, ast.Store):
        return "write"
    if isinstance(parent, ast.Call):
        func = parent.func
        name = func.attr if isinstance(func, ast.Attribute) else getattr(func, "id", None)
        position = WRITE_CALLS.get(str(name))
        if position is not None and position < len(parent.args) and parent.args[position] is ref:
            return "write"
    return "read"


def registry_uses(source: str) -> list[tuple[str, str, int]]:
    """``(registry name, "read" | "write", line)`` of every use of a name imported from workbench.tags."""
    tree = ast.parse(source)
    imported = {
        alias.asname or alias.name: alias.name
        for node in ast.walk(tree)
        if isinstance(node, ast.ImportFrom) and node.module == "workbench.tags"
        for alias in node.names
    }
    parents = {child: node for node in ast.walk(tree) for child in ast.iter_child_nodes(node)}
    uses = []
    for node in ast.walk(tree):
        if not (isinstance(node, ast.Name) and node.id in imported):
            continue
        name, ref = imported[node.id], node
        if name in FUNCTIONS:
            call = parents.get(node)
            if not (isinstance(call, ast.Call) and call.func is node):
                continue
            name, ref = FUNCTIONS[name], call
        if name in REGISTRY:
            uses.append((name, _role(ref, parents), node.lineno))
    return uses


def _is_tag_literal(text: str) -> bool:
    if text.startswith(tags.FACTOR_PREFIX) or tags.PARENT_RUN_ID in text:
        return True
    values = {getattr(tags, name) for name in REGISTRY}
    for match in re.finditer(r"workbench((?:\.\w+)+)\.?", text):
        dotted = match.group(0)
        first = match.group(1).split(".")[1]
        if dotted in values or dotted.startswith(tags.EVALUATED_PREFIX) or first not in MODULES:
            return True
    return False


def tag_literals(source: str) -> list[tuple[int, str]]:
    """String constants (docstrings and other bare string statements aside) that spell a tag name."""
    tree = ast.parse(source)
    docs = {
        id(node.value)
        for node in ast.walk(tree)
        if isinstance(node, ast.Expr) and isinstance(node.value, ast.Constant)
    }
    return [
        (node.lineno, node.value)
        for node in ast.walk(tree)
        if isinstance(node, ast.Constant)
        and isinstance(node.value, str)
        and id(node) not in docs
        and _is_tag_literal(node.value)
    ]


@functools.cache
def _package_uses() -> dict[str, list[tuple[str, str, int]]]:
    return {path: registry_uses(text) for path, text in _sources() if not path.endswith("workbench/tags.py")}


def test_every_tag_read_is_written_by_some_writer() -> None:
    uses = _package_uses()
    written = {name for found in uses.values() for name, role, _ in found if role == "write"}
    unwritten = [
        f"{path}:{line} reads {name}"
        for path, found in uses.items()
        for name, role, line in found
        if role == "read" and name not in written
    ]
    assert not unwritten, unwritten
    # the figures and the results are the readers this guards: the scan must see their reads
    reads = {path: {n for n, role, _ in found if role == "read"} for path, found in uses.items()}
    assert {"ROLE", "STUDY", "PROFILE", "RUN_CELL", "STUDENT_RUN_ID", "SEED", "CYCLE", "BASELINE"} <= reads[
        "workbench/figures/tracked.py"
    ]
    assert {"FACTOR_PREFIX", "OBJECTIVE"} <= reads["workbench/figures/tracked.py"]
    assert "RETRY_BELOW" in reads["workbench/studies/results.py"]


def test_every_registered_tag_is_written() -> None:
    written = {name for found in _package_uses().values() for name, role, _ in found if role == "write"}
    assert sorted(REGISTRY - written) == []


def test_tag_names_are_imported_by_name() -> None:
    """The scan follows ``from workbench.tags import NAME``; a module import would hide uses from it."""
    hidden = [
        path
        for path, text in _sources()
        if re.search(r"^\s*(import workbench\.tags|from workbench import .*\btags\b)", text, re.MULTILINE)
    ]
    assert not hidden


def test_no_tag_literal_outside_the_registry() -> None:
    found = [
        f"{path}:{line}: {text!r}"
        for path, source in _sources()
        if not path.endswith("workbench/tags.py")
        for line, text in tag_literals(source)
    ]
    assert not found, found


def test_the_scans_catch_what_they_guard_against() -> None:
    """The analysers on a small module: a read of an unwritten tag and a literal tag are both seen."""
    source = (
        "from workbench.tags import ROLE, SEED, factor_tag\n"
        "def log(client, run_id, tags):\n"
        "    client.set_tag(run_id, ROLE, 'expert')\n"
        "    tags[factor_tag('init')] = 'expert'\n"
        "    literal = {'workbench.role': 'x'}, f'factor.{run_id}', 'workbench.studies.trials:f'\n"
        "    return tags.get(SEED), literal\n"
    )
    assert sorted(registry_uses(source)) == [
        ("FACTOR_PREFIX", "write", 4),
        ("ROLE", "write", 3),
        ("SEED", "read", 6),
    ]
    assert [text for _, text in tag_literals(source)] == ["workbench.role", "factor."]
    assert _is_tag_literal("workbench.metrics") and not _is_tag_literal("workbench.metrics.summarize")
    assert _is_tag_literal("workbench.something_new") and not _is_tag_literal("workbench.cli.")
