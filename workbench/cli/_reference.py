"""The reference pages of the docs site, generated from the code (``workbench docs reference``).

Five Markdown pages under ``docs/reference/``: the command line (the click tree of the Typer app), the
configuration (the schema and :mod:`workbench.config_fields`), the MLflow tags and Optuna attributes
(the constants of ``workbench/tags.py`` and their comments), the make targets (the ``## `` help of the
Makefile) and the env's specification (the docstring of
:class:`~workbench.envs.hev.HybridEnergyEnv`). The output depends on the code alone: no date, path or
terminal width, so a test can compare the committed pages with a fresh rendering.

It lives under ``workbench/cli/`` because the command-line page walks the Typer app.
"""

from __future__ import annotations

import ast
import dataclasses
import inspect
import io
import re
import tokenize
import types
import typing
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, Literal, get_args, get_origin, get_type_hints

import typer
from typer.core import TyperArgument, TyperOption

from workbench.config import WorkbenchConfig
from workbench.config_fields import FIELDS, STATUS_MEANINGS, STATUSES
from workbench.paths import project_root

PACKAGE = Path(__file__).resolve().parents[1]
REFERENCE_DIR = Path("docs") / "reference"

_ROLE = re.compile(r":(?:mod|class|func|meth|data|attr|obj|exc|const):`(~?)([^`]+)`")
_CODE = re.compile(r"(``[^`]+``|`[^`]+`)")


# Front matter of a page whose tables want the width the table of contents takes (mkdocs-material).
_HIDE_TOC = ["---", "hide:", "  - toc", "---", ""]


def _generated(source: str) -> str:
    return f"<!-- Generated from {source} by `workbench docs reference`: edit the code, not this page. -->\n"


# --- Markdown text -------------------------------------------------------------------------------------


def _rst_inline(text: str) -> str:
    """Sphinx roles and RST double-backtick literals as Markdown code spans."""
    text = _ROLE.sub(lambda m: f"`{m.group(2).rsplit('.', 1)[-1] if m.group(1) else m.group(2)}`", text)
    return re.sub(r"``([^`]+)``", r"`\1`", text)


def _escape(text: str, cell: bool) -> str:
    """``text`` with the characters Markdown would read as markup escaped, code spans kept as they are;
    in a table cell also ``|``."""
    out = []
    for k, part in enumerate(_CODE.split(_rst_inline(text))):
        if k % 2:
            out.append(part)
            continue
        part = part.replace("\\", "\\\\")
        for char in "*_[]":
            part = part.replace(char, "\\" + char)
        part = part.replace("<", "&lt;").replace(">", "&gt;")
        if cell:
            part = part.replace("|", "\\|")
        out.append(part)
    return "".join(out)


def _prose(text: str) -> str:
    """A help text or docstring paragraph by paragraph, escaped (lines of a paragraph kept)."""
    paragraphs = [p.strip() for p in re.split(r"\n\s*\n", inspect.cleandoc(text)) if p.strip()]
    return "\n\n".join(_escape(p, cell=False) for p in paragraphs)


def _cell(text: str) -> str:
    """One table cell: escaped, on one line."""
    return _escape(" ".join(text.split()), cell=True)


def _code(text: str) -> str:
    """``text`` as a code span safe in a table cell (a ``|`` separates spans)."""
    return " \\| ".join(f"`{part}`" for part in text.split("|")) if text else ""


def _table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(" --- " for _ in header) + "|"]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines)


# --- the command line ----------------------------------------------------------------------------------


def _walk(command: Any, ctx: typer.Context) -> Iterator[tuple[Any, typer.Context]]:
    """``command`` and every visible subcommand below it, depth first, in the order ``--help`` lists."""
    yield command, ctx
    if isinstance(command, typer.core.TyperGroup):
        for name in command.list_commands(ctx):
            sub = command.get_command(ctx, name)
            if sub is not None and not sub.hidden:
                yield from _walk(sub, typer.Context(sub, info_name=name, parent=ctx))


def _param_default(param: TyperOption | TyperArgument, ctx: typer.Context) -> str:
    if param.required:
        return "required"
    if isinstance(param.show_default, str):
        return _cell(param.show_default)
    value = param.get_default(ctx, call=False)
    if callable(value):
        return "(dynamic)"
    if isinstance(param, TyperOption) and param.is_bool_flag:
        if param.secondary_opts:
            return _code(param.opts[0] if value else param.secondary_opts[0])
        return "" if not value else "on"
    if value is None or value in ((), []):
        return ""
    if isinstance(value, (list, tuple)):
        return ", ".join(_code(str(v)) for v in value)
    return _code(str(value))


