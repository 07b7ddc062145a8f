"""``workbench controller run``: the exported controller driving cycles closed loop, without torch.

A thin shell over :mod:`workbench.controller` (onnxruntime and numpy; neither torch nor
stable-baselines3 is imported). Prints ``evaluate``'s metrics per cycle and the safe-input counts;
``--json`` prints ``[{"cycle_id", "metrics", "safe_inputs"}, ...]``. ``--out DIR`` writes
``trajectories/<cycle_id>.parquet`` and ``metrics.json``; ``--log`` logs them to the source run. A bad
argument exits with code 2.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from workbench.cli._common import (
    ConfigOption,
    JsonOption,
    SetOption,
    emit_json,
    emit_table,
    fail,
    resolve_config,
)


def run_cmd(
    model: Annotated[
        str,
        typer.Option("--model", help="Controller folder, or runs:/RUN_ID/controller in the MLflow store."),
    ] = "",
    cycle: Annotated[str, typer.Option("--cycle", help="Cycle id, or several comma-separated.")] = "",
    out: Annotated[
        Path | None, typer.Option("--out", help="Write trajectories/<cycle>.parquet and metrics.json here.")
    ] = None,
    log: Annotated[
        bool, typer.Option("--log/--no-log", help="Log trajectories and metrics to the source run.")
    ] = False,
    config: ConfigOption = None,
    set_: SetOption = None,
    as_json: JsonOption = False,
) -> None:
    """Software-in-the-loop: drive each cycle with the ONNX controller through the env."""
    if not model or not cycle:
        fail("--model DIR|runs:/RUN_ID/controller and --cycle ID are required", code=2)
    ids = [c.strip() for c in cycle.split(",") if c.strip()]
    if not ids:
        fail(f"--cycle {cycle!r} names no cycle", code=2)
    cfg = resolve_config(config, set_)
    from workbench.config import ConfigError
    from workbench.controller import load_controller, run_cycles
    from workbench.data import DataError

    try:
        controller = load_controller(model, cfg)
        results = run_cycles(controller, ids, cfg, out=out, log_to_run=log)
    except (ValueError, ConfigError, DataError) as exc:
        fail(str(exc), code=2)
        return
    if as_json:
        emit_json(
            [{"cycle_id": r.cycle_id, "metrics": r.metrics, "safe_inputs": r.warnings} for r in results]
        )
        return
    for r in results:
        rows = [{"metric": k, "value": v} for k, v in r.metrics.items()]
        emit_table(rows, title=f"controller on {r.cycle_id}")
        if r.warnings:
            typer.echo(f"safe-input rules applied on {r.cycle_id}: {r.warnings}")


def register(root: typer.Typer) -> None:
    controller = typer.Typer(help="The exported learned EMS as a controller (onnxruntime, no torch).")
    controller.command("run")(run_cmd)
    root.add_typer(controller, name="controller")
