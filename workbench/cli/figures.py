"""``workbench figures``: regenerate the paper's figures from tracked runs, and serve them."""

from __future__ import annotations

import functools
import http.server
from pathlib import Path
from typing import Annotated

import mlflow
import typer

from workbench.cli._common import ConfigOption, JsonOption, SetOption, emit_json, fail, resolve_config
from workbench.paths import dashboards_dir
from workbench.redact import mask_uri
from workbench.tracking import resolve_tracking_uri

app = typer.Typer(
    help="Regenerate the paper's figures from tracked runs into dashboards/.", no_args_is_help=True
)


@app.command("build")
def build(
    study: Annotated[
        list[str] | None,
        typer.Option("--study", help="Only this study (repeatable); default: every finished one."),
    ] = None,
    out: Annotated[Path | None, typer.Option(help="Output folder (default dashboards/).")] = None,
    mlflow_ui_url: Annotated[
        str | None,
        typer.Option(
            "--mlflow-ui-url",
            envvar="WORKBENCH_MLFLOW_UI_URL",
            help="Base URL of the MLflow UI the study pages link runs to (default http://127.0.0.1:5000, "
            "where `make ui` serves).",
        ),
    ] = None,
    config: ConfigOption = None,
    set_: SetOption = None,
    as_json: JsonOption = False,
) -> None:
    """Write every figure of the finished studies as offline HTML (+ PNG) with index pages."""
    from workbench.figures.build import build_all
    from workbench.figures.study_page import DEFAULT_MLFLOW_UI_URL
    from workbench.figures.tracked import LAYOUTS

    unknown = [s for s in study or [] if s not in LAYOUTS]
    if unknown:
        fail(f"--study {unknown[0]!r}: no figures for it; studies with figures: {', '.join(LAYOUTS)}", code=2)
    cfg = resolve_config(config, set_)
    client = mlflow.MlflowClient(resolve_tracking_uri(cfg.tracking.mlflow_uri))
    root = out or dashboards_dir()
    report = build_all(
        client, root, studies=study or None, mlflow_ui_url=mlflow_ui_url or DEFAULT_MLFLOW_UI_URL
    )
    if as_json:
        emit_json({"out": root, "sections": report.sections, "skipped": report.skipped, "png": report.png})
        return
    if not report.png:
        typer.echo(
            "PNG export skipped: no Chromium found (apt-get install chromium); HTML pages were written."
        )
    for folder, title, caption in report.sections:
        typer.echo(f"{root / folder / 'index.html'}  {title}: {caption}")
    for reason in report.skipped:
        typer.echo(f"skipped: {reason}")
    if not any(folder != "dataset" for folder, _, _ in report.sections):
        typer.echo(
            f"no finished study in {mask_uri(cfg.tracking.mlflow_uri)}: "
            "run e.g. `make study-source-count PROFILE=quick`"
        )
    typer.echo(f"open {root / 'index.html'}")


@app.command("serve")
def serve(
    port: Annotated[int, typer.Option(help="Port on 127.0.0.1.")] = 8765,
    root: Annotated[Path | None, typer.Option(help="Folder to serve (default dashboards/).")] = None,
) -> None:
    """Serve the dashboards folder on 127.0.0.1 and print the URL (Ctrl-C to stop)."""
    folder = root or dashboards_dir()
    if not (folder / "index.html").exists():
        fail(f"{folder / 'index.html'} does not exist: run `make figures` first")
    handler = functools.partial(http.server.SimpleHTTPRequestHandler, directory=str(folder))
    with http.server.ThreadingHTTPServer(("127.0.0.1", port), handler) as server:
        typer.echo(f"dashboards at http://127.0.0.1:{server.server_address[1]}/  (Ctrl-C to stop)")
        try:
            server.serve_forever()
        except KeyboardInterrupt:
            typer.echo("stopped")


def register(root: typer.Typer) -> None:
    root.add_typer(app, name="figures")
