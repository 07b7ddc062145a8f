"""``workbench config``: show and check the resolved configuration."""

from __future__ import annotations

import typer

from workbench.cli._common import ConfigOption, JsonOption, SetOption, emit_json, resolve_config
from workbench.config import flatten, to_dict

app = typer.Typer(
    help="Show or check the resolved configuration (defaults < file < --set).", no_args_is_help=True
)


@app.command("show")
def show(
    config: ConfigOption = None,
    set_: SetOption = None,
    as_json: JsonOption = False,
) -> None:
    """Print the resolved configuration; fails naming any unknown key or mistyped value."""
    cfg = resolve_config(config, set_)
    if as_json:
        emit_json(to_dict(cfg))
        return
    for key, value in flatten(cfg).items():
        typer.echo(f"{key} = {value!r}")


def register(root: typer.Typer) -> None:
    root.add_typer(app, name="config")