def _param_row(param: TyperOption | TyperArgument, ctx: typer.Context) -> list[str]:
    if isinstance(param, TyperOption):
        name = ", ".join(sorted(param.opts, key=len))
        if param.secondary_opts:
            name += " / " + ", ".join(param.secondary_opts)
        kind = "flag" if param.is_flag else param.display_type(ctx).strip("<>")
    else:
        name = param.display_name_raw.upper()
        kind = param.display_type(ctx).strip("<>")
    help_text = param.help or ""
    if param.envvar:
        names = [param.envvar] if isinstance(param.envvar, str) else list(param.envvar)
        help_text += f" (environment: {', '.join(f'`{n}`' for n in names)})"
    return [
        _code(name),
        _code(kind) if kind != "flag" else "flag",
        _param_default(param, ctx),
        _cell(help_text),
    ]


def cli_page() -> str:
    """Every command and subcommand of ``workbench``: help, usage, arguments and options."""
    from workbench.cli import app

    root = typer.main.get_command(app)
    out = [
        "# Command line",
        "",
        _generated("the Typer app (workbench/cli/)"),
        "Every command of `workbench`, as `workbench COMMAND --help` prints it; each also takes `--help`. "
        "Options of type `list[...]` are repeatable.",
    ]
    for command, ctx in _walk(root, typer.Context(root, info_name="workbench")):
        path = ctx.command_path
        out += ["", f"## `{path}`", ""]
        if command.help:
            out += [_prose(command.help), ""]
        usage = " ".join([path, *command.collect_usage_pieces(ctx)])
        out += ["```text", usage, "```"]
        params = [p for p in command.params if isinstance(p, (TyperOption, TyperArgument)) and not p.hidden]
        arguments = [_param_row(p, ctx) for p in params if isinstance(p, TyperArgument)]
        options = [_param_row(p, ctx) for p in params if isinstance(p, TyperOption)]
        if arguments:
            out += ["", _table(["Argument", "Type", "Default", "Description"], arguments)]
        if options:
            out += ["", _table(["Option", "Type", "Default", "Description"], options)]
        if isinstance(command, typer.core.TyperGroup):
            subs = [
                [f"[`{name}`](#{_anchor(f'{path} {name}')})", _cell(sub.get_short_help_str(limit=200))]
                for name in command.list_commands(ctx)
                if (sub := command.get_command(ctx, name)) is not None and not sub.hidden
            ]
            out += ["", _table(["Command", "What it does"], subs)]
    return "\n".join(out) + "\n"


def _anchor(heading: str) -> str:
    """The id Python-Markdown's toc gives a heading of text ``heading`` (code spans dropped)."""
    slug = re.sub(r"[^\w\s-]", "", heading.lower()).strip()
    return re.sub(r"[\s]+", "-", slug)


# --- the configuration ---------------------------------------------------------------------------------


def _type_name(tp: Any) -> str:
    origin = get_origin(tp)
    if origin is Literal:
        return " \\| ".join(_code(_toml(v)) for v in get_args(tp))
    if origin is tuple:
        return f"list of {_type_name(get_args(tp)[0])}"
    if origin in (typing.Union, types.UnionType):
        args = [a for a in get_args(tp) if a is not type(None)]
        return f"{_type_name(args[0])} or none"
    return {bool: "boolean", int: "integer", float: "number", str: "string"}.get(tp, str(tp))


