"""``workbench docs``: the reference pages of the documentation site, generated from the code."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from workbench.cli._common import fail
from workbench.paths import project_root

app = typer.Typer(help="The documentation site (docs/, built by `make docs`).", no_args_is_help=True)


@app.command("reference")
def reference(
    check: Annotated[
        bool,
        typer.Option("--check", help="Write nothing; fail naming each page that differs from the code."),
    ] = False,
    out: Annotated[Path | None, typer.Option(help="Folder of the pages (default docs/reference/).")] = None,
) -> None:
    """Generate the reference pages (command line, configuration, tags, make targets, env) from the
    code into docs/reference/."""
    from workbench.cli._reference import REFERENCE_DIR, render, stale, write

    folder = out if out is not None else project_root() / REFERENCE_DIR
    pages = render()
    if check:
        differ = stale(folder, pages)
        if differ:
            names = ", ".join(str(folder / name) for name in differ)
            fail(f"{names}: differ from the code; run `workbench docs reference` (or `make docs`)")
        typer.echo(f"{folder}: {len(pages)} reference pages agree with the code")
        return
    changed = write(folder, pages)
    for name in pages:
        typer.echo(f"{folder / name}: {'written' if name in changed else 'unchanged'}")


def register(root: typer.Typer) -> None:
    root.add_typer(app, name="docs")
