"""``workbench ui`` and ``workbench optuna-dashboard``: the MLflow UI and Optuna's dashboard, on 127.0.0.1."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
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


def optuna_dashboard(
    storage: Annotated[
        str | None,
        typer.Option(help="Optuna storage URL or journal file (default: the studies' journal file)."),
    ] = None,
    port: Annotated[int, typer.Option(help="Port on 127.0.0.1.")] = 8080,
) -> None:
    """Serve Optuna's dashboard for the study storage on 127.0.0.1 and print its URL."""
    import optuna_dashboard as dashboard  # start-up weight: only this command needs it

    from workbench.studies.storage import default_storage_url, open_storage

    url = storage or default_storage_url()
    if storage is None and not Path(url).exists():
        raise typer.BadParameter(f"no study storage at {url}: run a study first, or pass --storage")
    backend = open_storage(url)
    typer.echo(f"Optuna dashboard for {mask_uri(url)} at http://127.0.0.1:{port}  (Ctrl-C to stop)")
    dashboard.run_server(backend, host="127.0.0.1", port=port)


def register(root: typer.Typer) -> None:
    root.command("ui")(ui)
    root.command("optuna-dashboard")(optuna_dashboard)