def _toml(value: Any) -> str:
    """``value`` as TOML writes it."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return f'"{value}"'
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    return repr(value)


def config_page() -> str:
    """Every field of the schema, section by section: type, default, unit, status and meaning."""
    counts = {s: sum(doc.status == s for doc in FIELDS.values()) for s in STATUSES}
    out = [
        *_HIDE_TOC,
        "# Configuration",
        "",
        _generated("workbench/config/ and workbench/config_fields.py"),
        "One typed schema, read from TOML or YAML: defaults < environment (`MLFLOW_TRACKING_URI`, "
        "`MLFLOW_EXPERIMENT_NAME`) < `--config FILE` < `--set section.key=value`. "
        "`workbench config show [--json]` prints the resolved values, where each came from and its status.",
        "",
        f"{len(FIELDS)} fields; the status of each says what kind of setting it is:",
        "",
        _table(
            ["Status", "Fields", "Meaning"],
            [[f"`{s}`", str(counts[s]), _cell(STATUS_MEANINGS[s])] for s in STATUSES],
        ),
    ]
    top = WorkbenchConfig()
    for section in dataclasses.fields(top):
        cfg = getattr(top, section.name)
        hints = get_type_hints(type(cfg))
        doc = inspect.getdoc(type(cfg)) or ""
        out += ["", f"## `[{section.name}]`", "", _prose(re.split(r"\n\s*\n", doc)[0]), ""]
        out += [
            f"Set with `--set {section.name}.KEY=VALUE`, or under `[{section.name}]` in a config file.",
            "",
        ]
        rows = []
        for f in dataclasses.fields(cfg):
            key = f"{section.name}.{f.name}"
            entry = FIELDS[key]
            rows.append(
                [
                    f"`{f.name}`",
                    _type_name(hints[f.name]),
                    _code(_toml(getattr(cfg, f.name))),
                    _cell(entry.unit) if entry.unit else "",
                    f"`{entry.status}`",
                    _cell(entry.meaning),
                ]
            )
        out.append(_table(["Key", "Type", "Default", "Unit", "Status", "Meaning"], rows))
    return "\n".join(out) + "\n"


# --- tags ----------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class _Tag:
    name: str
    value: str
    meaning: str


def _comments(source: str) -> dict[int, tuple[str, bool]]:
    """``{line: (comment text, whether the comment is alone on its line)}`` of a module."""
    found: dict[int, tuple[str, bool]] = {}
    lines = source.splitlines()
    for tok in tokenize.generate_tokens(io.StringIO(source).readline):
        if tok.type == tokenize.COMMENT:
            row, col = tok.start
            alone = not lines[row - 1][:col].strip()
            found[row] = (tok.string.lstrip("#").strip(), alone)
    return found


def tag_groups(source: str, where: str) -> list[tuple[str, list[tuple[str, list[_Tag]]]]]:
    """The string constants of ``workbench/tags.py`` (given as ``source``) grouped as the module groups
    them: ``[(part title, [(group caption, [tag, ...]), ...]), ...]``. A part starts at a
    ``# --- title ---`` line and a group at a comment block; a tag's meaning is its trailing comment, or
    else the comment lines right above it. A constant without either is an error naming it."""
    comments = _comments(source)
    parts: list[tuple[str, list[tuple[str, list[_Tag]]]]] = [("", [("", [])])]
    previous_end = 0
    for node in ast.parse(source).body:
        if not (
            isinstance(node, ast.Assign)
            and len(node.targets) == 1
            and isinstance(node.targets[0], ast.Name)
            and node.targets[0].id.isupper()
            and isinstance(node.value, ast.Constant)
            and isinstance(node.value.value, str)
        ):
            continue
        name, end = node.targets[0].id, node.end_lineno or node.lineno
        blocks: list[list[str]] = [[]]  # comment blocks between the previous constant and this one
        for row in range(previous_end + 1, node.lineno):
            text, alone = comments.get(row, ("", False))
            title = re.fullmatch(r"-+\s*(.*?)\s*-+", text) if alone else None
            if title:
                parts.append((title.group(1)[:1].upper() + title.group(1)[1:], []))
                blocks = [[]]
            elif alone:
                blocks[-1].append(text)
            elif blocks[-1]:
                blocks.append([])
        adjacent = blocks[-1]
        groups = parts[-1][1]
        groups += [(" ".join(block), []) for block in blocks[:-1] if block]
        trailing = [
            comments[r][0] for r in range(node.lineno, end + 1) if r in comments and not comments[r][1]
        ]
        meaning = " ".join(trailing)
        if adjacent and trailing:
            groups.append((" ".join(adjacent), []))
        elif adjacent:
            meaning = " ".join(adjacent)
        if not meaning:
            raise ValueError(f"{where}:{node.lineno}: {name} has no comment saying what it means")
        if not groups:
            groups.append(("", []))
        groups[-1][1].append(_Tag(name, str(node.value.value), meaning))
        previous_end = end
    return [(title, [g for g in groups if g[1]]) for title, groups in parts if any(g[1] for g in groups)]


def tags_page() -> str:
    """Every MLflow tag and Optuna attribute name of ``workbench/tags.py`` with its meaning."""
    path = PACKAGE / "tags.py"
    source = path.read_text()
    module_doc = ast.get_docstring(ast.parse(source)) or ""
    out = [
        *_HIDE_TOC,
        "# MLflow tags and Optuna attributes",
        "",
        _generated("workbench/tags.py"),
        _prose(module_doc),
    ]
    for title, groups in tag_groups(source, "workbench/tags.py"):
        out += ["", f"## {_escape(title, cell=False)}"]
        for caption, tags in groups:
            if caption:
                out += ["", _prose(caption)]
            rows = [[_code(t.value), f"`{t.name}`", _cell(t.meaning)] for t in tags]
            out += ["", _table(["Name", "Constant", "Meaning"], rows)]
    return "\n".join(out) + "\n"


# --- make targets --------------------------------------------------------------------------------------

_TARGET = re.compile(r"^([a-zA-Z_-]+):([^=#]*?)\s*## (.*)$")


_VARIABLE = re.compile(r"^([A-Z_]+)\s*(?::=|\?=|=)\s*(.*?)\s*$")


def make_targets(makefile: str) -> list[tuple[str, list[str], str]]:
    """``(target, prerequisites, help)`` of every target with a ``## `` help, in Makefile order (the
    lines ``make help`` lists); ``$(VAR)`` in a prerequisite expanded from the Makefile's assignments."""
    variables: dict[str, str] = {}
    found = []
    for line in makefile.splitlines():
        if m := _VARIABLE.match(line):
            variables.setdefault(m.group(1), m.group(2))
        elif m := _TARGET.match(line):
            found.append(
                (m.group(1), [_expand(p, variables) for p in m.group(2).split()], m.group(3).strip())
            )
    return found


