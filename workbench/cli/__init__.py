"""The ``workbench`` command line: one Typer app, one module per command group.

Each group lives in its own module (``data``, ``env``, ``baseline``, ``agent`` for train/transfer/
evaluate, ``study``, ``figures``, ``ui``) and registers itself here.
"""

from __future__ import annotations

import importlib
from typing import Annotated

import typer

from workbench import __version__

app = typer.Typer(
    name="workbench",
    help="HEV energy-management research workbench (transfer-DRL PPO, DP/ECMS baselines, TSDC data).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

# Command groups, in the order `--help` lists them. Each module exposes `register(app)`.
_GROUP_MODULES = ("config", "data", "env", "baseline", "agent", "study", "figures", "ui")


def _version(value: bool) -> None:
    if value:
        typer.echo(f"workbench {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: Annotated[
        bool, typer.Option("--version", callback=_version, is_eager=True, help="Print the version and exit.")
    ] = False,
) -> None:
    """HEV energy-management research workbench."""


for _name in _GROUP_MODULES:
    try:
        _module = importlib.import_module(f"workbench.cli.{_name}")
    except ModuleNotFoundError as _exc:  # a group whose module is not written yet
        if _exc.name != f"workbench.cli.{_name}":
            raise
        continue
    _module.register(app)


def main() -> None:
    """Console-script entry point."""
    app()
