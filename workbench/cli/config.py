"""``workbench config``: show and check the resolved configuration."""

from __future__ import annotations

import typer

from workbench.cli._common import ConfigOption, JsonOption, SetOption, emit_json, resolve_config_sources
from workbench.config import flatten, to_dict
from workbench.config_fields import field_doc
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
    """Print the resolved configuration, where each value came from (default, env VARIABLE, the config
    file, --set) and each field's status (paper, recommended, research, infrastructure: a
    ``# status: ...`` line above each run of fields that share one); fails naming any unknown key or
    mistyped value. Credentials are masked.

    ``--json`` prints the sections as nested objects plus ``sources`` and ``status``: dotted key -> where
    from, and dotted key -> status.
    """
    resolved = resolve_config_sources(config, set_)
    flat = flatten(resolved.config)
    status = {key: field_doc(key).status for key in flat}
    if as_json:
        emit_json({**to_dict(resolved.config), "sources": dict(resolved.sources), "status": status})
        return
    shown = None
    for key, value in flat.items():
        if status[key] != shown:
            shown = status[key]
            typer.echo(f"# status: {shown}")
        typer.echo(f"{key} = {mask_values(value)!r}  # {resolved.sources[key]}")


def register(root: typer.Typer) -> None:
    root.add_typer(app, name="config")
