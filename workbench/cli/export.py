"""``workbench export``: a trained run's policy as an ONNX controller folder, logged to the run.

A thin shell over :func:`workbench.agents.export.export_run` (imported inside the command, so
``workbench --help`` stays fast). Prints the folder, the graph's largest deviation from SB3's
``predict`` and the ``runs:/`` URI that ``workbench controller run --model`` reads; ``--json`` prints
them as JSON. A bad argument exits with code 2.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from workbench.cli._common import ConfigOption, JsonOption, SetOption, emit_json, fail, resolve_config

FORMATS = ("onnx",)


def export_cmd(
    run: Annotated[str, typer.Option("--run", help="Run id of a trained model (any learner).")] = "",
    format_: Annotated[str, typer.Option("--format", help="Export format (onnx).")] = "onnx",
    out: Annotated[
        Path | None,
        typer.Option("--out", help="Folder for policy.onnx and controller.json (default: a temporary one)."),
    ] = None,
    log: Annotated[
        bool, typer.Option("--log/--no-log", help="Log the folder to the run as controller/.")
    ] = True,
    config: ConfigOption = None,
    set_: SetOption = None,
    as_json: JsonOption = False,
) -> None:
    """Export a run's deterministic policy (raw observation -> action) as policy.onnx + controller.json."""
    if not run:
        fail("--run RUN_ID is required", code=2)
    if format_ not in FORMATS:
        fail(f"--format must be one of {', '.join(FORMATS)}, got {format_!r}", code=2)
    cfg = resolve_config(config, set_)
    from workbench.agents.export import export_run
    from workbench.config import ConfigError
    from workbench.data import DataError

    try:
        result = export_run(run, cfg, out=out, log=log)
    except (ValueError, ConfigError, DataError) as exc:
        fail(str(exc), code=2)
        return
    payload = {
        "run_id": result.run_id,
        "folder": str(result.folder),
        "max_abs_diff": result.max_abs_diff,
        "artifact_uri": result.artifact_uri,
    }
    if as_json:
        emit_json(payload)
        return
    typer.echo(f"exported run {result.run_id} to {result.folder}")
    typer.echo(f"graph vs predict(deterministic=True): max |difference| {result.max_abs_diff:.3g}")
    if result.artifact_uri:
        typer.echo(f"logged as {result.artifact_uri}")


def register(root: typer.Typer) -> None:
    root.command("export")(export_cmd)
