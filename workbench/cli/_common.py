"""Shared CLI plumbing: configuration options, ``--json`` output, tables and errors.

What these helpers print is masked (:func:`workbench.redact.mask_text`): a URI with credentials in an
error message, a table or a JSON payload shows as ``user:***@host``.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.table import Table

from workbench import outage
from workbench.config import ConfigError, ResolvedConfig, WorkbenchConfig, resolve
from workbench.redact import mask_text

# Tables are wide: when output goes to a file or a pipe (no terminal to size them by), use 200 columns
# instead of rich's default 80 so that logs and CI output stay readable.
_WIDTH = None if sys.stdout.isatty() else 200
console = Console(width=_WIDTH)
err_console = Console(stderr=True, width=_WIDTH)

ConfigOption = Annotated[
    Path | None,
    typer.Option(
        "--config",
        "-c",
        help="TOML or YAML config file (defaults < MLFLOW_* environment < file < --set).",
        exists=False,
    ),
]
SetOption = Annotated[
    list[str] | None,
    typer.Option("--set", help="Override one config value, e.g. --set ppo.learning_rate=0.001 (repeatable)."),
]
JsonOption = Annotated[bool, typer.Option("--json", help="Print machine-readable JSON instead of a table.")]
BoardFileOption = Annotated[
    Path | None, typer.Option("--file", help="Leaderboard definition (default studies/leaderboard.toml).")
]
OnlyOption = Annotated[
    str | None,
    typer.Option(
        "--only",
        help="Comma-separated strategy keys: only these strategies (default: every one of the profile).",
    ),
]


def strategy_keys(only: str | None) -> list[str]:
    """The strategy keys of ``--only`` (none: every strategy)."""
    return [k.strip() for k in (only or "").split(",") if k.strip()]


ProgressOption = Annotated[
    bool,
    typer.Option(
        "--progress/--no-progress",
        help="Progress bar with ETA (only when stdout is a terminal, never with --json).",
    ),
]


def resolve_config(path: Path | None, overrides: list[str] | None) -> WorkbenchConfig:
    """Load the config or exit with the error message (exit code 2)."""
    return resolve_config_sources(path, overrides).config


def resolve_config_sources(path: Path | None, overrides: list[str] | None) -> ResolvedConfig:
    """The config and where each value came from (:func:`workbench.config.resolve`), or exit 2; sets how
    long the command waits for an unreachable service (``tracking.service_wait_s``)."""
    try:
        resolved = resolve(path, overrides or [])
    except ConfigError as exc:
        fail(str(exc), code=2)
        raise  # unreachable; keeps type checkers happy
    outage.set_window(resolved.config.tracking.service_wait_s)
    return resolved


def fail(message: str, code: int = 1) -> None:
    """Print an error (credentials masked) to stderr and exit with ``code``."""
    err_console.print(f"[bold red]error:[/] {mask_text(message)}", highlight=False, soft_wrap=True)
    raise typer.Exit(code)


def _jsonable(value: Any) -> Any:
    if isinstance(value, str):
        return mask_text(value)
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if hasattr(value, "item") and callable(value.item):  # numpy scalars
        return _jsonable(value.item())
    if isinstance(value, Path):
        return mask_text(str(value))
    return value


def emit_json(payload: Any) -> None:
    """Print ``payload`` as JSON on stdout (numpy scalars and paths converted, NaN as null, strings
    masked)."""
    typer.echo(json.dumps(_jsonable(payload), indent=2, sort_keys=False))


def emit_table(rows: list[dict[str, Any]], title: str | None = None) -> None:
    """Print rows (dicts with the same keys) as a rich table; floats with 4 significant digits, text
    masked."""
    title = mask_text(title) if title is not None else None
    table = Table(title=title)
    if not rows:
        console.print(f"{title or ''}: no rows")
        return
    for key in rows[0]:
        table.add_column(str(key))
    for row in rows:
        table.add_row(*(_fmt(v) for v in row.values()))
    console.print(table)


def _fmt(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    return mask_text(str(value))