def _expand(text: str, variables: dict[str, str], depth: int = 0) -> str:
    """``text`` with ``$(NAME)`` replaced by the assignments in ``variables``, recursively."""
    expanded = re.sub(r"\$\(([A-Z_]+)\)", lambda m: variables.get(m.group(1), m.group(0)), text)
    return expanded if expanded == text or depth > 10 else _expand(expanded, variables, depth + 1)


def make_page() -> str:
    """Every make target with its help and what it runs first."""
    targets = make_targets((project_root() / "Makefile").read_text())
    rows = [
        [f"`make {name}`", ", ".join(f"`{p}`" for p in prereqs), _cell(help_text)]
        for name, prereqs, help_text in targets
    ]
    return (
        "\n".join(
            [
                *_HIDE_TOC,
                "# Make targets",
                "",
                _generated("the Makefile's `## ` help lines"),
                "`make help` lists the same. A target runs what it depends on first: `setup` creates `.venv` "
                "from `requirements.lock` (quick when done), `data` fetches and ingests the data.",
                "",
                _table(["Target", "Depends on", "What it does"], rows),
            ]
        )
        + "\n"
    )


# --- the env -------------------------------------------------------------------------------------------


def env_page() -> str:
    """The env's specification: the docstring of ``HybridEnergyEnv`` (Gymnasium style), and its info keys."""
    from workbench import ENV_ID
    from workbench.envs.hev import INFO_KEYS, HybridEnergyEnv

    doc = inspect.getdoc(HybridEnergyEnv) or ""
    return (
        "\n".join(
            [
                f"# The environment `{ENV_ID}`",
                "",
                _generated("the docstring of HybridEnergyEnv (workbench/envs/hev.py)"),
                f'`gymnasium.make("{ENV_ID}")` after `import workbench`; the class is '
                "`workbench.envs.hev.HybridEnergyEnv`, its settings the `[env]` section of the "
                "[configuration](config.md).",
                "",
                _rst_inline(doc),
                "",
                "## Info keys, in order",
                "",
                ", ".join(f"`{k}`" for k in INFO_KEYS),
            ]
        )
        + "\n"
    )


PAGES: dict[str, Callable[[], str]] = {
    "cli.md": cli_page,
    "config.md": config_page,
    "tags.md": tags_page,
    "make.md": make_page,
    "env.md": env_page,
}


def render() -> dict[str, str]:
    """``{page file name: Markdown}`` of every reference page."""
    return {name: page() for name, page in PAGES.items()}


def stale(folder: Path, pages: dict[str, str]) -> list[str]:
    """The names of ``pages`` whose file in ``folder`` is missing or differs."""
    return [
        name
        for name, text in pages.items()
        if not (folder / name).is_file() or (folder / name).read_text() != text
    ]


def write(folder: Path, pages: dict[str, str]) -> list[str]:
    """Write ``pages`` into ``folder``; the names of those that changed."""
    changed = stale(folder, pages)
    folder.mkdir(parents=True, exist_ok=True)
    for name in changed:
        (folder / name).write_text(pages[name])
    return changed
