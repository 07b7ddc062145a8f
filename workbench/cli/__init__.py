"""The ``workbench`` command line: one Typer app, one module per command group.

Each group lives in its own module (``data``, ``env``, ``baseline``, ``agent`` for train/transfer/
evaluate, ``export``, ``controller``, ``study``, ``leaderboard``, ``figures``, ``ui``) and registers
itself with ``register(app)``.
The root group imports a module only when one of its commands runs or a help page lists it, so
``workbench data list`` does not pay for MLflow (``figures``) or the compiled powertrain;
``workbench --help`` loads them all.
"""

from __future__ import annotations

import importlib
import sys
from collections.abc import Callable
from typing import TYPE_CHECKING, Annotated, Any

import typer
from typer.core import TyperGroup

from workbench import __version__, outage
from workbench.redact import mask_output

if TYPE_CHECKING:
    from typer import _click  # Typer vendors click; its Context and Command are what TyperGroup uses

# Top-level command -> the module of workbench.cli that registers it, in the order `--help` lists them
# (the commands, then the groups). A command missing here still works (an unknown name loads every
# module), only slower to start; tests/test_data_imports.py checks that every registered one is listed.
COMMAND_MODULES = {
    "train": "agent",
    "transfer": "agent",
    "evaluate": "agent",
    "export": "export",
    "ui": "ui",
    "optuna-dashboard": "ui",
    "config": "config",
    "data": "data",
    "env": "env",
    "baseline": "baseline",
    "study": "study",
    "leaderboard": "leaderboard",
    "figures": "figures",
    "docs": "docs",
    "report": "report",
    "vehicle": "vehicle",
    "controller": "controller",
}


class _LazyGroup(TyperGroup):
    """The root group: a command group's module is imported on first use of one of its commands."""

    def __init__(self, **attrs: Any) -> None:
        super().__init__(**attrs)
        self._loaded_modules: set[str] = set()

    def list_commands(self, ctx: _click.Context) -> list[str]:
        for module in dict.fromkeys(COMMAND_MODULES.values()):
            self._load(module)
        listed = [name for name in COMMAND_MODULES if name in self.commands]
        return listed + [name for name in self.commands if name not in COMMAND_MODULES]

    def get_command(self, ctx: _click.Context, cmd_name: str) -> _click.Command | None:
        if cmd_name not in self.commands and cmd_name in COMMAND_MODULES:
            self._load(COMMAND_MODULES[cmd_name])
        if cmd_name not in self.commands:  # not in the table: load every module (and suggest from all)
            self.list_commands(ctx)
        return super().get_command(ctx, cmd_name)

    def _load(self, module_name: str) -> None:
        if module_name in self._loaded_modules:
            return
        self._loaded_modules.add(module_name)
        group_app = typer.Typer()
        importlib.import_module(f"workbench.cli.{module_name}").register(group_app)
        for name, command in typer.main.get_group(group_app).commands.items():
            self.add_command(command, name)


app = typer.Typer(
    name="workbench",
    help="HEV energy-management research workbench (transfer-DRL PPO, DP/ECMS baselines, TSDC data).",
    cls=_LazyGroup,
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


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


def guarded(command: Callable[[], object]) -> None:
    """Run ``command`` as the command line runs every command: what it prints is masked
    (:func:`~workbench.redact.mask_output`); a shared service that stayed unreachable ends it with one
    line and exit code :data:`workbench.outage.EXIT_CODE`, any other uncaught error with its masked
    traceback and 1; ``typer.Exit`` gives its code."""
    mask_output()
    try:
        command()
    except typer.Exit as exc:
        sys.exit(exc.exit_code)
    except Exception as exc:  # in the app, click handles its own (usage errors, typer.Exit) before this
        outage.report(exc)
        sys.exit(outage.EXIT_CODE if outage.unavailable(exc) is not None else 1)


def main() -> None:
    """Console-script entry point (:func:`guarded`)."""
    guarded(app)
