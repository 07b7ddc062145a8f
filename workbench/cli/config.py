"""``workbench config``: show and check the resolved configuration."""

from __future__ import annotations

import typer

from workbench.cli._common import ConfigOption, JsonOption, SetOption, emit_json, resolve_config_sources
from workbench.config import flatten, to_dict
from workbench.redact import mask_values

app = typer.Typer(
    help="Show or check the resolved configuration (defaults < environment < file < --set).",
    no_args_is_help=True,
)


@app.command("show")
def show(
    config: ConfigOption = None,
    set_: SetOption = None,
    as_json: JsonOption = False,
) -> None:
    """Print the resolved configuration and where each value came from (default, env VARIABLE, the
    config file, --set); fails naming any unknown key or mistyped value. Credentials are masked.

    ``--json`` prints the sections as nested objects plus ``sources``: dotted key -> where from.
    """
    resolved = resolve_config_sources(config, set_)
    if as_json:
        emit_json({**to_dict(resolved.config), "sources": dict(resolved.sources)})
        return
    for key, value in flatten(resolved.config).items():
        typer.echo(f"{key} = {mask_values(value)!r}  # {resolved.sources[key]}")


def register(root: typer.Typer) -> None:
    root.add_typer(app, name="config")
