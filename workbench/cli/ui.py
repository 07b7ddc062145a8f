"""``workbench ui``: the MLflow UI on the local tracking store."""

from __future__ import annotations

import subprocess
import sys
from typing import Annotated

import typer

from workbench.cli._common import ConfigOption, SetOption, resolve_config
from workbench.paths import project_root
from workbench.redact import mask_uri


def ui(
    config: ConfigOption = None,
    set_: SetOption = None,
    port: Annotated[int, typer.Option(help="Port on 127.0.0.1.")] = 5000,
) -> None:
    """Serve the MLflow UI for the configured tracking store on 127.0.0.1 and print its URL."""
    cfg = resolve_config(config, set_)
    uri = cfg.tracking.mlflow_uri
    typer.echo(f"MLflow UI for {mask_uri(uri)} at http://127.0.0.1:{port}  (Ctrl-C to stop)")
    cmd = [sys.executable, "-m", "mlflow", "ui", "--backend-store-uri", uri, "--host", "127.0.0.1"]
    cmd += ["--port", str(port)]
    raise typer.Exit(subprocess.call(cmd, cwd=project_root()))


def register(root: typer.Typer) -> None:
    root.command("ui")(ui)
